"""Residual network r_theta(x, u, psi(t)): architecture, parameter layout, time embedding (NumPy).

The residual is an MLP with ReLU hidden layers and a linear output layer (docs/design.md), or a
*feature model* (:attr:`NetworkSpec.features` 'rff' or 'rbf'): one fixed hidden layer of random
Fourier features or Gaussian radial basis functions of a plant-chosen, normalised subset of the
input, and a linear output layer without bias (:mod:`t2s_common.core.features`). Its input
is ``[x (nx), u (nu), psi (embed_dim)]`` (``psi`` only if the network uses time); its output is the
continuous-time residual of the state derivatives at the plant's ``residual_idx``
(:class:`t2s_common.plants.Plant`). The sizes come from the plant (:meth:`NetworkSpec.for_plant`;
the planar quadrotor's: ``x (6), u (2)`` and the residual ``[ddx, ddz, ddphi]``, m/s^2, m/s^2,
rad/s^2).

Parameters travel as one flat float32 vector ``theta``: every tensor of :meth:`NetworkSpec.param_layout`
row-major (PyTorch order), back to back. The last layer is the *fast* set, all others the *slow*
set, so ``theta = [slow | fast]``. The network itself is built by :mod:`t2s_common.core.network_torch`
(learner) and :mod:`t2s_common.core.network_casadi` (controller); this module imports neither torch
nor CasADi.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from t2s_common.plants import Plant

#: Names of the two parameter sets, in the order they appear in a weight message pair.
SET_NAMES: tuple[str, str] = ('fast', 'slow')
#: Kinds of residual network (:attr:`NetworkSpec.features`): the ReLU MLP, random Fourier
#: features of a Gaussian kernel, Gaussian radial basis functions.
FEATURE_KINDS: tuple[str, ...] = ('mlp', 'rff', 'rbf')


# ----------------------------------------------------------------------------------------------
# Network specification
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkSpec:
    """Architecture of the residual network.

    Input ``[x(nx), u(nu), psi(embed_dim) if use_time]``, ReLU after every hidden layer, linear
    output (``n_out``). The sizes ``n_out``, ``nx`` and ``nu`` (keyword-only) are the plant's:
    :meth:`for_plant` takes them from a plant. A feature model ('rff', 'rbf') has one hidden layer
    of ``hidden[0]`` features of the inputs ``feature_inputs``, normalised as
    ``(input - input_offset) / input_scale``, and no output bias; :meth:`for_plant` takes those
    inputs and their normalisation from the plant too.
    """

    hidden: tuple[int, ...]
    """Widths of the hidden layers, e.g. ``(64, 64)``."""
    use_time: bool
    """Whether the time embedding psi(t) is part of the input."""
    embed_dim: int = 32
    """Dimension d of psi(t) (even). Also the size of the ``psi`` input of the CasADi functions,
    which is ignored when ``use_time`` is False."""
    n_out: int = field(kw_only=True)
    """Number of outputs: one per entry of the plant's ``residual_idx`` (planar: [ddx, ddz, ddphi])."""
    nx: int = field(kw_only=True)
    """State size: the first ``nx`` inputs are the state."""
    nu: int = field(kw_only=True)
    """Input size: the next ``nu`` inputs are the plant's inputs."""
    features: str = field(default='mlp', kw_only=True)
    """Kind of network (:data:`FEATURE_KINDS`): 'mlp' (ReLU layers, all trainable), 'rff'
    (``phi_j = sqrt(2/D) cos(w_j . z + b_j)``, w_j ~ N(0, I / length_scale^2), b_j ~ U(0, 2 pi)) or
    'rbf' (``phi_j = exp(-|z - c_j|^2 / (2 length_scale^2))``, centres c_j); z = the normalised
    feature inputs. The features are the slow set, fixed at their initialisation."""
    length_scale: float = field(default=1.0, kw_only=True)
    """Length scale l of the feature kernels, in normalised input units ('mlp': unused)."""
    feature_inputs: tuple[int, ...] = field(default=(), kw_only=True)
    """Indices into ``[x, u]`` of the inputs the features see (the plant's ``feature_inputs``;
    'mlp': unused, empty)."""
    input_offset: tuple[float, ...] = field(default=(), kw_only=True)
    """Centre of each feature input (its normalisation, see :func:`input_normalisation`)."""
    input_scale: tuple[float, ...] = field(default=(), kw_only=True)
    """Scale of each feature input."""

    def __post_init__(self) -> None:
        hidden = tuple(int(h) for h in self.hidden)
        object.__setattr__(self, 'hidden', hidden)
        object.__setattr__(self, 'use_time', bool(self.use_time))
        if not hidden or any(h < 1 for h in hidden):
            raise ValueError(f'NetworkSpec.hidden must be a non-empty tuple of positive widths, got {hidden!r}')
        self._check_features()
        if int(self.embed_dim) != self.embed_dim or self.embed_dim < 2 or self.embed_dim % 2:
            raise ValueError(f'NetworkSpec.embed_dim must be a positive even integer, got {self.embed_dim!r}')
        for name in ('n_out', 'nx', 'nu'):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f'NetworkSpec.{name} must be a positive integer, got {value!r}')
            object.__setattr__(self, name, int(value))

    def _check_features(self) -> None:
        if self.features not in FEATURE_KINDS:
            raise ValueError(f'NetworkSpec.features must be one of {FEATURE_KINDS}, got {self.features!r}')
        for name in ('feature_inputs', 'input_offset', 'input_scale'):
            object.__setattr__(self, name, tuple((int if name == 'feature_inputs' else float)(v)
                                                 for v in getattr(self, name)))
        length = float(self.length_scale)
        object.__setattr__(self, 'length_scale', length)
        if not self.is_feature_model:
            return
        n = len(self.feature_inputs)
        if len(self.hidden) != 1:
            raise ValueError(f'a {self.features} network has one hidden layer (its features), '
                             f'got hidden={self.hidden!r}')
        if self.use_time:
            raise ValueError(f'a {self.features} network takes no time embedding (use_time false)')
        if not (math.isfinite(length) and length > 0.0):
            raise ValueError(f'NetworkSpec.length_scale must be > 0, got {self.length_scale!r}')
        if n == 0 or len(set(self.feature_inputs)) != n \
                or not all(0 <= i < self.nx + self.nu for i in self.feature_inputs):
            raise ValueError(f'NetworkSpec.feature_inputs must be distinct indices into [x, u] '
                             f'({self.nx + self.nu} inputs), got {self.feature_inputs!r}')
        if len(self.input_offset) != n or len(self.input_scale) != n \
                or not all(math.isfinite(v) for v in self.input_offset) \
                or not all(math.isfinite(v) and v > 0.0 for v in self.input_scale):
            raise ValueError(f'NetworkSpec.input_offset and input_scale need {n} finite values '
                             f'(scales > 0), got {self.input_offset!r}, {self.input_scale!r}')

    @classmethod
    def for_plant(cls, plant: Plant, hidden: Sequence[int], use_time: bool,
                  embed_dim: int = 32, features: str = 'mlp',
                  length_scale: float = 1.0) -> 'NetworkSpec':
        """The network of ``plant``: inputs ``[x (plant.nx), u (plant.nu), psi]``, one output per
        entry of ``plant.residual_idx``; a feature model sees the plant's ``feature_inputs``,
        normalised by :func:`input_normalisation`.
        """
        sizes = dict(n_out=len(plant.residual_idx), nx=plant.nx, nu=plant.nu)
        if features == 'mlp':
            return cls(tuple(hidden), use_time, embed_dim, **sizes)
        return cls(tuple(hidden), use_time, embed_dim, **sizes, **feature_fields(plant),
                   features=features, length_scale=length_scale)

    def with_plant(self, plant: Plant) -> 'NetworkSpec':
        """This network (widths, time embedding, kind) with the sizes of ``plant``."""
        return NetworkSpec.for_plant(plant, self.hidden, self.use_time, self.embed_dim,
                                     self.features, self.length_scale)

    @property
    def is_feature_model(self) -> bool:
        """Whether the hidden layer is a fixed feature map ('rff', 'rbf') rather than an MLP."""
        return self.features != 'mlp'

    @property
    def n_features(self) -> int:
        """Number of inputs the feature map sees (``len(feature_inputs)``; 'mlp': 0)."""
        return len(self.feature_inputs)

    @property
    def n_xu(self) -> int:
        """Number of network inputs that are [x, u] (the Jacobian columns)."""
        return self.nx + self.nu

    @property
    def input_dim(self) -> int:
        """Number of network inputs: ``nx + nu`` (planar: 8), plus ``embed_dim`` with time."""
        return self.n_xu + (self.embed_dim if self.use_time else 0)

    @property
    def n_layers(self) -> int:
        """Number of affine layers (hidden layers + output layer)."""
        return len(self.hidden) + 1

    @property
    def layer_dims(self) -> list[tuple[int, int]]:
        """``(in, out)`` of every affine layer, first to last."""
        widths = [self.input_dim, *self.hidden, self.n_out]
        return list(zip(widths[:-1], widths[1:]))

    def param_layout(self) -> list[tuple[str, tuple[int, ...]]]:
        """``(name, shape)`` of every tensor in flat-vector order: ``layer1.weight (out, in)``,
        ``layer1.bias (out,)``, ..., last layer. Feature models: 'rff' ``layer1.weight (D, n_z)``,
        ``layer1.bias (D,)``, 'rbf' ``layer1.centres (D, n_z)``, then ``layer2.weight (n_out, D)``
        (D = hidden[0], n_z = len(feature_inputs); no output bias).
        """
        if self.is_feature_model:
            width, n_z = self.hidden[0], self.n_features
            first = ([('layer1.weight', (width, n_z)), ('layer1.bias', (width,))]
                     if self.features == 'rff' else [('layer1.centres', (width, n_z))])
            return [*first, ('layer2.weight', (self.n_out, width))]
        layout: list[tuple[str, tuple[int, ...]]] = []
        for k, (n_in, n_out) in enumerate(self.layer_dims, start=1):
            layout.append((f'layer{k}.weight', (n_out, n_in)))
            layout.append((f'layer{k}.bias', (n_out,)))
        return layout

    @property
    def n_params(self) -> int:
        """Total number of parameters (length of the flat vector ``theta``)."""
        return sum(_numel(shape) for _, shape in self.param_layout())

    def fast_names(self) -> list[str]:
        """Tensor names of the fast set theta_f (the output layer)."""
        if self.is_feature_model:
            return [f'layer{self.n_layers}.weight']
        return [f'layer{self.n_layers}.weight', f'layer{self.n_layers}.bias']

    def slow_names(self) -> list[str]:
        """Tensor names of the slow set theta_s (all hidden layers)."""
        fast = set(self.fast_names())
        return [name for name, _ in self.param_layout() if name not in fast]

    def set_names(self, set_name: str) -> list[str]:
        """Tensor names of ``set_name`` ('fast' or 'slow')."""
        if set_name == 'fast':
            return self.fast_names()
        if set_name == 'slow':
            return self.slow_names()
        raise ValueError(f"unknown parameter set {set_name!r}; expected one of {SET_NAMES}")

    def set_layout(self, set_name: str) -> list[tuple[str, tuple[int, ...]]]:
        """``(name, shape)`` of the tensors of ``set_name``, in flat-vector order."""
        names = set(self.set_names(set_name))
        return [(name, shape) for name, shape in self.param_layout() if name in names]

    def set_slices(self) -> dict[str, slice]:
        """Where each set lives in ``theta``: ``{'slow': slice(0, n_s), 'fast': slice(n_s, n_params)}``."""
        n_slow = sum(_numel(shape) for _, shape in self.set_layout('slow'))
        return {'fast': slice(n_slow, self.n_params), 'slow': slice(0, n_slow)}

    def arch_hash(self) -> str:
        """Short stable hex digest of everything that defines the meaning of ``theta``."""
        if self.is_feature_model:
            canon = (f't2s-residual-{self.features}/v1;input=x{self.nx}u{self.nu};'
                     f'z={list(self.feature_inputs)};offset={list(self.input_offset)};'
                     f'scale={list(self.input_scale)};features={self.hidden[0]};'
                     f'l={self.length_scale!r};out={self.n_out};layout=torch-row-major')
            return hashlib.sha256(canon.encode('ascii')).hexdigest()[:12]
        canon = (
            f't2s-residual-mlp/v1;input=x{self.nx}u{self.nu}'
            f"{f'psi{self.embed_dim}(sin,cos;omega=pi/i)' if self.use_time else ''};"
            f"hidden={'x'.join(str(h) for h in self.hidden)};act=relu;out={self.n_out};layout=torch-row-major")
        return hashlib.sha256(canon.encode('ascii')).hexdigest()[:12]


