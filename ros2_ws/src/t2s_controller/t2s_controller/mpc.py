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

Each step runs the functions of :mod:`t2s_controller.mpc_functions` (the condensed QP's data, the
cold-start rollout, the update), compiled by :mod:`t2s_controller.compiled`. Every function (and
the QP) is called through CasADi's buffer interface on preallocated numpy arrays, so a step
converts nothing; the QP runs with ``error_on_fail`` so that a solved one needs no statistics. The
network weights ``theta`` are one such array, a runtime input shared by all stages:
:meth:`Mpc.set_weights` only copies numbers into it.
"""
from __future__ import annotations

import logging
import math
import subprocess
import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from t2s_common.plants import Plant
from t2s_controller.compiled import BoundFunction, compile_cached
from t2s_controller.mpc_functions import qp_data_function, rollout_function, update_function

#: Status codes of :class:`MpcResult`.
STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_NONFINITE = 2
#: :attr:`MpcResult.qp_status` of a solved QP (CasADi's unified status; the plugin's own status is
#: read only when the QP fails, which spares reading the solver statistics at every step).
QP_SOLVED = 'SOLVER_RET_SUCCESS'
#: Part of CasADi's message when a conic plugin did not solve the QP (option error_on_fail).
_ERROR_ON_FAIL = 'error_on_fail'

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


def _qp_options(plugin: str) -> dict:
    """Quiet, and raising when the QP is not solved (so that success needs no statistics)."""
    if plugin == 'qpoases':
        return {'printLevel': 'none', 'error_on_fail': True}
    if plugin == 'osqp':
        return {'osqp': {'verbose': False}, 'error_on_fail': True}
    return {'error_on_fail': True}
