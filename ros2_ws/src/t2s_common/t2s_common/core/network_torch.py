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
    the module maps input rows (n, input_dim) to residuals (n, n_out).

    Args:
        spec: network specification.
        zero_output: zero the output layer, so that the initial residual is exactly 0.
        generator: torch RNG for the initialisation (PyTorch's default ``nn.Linear`` scheme:
            kaiming-uniform weights, uniform(+-1/sqrt(fan_in)) biases). ``None`` uses the global RNG.
    """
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
    with respect to the raw inputs.
    """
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
