"""The residual network as a PyTorch module (the learner's side), and its parameters as ``theta``.

A module of its own so that the controller and the simulator, which use
:mod:`t2s_common.core.network` for the network's sizes and layout, never import torch.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import Iterable

import numpy as np
import torch

from t2s_common.core.network import NetworkSpec


def make_torch_module(spec: NetworkSpec, zero_output: bool = False,
                      generator: torch.Generator | None = None) -> torch.nn.Sequential:
    """Build the residual MLP as a float32 ``torch.nn.Sequential``.

    Parameter names are exactly those of :meth:`NetworkSpec.param_layout` (``layer1.weight``, ...);
    the module maps input rows (n, input_dim) to residuals (n, n_out). A feature model is
    ``[FeatureLayer, Linear without bias]`` (:class:`FeatureLayer`; its raw inputs are normalised
    inside it).

    Args:
        spec: network specification.
        zero_output: zero the output layer, so that the initial residual is exactly 0.
        generator: torch RNG for the initialisation (PyTorch's default ``nn.Linear`` scheme:
            kaiming-uniform weights, uniform(+-1/sqrt(fan_in)) biases). ``None`` uses the global RNG.
    """
    if spec.is_feature_model:
        return _feature_module(spec, zero_output, generator)
    modules: OrderedDict[str, torch.nn.Module] = OrderedDict()
    for k, (n_in, n_out) in enumerate(spec.layer_dims, start=1):
        layer = torch.nn.Linear(n_in, n_out, dtype=torch.float32)
        with torch.no_grad():
            torch.nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5.0), generator=generator)
            bound = 1.0 / math.sqrt(n_in)
            torch.nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
        modules[f'layer{k}'] = layer
        if k < spec.n_layers:
            modules[f'relu{k}'] = torch.nn.ReLU()
    module = torch.nn.Sequential(modules)
    if zero_output:
        with torch.no_grad():
            module[-1].weight.zero_()
            module[-1].bias.zero_()
    return module


class FeatureLayer(torch.nn.Module):
    """The fixed feature map of a feature model (:mod:`t2s_common.core.features`), float32.

    Maps raw network input rows (B, input_dim) to the features (B, D) of their normalised feature
    inputs. Initialised from ``generator``: 'rff' w ~ N(0, I / l^2), b ~ U(0, 2 pi); 'rbf' centres
    ~ N(0, I) in normalised units (a caller with its own centres loads them into the slow set).
    """

    def __init__(self, spec: NetworkSpec, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.kind = spec.features
        self.inv_two_l2 = 0.5 / spec.length_scale ** 2
        self.scale = math.sqrt(2.0 / spec.hidden[0])
        self.register_buffer('idx', torch.tensor(spec.feature_inputs, dtype=torch.long))
        self.register_buffer('offset', torch.tensor(spec.input_offset, dtype=torch.float32))
        self.register_buffer('in_scale', torch.tensor(spec.input_scale, dtype=torch.float32))
        shape = (spec.hidden[0], spec.n_features)
        first = torch.randn(shape, generator=generator, dtype=torch.float32)
        if self.kind == 'rff':
            self.weight = torch.nn.Parameter(first / spec.length_scale)
            self.bias = torch.nn.Parameter(
                torch.rand(shape[0], generator=generator, dtype=torch.float32) * (2.0 * math.pi))
        else:
            self.centres = torch.nn.Parameter(first)

    def normalised(self, inp: torch.Tensor) -> torch.Tensor:
        """z (B, n_z) of the input rows (B, input_dim)."""
        return (inp[:, self.idx] - self.offset) / self.in_scale

    def forward(self, inp: torch.Tensor) -> torch.Tensor:
        z = self.normalised(inp)
        if self.kind == 'rff':
            return self.scale * torch.cos(torch.nn.functional.linear(z, self.weight, self.bias))
        d2 = (z[:, None, :] - self.centres[None, :, :]).square().sum(dim=2)
        return torch.exp(-self.inv_two_l2 * d2)

    def input_jacobian(self, inp: torch.Tensor, cols: slice,
                       col_scale: torch.Tensor | None = None) -> torch.Tensor:
        """d phi / d inp[:, cols] per row of ``inp`` (B, input_dim): (B, D, c), each column
        divided by ``col_scale`` (c,) if given; 0 in the columns the features do not see.
        """
        z = self.normalised(inp)
        if self.kind == 'rff':
            dz = (-self.scale * torch.sin(torch.nn.functional.linear(z, self.weight, self.bias)))
            dz = dz.unsqueeze(-1) * self.weight                      # (B, D, n_z)
        else:
            phi = self.forward(inp)
            dz = (-2.0 * self.inv_two_l2) * phi.unsqueeze(-1) * (z[:, None, :] - self.centres)
        full = torch.zeros(inp.shape[0], dz.shape[1], inp.shape[1], dtype=dz.dtype)
        full[:, :, self.idx] = dz / self.in_scale
        jac = full[:, :, cols]
        return jac if col_scale is None else jac / col_scale


def _feature_module(spec: NetworkSpec, zero_output: bool,
                    generator: torch.Generator | None) -> torch.nn.Sequential:
    features = FeatureLayer(spec, generator)
    out = torch.nn.Linear(spec.hidden[0], spec.n_out, bias=False, dtype=torch.float32)
    with torch.no_grad():
        if zero_output:
            out.weight.zero_()
        else:
            torch.nn.init.kaiming_uniform_(out.weight, a=math.sqrt(5.0), generator=generator)
    return torch.nn.Sequential(OrderedDict([('layer1', features), ('layer2', out)]))


def _torch_tensors(module: torch.nn.Module, spec: NetworkSpec,
                   names: Iterable[str] | None = None) -> list[tuple[str, torch.Tensor]]:
    layout = spec.param_layout() if names is None else [
        (n, s) for n, s in spec.param_layout() if n in set(names)]
    params = dict(module.named_parameters())
    out = []
    for name, shape in layout:
        if name not in params:
            raise ValueError(f'module has no parameter {name!r} required by {spec}')
        if tuple(params[name].shape) != shape:
            raise ValueError(f'parameter {name!r} has shape {tuple(params[name].shape)}, expected {shape}')
        out.append((name, params[name]))
    return out


def flatten_params(module: torch.nn.Module, spec: NetworkSpec, set_name: str | None = None) -> np.ndarray:
    """Parameters of ``module`` as a flat float32 vector in layout order, shape (n_params,)
    (or only the tensors of ``set_name``).
    """
    names = None if set_name is None else spec.set_names(set_name)
    tensors = _torch_tensors(module, spec, names)
    return np.concatenate([p.detach().cpu().reshape(-1).numpy() for _, p in tensors]).astype(np.float32)


def load_flat_params(module: torch.nn.Module, spec: NetworkSpec, flat: np.ndarray,
                     set_name: str | None = None) -> None:
    """Copy a flat vector (layout order) into ``module``'s parameters in place.

    ``flat`` has n_params entries, or the size of ``set_name``'s tensors if that is given.
    """
    names = None if set_name is None else spec.set_names(set_name)
    tensors = _torch_tensors(module, spec, names)
    flat = np.asarray(flat, dtype=np.float32).reshape(-1)
    expected = sum(p.numel() for _, p in tensors)
    if flat.size != expected:
        raise ValueError(f'flat parameter vector has {flat.size} entries, expected {expected}')
    offset = 0
    with torch.no_grad():
        for _, p in tensors:
            n = p.numel()
            p.copy_(torch.from_numpy(flat[offset:offset + n].copy()).reshape(p.shape))
            offset += n


def input_jacobian(module: torch.nn.Sequential, inp: torch.Tensor, cols: slice,
                   col_scale: torch.Tensor | None = None) -> torch.Tensor:
    """Jacobian of the output of ``module`` (Linear and ReLU layers) with respect to the input
    columns ``cols``, per row of ``inp`` (B, n_in): shape (B, n_out, c).

    The ReLU masks are those of ``inp``; the result is differentiable with respect to the layers'
    weights (a penalty on it trains them). ``col_scale`` (c,): the columns were divided by it
    before the module (the learner's input normalisation), so the Jacobian is divided by it too:
    with respect to the raw inputs. A module that starts with a :class:`FeatureLayer` is its
    features' Jacobian followed by the linear layers.
    """
    if isinstance(module[0], FeatureLayer):
        jac = module[0].input_jacobian(inp, cols, col_scale)
        for layer in list(module)[1:]:
            jac = torch.matmul(layer.weight, jac)
        return jac
    first = next(m for m in module if isinstance(m, torch.nn.Linear))
    jac = first.weight[:, cols]
    if col_scale is not None:
        jac = jac / col_scale
    jac = jac.expand(inp.shape[0], *jac.shape)
    x = inp
    seen_first = False
    for layer in module:
        if isinstance(layer, torch.nn.Linear):
            if seen_first:
                jac = torch.matmul(layer.weight, jac)
            seen_first = True
            x = layer(x)
        elif isinstance(layer, torch.nn.ReLU):
            jac = (x > 0).to(jac.dtype).unsqueeze(-1) * jac
            x = layer(x)
        else:
            raise ValueError(f'input_jacobian: unsupported layer {layer!r}')
    return jac
