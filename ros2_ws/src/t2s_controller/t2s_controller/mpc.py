"""Real-time-iteration MPC with an optional learned residual, generic in the plant (ROS-free).

Problem, horizon ``N`` intervals of ``dt = t_p / N``, multiple shooting with explicit RK4::

    min  sum_{k=0}^{N} |x_k - xref_k|_Q^2 + sum_{k=0}^{N-1} |u_k - u_c|_R^2
    s.t. x_0 = x(t),  x_{k+1} = F(x_k, u_k; p_k, r_k),  u_min <= u_k <= u_max

``u_c`` is 0, or the model's safe (hover) input with :attr:`MpcConfig.input_cost_about_safe`.
``F`` is one RK4 step of the model's continuous dynamics ``f(x, u, p, r)`` followed by the model's
projection (:class:`MpcModel`, built from a plant by :func:`mpc_model`: the quaternion of the 3D
quadrotor normalised, the identity for the planar one) with the stage's residual
``r_k = r_theta(x_k, u_k, psi(tau_k))`` (``tau_k = t + k dt``) held over the interval, the same
zero-order hold over which the learner's finite-difference target is defined. ``p_k`` are per-stage
plant parameters (the model's nominal ones, or the oracle's true values at ``tau_k``).

Real-time iteration: at every call one Gauss-Newton SQP step. Linearise the dynamics along the
shifted previous solution (the residual's Jacobian enters by the chain rule
``A_k = dF/dx + dF/dr dr/dx``), condense the states out, and solve the ``nu N``-variable
box-constrained QP with a CasADi conic plugin (daqp by default).

Implementation: linearisation and condensing are one CasADi graph (:func:`qp_data_function`:
inputs x0, xbar, ubar, p, xref [, psi, theta]; outputs the QP's H, g, bounds and the affine map
``dX = phi + G du`` that recovers the states). The Hessian is condensed by the backward recursion
``P_k = Q + A_k^T P_{k+1} A_k`` (``H_ij = G_{j+1,i}^T P_{j+1} B_j``), the gradient by the adjoint
``lambda_k = Q e_k + A_k^T lambda_{k+1}``. The residual network's dense products use CasADi's
'classic' BLAS plugin (:data:`t2s_common.core.residual.BLAS`). With the cold-start rollout and :func:`update_function`
(apply the QP's step, clip, shift the warm start) it is turned into C by CasADi's code generator,
compiled into one shared library cached under :func:`cache_dir` (keyed by a hash of the generated
source and the compiler command) and loaded with ``casadi.external``; if compiling fails the
graphs run in CasADi's virtual machine (the same numbers, several times slower). Every function
(and the QP) is called through CasADi's buffer interface on preallocated numpy arrays, so a step
converts nothing; the QP runs with ``error_on_fail`` so that a solved one needs no statistics. The
network weights ``theta`` are one such array, a runtime input shared by all stages:
:meth:`Mpc.set_weights` only copies numbers into it.
"""
from __future__ import annotations

import ctypes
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

