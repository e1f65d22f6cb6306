"""Residual network shared by the learner (PyTorch) and the controller (CasADi), and weight-set layout.

The residual r_theta(x, u, psi(t)) is an MLP with ReLU hidden layers and a linear output layer
(docs/design.md). Its input is ``[x (nx), u (nu), psi (embed_dim)]`` (``psi`` only if the network uses
time); its output is the continuous-time residual of the state derivatives at the plant's
``residual_idx`` (:class:`t2s_common.plants.Plant`). The sizes come from the plant
(:meth:`NetworkSpec.for_plant`); the defaults are the planar quadrotor's: ``x (6), u (2)`` and the
residual ``[ddx, ddz, ddphi]`` (m/s^2, m/s^2, rad/s^2) at :data:`t2s_common.core.model.VEL_IDX`.
The 3D quadrotor has ``x (13), u (4)`` and 6 outputs (3 translational, 3 angular accelerations).

Parameters travel as one flat float32 vector ``theta``: every tensor of :meth:`NetworkSpec.param_layout`
row-major (PyTorch order), back to back. The last layer is the *fast* set, all others the *slow*
set, so ``theta = [slow | fast]``. On the CasADi side ``theta`` is always a runtime input, never a
constant, so a weight update never rebuilds a solver.

Weight messages (docs/interfaces.md) are described ROS-free by :class:`WeightSet`; the learner
node only converts :meth:`WeightSet.layout_dims` and ``data`` to ``std_msgs/Float32MultiArray``.
"""
from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Sequence

import casadi as ca
import numpy as np

from t2s_common.core.model import NU, NX

if TYPE_CHECKING:  # torch is imported lazily (see the PyTorch section)
    import torch

    from t2s_common.plants import Plant

#: Names of the two parameter sets, in the order they appear in a weight message pair.
SET_NAMES: tuple[str, str] = ('fast', 'slow')
#: Magic first field of a weight message header label.
HEADER_MAGIC = 't2s_weights'
#: Number of network inputs that are [x, u] (the Jacobian columns) of the planar network;
#: :attr:`NetworkSpec.n_xu` of any network.
N_XU = NX + NU


