"""Real-time-iteration MPC of the planar quadrotor with an optional learned residual (ROS-free).

Problem (SPEC §4), horizon ``N`` intervals of ``dt = t_p / N``, multiple shooting with explicit RK4::

    min  sum_{k=0}^{N} |x_k - xref_k|_Q^2 + sum_{k=0}^{N-1} |u_k|_R^2
    s.t. x_0 = x(t),  x_{k+1} = F(x_k, u_k; p_k, r_k),  u_min <= u_k <= u_max

``F`` is one RK4 step of the nominal dynamics plus, on [ddx, ddz, ddphi], the stage's residual
``r_k = r_theta(x_k, u_k, psi(tau_k))`` (``tau_k = t + k dt``) held over the interval — the same
zero-order hold over which the learner's finite-difference target is defined. ``p_k = [a_w, mass]``
are per-stage plant parameters: ``[0, m]`` for every method but the oracle, which gets the true
deterministic disturbance and mass at ``tau_k``.

Real-time iteration: at every call one Gauss-Newton SQP step — linearise the dynamics along the
shifted previous solution (the residual's Jacobian enters by the chain rule
``A_k = dF/dx + dF/dr dr/dx``), condense the states out, and solve the 2N-variable box-constrained QP
with a CasADi conic plugin (daqp by default).

Implementation (docs/performance.md): linearisation *and* condensing are one function
(:func:`qp_data_function`; inputs x0, xbar, ubar, p, xref, psi, theta; outputs the QP's H, g, bounds
and the affine map ``dX = phi + G du`` that recovers the states). The Hessian is condensed by the
backward recursion ``P_k = Q + A_k^T P_{k+1} A_k`` (``H_ij = G_{j+1,i}^T P_{j+1} B_j``), the gradient
by the adjoint ``lambda_k = Q e_k + A_k^T lambda_{k+1}``. As a CasADi graph it is the reference and
the uncompiled path. Compiled, it is the hand-written C of :mod:`t2s_controller.kernels` (the
residual network over the stages, the CasADi-generated stage linearisation, the condensing loops),
which gives the graph's numbers bit for bit; with the cold-start rollout and :func:`update_function`
(apply the QP's step, clip, shift the warm start) it is compiled with the C compiler into one shared
library cached under :func:`cache_dir` (keyed by a hash of the source and the compiler command) and
loaded; if compiling fails the uncompiled functions are used. Every function (and the QP) is called
through CasADi's buffer interface on preallocated numpy arrays, so a step converts nothing; the QP
runs with ``error_on_fail`` so that a solved one needs no statistics. The network weights ``theta``
are one such array, a runtime input shared by all stages: :meth:`Mpc.set_weights` only copies
numbers into it.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import platform
import shlex
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from t2s_common.core.model import NU, NX, VEL_IDX, InputIdx, PlantParams, StateIdx
from t2s_common.core.residual import NetworkSpec
from t2s_controller.kernels import Condensing, qp_data_source

#: Per-stage plant parameters p_k = [a_w (m/s^2), mass (kg)].
NP_STAGE = 2
#: Number of residual outputs (the accelerations of VEL_IDX).
NR = len(VEL_IDX)
#: Status codes of :class:`MpcResult`.
STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_NONFINITE = 2
#: :attr:`MpcResult.qp_status` of a solved QP (CasADi's unified status; the plugin's own status is
#: read only when the QP fails, which spares reading the solver statistics at every step).
QP_SOLVED = 'SOLVER_RET_SUCCESS'
#: Part of CasADi's message when a conic plugin did not solve the QP (option error_on_fail).
_ERROR_ON_FAIL = 'error_on_fail'
#: Environment variable that overrides :func:`cache_dir`.
CACHE_ENV = 'T2S_CACHE_DIR'

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MpcConfig:
    """Settings of the MPC (SPEC §4)."""

    horizon_steps: int = 20
    """Number of shooting intervals N."""
    horizon_s: float = 1.0
    """Prediction horizon t_p (s); interval dt = t_p / N."""
    q_diag: tuple[float, ...] = (5.0, 0.1, 5.0, 0.1, 0.1, 0.1)
    """Diagonal of the state weight Q (stage and terminal), order x, vx, z, vz, phi, vphi."""
    r_diag: tuple[float, ...] = (0.1, 0.1)
    """Diagonal of the input weight R, order T1, T2."""
    qp_solver: str = 'daqp'
    """CasADi conic plugin for the condensed QP (daqp, qpoases, osqp, ...)."""
    init_iterations: int = 10
    """Gauss-Newton iterations on the first call (cold start); later calls do one (RTI)."""
    control_period_s: float = 0.02
    """Time between two calls (s); the warm start is shifted by this much (linear interpolation)."""
    compile: bool = True
    """Compile the per-step functions to a cached shared library (False: CasADi's virtual machine
    on the graphs; the same numbers, several times slower)."""
    compiler: str = 'gcc'
    """C compiler command used when ``compile`` is set."""
    compile_flags: tuple[str, ...] = ('-O3', '-ffp-contract=off')
    """Compiler flags. No fast-math and no FMA contraction, so that the compiled functions compute
    exactly what the virtual machine computes (tests/test_mpc_equivalence.py checks it)."""

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError(f'MpcConfig.horizon_steps must be >= 1, got {self.horizon_steps}')
        if not self.horizon_s > 0.0:
            raise ValueError(f'MpcConfig.horizon_s must be > 0, got {self.horizon_s}')
        if len(self.q_diag) != NX or not all(math.isfinite(q) and q >= 0.0 for q in self.q_diag):
            raise ValueError(f'MpcConfig.q_diag must be {NX} non-negative values, got {self.q_diag}')
        if len(self.r_diag) != NU or not all(math.isfinite(r) and r > 0.0 for r in self.r_diag):
            raise ValueError(f'MpcConfig.r_diag must be {NU} positive values, got {self.r_diag}')
        if not self.control_period_s > 0.0:
            raise ValueError(f'MpcConfig.control_period_s must be > 0, got {self.control_period_s}')
        if self.init_iterations < 1:
            raise ValueError(f'MpcConfig.init_iterations must be >= 1, got {self.init_iterations}')
        object.__setattr__(self, 'compile_flags', tuple(self.compile_flags))

    @property
    def dt_s(self) -> float:
        """Shooting interval dt = t_p / N (s)."""
        return self.horizon_s / self.horizon_steps


@dataclass(frozen=True)
class MpcResult:
    """Outcome of one :meth:`Mpc.solve`."""

    u: np.ndarray
    """Command to apply, shape (2,) [T1, T2] in N (the safe command when ``status != 0``)."""
    status: int
    """0 ok, 1 QP failed, 2 non-finite linearisation or solution."""
    qp_status: str
    """:data:`QP_SOLVED`, or why the step failed (the QP plugin's return status, an exception)."""
    solve_ms: float
    """Wall time of the whole step (linearise, condense, QP), ms."""
    x_pred: np.ndarray = field(repr=False)
    """Predicted state trajectory, shape (N+1, 6)."""
    u_plan: np.ndarray = field(repr=False)
    """Planned inputs, shape (N, 2)."""


@dataclass(frozen=True)
class BuildInfo:
    """How the MPC's functions were built (reported at node start-up and by the benchmarks)."""

    build_s: float
    """Wall time of the constructor (graph construction, code generation, compile or load), s."""
    compiled: bool
    """Whether the step functions run from a compiled shared library."""
    cache_hit: bool
    """Whether that library was already in the cache (no compiler run)."""
    compile_s: float
    """Wall time of the compiler run (0 on a cache hit or without compiling), s."""
    library: str
    """Path of the shared library ('' when uncompiled)."""
    error: str = ''
    """Why compiling failed, if it did."""


# ------------------------------------------------------------------------------------------------
# Model
# ------------------------------------------------------------------------------------------------
def continuous_dynamics_sx(plant: PlantParams) -> ca.Function:
    """CasADi ``f(x[6], u[2], p[2], r[3]) -> xdot[6]``: nominal dynamics with a_w = p[0], mass = p[1],
    plus the residual r on [ddx, ddz, ddphi].
    """
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', NR)
    thrust = u[InputIdx.T1] + u[InputIdx.T2]
    phi = x[StateIdx.PHI]
    acc = [
        ca.sin(phi) * thrust / p[1] + p[0],
        ca.cos(phi) * thrust / p[1] - plant.gravity_mps2,
        (u[InputIdx.T2] - u[InputIdx.T1]) * plant.moment_arm_m / plant.iyy_kgm2,
    ]
    xdot = [None] * NX
    xdot[StateIdx.X] = x[StateIdx.VX]
    xdot[StateIdx.Z] = x[StateIdx.VZ]
    xdot[StateIdx.PHI] = x[StateIdx.VPHI]
    for i, idx in enumerate(VEL_IDX):
        xdot[idx] = acc[i] + r[i]
    return ca.Function('f', [x, u, p, r], [ca.vertcat(*xdot)], ['x', 'u', 'p', 'r'], ['xdot'])


def _rk4_sx(plant: PlantParams, dt_s: float):
    """SX symbols (x, u, p, r) and one explicit RK4 step x_next of the model over dt_s."""
    f = continuous_dynamics_sx(plant)
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', NR)
    k1 = f(x, u, p, r)
    k2 = f(x + 0.5 * dt_s * k1, u, p, r)
    k3 = f(x + 0.5 * dt_s * k2, u, p, r)
    k4 = f(x + dt_s * k3, u, p, r)
    return x, u, p, r, x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def stage_linearisation(plant: PlantParams, dt_s: float) -> ca.Function:
    """CasADi ``lin(x, u, p, r) -> (F[6], Fx[6x6], Fu[6x2], Fr[6x3])`` of one RK4 interval."""
    x, u, p, r, xn = _rk4_sx(plant, dt_s)
    return ca.Function('lin', [x, u, p, r],
                       [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, r)],
                       ['x', 'u', 'p', 'r'], ['F', 'Fx', 'Fu', 'Fr'])