from t2s_common.plants import Plant, rk4_interval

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
    """Settings of the MPC. The weight defaults are the planar quadrotor's; their lengths are
    checked against the model by :class:`Mpc`.
    """

    horizon_steps: int = 20
    """Number of shooting intervals N."""
    horizon_s: float = 1.0
    """Prediction horizon t_p (s); interval dt = t_p / N."""
    q_diag: tuple[float, ...] = (5.0, 0.1, 5.0, 0.1, 0.1, 0.1)
    """Diagonal of the state weight Q (stage and terminal), in the model's state order (planar:
    x, vx, z, vz, phi, vphi)."""
    r_diag: tuple[float, ...] = (0.1, 0.1)
    """Diagonal of the input weight R, in the model's input order (planar: T1, T2)."""
    qp_solver: str = 'daqp'
    """CasADi conic plugin for the condensed QP (daqp, qpoases, osqp, ...)."""
    init_iterations: int = 10
    """Gauss-Newton iterations on the first call (cold start); later calls do one (RTI)."""
    control_period_s: float = 0.02
    """Time between two calls (s); the warm start is shifted by this much (linear interpolation)."""
    input_cost_about_safe: bool = False
    """Input cost ``|u_k - u_safe|_R^2`` (about the model's safe command, the hover input) instead
    of ``|u_k|_R^2``, so that hovering at the reference is the problem's solution (with the cost on
    ``u`` itself the answer at rest sits below the hover thrust)."""
    compile: bool = True
    """Compile the per-step functions to a cached shared library (False: CasADi's virtual machine
    on the graphs; the same numbers, several times slower)."""
    compiler: str = 'gcc'
    """C compiler command used when ``compile`` is set."""
    compile_flags: tuple[str, ...] = ('-O3', '-ffp-contract=off')
    """Compiler flags. No fast-math and no FMA contraction: the compiled functions compute the
    operations of the virtual machine, in its order."""

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError(f'MpcConfig.horizon_steps must be >= 1, got {self.horizon_steps}')
        if not self.horizon_s > 0.0:
            raise ValueError(f'MpcConfig.horizon_s must be > 0, got {self.horizon_s}')
        if not self.q_diag or not all(math.isfinite(q) and q >= 0.0 for q in self.q_diag):
            raise ValueError(f'MpcConfig.q_diag must be non-negative values, got {self.q_diag}')
        if not self.r_diag or not all(math.isfinite(r) and r > 0.0 for r in self.r_diag):
            raise ValueError(f'MpcConfig.r_diag must be positive values, got {self.r_diag}')
        if not self.control_period_s > 0.0:
            raise ValueError(f'MpcConfig.control_period_s must be > 0, got {self.control_period_s}')
        if self.init_iterations < 1:
            raise ValueError(f'MpcConfig.init_iterations must be >= 1, got {self.init_iterations}')
        object.__setattr__(self, 'q_diag', tuple(float(q) for q in self.q_diag))
        object.__setattr__(self, 'r_diag', tuple(float(r) for r in self.r_diag))
        object.__setattr__(self, 'compile_flags', tuple(self.compile_flags))

    @property
    def dt_s(self) -> float:
        """Shooting interval dt = t_p / N (s)."""
        return self.horizon_s / self.horizon_steps


@dataclass(frozen=True, eq=False)
class MpcModel:
    """What the MPC knows of a plant: its continuous dynamics and input bounds.

    ``dynamics`` is a CasADi ``f(x[nx], u[nu], p[np], r[nr]) -> xdot[nx]`` (SX, so that the stage
    functions expand to scalar code): ``p`` the per-stage plant parameters, ``r`` the residual's
    outputs (``nr`` = the residual network's output size; where they enter is the model's choice).
    """

    dynamics: ca.Function
    """``f(x, u, p, r) -> xdot``."""
    u_min: np.ndarray
    """Lower input bounds, shape (nu,)."""
    u_max: np.ndarray
    """Upper input bounds, shape (nu,)."""
    u_safe: np.ndarray
    """Command when a solve fails, and the cold start's inputs, shape (nu,), within the bounds."""
    stage_params: np.ndarray
    """Nominal per-stage parameters p, shape (np,)."""
    project: Callable[[ca.SX], ca.SX] | None = None
    """Puts a state back on its manifold after each RK4 interval (symbolic, (nx,) -> (nx,); the
    plant's :meth:`~t2s_common.plants.Plant.project`); ``None``: the identity."""

    def __post_init__(self) -> None:
        f = self.dynamics
        if f.n_in() != 4 or f.n_out() != 1 or any(f.size2_in(i) != 1 for i in range(4)) \
                or f.size_out(0) != (f.size1_in(0), 1):
            raise ValueError(f'MpcModel.dynamics must be f(x, u, p, r) -> xdot (column vectors, '
                             f'xdot like x), got {f}')
        for name, size in (('u_min', self.nu), ('u_max', self.nu), ('u_safe', self.nu),
                           ('stage_params', self.n_stage_params)):
            value = np.array(getattr(self, name), dtype=float).reshape(-1)
            if value.size != size or not np.all(np.isfinite(value)):
                raise ValueError(f'MpcModel.{name} must be {size} finite values, got {value}')
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if not (np.all(self.u_min < self.u_max) and np.all(self.u_min <= self.u_safe)
                and np.all(self.u_safe <= self.u_max)):
            raise ValueError('MpcModel: need u_min < u_max and u_safe within them')

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.dynamics.size1_in(0)

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.dynamics.size1_in(1)

    @property
    def n_stage_params(self) -> int:
        """Number of per-stage parameters."""
        return self.dynamics.size1_in(2)

    @property
    def n_residual(self) -> int:
        """Number of residual outputs the dynamics take."""
        return self.dynamics.size1_in(3)