# ----------------------------------------------------------------------------------------------
# Network specification
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkSpec:
    """Architecture of the residual MLP.

    Input ``[x(nx), u(nu), psi(embed_dim) if use_time]``, ReLU after every hidden layer, linear
    output (``n_out``). The defaults of ``nx``, ``nu`` and ``n_out`` are the planar quadrotor's;
    :meth:`for_plant` takes them from a plant.
    """

    hidden: tuple[int, ...]
    """Widths of the hidden layers, e.g. ``(64, 64)``."""
    use_time: bool
    """Whether the time embedding psi(t) is part of the input."""
    embed_dim: int = 32
    """Dimension d of psi(t) (even). Also the size of the ``psi`` input of the CasADi functions,
    which is ignored when ``use_time`` is False."""
    n_out: int = 3
    """Number of outputs: one per entry of the plant's ``residual_idx`` (planar: [ddx, ddz, ddphi])."""
    nx: int = NX
    """State size: the first ``nx`` inputs are the state."""
    nu: int = NU
    """Input size: the next ``nu`` inputs are the plant's inputs."""

    def __post_init__(self) -> None:
        hidden = tuple(int(h) for h in self.hidden)
        object.__setattr__(self, 'hidden', hidden)
        object.__setattr__(self, 'use_time', bool(self.use_time))
        if not hidden or any(h < 1 for h in hidden):
            raise ValueError(f'NetworkSpec.hidden must be a non-empty tuple of positive widths, got {hidden!r}')
        if int(self.embed_dim) != self.embed_dim or self.embed_dim < 2 or self.embed_dim % 2:
            raise ValueError(f'NetworkSpec.embed_dim must be a positive even integer, got {self.embed_dim!r}')
        for name in ('n_out', 'nx', 'nu'):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f'NetworkSpec.{name} must be a positive integer, got {value!r}')
            object.__setattr__(self, name, int(value))

    @classmethod
    def for_plant(cls, plant: Plant, hidden: Sequence[int], use_time: bool,
                  embed_dim: int = 32) -> 'NetworkSpec':
        """The network of ``plant``: inputs ``[x (plant.nx), u (plant.nu), psi]``, one output per
        entry of ``plant.residual_idx``.
        """
        return cls(tuple(hidden), use_time, embed_dim, n_out=len(plant.residual_idx),
                   nx=plant.nx, nu=plant.nu)

    def with_plant(self, plant: Plant) -> 'NetworkSpec':
        """This network (widths, time embedding) with the sizes of ``plant``."""
        return NetworkSpec.for_plant(plant, self.hidden, self.use_time, self.embed_dim)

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
        ``layer1.bias (out,)``, ..., last layer.
        """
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
        canon = (
            f't2s-residual-mlp/v1;input=x{self.nx}u{self.nu}'
            f"{f'psi{self.embed_dim}(sin,cos;omega=pi/i)' if self.use_time else ''};"
            f"hidden={'x'.join(str(h) for h in self.hidden)};act=relu;out={self.n_out};layout=torch-row-major")
        return hashlib.sha256(canon.encode('ascii')).hexdigest()[:12]


def _numel(shape: Sequence[int]) -> int:
    return int(math.prod(shape))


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


def casadi_time_embedding(t_s: ca.SX | ca.MX, embed_dim: int = 32) -> ca.SX | ca.MX:
    """Symbolic psi(t) of a scalar SX/MX ``t_s``, shape (d, 1)."""
    wt = ca.DM(embedding_frequencies(embed_dim)) * t_s
    return ca.vertcat(ca.sin(wt), ca.cos(wt))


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


# ----------------------------------------------------------------------------------------------
# PyTorch side (torch is imported inside these functions: the controller and the simulator use
# this module without paying torch's ~2 s import)
# ----------------------------------------------------------------------------------------------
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
    import torch  # only the learner needs torch: the controller and simulator never import it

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
    import torch

    with torch.no_grad():
        for _, p in tensors:
            n = p.numel()
            p.copy_(torch.from_numpy(flat[offset:offset + n].copy()).reshape(p.shape))
            offset += n


# ----------------------------------------------------------------------------------------------
# CasADi side
# ----------------------------------------------------------------------------------------------
_SYM = {'SX': ca.SX, 'MX': ca.MX}
#: Symbol kind measured fastest for calls with DM arguments (MX: about 32 us per stage for r and J
#: of the t2s network against 75 us with SX; see test_benchmark_casadi_eval in tests/test_residual.py).
DEFAULT_KIND = 'MX'


def _sym(kind: str):
    try:
        return _SYM[kind]
    except KeyError:
        raise ValueError(f"kind must be 'SX' or 'MX', got {kind!r}") from None


def _unpack_theta(spec: NetworkSpec, theta):
    """List of (W (out x in), b (out x 1)) views of the symbolic flat vector ``theta``."""
    layers = []
    offset = 0
    for n_in, n_out in spec.layer_dims:
        # theta holds W row-major; CasADi reshapes column-major, so reshape to (in, out) and transpose.
        w = ca.reshape(theta[offset:offset + n_in * n_out], n_in, n_out).T
        offset += n_in * n_out
        b = theta[offset:offset + n_out]
        offset += n_out
        layers.append((w, b))
    return layers


def _inputs(spec: NetworkSpec, kind: str, n: int = 1):
    sym = _sym(kind)
    x = sym.sym('x', spec.nx, n)
    u = sym.sym('u', spec.nu, n)
    psi = sym.sym('psi', spec.embed_dim, n)
    theta = sym.sym('theta', spec.n_params)
    z0 = ca.vertcat(x, u, psi) if spec.use_time else ca.vertcat(x, u)
    return x, u, psi, theta, z0


#: CasADi BLAS plugin of the network's dense products: 'classic' is the OpenBLAS that CasADi ships
#: (in the virtual machine and in generated C, linked by :func:`t2s_controller.mpc.compile_cached`),
#: about 3x faster than the reference triple loop for the batched stages. Its kernels (CORE2 build,
#: no FMA) sum every product in the reference loop's order: the same numbers.
BLAS = 'classic'


def _mm(a, b):
    """``a @ b`` with the :data:`BLAS` plugin (MX; SX ignores it)."""
    return ca.mtimes(a, b, BLAS)


def _forward(layers, z0, n: int = 1):
    """Residual (n_out x n) and the hidden pre-activations (h_k x n) of a batch of columns ``z0``."""
    pre = []
    z = z0
    for w, b in layers[:-1]:
        a = _mm(w, z) + (b if n == 1 else ca.repmat(b, 1, n))
        pre.append(a)
        z = ca.fmax(a, 0)
    w, b = layers[-1]
    r = _mm(w, z) + (b if n == 1 else ca.repmat(b, 1, n))
    return r, pre


def _jacobian_xu(layers, pre, n_xu: int):
    """J = W_L D_{L-1} W_{L-1} ... D_1 W_1[:, :n_xu] of one stage, evaluated left to right
    (n_out rows).
    """
    g = layers[-1][0]
    n_rows = g.shape[0]
    for k in range(len(layers) - 2, -1, -1):
        d = pre[k] > 0                               # relu'(a_k) as 0/1, (h_k x 1)
        g = g * ca.repmat(d.T, n_rows, 1)            # G D_k
        w = layers[k][0]
        g = _mm(g, w[:, :n_xu] if k == 0 else w)
    return g


def casadi_residual(spec: NetworkSpec, kind: str = DEFAULT_KIND) -> ca.Function:
    """``residual(x[nx], u[nu], psi[d], theta[n_params]) -> (r[n_out])``.

    ``psi`` is always an input (ignored if ``spec.use_time`` is False) so that callers are uniform.
    """
    x, u, psi, theta, z0 = _inputs(spec, kind)
    r, _ = _forward(_unpack_theta(spec, theta), z0)
    return ca.Function('t2s_residual', [x, u, psi, theta], [r], ['x', 'u', 'psi', 'theta'], ['r'])


def casadi_residual_jac(spec: NetworkSpec, kind: str = DEFAULT_KIND) -> ca.Function:
    """``residual_jac(x[nx], u[nu], psi[d], theta[n_params]) -> (r[n_out], J[n_out x (nx+nu)])``
    with J = dr/d[x, u] (planar: r[3], J[3x8]).

    J is built by the chain rule of the MLP (``W_L D_{L-1} W_{L-1} ... D_1 W_1[:, :nx+nu]``, D = diag of
    relu'(pre-activation), relu'(0) = 0), not by generic AD.
    """
    x, u, psi, theta, z0 = _inputs(spec, kind)
    layers = _unpack_theta(spec, theta)
    r, pre = _forward(layers, z0)
    jac = _jacobian_xu(layers, pre, spec.n_xu)
    return ca.Function('t2s_residual_jac', [x, u, psi, theta], [r, jac],
                       ['x', 'u', 'psi', 'theta'], ['r', 'J'])


def _batched_jac(spec: NetworkSpec, kind: str, n: int) -> ca.Function:
    """All stages in matrix-matrix products: the stage Jacobians are stacked as (3n x h) blocks."""
    x, u, psi, theta, z0 = _inputs(spec, kind, n)
    layers = _unpack_theta(spec, theta)
    r, pre = _forward(layers, z0, n)
    n_out, n_xu = spec.n_out, spec.n_xu
    rows = [k for k in range(n) for _ in range(n_out)]     # stage index of each stacked row
    g = ca.repmat(layers[-1][0], n, 1)                      # (n_out n x h_L), block k = W_L
    for k in range(len(layers) - 2, -1, -1):
        d_t = (pre[k] > 0).T                                # (n x h_k), row = stage
        g = g * d_t[rows, :]
        w = layers[k][0]
        g = _mm(g, w[:, :n_xu] if k == 0 else w)      # (n_out n x ...)
    # g is vertcat(J_0..J_{n-1}) (n_out n x n_xu); reorder to horzcat(J_0..J_{n-1}) (n_out x n_xu n).
    g = ca.reshape(g, n_out, n_xu * n)                      # column j = stage (j % n), input (j // n)
    perm = [stage + n * col for stage in range(n) for col in range(n_xu)]
    jac = g[:, perm]
    return ca.Function(f't2s_residual_jac_batched{n}', [x, u, psi, theta], [r, jac],
                       ['X', 'U', 'PSI', 'theta'], ['R', 'J'])


def casadi_residual_jac_map(spec: NetworkSpec, n_stages: int, kind: str = DEFAULT_KIND,
                            impl: str = 'batched') -> ca.Function:
    """Residual and Jacobian of ``n_stages`` stages with ONE shared weight vector.

    ``(X[nx x n], U[nu x n], PSI[d x n], theta[n_params]) -> (R[n_out x n], J[n_out x m n])``,
    m = nx + nu (planar: X[6 x n], U[2 x n], R[3 x n], J[3 x 8n]), stage k in column k of R and
    columns m k .. m k + m - 1 of J (J_k = dr_k/d[x_k, u_k]). theta is not repeated.

    Args:
        spec: network specification.
        n_stages: number of stages n >= 1.
        kind: 'SX' or 'MX' symbols.
        impl: 'batched' (one graph with matrix-matrix products over all stages; fastest, about
            210 us for the t2s network and 20 stages with MX) or 'map' (``Function.map`` of
            :func:`casadi_residual_jac` with theta shared; about 350 us). Both give the same numbers.
    """
    if n_stages < 1:
        raise ValueError(f'n_stages must be >= 1, got {n_stages!r}')
    if impl == 'batched':
        return _batched_jac(spec, kind, n_stages)
    if impl != 'map':
        raise ValueError(f"impl must be 'map' or 'batched', got {impl!r}")
    stage = casadi_residual_jac(spec, kind)
    mapped = stage.map(n_stages, [False, False, False, True], [False, False])
    sym = ca.MX
    xs = sym.sym('X', spec.nx, n_stages)
    us = sym.sym('U', spec.nu, n_stages)
    psis = sym.sym('PSI', spec.embed_dim, n_stages)
    theta = sym.sym('theta', spec.n_params)
    r, jac = mapped(xs, us, psis, theta)
    return ca.Function(f't2s_residual_jac_map{n_stages}', [xs, us, psis, theta], [r, jac],
                       ['X', 'U', 'PSI', 'theta'], ['R', 'J'])


# ----------------------------------------------------------------------------------------------
# Weight sets (message layout, ROS-free)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WeightHeader:
    """Parsed ``layout.dim[0].label`` of a weight message."""

    set_name: str
    version: int
    step: int
    method: str
    arch: str


def _check_header_fields(set_name: str, version: int, step: int, method: str, arch: str) -> None:
    if set_name not in SET_NAMES:
        raise ValueError(f'weight set name must be one of {SET_NAMES}, got {set_name!r}')
    for name, value in (('version', version), ('step', step)):
        if isinstance(value, bool) or int(value) != value:
            raise ValueError(f'weight set {name} must be an integer, got {value!r}')
    if version < 0:
        raise ValueError(f'weight set version must be >= 0, got {version}')
    if step < -1:
        raise ValueError(f'weight set step must be >= -1 (-1 = initial weights), got {step}')
    for name, value in (('method', method), ('arch', arch)):
        if not isinstance(value, str) or not value or any(c in value for c in ';=: \n'):
            raise ValueError(f'weight set {name} must be a non-empty string without ";=: ", got {value!r}')


def encode_header(set_name: str, version: int, step: int, method: str, arch: str) -> str:
    """``"t2s_weights;set=<fast|slow>;version=<int>;step=<int>;method=<name>;arch=<hash>"``."""
    _check_header_fields(set_name, version, step, method, arch)
    return (f'{HEADER_MAGIC};set={set_name};version={int(version)};step={int(step)};'
            f'method={method};arch={arch}')


def parse_header(label: str) -> WeightHeader:
    """Inverse of :func:`encode_header`; raises ``ValueError`` for anything else."""
    fields = label.split(';')
    if not fields or fields[0] != HEADER_MAGIC:
        raise ValueError(f'not a weight header (must start with {HEADER_MAGIC!r}): {label!r}')
    values: dict[str, str] = {}
    for item in fields[1:]:
        key, sep, value = item.partition('=')
        if not sep or key in values:
            raise ValueError(f'malformed or duplicate field {item!r} in weight header {label!r}')
        values[key] = value
    keys = ('set', 'version', 'step', 'method', 'arch')
    if set(values) != set(keys):
        raise ValueError(f'weight header must have exactly the fields {keys}, got {tuple(values)}: {label!r}')
    try:
        version, step = int(values['version']), int(values['step'])
    except ValueError:
        raise ValueError(f'version and step must be integers in weight header {label!r}') from None
    _check_header_fields(values['set'], version, step, values['method'], values['arch'])
    return WeightHeader(values['set'], version, step, values['method'], values['arch'])


def encode_tensor_label(name: str, shape: Sequence[int]) -> str:
    """``"<name>:<rows>x<cols>"`` (matrices) or ``"<name>:<n>"`` (vectors)."""
    return f"{name}:{'x'.join(str(int(s)) for s in shape)}"


def parse_tensor_label(label: str) -> tuple[str, tuple[int, ...]]:
    """Inverse of :func:`encode_tensor_label`."""
    name, sep, dims = label.rpartition(':')
    try:
        shape = tuple(int(s) for s in dims.split('x'))
    except ValueError:
        shape = ()
    if not sep or not name or not shape or any(s < 1 for s in shape):
        raise ValueError(f'malformed tensor label {label!r} (expected "<name>:<rows>x<cols>" or "<name>:<n>")')
    return name, shape


@dataclass(frozen=True, eq=False)
class WeightSet:
    """One parameter set as it travels from the learner to the controller.

    ``data`` is stored as a read-only contiguous float32 copy.
    """

    set_name: str
    """'fast' or 'slow'."""
    version: int
    """Per-set counter, 0 for the initial network."""
    step: int
    """Index i of the last sample the update was trained on (-1 for the initial network); the
    controller uses it from control step i + 1 on."""
    method: str
    """Method name (methods.yaml)."""
    arch: str
    """:meth:`NetworkSpec.arch_hash` of the network."""
    tensors: tuple[tuple[str, tuple[int, ...]], ...]
    """``(name, shape)`` of each tensor in ``data`` order."""
    data: np.ndarray = field(repr=False)
    """All tensors row-major back to back, float32, shape (sum of sizes,)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, 'tensors', tuple((str(n), tuple(int(s) for s in shape))
                                                  for n, shape in self.tensors))
        data = np.array(self.data, dtype=np.float32, copy=True).reshape(-1)
        data.setflags(write=False)
        object.__setattr__(self, 'data', data)

    @classmethod
    def from_params(cls, spec: NetworkSpec, set_name: str, flat_params: np.ndarray, version: int,
                    step: int, method: str) -> 'WeightSet':
        """Cut ``set_name`` out of a full flat parameter vector (n_params,)."""
        flat_params = np.asarray(flat_params).reshape(-1)
        if flat_params.size != spec.n_params:
            raise ValueError(f'flat parameter vector has {flat_params.size} entries, expected {spec.n_params}')
        return cls(set_name, int(version), int(step), method, spec.arch_hash(),
                   tuple(spec.set_layout(set_name)), flat_params[spec.set_slices()[set_name]])

    @property
    def header(self) -> str:
        """The ``layout.dim[0].label`` string."""
        return encode_header(self.set_name, self.version, self.step, self.method, self.arch)

    def layout_dims(self) -> list[tuple[str, int, int]]:
        """``(label, size, stride)`` of every ``layout.dim`` entry: the header (size = stride =
        number of floats), then one per tensor (size = element count, stride = offset in data).
        """
        dims = [(self.header, int(self.data.size), int(self.data.size))]
        offset = 0
        for name, shape in self.tensors:
            n = _numel(shape)
            dims.append((encode_tensor_label(name, shape), n, offset))
            offset += n
        return dims

    @classmethod
    def from_layout(cls, dims: Sequence[tuple[str, int, int]], data: np.ndarray) -> 'WeightSet':
        """Rebuild a weight set from message ``layout.dim`` entries ``(label, size, stride)`` and data.

        Checks the message's internal consistency (header sizes, tensor offsets and sizes); the
        match with a network is :func:`validate_weight_set`'s job.
        """
        if not dims:
            raise ValueError('weight message has no layout.dim header')
        head = parse_header(dims[0][0])
        data = np.asarray(data, dtype=np.float32).reshape(-1)
        if dims[0][1] != data.size or dims[0][2] != data.size:
            raise ValueError(f'weight header size/stride {dims[0][1]}/{dims[0][2]} != data length {data.size}')
        tensors = []
        offset = 0
        for label, size, stride in dims[1:]:
            name, shape = parse_tensor_label(label)
            if size != _numel(shape) or stride != offset:
                raise ValueError(f'tensor {label!r}: size {size} / offset {stride} inconsistent '
                                 f'(expected {_numel(shape)} / {offset})')
            tensors.append((name, shape))
            offset += size
        if offset != data.size:
            raise ValueError(f'tensors cover {offset} floats but data has {data.size}')
        return cls(head.set_name, head.version, head.step, head.method, head.arch, tuple(tensors), data)