def stage_chain(plant: PlantParams, dt_s: float) -> ca.Function:
    """CasADi ``stage(x, u, p, r, J[3x8]) -> (F[6], A[6x6], B[6x2])`` of one RK4 interval with the
    residual's Jacobian ``J = dr/d[x, u]`` chained in: ``A = Fx + Fr J_x``, ``B = Fu + Fr J_u``.
    """
    x, u, p, r, xn = _rk4_sx(plant, dt_s)
    jac = ca.SX.sym('J', NR, NX + NU)
    fr = ca.jacobian(xn, r)
    a = ca.jacobian(xn, x) + ca.mtimes(fr, jac[:, :NX])
    b = ca.jacobian(xn, u) + ca.mtimes(fr, jac[:, NX:])
    return ca.Function('t2s_stage', [x, u, p, r, jac], [xn, ca.densify(a), ca.densify(b)],
                       ['x', 'u', 'p', 'r', 'J'], ['F', 'A', 'B'])


def stage_step(plant: PlantParams, dt_s: float) -> ca.Function:
    """CasADi ``step(x, u, p, r) -> F[6]``: one RK4 interval of the model (no derivatives)."""
    x, u, p, r, xn = _rk4_sx(plant, dt_s)
    return ca.Function('t2s_step', [x, u, p, r], [xn], ['x', 'u', 'p', 'r'], ['F'])