def mpc_model(plant: Plant) -> MpcModel:
    """The MPC's model of ``plant``: its nominal dynamics, projection, input bounds and nominal
    stage parameters; the hover input (clipped to the bounds) as the safe command.
    """
    u_min, u_max = np.asarray(plant.u_min, float), np.asarray(plant.u_max, float)
    return MpcModel(dynamics=plant.dynamics(), u_min=u_min, u_max=u_max,
                    u_safe=np.clip(np.asarray(plant.u_hover, float), u_min, u_max),
                    stage_params=np.asarray(plant.nominal_stage_params(), float),
                    project=plant.project)


@dataclass(frozen=True)
class MpcResult:
    """Outcome of one :meth:`Mpc.solve`."""

    u: np.ndarray
    """Command to apply, shape (nu,) (the safe command when ``status != 0``)."""
    status: int
    """0 ok, 1 QP failed, 2 non-finite linearisation or solution."""
    qp_status: str
    """:data:`QP_SOLVED`, or why the step failed (the QP plugin's return status, an exception)."""
    solve_ms: float
    """Wall time of the whole step (linearise, condense, QP), ms."""
    x_pred: np.ndarray = field(repr=False)
    """Predicted state trajectory, shape (N+1, nx)."""
    u_plan: np.ndarray = field(repr=False)
    """Planned inputs, shape (N, nu)."""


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
# Stage functions
# ------------------------------------------------------------------------------------------------
def _rk4_sx(model: MpcModel, dt_s: float):
    """SX symbols (x, u, p, r) and one explicit RK4 step x_next of the model over dt_s, followed
    by the model's projection (:func:`t2s_common.plants.rk4_interval`).
    """
    return rk4_interval(model.dynamics, dt_s, model.project)


def stage_linearisation(model: MpcModel, dt_s: float) -> ca.Function:
    """CasADi ``lin(x, u, p, r) -> (F[nx], Fx[nx x nx], Fu[nx x nu], Fr[nx x nr])`` of one RK4
    interval.
    """
    x, u, p, r, xn = _rk4_sx(model, dt_s)
    return ca.Function('lin', [x, u, p, r],
                       [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, r)],
                       ['x', 'u', 'p', 'r'], ['F', 'Fx', 'Fu', 'Fr'])


def stage_chain(model: MpcModel, dt_s: float) -> ca.Function:
    """CasADi ``stage(x, u, p, r, J[nr x (nx+nu)]) -> (F[nx], A[nx x nx], B[nx x nu])`` of one RK4
    interval with the residual's Jacobian ``J = dr/d[x, u]`` chained in: ``A = Fx + Fr J_x``,
    ``B = Fu + Fr J_u``.
    """
    x, u, p, r, xn = _rk4_sx(model, dt_s)
    jac = ca.SX.sym('J', model.n_residual, model.nx + model.nu)
    fr = ca.jacobian(xn, r)
    a = ca.jacobian(xn, x) + ca.mtimes(fr, jac[:, :model.nx])
    b = ca.jacobian(xn, u) + ca.mtimes(fr, jac[:, model.nx:])
    return ca.Function('t2s_stage', [x, u, p, r, jac], [xn, ca.densify(a), ca.densify(b)],
                       ['x', 'u', 'p', 'r', 'J'], ['F', 'A', 'B'])