def validate_weight_set(ws: WeightSet, spec: NetworkSpec, expected_method: str | None = None) -> None:
    """Raise ``ValueError`` (with the reason) unless ``ws`` is a usable set of ``spec``'s network.

    Checks set name, arch hash, tensor names and shapes, data size, finiteness, and (if given) the
    method name. Version ordering is the receiver's job.
    """
    if ws.set_name not in SET_NAMES:
        raise ValueError(f'unknown weight set {ws.set_name!r}; expected one of {SET_NAMES}')
    if expected_method is not None and ws.method != expected_method:
        raise ValueError(f'weight set is for method {ws.method!r}, expected {expected_method!r}')
    if ws.arch != spec.arch_hash():
        raise ValueError(f'weight set arch {ws.arch!r} does not match this network ({spec.arch_hash()!r}, {spec})')
    expected = tuple(spec.set_layout(ws.set_name))
    if tuple(ws.tensors) != expected:
        raise ValueError(f'{ws.set_name} weight set tensors {list(ws.tensors)} != expected {list(expected)}')
    n_expected = sum(_numel(shape) for _, shape in expected)
    if ws.data.size != n_expected:
        raise ValueError(f'{ws.set_name} weight set has {ws.data.size} floats, expected {n_expected}')
    if not np.all(np.isfinite(ws.data)):
        bad = int(np.count_nonzero(~np.isfinite(ws.data)))
        raise ValueError(f'{ws.set_name} weight set has {bad} non-finite values')


def insert_weight_set(theta: np.ndarray, ws: WeightSet, spec: NetworkSpec) -> None:
    """Validate ``ws`` and write it into the full parameter vector ``theta`` (n_params,) in place."""
    validate_weight_set(ws, spec)
    if theta.shape != (spec.n_params,):
        raise ValueError(f'theta has shape {theta.shape}, expected ({spec.n_params},)')
    theta[spec.set_slices()[ws.set_name]] = ws.data