def _numel(shape: Sequence[int]) -> int:
    return int(math.prod(shape))


def input_normalisation(plant: Plant, input_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed affine input map of the learner (and of the feature models): ``(offset, scale)``,
    each (input_dim,), normalised input = (input - offset) / scale.

    The state is centred on the plant's :meth:`~t2s_common.plants.Plant.learner_state_offset` (the
    hover state: z = 1 m, the hover height of every task, and for the 3D plant the level
    quaternion), each input on the hover input and scaled by half its range, so that [x, u] reach
    the first layer with magnitudes comparable to psi's (raw thrust varies by ~1e-3 N around
    0.13 N and is invisible next to the 32 unit-size psi inputs). Everything else (and psi) is
    left as is.
    """
    nx, nu = plant.nx, plant.nu
    offset = np.zeros(input_dim)
    scale = np.ones(input_dim)
    offset[:nx] = plant.learner_state_offset()
    offset[nx:nx + nu] = plant.u_hover
    scale[nx:nx + nu] = 0.5 * (plant.u_max - plant.u_min)
    return offset, scale


def feature_fields(plant: Plant) -> dict[str, tuple]:
    """The plant's part of a feature model's :class:`NetworkSpec`: ``feature_inputs`` (the
    plant's) and their ``input_offset`` and ``input_scale`` (:func:`input_normalisation`).
    """
    idx = tuple(int(i) for i in plant.feature_inputs)
    offset, scale = input_normalisation(plant, plant.nx + plant.nu)
    return {'feature_inputs': idx, 'input_offset': tuple(float(offset[i]) for i in idx),
            'input_scale': tuple(float(scale[i]) for i in idx)}


# ----------------------------------------------------------------------------------------------
# Time embedding
# ----------------------------------------------------------------------------------------------
def embedding_frequencies(embed_dim: int = 32) -> np.ndarray:
    """Frequencies omega_i = pi / i, i = 1..d/2 (rad/s), shape (d/2,)."""
    if embed_dim < 2 or embed_dim % 2:
        raise ValueError(f'embed_dim must be a positive even integer, got {embed_dim!r}')
    return math.pi / np.arange(1, embed_dim // 2 + 1, dtype=float)


def time_embedding(t_s: float, embed_dim: int = 32) -> np.ndarray:
    """psi(t) = [sin(omega_1 t)..sin(omega_{d/2} t), cos(omega_1 t)..cos(omega_{d/2} t)], shape (d,)."""
    wt = embedding_frequencies(embed_dim) * float(t_s)
    return np.concatenate([np.sin(wt), np.cos(wt)])


def time_embedding_batch(t_s: np.ndarray, embed_dim: int = 32) -> np.ndarray:
    """:func:`time_embedding` of every entry of ``t_s`` (n,), shape (n, d)."""
    wt = np.asarray(t_s, dtype=float).reshape(-1, 1) * embedding_frequencies(embed_dim)[None, :]
    return np.concatenate([np.sin(wt), np.cos(wt)], axis=1)


def network_input(x: np.ndarray, u: np.ndarray, t_s: np.ndarray | float, spec: NetworkSpec) -> np.ndarray:
    """Network input rows ``[x, u, psi(t)]`` (psi only if ``spec.use_time``).

    Args:
        x: states, shape (n, nx) or (nx,).
        u: inputs, shape (n, nu) or (nu,).
        t_s: times (s), shape (n,) or scalar.
        spec: network specification.

    Returns:
        float64 array of shape (n, input_dim), or (input_dim,) for a single sample.
    """
    single = np.ndim(x) == 1
    x2 = np.atleast_2d(np.asarray(x, dtype=float))
    u2 = np.atleast_2d(np.asarray(u, dtype=float))
    parts = [x2, u2]
    if spec.use_time:
        parts.append(time_embedding_batch(np.atleast_1d(t_s), spec.embed_dim))
    out = np.concatenate(parts, axis=1)
    return out[0] if single else out