def stage_step(model: MpcModel, dt_s: float) -> ca.Function:
    """CasADi ``step(x, u, p, r) -> F[nx]``: one RK4 interval of the model (no derivatives)."""
    x, u, p, r, xn = _rk4_sx(model, dt_s)
    return ca.Function('t2s_step', [x, u, p, r], [xn], ['x', 'u', 'p', 'r'], ['F'])


def stages_function(config: MpcConfig, model: MpcModel) -> ca.Function:
    """:func:`stage_chain` of every stage, ``(x[nx x N], u[nu x N], p[np x N], r[nr x N],
    J[nr x (nx+nu)N]) -> (F[nx x N], A[nx x nx N], B[nx x nu N])`` (stage k in column k, in
    columns nx k.., in columns nu k..).
    """
    n, nx, nu, nr = config.horizon_steps, model.nx, model.nu, model.n_residual
    args = [ca.MX.sym('x', nx, n), ca.MX.sym('u', nu, n),
            ca.MX.sym('p', model.n_stage_params, n), ca.MX.sym('r', nr, n),
            ca.MX.sym('J', nr, (nx + nu) * n)]
    outs = stage_chain(model, config.dt_s).map(n, 'serial')(*args)
    return ca.Function('t2s_mpc_stages', args, list(outs), ['x', 'u', 'p', 'r', 'J'],
                       ['F', 'A', 'B'])


# ------------------------------------------------------------------------------------------------
# Linearisation + condensing, cold-start rollout, update
# ------------------------------------------------------------------------------------------------
def _check_residual(model: MpcModel, residual: ca.Function, n: int) -> None:
    """``residual`` must be ``(X[nx x N], U[nu x N], PSI[d x N], theta[n]) -> (R[nr x N],
    J[nr x (nx+nu)N])``.
    """
    nx, nu, nr = model.nx, model.nu, model.n_residual
    ok = (residual.n_in() == 4 and residual.n_out() == 2
          and residual.size_in(0) == (nx, n) and residual.size_in(1) == (nu, n)
          and residual.size2_in(2) == n and residual.size2_in(3) == 1
          and residual.size_out(0) == (nr, n) and residual.size_out(1) == (nr, (nx + nu) * n))
    if not ok:
        raise ValueError(f'Mpc: the residual {residual} is not (X[{nx}x{n}], U[{nu}x{n}], '
                         f'PSI[d x {n}], theta) -> (R[{nr}x{n}], J[{nr}x{(nx + nu) * n}])')


