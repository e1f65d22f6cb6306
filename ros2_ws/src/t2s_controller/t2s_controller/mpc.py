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
with a CasADi conic plugin (daqp by default). The network weights ``theta`` are a runtime input of the
compiled functions: :meth:`Mpc.set_weights` only copies numbers.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from t2s_common.core.model import NU, NX, VEL_IDX, InputIdx, PlantParams, StateIdx

#: Per-stage plant parameters p_k = [a_w (m/s^2), mass (kg)].
NP_STAGE = 2
#: Status codes of :class:`MpcResult`.
STATUS_OK = 0
STATUS_QP_FAILED = 1
STATUS_NONFINITE = 2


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

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError(f'MpcConfig.horizon_steps must be >= 1, got {self.horizon_steps}')
        if not self.horizon_s > 0.0:
            raise ValueError(f'MpcConfig.horizon_s must be > 0, got {self.horizon_s}')
        if len(self.q_diag) != NX or min(self.q_diag) < 0.0:
            raise ValueError(f'MpcConfig.q_diag must be {NX} non-negative values, got {self.q_diag}')
        if len(self.r_diag) != NU or min(self.r_diag) <= 0.0:
            raise ValueError(f'MpcConfig.r_diag must be {NU} positive values, got {self.r_diag}')
        if not self.control_period_s > 0.0:
            raise ValueError(f'MpcConfig.control_period_s must be > 0, got {self.control_period_s}')
        if self.init_iterations < 1:
            raise ValueError(f'MpcConfig.init_iterations must be >= 1, got {self.init_iterations}')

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
    """The QP plugin's return status."""
    solve_ms: float
    """Wall time of the whole step (linearise, condense, QP), ms."""
    x_pred: np.ndarray = field(repr=False)
    """Predicted state trajectory, shape (N+1, 6)."""
    u_plan: np.ndarray = field(repr=False)
    """Planned inputs, shape (N, 2)."""


def continuous_dynamics_sx(plant: PlantParams) -> ca.Function:
    """CasADi ``f(x[6], u[2], p[2], r[3]) -> xdot[6]``: nominal dynamics with a_w = p[0], mass = p[1],
    plus the residual r on [ddx, ddz, ddphi]."""
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', len(VEL_IDX))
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


def stage_linearisation(plant: PlantParams, dt_s: float) -> ca.Function:
    """CasADi ``lin(x, u, p, r) -> (F[6], Fx[6x6], Fu[6x2], Fr[6x3])`` of one RK4 interval."""
    f = continuous_dynamics_sx(plant)
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', len(VEL_IDX))
    k1 = f(x, u, p, r)
    k2 = f(x + 0.5 * dt_s * k1, u, p, r)
    k3 = f(x + 0.5 * dt_s * k2, u, p, r)
    k4 = f(x + dt_s * k3, u, p, r)
    xn = x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function('lin', [x, u, p, r],
                       [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, r)],
                       ['x', 'u', 'p', 'r'], ['F', 'Fx', 'Fu', 'Fr'])