# ------------------------------------------------------------------------------------------------
# Linearisation + condensing, cold-start rollout
# ------------------------------------------------------------------------------------------------
ResidualJacFn = Callable[..., tuple]


def qp_data_function(config: MpcConfig, plant: PlantParams,
                     residual: ca.Function | None = None) -> ca.Function:
    """One Gauss-Newton step's condensed QP as one CasADi function.

    ``(x0[6], xbar[6 x N+1], ubar[2 x N], p[2 x N], xref[6 x N+1] [, psi[d x N], theta[n]])
    -> (h[2N x 2N], g[2N], lbx[2N], ubx[2N], gmat[6(N+1) x 2N], phi[6 x N+1])``

    The QP is ``min 1/2 du' h du + g' du, lbx <= du <= ubx`` in the input deviations ``du`` from
    ``ubar`` (stage k in entries 2k, 2k+1); the state deviations are ``dX = phi + gmat du`` (stage k
    in rows 6k..6k+5). ``psi`` and ``theta`` (the residual's inputs) exist only with a residual.
    """
    n = config.horizon_steps
    nv = NU * n
    x0 = ca.MX.sym('x0', NX)
    xbar = ca.MX.sym('xbar', NX, n + 1)
    ubar = ca.MX.sym('ubar', NU, n)
    p = ca.MX.sym('p', NP_STAGE, n)
    xref = ca.MX.sym('xref', NX, n + 1)
    inputs = [x0, xbar, ubar, p, xref]
    xs = xbar[:, :n]
    if residual is None:
        r = ca.MX.zeros(NR, n)
        jac = ca.MX.zeros(NR, (NX + NU) * n)
    else:
        psi = ca.MX.sym('psi', residual.size1_in(2), n)
        theta = ca.MX.sym('theta', residual.size1_in(3))
        inputs += [psi, theta]
        r, jac = residual(xs, ubar, psi, theta)
    f, a_all, b_all = stages_function(config, plant)(xs, ubar, p, r, jac)
    defect = f - xbar[:, 1:]
    a = [a_all[:, NX * k:NX * (k + 1)] for k in range(n)]
    b = [b_all[:, NU * k:NU * (k + 1)] for k in range(n)]
    q = ca.DM(config.q_diag)
    q_mat = ca.diag(q)
    r_vec = ca.DM(np.tile(config.r_diag, n))

    # Forward: phi_{k+1} = A_k phi_k + d_k, G_{k+1} = [A_k G_k, B_k] (6 x 2(k+1)).
    phi = [x0 - xbar[:, 0]]
    gk = [ca.MX(NX, 0)]
    for k in range(n):
        phi.append(ca.mtimes(a[k], phi[k]) + defect[:, k])
        gk.append(ca.horzcat(ca.mtimes(a[k], gk[k]), b[k]) if k else b[k])
    err = [xbar[:, k] + phi[k] - xref[:, k] for k in range(n + 1)]

    # Backward: P_N = Q, P_k = Q + A_k' P_{k+1} A_k; lambda_N = Q e_N, lambda_k = Q e_k + A_k' lambda_{k+1}.
    # Block column j of the upper triangle of G'QG is G_{j+1}' P_{j+1} B_j, gradient block j is
    # B_j' lambda_{j+1}.
    p_next = q_mat
    lam = q * err[n]
    cols = [None] * n
    grad = [None] * n
    for j in range(n - 1, -1, -1):
        col = ca.mtimes(gk[j + 1].T, ca.mtimes(p_next, b[j]))
        cols[j] = ca.vertcat(col, ca.MX(nv - NU * (j + 1), NU)) if j < n - 1 else col
        grad[j] = ca.mtimes(b[j].T, lam)
        if j:
            p_next = q_mat + ca.mtimes(a[j].T, ca.mtimes(p_next, a[j]))
            lam = q * err[j] + ca.mtimes(a[j].T, lam)
    upper = ca.horzcat(*cols)
    half = ca.triu(upper) + ca.triu(upper, False).T
    h = ca.densify(2.0 * half + ca.diag(2.0 * r_vec))
    g = 2.0 * ca.vertcat(*grad) + 2.0 * (r_vec * ca.vec(ubar))
    lbx = ca.DM(np.tile(plant.u_min, n)) - ca.vec(ubar)
    ubx = ca.DM(np.tile(plant.u_max, n)) - ca.vec(ubar)
    gmat = ca.densify(ca.vertcat(ca.MX(NX, nv), *[
        ca.horzcat(gk[k], ca.MX(NX, nv - NU * k)) if k < n else gk[k] for k in range(1, n + 1)]))
    names = ['x0', 'xbar', 'ubar', 'p', 'xref'] + (['psi', 'theta'] if residual is not None else [])
    return ca.Function('t2s_mpc_qp_data', inputs,
                       [h, g, lbx, ubx, gmat, ca.densify(ca.horzcat(*phi))],
                       names, ['h', 'g', 'lbx', 'ubx', 'gmat', 'phi'])