def qp_data_function(config: MpcConfig, model: MpcModel,
                     residual: ca.Function | None = None) -> ca.Function:
    """One Gauss-Newton step's condensed QP as one CasADi function.

    ``(x0[nx], xbar[nx x N+1], ubar[nu x N], p[np x N], xref[nx x N+1] [, psi[d x N], theta[n]])
    -> (h[nv x nv], g[nv], lbx[nv], ubx[nv], gmat[nx(N+1) x nv], phi[nx x N+1])``, ``nv = nu N``.

    The QP is ``min 1/2 du' h du + g' du, lbx <= du <= ubx`` in the input deviations ``du`` from
    ``ubar`` (stage k in entries nu k..); the state deviations are ``dX = phi + gmat du`` (stage k
    in rows nx k..). ``psi`` and ``theta`` (the residual's inputs) exist only with a residual.
    """
    n, nx, nu, nr = config.horizon_steps, model.nx, model.nu, model.n_residual
    nv = nu * n
    x0 = ca.MX.sym('x0', nx)
    xbar = ca.MX.sym('xbar', nx, n + 1)
    ubar = ca.MX.sym('ubar', nu, n)
    p = ca.MX.sym('p', model.n_stage_params, n)
    xref = ca.MX.sym('xref', nx, n + 1)
    inputs = [x0, xbar, ubar, p, xref]
    xs = xbar[:, :n]
    if residual is None:
        r = ca.MX.zeros(nr, n)
        jac = ca.MX.zeros(nr, (nx + nu) * n)
    else:
        _check_residual(model, residual, n)
        psi = ca.MX.sym('psi', residual.size1_in(2), n)
        theta = ca.MX.sym('theta', residual.size1_in(3))
        inputs += [psi, theta]
        r, jac = residual(xs, ubar, psi, theta)
    f, a_all, b_all = stages_function(config, model)(xs, ubar, p, r, jac)
    defect = f - xbar[:, 1:]
    a = [a_all[:, nx * k:nx * (k + 1)] for k in range(n)]
    b = [b_all[:, nu * k:nu * (k + 1)] for k in range(n)]
    q = ca.DM(config.q_diag)
    q_mat = ca.diag(q)
    r_vec = ca.DM(np.tile(config.r_diag, n))

    # Forward: phi_{k+1} = A_k phi_k + d_k, G_{k+1} = [A_k G_k, B_k] (nx x nu(k+1)).
    phi = [x0 - xbar[:, 0]]
    gk = [ca.MX(nx, 0)]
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
        cols[j] = ca.vertcat(col, ca.MX(nv - nu * (j + 1), nu)) if j < n - 1 else col
        grad[j] = ca.mtimes(b[j].T, lam)
        if j:
            p_next = q_mat + ca.mtimes(a[j].T, ca.mtimes(p_next, a[j]))
            lam = q * err[j] + ca.mtimes(a[j].T, lam)
    upper = ca.horzcat(*cols)
    half = ca.triu(upper) + ca.triu(upper, False).T
    h = ca.densify(2.0 * half + ca.diag(2.0 * r_vec))
    u_dev = ca.vec(ubar) - ca.DM(np.tile(model.u_safe, n)) if config.input_cost_about_safe \
        else ca.vec(ubar)
    g = 2.0 * ca.vertcat(*grad) + 2.0 * (r_vec * u_dev)
    lbx = ca.DM(np.tile(model.u_min, n)) - ca.vec(ubar)
    ubx = ca.DM(np.tile(model.u_max, n)) - ca.vec(ubar)
    gmat = ca.densify(ca.vertcat(ca.MX(nx, nv), *[
        ca.horzcat(gk[k], ca.MX(nx, nv - nu * k)) if k < n else gk[k] for k in range(1, n + 1)]))
    names = ['x0', 'xbar', 'ubar', 'p', 'xref'] + (['psi', 'theta'] if residual is not None else [])
    return ca.Function('t2s_mpc_qp_data', inputs,
                       [h, g, lbx, ubx, gmat, ca.densify(ca.horzcat(*phi))],
                       names, ['h', 'g', 'lbx', 'ubx', 'gmat', 'phi'])


def rollout_function(config: MpcConfig, model: MpcModel,
                     residual: ca.Function | None = None) -> ca.Function:
    """Forward simulation of the model (the cold start's initial guess) as one CasADi function.

    ``(x0[nx], ubar[nu x N], p[np x N] [, psi[d x N], theta[n]]) -> xbar[nx x N+1]``. With a
    residual the stages are evaluated as N sweeps of the batched network (stage k uses sweep k's
    column k).
    """
    n, nu = config.horizon_steps, model.nu
    step = stage_step(model, config.dt_s)
    x0 = ca.MX.sym('x0', model.nx)
    ubar = ca.MX.sym('ubar', nu, n)
    p = ca.MX.sym('p', model.n_stage_params, n)
    inputs = [x0, ubar, p]
    names = ['x0', 'ubar', 'p']
    if residual is not None:
        _check_residual(model, residual, n)
        psi = ca.MX.sym('psi', residual.size1_in(2), n)
        theta = ca.MX.sym('theta', residual.size1_in(3))
        inputs += [psi, theta]
        names += ['psi', 'theta']
        r_only = _residual_only(residual)
    xs = [x0]
    for k in range(n):
        if residual is None:
            r_k = ca.MX.zeros(model.n_residual, 1)
        else:
            sweep = ca.horzcat(*xs, ca.repmat(xs[-1], 1, n - len(xs))) if len(xs) < n \
                else ca.horzcat(*xs[:n])
            r_k = r_only(sweep, ubar, psi, theta)[:, k]
        xs.append(step(xs[k], ubar[:, k], p[:, k], r_k))
    return ca.Function('t2s_mpc_rollout', inputs, [ca.horzcat(*xs)], names, ['xbar'])


