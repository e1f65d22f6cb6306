"""The residual network as CasADi expressions (the controller's side).

The residual, its Jacobian dr/d[x, u] by the chain rule of the MLP, and both over all stages of a
horizon with one shared weight vector. ``theta`` is always a runtime input, never a constant, so a
weight update never rebuilds a solver. The feature models ('rff', 'rbf') are built by
:mod:`t2s_common.core.features_casadi` behind the same functions.
"""
from __future__ import annotations

import casadi as ca

from t2s_common.core import features_casadi
from t2s_common.core.network import NetworkSpec, embedding_frequencies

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
#: (in the virtual machine and in generated C, linked by
#: :func:`t2s_controller.compiled.compile_cached`), about 3x faster than the reference triple loop
#: for the batched stages. Its kernels (CORE2 build, no FMA) sum every product in the reference
#: loop's order: the same numbers.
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
    if spec.is_feature_model:
        r = features_casadi.residual(spec, x, u, theta)
    else:
        r, _ = _forward(_unpack_theta(spec, theta), z0)
    return ca.Function('t2s_residual', [x, u, psi, theta], [r], ['x', 'u', 'psi', 'theta'], ['r'])


def casadi_residual_jac(spec: NetworkSpec, kind: str = DEFAULT_KIND) -> ca.Function:
    """``residual_jac(x[nx], u[nu], psi[d], theta[n_params]) -> (r[n_out], J[n_out x (nx+nu)])``
    with J = dr/d[x, u] (planar: r[3], J[3x8]).

    J is built by the chain rule of the MLP (``W_L D_{L-1} W_{L-1} ... D_1 W_1[:, :nx+nu]``, D = diag of
    relu'(pre-activation), relu'(0) = 0), not by generic AD (a feature model's: see
    :mod:`t2s_common.core.features_casadi`).
    """
    x, u, psi, theta, z0 = _inputs(spec, kind)
    if spec.is_feature_model:
        r, jac = features_casadi.residual_and_jacobian(spec, x, u, theta, 1)
        return ca.Function('t2s_residual_jac', [x, u, psi, theta], [r, jac],
                           ['x', 'u', 'psi', 'theta'], ['r', 'J'])
    layers = _unpack_theta(spec, theta)
    r, pre = _forward(layers, z0)
    jac = _jacobian_xu(layers, pre, spec.n_xu)
    return ca.Function('t2s_residual_jac', [x, u, psi, theta], [r, jac],
                       ['x', 'u', 'psi', 'theta'], ['r', 'J'])


def _batched_jac(spec: NetworkSpec, kind: str, n: int) -> ca.Function:
    """All stages in matrix-matrix products: the stage Jacobians are stacked as (3n x h) blocks."""
    x, u, psi, theta, z0 = _inputs(spec, kind, n)
    if spec.is_feature_model:
        r, jac = features_casadi.residual_and_jacobian(spec, x, u, theta, n)
        return ca.Function(f't2s_residual_jac_batched{n}', [x, u, psi, theta], [r, jac],
                           ['X', 'U', 'PSI', 'theta'], ['R', 'J'])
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


def casadi_time_embedding(t_s: ca.SX | ca.MX, embed_dim: int = 32) -> ca.SX | ca.MX:
    """Symbolic psi(t) of a scalar SX/MX ``t_s``, shape (d, 1)."""
    wt = ca.DM(embedding_frequencies(embed_dim)) * t_s
    return ca.vertcat(ca.sin(wt), ca.cos(wt))