def stages_function(config: MpcConfig, plant: PlantParams) -> ca.Function:
    """:func:`stage_chain` of every stage, ``(x[6 x N], u[2 x N], p[2 x N], r[3 x N], J[3 x 8N])
    -> (F[6 x N], A[6 x 6N], B[6 x 2N])`` (stage k in column k, columns 6k.., columns 2k..): the part
    of the compiled QP-data function that CasADi generates (:mod:`t2s_controller.kernels`).
    """
    n = config.horizon_steps
    args = [ca.MX.sym('x', NX, n), ca.MX.sym('u', NU, n), ca.MX.sym('p', NP_STAGE, n),
            ca.MX.sym('r', NR, n), ca.MX.sym('J', NR, (NX + NU) * n)]
    outs = stage_chain(plant, config.dt_s).map(n, 'serial')(*args)
    return ca.Function('t2s_mpc_stages', args, list(outs), ['x', 'u', 'p', 'r', 'J'], ['F', 'A', 'B'])


def rollout_function(config: MpcConfig, plant: PlantParams,
                     residual: ca.Function | None = None) -> ca.Function:
    """Forward simulation of the model (the cold start's initial guess) as one CasADi function.

    ``(x0[6], ubar[2 x N], p[2 x N] [, psi[d x N], theta[n]]) -> xbar[6 x N+1]``. With a residual the
    stages are evaluated as N sweeps of the batched network (stage k uses sweep k's column k).
    """
    n = config.horizon_steps
    step = stage_step(plant, config.dt_s)
    x0 = ca.MX.sym('x0', NX)
    ubar = ca.MX.sym('ubar', NU, n)
    p = ca.MX.sym('p', NP_STAGE, n)
    inputs = [x0, ubar, p]
    names = ['x0', 'ubar', 'p']
    if residual is not None:
        psi = ca.MX.sym('psi', residual.size1_in(2), n)
        theta = ca.MX.sym('theta', residual.size1_in(3))
        inputs += [psi, theta]
        names += ['psi', 'theta']
        r_only = _residual_only(residual)
    xs = [x0]
    for k in range(n):
        if residual is None:
            r_k = ca.MX.zeros(NR, 1)
        else:
            sweep = ca.horzcat(*xs, ca.repmat(xs[-1], 1, n - len(xs))) if len(xs) < n \
                else ca.horzcat(*xs[:n])
            r_k = r_only(sweep, ubar, psi, theta)[:, k]
        xs.append(step(xs[k], ubar[:, k], p[:, k], r_k))
    return ca.Function('t2s_mpc_rollout', inputs, [ca.horzcat(*xs)], names, ['xbar'])


def update_function(config: MpcConfig, plant: PlantParams) -> ca.Function:
    """The end of a Gauss-Newton step as one CasADi function: apply the QP's step and shift.

    ``(xbar[6 x N+1], ubar[2 x N], phi[6 x N+1], gdu[6 x N+1], du[2N])
    -> (x_pred[6 x N+1], u_plan[2 x N], x_next[6 x N+1], u_next[2 x N])``

    ``gdu = gmat du`` is the caller's (numpy's matrix-vector product, as before this function
    existed, so that the closed loop stays bit-identical); ``x_pred = xbar + (phi + gdu)`` and
    ``u_plan = clip(ubar + du, u_min, u_max)`` are the new
    iterate; ``x_next`` and ``u_next`` are it shifted by one control period for the next problem's
    warm start: stage k of the next problem starts at ``k dt + control_period`` of this one, states
    and inputs are interpolated linearly between stages, the last stage is held.
    """
    n = config.horizon_steps
    xbar = ca.MX.sym('xbar', NX, n + 1)
    ubar = ca.MX.sym('ubar', NU, n)
    phi = ca.MX.sym('phi', NX, n + 1)
    gdu = ca.MX.sym('gdu', NX, n + 1)
    du = ca.MX.sym('du', NU * n)
    x_pred = xbar + (phi + gdu)
    u_plan = ca.fmin(ca.fmax(ubar + ca.reshape(du, NU, n), ca.repmat(ca.DM(plant.u_min), 1, n)),
                     ca.repmat(ca.DM(plant.u_max), 1, n))
    s = config.control_period_s / config.dt_s

    def shifted(values: ca.MX, columns: int) -> ca.MX:
        lo, hi, w = _interp_weights(np.minimum(np.arange(columns, dtype=float) + s, columns - 1),
                                    columns)
        w = w.ravel()
        return (values[:, lo.tolist()] * ca.repmat(ca.DM(1.0 - w).T, values.shape[0], 1)
                + values[:, hi.tolist()] * ca.repmat(ca.DM(w).T, values.shape[0], 1))

    return ca.Function('t2s_mpc_update', [xbar, ubar, phi, gdu, du],
                       [x_pred, u_plan, shifted(x_pred, n + 1), shifted(u_plan, n)],
                       ['xbar', 'ubar', 'phi', 'gdu', 'du'],
                       ['x_pred', 'u_plan', 'x_next', 'u_next'])