def update_function(config: MpcConfig, model: MpcModel) -> ca.Function:
    """The end of a Gauss-Newton step as one CasADi function: apply the QP's step and shift.

    ``(xbar[nx x N+1], ubar[nu x N], phi[nx x N+1], gdu[nx x N+1], du[nu N])
    -> (x_pred[nx x N+1], u_plan[nu x N], x_next[nx x N+1], u_next[nu x N])``

    ``gdu = gmat du`` is the caller's (numpy's matrix-vector product); ``x_pred = xbar + (phi + gdu)``
    and ``u_plan = clip(ubar + du, u_min, u_max)`` are the new iterate; ``x_next`` and ``u_next``
    are it shifted by one control period for the next problem's warm start: stage k of the next
    problem starts at ``k dt + control_period`` of this one, states and inputs are interpolated
    linearly between stages, the last stage is held.
    """
    n, nx, nu = config.horizon_steps, model.nx, model.nu
    xbar = ca.MX.sym('xbar', nx, n + 1)
    ubar = ca.MX.sym('ubar', nu, n)
    phi = ca.MX.sym('phi', nx, n + 1)
    gdu = ca.MX.sym('gdu', nx, n + 1)
    du = ca.MX.sym('du', nu * n)
    x_pred = xbar + (phi + gdu)
    u_plan = ca.fmin(ca.fmax(ubar + ca.reshape(du, nu, n), ca.repmat(ca.DM(model.u_min), 1, n)),
                     ca.repmat(ca.DM(model.u_max), 1, n))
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
                   directory: Path | None = None) -> tuple[list[ca.Function], bool, float, Path]:
    """Code-generate ``functions`` into one C file (CasADi's ``CodeGenerator``), compile it into
    ``<dir>/t2s_mpc_<hash>.so`` unless that exists, and load them from it (``casadi.external``).
    Products that use CasADi's 'classic' BLAS plugin call the OpenBLAS that CasADi ships
    (:func:`_blas_link_args`).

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
    source = gen.dump()
    libs = _blas_link_args(source)
    names = [fn.name() for fn in functions]
    cmd = [*shlex.split(compiler), *flags, '-fPIC', '-shared']
    key = [ca.__version__, platform.system(), platform.machine(), *cmd, *libs, source]
    digest = hashlib.sha256('\0'.join(key).encode()).hexdigest()[:24]
    lib = directory / f't2s_mpc_{digest}.so'
    if lib.exists():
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
        proc = subprocess.run([*cmd, str(src), '-o', str(out), *libs, '-lm'], capture_output=True,
                              text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f'{shlex.join(cmd)} failed ({proc.returncode}): '
                               f'{proc.stderr.strip()[-2000:]}')
        os.replace(out, lib)
    compile_s = time.perf_counter() - t0
    return [ca.external(name, str(lib)) for name in names], False, compile_s, lib


#: The OpenBLAS that CasADi ships (its 'classic' BLAS plugin uses it), in the casadi package.
_CASADI_OPENBLAS = 'libcasadi-tp-openblas.so.0'
#: What generated C that calls BLAS through the 'classic' plugin contains.
_CLASSIC_BLAS_CALL = 'CASADI_BLAS_DGEMM('


def _blas_link_args(source: str) -> tuple[str, ...]:
    """Linker arguments for generated C that calls dgemm (CasADi's OpenBLAS, found at run time
    through the rpath), and that library set to one thread (small products on a loaded machine:
    no thread hand-off). Empty when the source calls no BLAS.
    """
    if _CLASSIC_BLAS_CALL not in source:
        return ()
    pkg = Path(ca.__file__).resolve().parent
    lib = pkg / _CASADI_OPENBLAS
    if not lib.exists():
        raise RuntimeError(f'the generated code calls BLAS, but {lib} does not exist')
    ctypes.CDLL(str(lib)).openblas_set_num_threads(1)
    return (f'-L{pkg}', f'-l:{lib.name}', f'-Wl,-rpath,{pkg}')


class BoundFunction:
    """A CasADi function called through its buffer interface on fixed numpy arrays (``trigger()``
    evaluates it on the arrays given at construction, in place; no conversion per call).
    """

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


# ------------------------------------------------------------------------------------------------
# MPC
# ------------------------------------------------------------------------------------------------
class Mpc:
    """Real-time-iteration MPC; build once, call :meth:`solve` every control step.

    Args:
        config: MPC settings (``q_diag`` of nx values, ``r_diag`` of nu values).
        model: the plant as the MPC sees it (:func:`mpc_model`).
        reference: callable ``(t0_s, dt_s, n) -> (n, nx)`` full-state reference at ``t0 + k dt``.
        residual: ``None`` (no residual) or a CasADi function
            ``(X[nx x N], U[nu x N], PSI[d x N], theta[n]) -> (R[nr x N], J[nr x (nx+nu)N])``
            (``nr = model.n_residual``) with theta shared by stages.
        embedding: callable ``(t (N,)) -> (N, d)``, the time embedding used by ``residual``.
        n_params: length of theta.
        stage_params: ``None`` (the model's nominal parameters at every stage) or a callable
            ``(tau (N,)) -> (N, np)`` of the parameters per stage time (the oracle).
    """

    def __init__(self, config: MpcConfig, model: MpcModel,
                 reference: Callable[[float, float, int], np.ndarray],
                 residual: ca.Function | None = None,
                 embedding: Callable[[np.ndarray], np.ndarray] | None = None,
                 n_params: int = 0,
                 stage_params: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        t_build = time.perf_counter()
        self.config = config
        self.model = model
        self._reference = reference
        self._residual = residual
        self._embedding = embedding
        self._stage_params = stage_params
        n = config.horizon_steps
        nx, nu = model.nx, model.nu
        self._n, self._nx, self._nu = n, nx, nu
        self._dt = config.dt_s
        if len(config.q_diag) != nx or len(config.r_diag) != nu:
            raise ValueError(f'Mpc: q_diag needs {nx} values and r_diag {nu} (the model), got '
                             f'{len(config.q_diag)} and {len(config.r_diag)}')
        if residual is not None and (embedding is None or n_params <= 0):
            raise ValueError('Mpc: a residual needs its time embedding and n_params > 0')
        if residual is not None and residual.size1_in(3) != n_params:
            raise ValueError(f'Mpc: the residual takes {residual.size1_in(3)} weights, '
                             f'n_params is {n_params}')
        self._u_safe = np.array(model.u_safe)
        nv = nu * n
        self._tau_offsets = self._dt * np.arange(n + 1)

        # Arrays the functions read and write in place (numpy row-major == CasADi column-major of
        # the transposed shape: xbar (N+1, nx) is CasADi's nx x (N+1)).
        self._x0 = np.zeros(nx)
        self._xbar = np.zeros((n + 1, nx))
        self._ubar = np.zeros((n, nu))
        self._p = np.tile(model.stage_params, (n, 1))
        self._xref = np.zeros((n + 1, nx))
        self._warm = False
        self._resolvable = False  # a successful solve to re-solve (resolve)
        self._x_pred_last = self._u_plan_last = None
        sizes = {'h': nv * nv, 'g': nv, 'lbx': nv, 'ubx': nv, 'gmat': nx * (n + 1) * nv,
                 'phi': nx * (n + 1)}
        self._qp_data = np.zeros(sum(sizes.values()))  # one block: one finiteness check
        views, offset = {}, 0
        for name, size in sizes.items():
            views[name] = self._qp_data[offset:offset + size]
            offset += size
        self._gmat_t = views['gmat'].reshape(nv, nx * (n + 1))  # column-major G = row-major G'
        self._phi = views['phi'].reshape(n + 1, nx)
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

        functions = [qp_data_function(config, model, residual),
                     rollout_function(config, model, residual), update_function(config, model)]
        compiled, hit, compile_s, lib, error = False, False, 0.0, '', ''
        if config.compile:
            try:
                functions, hit, compile_s, path = compile_cached(
                    functions, config.compiler, config.compile_flags)
                compiled, lib = True, str(path)
            except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
                error = str(exc)
                _log.warning('Mpc: compiling the step functions failed, using the uncompiled '
                             'CasADi functions (several times slower): %s', error)
        self._qp_data_fn, self._rollout_fn, update_fn = functions
        self._f_qp_data = BoundFunction(self._qp_data_fn, args, views)
        self._f_rollout = BoundFunction(self._rollout_fn, roll_args, {'xbar': self._xbar})
        # The step's end: x_pred, u_plan (the new iterate) and their shift (the next warm start).
        self._x_pred, self._x_next = np.zeros((n + 1, nx)), np.zeros((n + 1, nx))
        self._u_plan, self._u_next = np.zeros((n, nu)), np.zeros((n, nu))
        self._gdu = np.zeros(nx * (n + 1))
        self._f_update = BoundFunction(update_fn, {'xbar': self._xbar, 'ubar': self._ubar,
                                            'phi': self._phi, 'gdu': self._gdu, 'du': self._du},
                                {'x_pred': self._x_pred, 'u_plan': self._u_plan,
                                 'x_next': self._x_next, 'u_next': self._u_next})
        self._qp_views = {name: views[name] for name in ('h', 'g', 'lbx', 'ubx')}
        self._qp = ca.conic('qp', config.qp_solver,
                            {'h': ca.Sparsity.dense(nv, nv), 'a': ca.Sparsity(0, nv)},
                            _qp_options(config.qp_solver))
        self._f_qp = BoundFunction(self._qp, self._qp_views, {'x': self._du})

        self.build_info = BuildInfo(build_s=time.perf_counter() - t_build, compiled=compiled,
                                    cache_hit=hit, compile_s=compile_s, library=lib, error=error)

    # ----------------------------------------------------------------------------------------
    @property
    def safe_command(self) -> np.ndarray:
        """Command published when a solve fails (the model's ``u_safe``), shape (nu,)."""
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

    def prime(self, x0: np.ndarray, t_s: float) -> MpcResult:
        """Solve from cold at state ``x0`` (nx,) and time ``t_s`` (s), and keep that solution,
        unshifted, as the warm start: a :meth:`solve` at ``t_s`` from a state near ``x0`` is then
        one RTI step instead of a cold start of ``init_iterations`` (a realtime episode's first
        answer within its period). Nothing to re-solve afterwards. On failure: as :meth:`reset`.
        """
        self.reset()
        result = self.solve(x0, t_s)
        if result.status == STATUS_OK:
            self._xbar[:] = self._x_pred_last
            self._ubar[:] = self._u_plan_last
        self._resolvable = False
        return result

    # ----------------------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, t_s: float) -> MpcResult:
        """One RTI step from state ``x0`` (nx,) at time ``t_s`` (s); returns the command to apply."""
        t_start = time.perf_counter()
        n, dt = self._n, self._dt
        self._x0[:] = np.asarray(x0, dtype=float).reshape(self._nx)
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
            x_pred = np.full((n + 1, self._nx), np.nan)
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