ResidualJacFn = Callable[..., tuple]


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
    """

    def __init__(self, config: MpcConfig, plant: PlantParams,
                 reference: Callable[[float, float, int], np.ndarray],
                 residual: ca.Function | None = None,
                 embedding: Callable[[np.ndarray], np.ndarray] | None = None,
                 n_params: int = 0,
                 stage_params: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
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
        self._lin = stage_linearisation(plant, self._dt).map(n, 'serial')
        self._theta = ca.DM.zeros(n_params, 1) if residual is not None else None
        self._q = np.asarray(config.q_diag, dtype=float)
        self._r = np.asarray(config.r_diag, dtype=float)
        self._u_min = plant.u_min
        self._u_max = plant.u_max
        nv = NU * n
        self._qp = ca.conic('qp', config.qp_solver,
                            {'h': ca.Sparsity.dense(nv, nv), 'a': ca.Sparsity(0, nv)},
                            _qp_options(config.qp_solver))
        self._default_p = np.tile([0.0, plant.mass_kg], (n, 1)).T.copy()  # (2, N)
        self._u_safe = np.clip(np.full(NU, plant.hover_thrust_n), self._u_min, self._u_max)
        self._xbar: np.ndarray | None = None  # (N+1, 6)
        self._ubar: np.ndarray | None = None  # (N, 2)
        self._zero_r = np.zeros((len(VEL_IDX), n))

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
        theta = np.asarray(theta, dtype=float).ravel()
        if start < 0 or start + theta.size > self._theta.shape[0]:
            raise ValueError(f'Mpc.set_weights: {theta.size} values at {start} do not fit '
                             f'{self._theta.shape[0]} weights')
        if not np.all(np.isfinite(theta)):
            raise ValueError('Mpc.set_weights: non-finite weights')
        self._theta[start:start + theta.size] = theta

    def weights(self) -> np.ndarray:
        """Current weight vector, shape (n_params,)."""
        return np.zeros(0) if self._theta is None else np.asarray(self._theta).ravel().copy()

    def reset(self) -> None:
        """Forget the warm start (next solve is a cold start)."""
        self._xbar = None
        self._ubar = None

    # ----------------------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, t_s: float) -> MpcResult:
        """One RTI step from state ``x0`` (6,) at time ``t_s`` (s); returns the command to apply."""
        t_start = time.perf_counter()
        n, dt = self._n, self._dt
        x0 = np.asarray(x0, dtype=float).reshape(NX)
        tau = t_s + dt * np.arange(n + 1)
        xref = np.asarray(self._reference(t_s, dt, n + 1), dtype=float)  # (N+1, 6)
        p = (self._default_p if self._stage_params is None
             else np.asarray(self._stage_params(tau[:n]), dtype=float).T)
        psi = None if self._residual is None else np.asarray(self._embedding(tau[:n])).T
        cold = self._xbar is None
        if cold:
            self._ubar = np.tile(self._u_safe, (n, 1))
            self._xbar = self._rollout(x0, self._ubar, p, psi)
        iterations = self.config.init_iterations if cold else 1
        status, qp_status = STATUS_OK, ''
        for _ in range(iterations):
            status, qp_status = self._gauss_newton_step(x0, xref, p, psi)
            if status != STATUS_OK:
                break
        if status != STATUS_OK:
            self.reset()
            u = self.safe_command
            x_pred = np.full((n + 1, NX), np.nan)
            u_plan = np.tile(u, (n, 1))
        else:
            u = np.clip(self._ubar[0].copy(), self._u_min, self._u_max)
            x_pred = self._xbar.copy()
            u_plan = self._ubar.copy()
            self._shift()
        return MpcResult(u=u, status=status, qp_status=qp_status,
                         solve_ms=(time.perf_counter() - t_start) * 1e3,
                         x_pred=x_pred, u_plan=u_plan)

    # ----------------------------------------------------------------------------------------
    def _linearise(self, xbar: np.ndarray, ubar: np.ndarray, p: np.ndarray,
                   psi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Discrete model and its Jacobians along (xbar[:N], ubar): F (N,6), A (N,6,6), B (N,6,2)."""
        n = self._n
        xs = xbar[:n].T
        us = ubar.T
        if self._residual is None:
            r, jac = self._zero_r, None
        else:
            r_dm, j_dm = self._residual(xs, us, psi, self._theta)
            r, jac = r_dm.full(), _blocks(j_dm, NX + NU, n)  # (N, 3, 8)
        f_dm, fx_dm, fu_dm, fr_dm = self._lin(xs, us, p, r)
        f = f_dm.full().T
        a = _blocks(fx_dm, NX, n)
        b = _blocks(fu_dm, NU, n)
        if jac is not None:
            chain = _blocks(fr_dm, 3, n) @ jac  # (N, 6, 8)
            a = a + chain[:, :, :NX]
            b = b + chain[:, :, NX:]
        return f, a, b

    def _rollout(self, x0: np.ndarray, ubar: np.ndarray, p: np.ndarray,
                 psi: np.ndarray | None) -> np.ndarray:
        """Forward simulation of the model from x0 under ubar, shape (N+1, 6) (cold start)."""
        xbar = np.tile(x0, (self._n + 1, 1))
        # The model is causal: N sweeps of the mapped step make every stage exact.
        for k in range(self._n):
            f, _, _ = self._linearise(xbar, ubar, p, psi)
            xbar[k + 1] = f[k]
        return xbar

    def _gauss_newton_step(self, x0: np.ndarray, xref: np.ndarray, p: np.ndarray,
                           psi: np.ndarray | None) -> tuple[int, str]:
        n = self._n
        xbar, ubar = self._xbar, self._ubar
        f, a, b = self._linearise(xbar, ubar, p, psi)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return STATUS_NONFINITE, 'nonfinite_linearisation'
        defect = f - xbar[1:]  # (N, 6)
        # Condensing: dX = G du + phi, dX stacked dx_0..dx_N.
        nv = NU * n
        g_mat = np.zeros((n + 1, NX, nv))
        phi = np.zeros((n + 1, NX))
        phi[0] = x0 - xbar[0]
        for k in range(n):
            g_mat[k + 1, :, :NU * k] = a[k] @ g_mat[k, :, :NU * k]
            g_mat[k + 1, :, NU * k:NU * (k + 1)] = b[k]
            phi[k + 1] = a[k] @ phi[k] + defect[k]
        gq = g_mat * self._q[None, :, None]  # Q G per stage
        h = 2.0 * np.einsum('kiv,kiw->vw', gq, g_mat)
        h[np.diag_indices(nv)] += 2.0 * np.tile(self._r, n)
        resid = xbar + phi - xref  # (N+1, 6)
        grad = 2.0 * np.einsum('kiv,ki->v', gq, resid) + 2.0 * (np.tile(self._r, n) * ubar.ravel())
        lbx = np.tile(self._u_min, n) - ubar.ravel()
        ubx = np.tile(self._u_max, n) - ubar.ravel()
        try:
            sol = self._qp(h=h, g=grad, lbx=lbx, ubx=ubx)
            stats = self._qp.stats()
        except RuntimeError as exc:  # plugin error
            return STATUS_QP_FAILED, f'exception: {exc}'
        qp_status = str(stats.get('return_status', ''))
        if not stats.get('success', False):
            return STATUS_QP_FAILED, qp_status
        du = sol['x'].full().ravel()
        if not np.all(np.isfinite(du)):
            return STATUS_NONFINITE, qp_status
        dx = phi + g_mat @ du
        self._xbar = xbar + dx
        self._ubar = np.clip(ubar + du.reshape(n, NU), self._u_min, self._u_max)
        return STATUS_OK, qp_status

    def _shift(self) -> None:
        """Shift the trajectory by one control period for the next warm start.

        Stage k of the next problem starts at ``k dt + control_period`` of this one: states and
        inputs are interpolated linearly between stages, the last stage is held.
        """
        s = self.config.control_period_s / self._dt
        grid_x = np.arange(self._n + 1, dtype=float)
        grid_u = np.arange(self._n, dtype=float)
        self._xbar = _interp_rows(self._xbar, np.minimum(grid_x + s, self._n))
        self._ubar = _interp_rows(self._ubar, np.minimum(grid_u + s, self._n - 1))


def _blocks(mat: ca.DM, cols: int, n: int) -> np.ndarray:
    """Split a mapped output [M_0 | M_1 | ... | M_{n-1}] (rows x cols*n) into shape (n, rows, cols)."""
    full = mat.full()
    return full.reshape(full.shape[0], cols, n, order='F').transpose(2, 0, 1)


def _interp_rows(values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (m, k) linearly interpolated at fractional row indices ``at``."""
    lo = np.floor(at).astype(int)
    hi = np.minimum(lo + 1, values.shape[0] - 1)
    w = (at - lo)[:, None]
    return (1.0 - w) * values[lo] + w * values[hi]


def _qp_options(plugin: str) -> dict:
    if plugin == 'qpoases':
        return {'printLevel': 'none', 'error_on_fail': False}
    if plugin == 'osqp':
        return {'osqp': {'verbose': False}, 'error_on_fail': False}
    return {'error_on_fail': False}
