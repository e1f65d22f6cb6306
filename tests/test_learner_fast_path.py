"""The learner's fast path changes the cost of an update, never its numbers.

* :class:`~t2s_learner.optim.Adam` (torch's functional Adam, fused kernel) gives parameters
  bit-identical to ``torch.optim.Adam(fused=True)``, on a full MLP with autograd gradients.
* :func:`~t2s_learner.optim.output_layer_grads` is bit-identical to autograd's gradient, and so
  are the parameters after many Adam steps that keep the moment estimates.
* A whole :class:`~t2s_learner.learner.Learner` replay is bit-identical with and without it (t2s:
  fast and slow schedules).

Bit-identical matters: the committed results (results/, docs/results.md) must stay reproducible.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from t2s_common.core.methods import load_method
from t2s_common.plants.planar_model import PlantParams
from t2s_learner.learner import Learner, LearnerConfig
from t2s_learner.optim import Adam
from t2s_learner.optim import loss as _loss
from t2s_learner.optim import output_layer_grads as _output_layer_grads


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One intra-op thread, as the learner runs (on a loaded machine two threads make every small
    op wait for the other)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _data(gen, batch, n_in, n_out):
    h = torch.relu(torch.randn(batch, n_in, generator=gen))
    return h, 0.1 * torch.randn(batch, n_out, generator=gen)


def test_closed_form_grads_match_autograd_through_many_adam_steps():
    torch.manual_seed(0)
    ours = torch.nn.Linear(64, 3)
    ref = torch.nn.Linear(64, 3)
    ref.load_state_dict(ours.state_dict())
    opt = Adam([ours.weight, ours.bias], lr=3e-3)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=3e-3, fused=True)
    gen = torch.Generator().manual_seed(1)
    for update in range(60):
        h, target = _data(gen, 32, 64, 3)
        inv = torch.tensor(1.0 / 32, dtype=torch.float32)
        for it in range(20):
            grads, loss = _output_layer_grads(ours, h, target, inv)
            opt.step(grads)
            ref_opt.zero_grad(set_to_none=True)
            ref_loss = _loss(ref(h), target)
            ref_loss.backward()
            assert torch.equal(grads[0], ref.weight.grad) and torch.equal(grads[1], ref.bias.grad), \
                f'gradient differs at update {update}, iteration {it}'
            assert float(loss) == float(ref_loss.detach())
            ref_opt.step()
        assert torch.equal(ours.weight, ref.weight) and torch.equal(ours.bias, ref.bias), update
    assert not torch.equal(ours.weight, torch.nn.Linear(64, 3).weight)  # it did train


def test_adam_on_a_full_mlp_matches_torch_adam():
    def mlp():
        torch.manual_seed(5)
        return torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 3))

    ours, ref = mlp(), mlp()
    opt = Adam(list(ours.parameters()), lr=1e-3)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-3, fused=True)
    gen = torch.Generator().manual_seed(2)
    for _ in range(40):
        x, target = _data(gen, 128, 8, 3)
        for _ in range(5):
            opt.step(list(torch.autograd.grad(_loss(ours(x), target), opt.params)))
            ref_opt.zero_grad(set_to_none=True)
            _loss(ref(x), target).backward()
            ref_opt.step()
    for a, b in zip(ours.parameters(), ref.parameters()):
        assert torch.equal(a, b)
    assert not torch.equal(ours[0].weight, mlp()[0].weight)  # it did train


def _replay(method_name: str, closed_form: bool, steps: int = 260,
            **config) -> tuple[np.ndarray, list]:
    """A learner fed a deterministic synthetic trajectory; its final theta and update losses."""
    method = load_method(method_name)
    learner = Learner(LearnerConfig(method=method, dt_s=0.02, seed=7, torch_threads=1, **config),
                      PlantParams())
    if not closed_form:
        learner._closed_form = [False] * len(learner._closed_form)
    rng = np.random.default_rng(3)
    x = np.zeros(6)
    losses = []
    for k in range(steps):
        u = 0.13 + 0.02 * rng.standard_normal(2)
        x_next = x + 0.02 * np.concatenate([x[3:], 0.1 * rng.standard_normal(3)])
        i = learner.add_transition(x, u, x_next, k * 0.02)
        losses += [(u_.loss_before, u_.loss_after) for u_ in learner.update(i, step=k)]
        x = x_next
    return learner.flat_params(), losses


@pytest.mark.parametrize('method_name', ['t2s', 'neural'])
def test_learner_replay_is_bit_identical_with_and_without_the_closed_form(method_name):
    fast, fast_losses = _replay(method_name, closed_form=True)
    slow, slow_losses = _replay(method_name, closed_form=False)
    assert len(fast_losses) >= 10  # t2s: 52 fast + 10 slow; neural: 11
    assert np.array_equal(fast, slow)
    assert fast_losses == slow_losses


def test_the_closed_form_takes_the_jacobian_penalties_as_autograd_does():
    penalties = {'jacobian_penalty': 1.0, 'input_jacobian_penalty': 1e-3}
    fast, fast_losses = _replay('t2s', closed_form=True, **penalties)
    slow, slow_losses = _replay('t2s', closed_form=False, **penalties)
    plain, _ = _replay('t2s', closed_form=True)
    np.testing.assert_allclose(fast, slow, rtol=1e-3, atol=1e-5)   # float32 Adam, 260 steps
    np.testing.assert_allclose(fast_losses, slow_losses, rtol=1e-3, atol=1e-9)
    assert np.max(np.abs(fast - plain)) > 1e-3   # the penalties changed the fit


def test_closed_form_is_used_exactly_for_output_layer_schedules():
    t2s = Learner(LearnerConfig(method=load_method('t2s'), dt_s=0.02, seed=0), PlantParams())
    by_sets = {tuple(s.sets): flag for s, flag in zip(t2s.config.method.schedules, t2s._closed_form)}
    assert by_sets == {('fast',): True, ('slow',): False}
    neural = Learner(LearnerConfig(method=load_method('neural'), dt_s=0.02, seed=0), PlantParams())
    assert neural._closed_form == [False]  # one schedule over every layer