def _residual_only(residual: ca.Function) -> ca.Function:
    """``(X, U, PSI, theta) -> R`` of ``residual``: inlined where possible, so that the unused
    Jacobian is pruned; called (not inlined) by the rollout, so its code exists once.
    """
    args = [ca.MX.sym(residual.name_in(i), residual.sparsity_in(i)) for i in range(4)]
    try:
        r = residual.call(args, True, False)[0]
    except RuntimeError:
        r = residual.call(args)[0]
    return ca.Function('t2s_residual_forward', args, [r])


# ------------------------------------------------------------------------------------------------
# Compiled-function cache
# ------------------------------------------------------------------------------------------------
def cache_dir() -> Path:
    """Directory of the compiled MPC libraries: ``$T2S_CACHE_DIR`` or ``~/.cache/t2s_mpc``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / '.cache' / 't2s_mpc'


def compile_cached(functions: list[ca.Function], compiler: str, flags: tuple[str, ...],
                   directory: Path | None = None, extra_source: str = '',
                   load: list[str] | None = None) -> tuple[list[ca.Function], bool, float, Path]:
    """Code-generate ``functions`` into one C file, compile it into ``<dir>/<hash>.so`` unless that
    exists, and load them from it.

    ``extra_source`` is appended to the generated C (hand-written functions in CasADi's external
    API that call the generated ones, :mod:`t2s_controller.kernels`); ``load`` names the
    functions to load (default: ``functions``' names).

    The hash covers the generated source, the compiler command, the CasADi version and the platform,
    so a changed model, horizon, weight layout or flag builds a new library; concurrent builders of
    the same library are safe (compile to a temporary name, atomic rename). A cached library that
    does not load is rebuilt once.

    Returns:
        (loaded functions in order, cache hit, compiler wall time s, library path).

    Raises:
        RuntimeError / OSError / subprocess errors when generating, compiling or loading fails.
    """
    directory = directory or cache_dir()
    gen = ca.CodeGenerator('t2s_mpc.c', {'with_header': False})
    for fn in functions:
        gen.add(fn)
    source = _vectorisable_mtimes(gen.dump()) + extra_source
    names = [fn.name() for fn in functions] if load is None else list(load)
    cmd = [*shlex.split(compiler), *flags, '-fPIC', '-shared']
    key = [ca.__version__, platform.system(), platform.machine(), *cmd, source]
    digest = hashlib.sha256('\0'.join(key).encode()).hexdigest()[:24]
    lib = directory / f't2s_mpc_{digest}.so'
    hit = lib.exists()
    if hit:
        try:
            return [ca.external(name, str(lib)) for name in names], True, 0.0, lib
        except RuntimeError:
            _log.warning('Mpc: cached library %s does not load; rebuilding it', lib)
    directory.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        src = Path(tmp) / f't2s_mpc_{digest}.c'
        src.write_text(source)
        out = Path(tmp) / lib.name
        proc = subprocess.run([*cmd, str(src), '-o', str(out), '-lm'], capture_output=True,
                              text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f'{shlex.join(cmd)} failed ({proc.returncode}): '
                               f'{proc.stderr.strip()[-2000:]}')
        os.replace(out, lib)
    compile_s = time.perf_counter() - t0
    return [ca.external(name, str(lib)) for name in names], False, compile_s, lib


#: CasADi's generated dense product z += x y (x: nrow_x x ncol_x, column-major) in dot-product order:
#: the innermost loop is a dependent sum, which the compiler may not vectorise without reassociating.
_MTIMES_DENSE_DOT = """    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }"""
#: The same product in axpy order: every z entry still sums its k terms in increasing k (the same
#: roundings, bit for bit), but the innermost loop runs down independent rows and vectorises.
_MTIMES_DENSE_AXPY = """    for (i=0; i<ncol_y; ++i) {
      for (k=0; k<ncol_x; ++k) {
        const casadi_real y_ki = y[k + i*ncol_x];
        for (j=0; j<nrow_x; ++j) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y_ki;
        }
      }
    }"""


def _vectorisable_mtimes(source: str) -> str:
    """Generated C with the dense matrix product in axpy loop order (about 2x faster for the
    network's products at -O3, identical results). Unchanged if CasADi generates something else.
    """
    return source.replace(_MTIMES_DENSE_DOT, _MTIMES_DENSE_AXPY)


class _Bound:
    """A CasADi function called through its buffer interface on fixed numpy arrays."""

    def __init__(self, fn: ca.Function, args: dict[str, np.ndarray],
                 results: dict[str, np.ndarray]) -> None:
        self.fn = fn
        self.buffer, self.trigger = fn.buffer()
        self._keep = (args, results)  # the buffer holds raw pointers into these arrays
        for name, arr in args.items():
            self.buffer.set_arg(fn.index_in(name), _checked(fn, arr, fn.nnz_in(name), name))
        for name, arr in results.items():
            self.buffer.set_res(fn.index_out(name), _checked(fn, arr, fn.nnz_out(name), name))


def _checked(fn: ca.Function, arr: np.ndarray, nnz: int, name: str) -> memoryview:
    if arr.dtype != np.float64 or not arr.flags.c_contiguous or arr.size != nnz:
        raise ValueError(f'{fn.name()}.{name}: need a contiguous float64 array of {nnz} values, '
                         f'got {arr.dtype} {arr.shape}')
    return memoryview(arr.reshape(-1))


def _compile_step_functions(config: MpcConfig, plant: PlantParams, functions: list[ca.Function],
                            residual: ca.Function | None, network: NetworkSpec | None
                            ) -> tuple[list[ca.Function], bool, float, Path]:
    """Compile ``[qp_data, *others]`` (see :func:`compile_cached`). The QP data come from the
    hand-written C of :mod:`t2s_controller.kernels` (same inputs, outputs and numbers as the graph),
    unless the residual is a CasADi function of unknown architecture: then the graph is compiled.
    """
    if residual is not None and network is None:
        return compile_cached(functions, config.compiler, config.compile_flags)
    graph, *others = functions
    stages = stages_function(config, plant)
    cond = Condensing(n=config.horizon_steps, q_diag=config.q_diag, r_diag=config.r_diag,
                      u_min=tuple(plant.u_min), u_max=tuple(plant.u_max))
    extra = qp_data_source(graph, stages, cond, network)
    return compile_cached([stages, *others], config.compiler, config.compile_flags,
                          extra_source=extra, load=[graph.name(), *(fn.name() for fn in others)])


# ------------------------------------------------------------------------------------------------
# MPC
# ------------------------------------------------------------------------------------------------
class Mpc:
    """Real-time-iteration MPC; build once, call :meth:`solve` every control step.

    Args:
        config: MPC settings.
        plant: nominal plant parameters (the model's mass, inertia, bounds).
        reference: callable ``(t0_s, dt_s, n) -> (n, 6)`` full-state reference at ``t0 + k dt``.
        residual: ``None`` (no residual) or a CasADi function
            ``(X[6xN], U[2xN], PSI[dxN], theta[n]) -> (R[3xN], J[3x8N])`` with theta shared by stages.
        embedding: callable ``(t (N,)) -> (N, d)``, the time embedding used by ``residual``.
        n_params: length of theta.
        stage_params: ``None`` (nominal: a_w = 0, mass = plant mass) or a callable
            ``(tau (N,)) -> (N, 2)`` of [a_w, mass] per stage (the oracle).
        network: the architecture of ``residual`` when it is the MLP of
            :func:`~t2s_common.core.residual.casadi_residual_jac_map` (weights in its layout). With
            ``config.compile``, the residual and its Jacobian then run in the hand-written C of
            :mod:`t2s_controller.kernels` (the same numbers, several times faster than the graph);
            ``residual`` still defines the uncompiled path and the cold-start rollout. Without it,
            a compiled MPC with a residual compiles the residual's graph.
    """

    def __init__(self, config: MpcConfig, plant: PlantParams,
                 reference: Callable[[float, float, int], np.ndarray],
                 residual: ca.Function | None = None,
                 embedding: Callable[[np.ndarray], np.ndarray] | None = None,
                 n_params: int = 0,
                 stage_params: Callable[[np.ndarray], np.ndarray] | None = None,
                 network: NetworkSpec | None = None) -> None:
        t_build = time.perf_counter()
        self.config = config
        self.plant = plant
        self._reference = reference
        self._residual = residual
        self._embedding = embedding
        self._stage_params = stage_params
        n = config.horizon_steps
        self._n = n
        self._dt = config.dt_s
        if residual is not None and (embedding is None or n_params <= 0):
            raise ValueError('Mpc: a residual needs its time embedding and n_params > 0')
        if residual is not None and residual.size1_in(3) != n_params:
            raise ValueError(f'Mpc: the residual takes {residual.size1_in(3)} weights, '
                             f'n_params is {n_params}')
        if network is not None and (residual is None or network.n_params != n_params
                                    or network.embed_dim != residual.size1_in(2)
                                    or network.n_out != NR):
            raise ValueError(f'Mpc: network {network} does not match the residual '
                             f'({n_params} weights)')
        self._u_min = plant.u_min
        self._u_max = plant.u_max
        self._u_safe = np.clip(np.full(NU, plant.hover_thrust_n), self._u_min, self._u_max)
        nv = NU * n
        self._tau_offsets = self._dt * np.arange(n + 1)

        # Arrays the functions read and write in place (numpy row-major == CasADi column-major of
        # the transposed shape: xbar (N+1, 6) is CasADi's 6 x (N+1)).
        self._x0 = np.zeros(NX)
        self._xbar = np.zeros((n + 1, NX))
        self._ubar = np.zeros((n, NU))
        self._p = np.tile([0.0, plant.mass_kg], (n, 1))
        self._xref = np.zeros((n + 1, NX))
        self._warm = False
        self._resolvable = False  # a successful solve to re-solve (resolve)
        self._x_pred_last = self._u_plan_last = None
        sizes = {'h': nv * nv, 'g': nv, 'lbx': nv, 'ubx': nv, 'gmat': NX * (n + 1) * nv,
                 'phi': NX * (n + 1)}
        self._qp_data = np.zeros(sum(sizes.values()))  # one block: one finiteness check
        views, offset = {}, 0
        for name, size in sizes.items():
            views[name] = self._qp_data[offset:offset + size]
            offset += size
        self._gmat_t = views['gmat'].reshape(nv, NX * (n + 1))  # column-major G = row-major G'
        self._phi = views['phi'].reshape(n + 1, NX)
        self._du = np.zeros(nv)
        args = {'x0': self._x0, 'xbar': self._xbar, 'ubar': self._ubar, 'p': self._p,
                'xref': self._xref}
        roll_args = {'x0': self._x0, 'ubar': self._ubar, 'p': self._p}
        if residual is not None:
            self._psi = np.zeros((n, residual.size1_in(2)))
            self._theta = np.zeros(n_params)
            args.update(psi=self._psi, theta=self._theta)
            roll_args.update(psi=self._psi, theta=self._theta)
        else:
            self._psi = self._theta = None

        functions = [qp_data_function(config, plant, residual),
                     rollout_function(config, plant, residual), update_function(config, plant)]
        compiled, hit, compile_s, lib, error = False, False, 0.0, '', ''
        if config.compile:
            try:
                functions, hit, compile_s, path = _compile_step_functions(
                    config, plant, functions, residual, network)
                compiled, lib = True, str(path)
            except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
                error = str(exc)
                _log.warning('Mpc: compiling the step functions failed, using the uncompiled '
                             'CasADi functions (several times slower): %s', error)
        self._qp_data_fn, self._rollout_fn, update_fn = functions
        self._f_qp_data = _Bound(self._qp_data_fn, args, views)
        self._f_rollout = _Bound(self._rollout_fn, roll_args, {'xbar': self._xbar})
        # The step's end: x_pred, u_plan (the new iterate) and their shift (the next warm start).
        self._x_pred, self._x_next = np.zeros((n + 1, NX)), np.zeros((n + 1, NX))
        self._u_plan, self._u_next = np.zeros((n, NU)), np.zeros((n, NU))
        self._gdu = np.zeros(NX * (n + 1))
        self._f_update = _Bound(update_fn, {'xbar': self._xbar, 'ubar': self._ubar,
                                            'phi': self._phi, 'gdu': self._gdu, 'du': self._du},
                                {'x_pred': self._x_pred, 'u_plan': self._u_plan,
                                 'x_next': self._x_next, 'u_next': self._u_next})
        self._qp_views = {name: views[name] for name in ('h', 'g', 'lbx', 'ubx')}
        self._qp = ca.conic('qp', config.qp_solver,
                            {'h': ca.Sparsity.dense(nv, nv), 'a': ca.Sparsity(0, nv)},
                            _qp_options(config.qp_solver))
        self._f_qp = _Bound(self._qp, self._qp_views, {'x': self._du})

        self.build_info = BuildInfo(build_s=time.perf_counter() - t_build, compiled=compiled,
                                    cache_hit=hit, compile_s=compile_s, library=lib, error=error)

    # ----------------------------------------------------------------------------------------
    @property
    def safe_command(self) -> np.ndarray:
        """Command published when a solve fails: hover thrust on both sides, shape (2,)."""
        return self._u_safe.copy()

    @property
    def n_params(self) -> int:
        """Length of the residual's weight vector (0 without residual)."""
        return 0 if self._theta is None else self._theta.shape[0]

    def set_weights(self, theta: np.ndarray, start: int = 0) -> None:
        """Copy ``theta`` (float, shape (k,)) into the weight vector at ``start`` (no rebuild)."""
        if self._theta is None:
            raise ValueError('Mpc.set_weights: this MPC has no residual')
        theta = np.asarray(theta).ravel()
        if start < 0 or start + theta.size > self._theta.shape[0]:
            raise ValueError(f'Mpc.set_weights: {theta.size} values at {start} do not fit '
                             f'{self._theta.shape[0]} weights')
        if not np.all(np.isfinite(theta)):
            raise ValueError('Mpc.set_weights: non-finite weights')
        self._theta[start:start + theta.size] = theta

    def weights(self) -> np.ndarray:
        """Current weight vector, shape (n_params,)."""
        return np.zeros(0) if self._theta is None else self._theta.copy()

    @property
    def can_resolve(self) -> bool:
        """Whether :meth:`resolve` has a problem to re-solve (a successful solve, no reset since)."""
        return self._resolvable

    def reset(self) -> None:
        """Forget the warm start (next solve is a cold start)."""
        self._warm = False
        self._resolvable = False

    # ----------------------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, t_s: float) -> MpcResult:
        """One RTI step from state ``x0`` (6,) at time ``t_s`` (s); returns the command to apply."""
        t_start = time.perf_counter()
        n, dt = self._n, self._dt
        self._x0[:] = np.asarray(x0, dtype=float).reshape(NX)
        tau = t_s + self._tau_offsets
        self._xref[:] = self._reference(t_s, dt, n + 1)
        if self._stage_params is not None:
            self._p[:] = self._stage_params(tau[:n])
        if self._psi is not None:
            self._psi[:] = self._embedding(tau[:n])
        cold = not self._warm
        if cold:
            self._ubar[:] = self._u_safe
            self._f_rollout.trigger()
        iterations = self.config.init_iterations if cold else 1
        status, qp_status = STATUS_OK, ''
        for _ in range(iterations):
            status, qp_status = self._gauss_newton_step()
            if status != STATUS_OK:
                break
        return self._result(status, qp_status, t_start)

    def resolve(self) -> MpcResult | None:
        """One more Gauss-Newton step on the problem of the last :meth:`solve` (same state, time
        and reference), from that solve's solution, e.g. with weights that arrived since; the
        warm start for the next :meth:`solve` is then shifted from this solution instead.

        Returns ``None`` (and changes nothing) if there is nothing to re-solve: no solve yet, the
        last one failed, or :meth:`reset` since. A failing re-solve resets like a failing solve.
        """
        if not self.can_resolve:
            return None
        t_start = time.perf_counter()
        self._xbar[:] = self._x_pred_last
        self._ubar[:] = self._u_plan_last
        status, qp_status = self._gauss_newton_step()
        return self._result(status, qp_status, t_start)

    def _result(self, status: int, qp_status: str, t_start: float) -> MpcResult:
        """End a solve or re-solve: on failure reset and answer the safe command, else the first
        planned input, keep the solution for :meth:`resolve` and shift the warm start.
        """
        n = self._n
        if status != STATUS_OK:
            self.reset()
            u = self.safe_command
            x_pred = np.full((n + 1, NX), np.nan)
            u_plan = np.tile(u, (n, 1))
        else:
            x_pred = self._xbar.copy()
            u_plan = self._ubar.copy()
            u = u_plan[0].copy()  # within the bounds: the update clips every planned input
            self._xbar[:] = self._x_next
            self._ubar[:] = self._u_next
            self._warm = True
        self._resolvable = status == STATUS_OK
        self._x_pred_last, self._u_plan_last = x_pred, u_plan
        return MpcResult(u=u, status=status, qp_status=qp_status,
                         solve_ms=(time.perf_counter() - t_start) * 1e3,
                         x_pred=x_pred, u_plan=u_plan)

    # ----------------------------------------------------------------------------------------
    def _gauss_newton_step(self) -> tuple[int, str]:
        """Linearise + condense (one call), solve the QP, update xbar and ubar in place (one call,
        which also prepares the shifted warm start in x_next, u_next).
        """
        self._f_qp_data.trigger()
        if not np.isfinite(self._qp_data).all():
            return STATUS_NONFINITE, 'nonfinite_linearisation'
        if self._qp is self._f_qp.fn:
            try:
                self._f_qp.trigger()
            except RuntimeError as exc:
                if _ERROR_ON_FAIL not in str(exc):  # plugin error
                    return STATUS_QP_FAILED, f'exception: {exc}'
                # The plugin reported a failure (error_on_fail): its own status says which.
                return STATUS_QP_FAILED, str(self._f_qp.buffer.stats().get('return_status', ''))
            qp_status = QP_SOLVED
        else:  # a solver swapped in after construction (tests): the generic call
            v = self._qp_views
            try:
                self._du[:] = np.asarray(self._qp(h=v['h'].reshape(self._du.size, -1), g=v['g'],
                                                  lbx=v['lbx'], ubx=v['ubx'])['x']).ravel()
            except RuntimeError as exc:  # plugin error
                return STATUS_QP_FAILED, f'exception: {exc}'
            stats = self._qp.stats()
            qp_status = str(stats.get('return_status', ''))
            if not stats.get('success', False):
                return STATUS_QP_FAILED, qp_status
        if not np.isfinite(self._du).all():
            return STATUS_NONFINITE, qp_status
        np.matmul(self._du, self._gmat_t, out=self._gdu)
        self._f_update.trigger()
        self._xbar[:] = self._x_pred
        self._ubar[:] = self._u_plan
        return STATUS_OK, qp_status


def _interp_weights(at: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row indices (lo, hi) and weight w (k, 1) that interpolate ``rows`` rows at fractional ``at``."""
    lo = np.floor(at).astype(int)
    hi = np.minimum(lo + 1, rows - 1)
    return lo, hi, (at - lo)[:, None]


def _qp_options(plugin: str) -> dict:
    """Quiet, and raising when the QP is not solved (so that success needs no statistics)."""
    if plugin == 'qpoases':
        return {'printLevel': 'none', 'error_on_fail': True}
    if plugin == 'osqp':
        return {'osqp': {'verbose': False}, 'error_on_fail': True}
    return {'error_on_fail': True}
