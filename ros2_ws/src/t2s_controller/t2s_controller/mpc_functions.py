"""The CasADi functions of the RTI MPC (:class:`t2s_controller.mpc.Mpc`), built from its settings
and model: RK4 stage functions, one Gauss-Newton step's condensed QP, the cold-start rollout and
the update that applies the QP's step and shifts the warm start.

Linearisation and condensing are one CasADi graph (:func:`qp_data_function`: inputs x0, xbar,
ubar, p, xref [, psi, theta]; outputs the QP's H, g, bounds and the affine map ``dX = phi + G du``
that recovers the states). The Hessian is condensed by the backward recursion
``P_k = Q + A_k^T P_{k+1} A_k`` (``H_ij = G_{j+1,i}^T P_{j+1} B_j``), the gradient by the adjoint
``lambda_k = Q e_k + A_k^T lambda_{k+1}``. The residual network's dense products use CasADi's
'classic' BLAS plugin (:data:`t2s_common.core.network_casadi.BLAS`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from t2s_common.plants import rk4_interval

if TYPE_CHECKING:  # annotations only: mpc.py builds its functions from this module
    from t2s_controller.mpc import MpcConfig, MpcModel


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


def _interp_weights(at: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row indices (lo, hi) and weight w (k, 1) that interpolate ``rows`` rows at fractional ``at``."""
    lo = np.floor(at).astype(int)
    hi = np.minimum(lo + 1, rows - 1)
    return lo, hi, (at - lo)[:, None]

