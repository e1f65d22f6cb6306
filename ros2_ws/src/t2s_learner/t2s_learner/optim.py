"""The learner's loss and optimizer steps (ROS-free): Adam, plain gradient steps, and the output
layer's gradient in closed form.

:func:`make_optimizer` builds the optimizer of a schedule (:attr:`UpdateSchedule.optimizer
<t2s_common.core.methods.UpdateSchedule.optimizer>`): 'adam' (:class:`Adam`) or 'sgd'
(:class:`Sgd`, ``theta <- theta - lr * grad``). Every optimizer holds its parameters and takes one
gradient per parameter in :meth:`step`.
"""
from __future__ import annotations

import torch
from torch.optim.adam import adam as functional_adam

from t2s_common.core.methods import UpdateSchedule


def loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Paper eq. (loss): mean over the batch of the squared 2-norm of the residual error (on a
    batch of one: the sum over the outputs of the squared errors).
    """
    return (pred - target).square().sum(dim=1).mean()


class Adam:
    """Adam with torch's defaults (betas (0.9, 0.999), eps 1e-8, no weight decay) through torch's
    functional optimizer API (:func:`torch.optim.adam.adam`, fused CPU kernel), holding its state.

    The same kernel on the same state as ``torch.optim.Adam(params, lr, fused=True)``, so the same
    parameters bit for bit (tests/test_learner_fast_path.py), without that class's per-step Python
    work (profiler record, parameter grouping, grad-mode switch): about 30 us a step against 86 us
    here, which over the 20 steps of a fast update is most of its cost.
    """

    BETAS = (0.9, 0.999)
    EPS = 1e-8

    def __init__(self, params: list[torch.Tensor], lr: float) -> None:
        self.params = list(params)
        self.lr = float(lr)
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format)
                           for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in self.params]

    def step(self, grads: list[torch.Tensor]) -> None:
        """One Adam step with ``grads`` (one per parameter, same shapes), in place."""
        with torch.no_grad():
            functional_adam(self.params, grads, self.exp_avg, self.exp_avg_sq, [], self.steps,
                            fused=True, amsgrad=False, beta1=self.BETAS[0], beta2=self.BETAS[1],
                            lr=self.lr, weight_decay=0.0, eps=self.EPS, maximize=False)


class Sgd:
    """Plain gradient descent without state: ``p <- p - lr * grad``."""

    def __init__(self, params: list[torch.Tensor], lr: float) -> None:
        self.params = list(params)
        self.lr = float(lr)

    def step(self, grads: list[torch.Tensor]) -> None:
        """One step with ``grads`` (one per parameter, same shapes), in place."""
        with torch.no_grad():
            for p, g in zip(self.params, grads):
                p.add_(g, alpha=-self.lr)


def make_optimizer(schedule: UpdateSchedule, params: list[torch.Tensor]) -> Adam | Sgd:
    """The optimizer of ``schedule`` over ``params``, at the schedule's learning rate."""
    if schedule.optimizer == 'sgd':
        return Sgd(params, schedule.lr)
    return Adam(params, schedule.lr)


def output_layer_grads(layer: torch.nn.Linear, h: torch.Tensor, target: torch.Tensor,
                       inv_batch: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Loss of :func:`loss` for ``layer(h)`` and its gradients [d/dW (n_out, n_in), d/db (n_out,)
    (only with a bias)] in closed form, with exactly the operations (and so the rounding) of
    autograd's backward pass: d loss / d pred = (1/B) * (2 * diff), dW = (d pred)^T h, db = sum
    over the batch. On one sample with error e = pred - target: dW = 2 e h^T.

    Args:
        h: (B, n_in) output of the frozen hidden layers; target: (B, n_out); inv_batch: 1/B as a
            float32 scalar tensor.
    """
    with torch.no_grad():
        diff = torch.nn.functional.linear(h, layer.weight, layer.bias) - target
        value = diff.square().sum(dim=1).mean()
        g = inv_batch * (2.0 * diff)
        if layer.bias is None:
            return [torch.mm(g.t(), h)], value
        return [torch.mm(g.t(), h), g.sum(0)], value
