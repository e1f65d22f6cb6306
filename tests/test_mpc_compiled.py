"""The MPC's compiled step functions (CasADi code generation, cached library) against the uncompiled
CasADi graphs, the condensing against a brute-force construction, and the MPC on plants of other
dimensions than the planar quadrotor's (no ROS).
"""
from __future__ import annotations

import os

import casadi as ca
import numpy as np
import pytest
import torch

from t2s_common.core.network import NetworkSpec, time_embedding_batch
from t2s_common.core.network_casadi import casadi_residual_jac_map
from t2s_common.core.network_torch import flatten_params, make_torch_module
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_model import NU, NX, VEL_IDX, PlantParams, rk4_step
from t2s_common.plants.planar_reference import Reference
from t2s_controller.compiled import compile_cached
from t2s_controller.mpc import STATUS_OK, Mpc, MpcConfig, MpcModel, mpc_model
from t2s_controller.mpc_functions import (
    qp_data_function,
    rollout_function,
    stage_linearisation,
    update_function,
)

PLANT = PlantParams()
MODEL = mpc_model(PlanarPlant(params=PLANT))
PLANAR_SIZES = {'n_out': len(VEL_IDX), 'nx': NX, 'nu': NU}
T2S = NetworkSpec(hidden=(64, 64), use_time=True, **PLANAR_SIZES)
RTOL = 1e-12


def _theta(spec: NetworkSpec, seed: int = 3, scale: float = 0.3) -> np.ndarray:
    net = make_torch_module(spec, generator=torch.Generator().manual_seed(seed))
    return flatten_params(net, spec).astype(np.float64) * scale


def _qp_inputs(config: MpcConfig, spec: NetworkSpec | None, rng: np.random.Generator) -> dict:
    """Random inputs of the planar QP-data function (CasADi shapes) around the hover point."""
    n = config.horizon_steps
    x0 = rng.uniform(-0.3, 0.3, MODEL.nx) + [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    p = np.tile(MODEL.stage_params, (n, 1)).T.copy()
    p[0] += rng.uniform(-1.0, 1.0, n)  # a_w
    args = {'x0': x0, 'xbar': (x0 + rng.uniform(-0.1, 0.1, (n + 1, MODEL.nx))).T,
            'ubar': rng.uniform(MODEL.u_min, MODEL.u_max, (n, MODEL.nu)).T, 'p': p,
            'xref': rng.uniform(-1, 1, (MODEL.nx, n + 1))}
    if spec is not None:
        args['psi'] = time_embedding_batch(3.0 + config.dt_s * np.arange(n), spec.embed_dim).T
        args['theta'] = _theta(spec)
    return args


def _assert_close(compiled: ca.Function, graph: ca.Function, args: dict) -> None:
    """Every output of ``compiled`` equals ``graph``'s within RTOL (relative to the output's size)."""
    got, want = compiled(**args), graph(**args)
    assert set(got) == set(want)
    for name in want:
        g, w = np.array(got[name]), np.array(want[name])
        scale = max(np.abs(w).max(), 1e-300)
        np.testing.assert_allclose(g, w, rtol=RTOL, atol=RTOL * scale, err_msg=name)


# ------------------------------------------------------------------------------ compiled vs graph
@pytest.mark.parametrize('spec, horizon', [
    (None, 20),
    (T2S, 20),
    (NetworkSpec(hidden=(16,), use_time=False, **PLANAR_SIZES), 7),
    (NetworkSpec(hidden=(32, 8, 16), use_time=True, embed_dim=4, **PLANAR_SIZES), 5),
])
def test_compiled_functions_equal_the_graphs(spec, horizon):
    config = MpcConfig(horizon_steps=horizon, horizon_s=0.05 * horizon)
    residual = None if spec is None else casadi_residual_jac_map(spec, horizon)
    graphs = [qp_data_function(config, MODEL, residual), rollout_function(config, MODEL, residual),
              update_function(config, MODEL)]
    # The default cache: the horizon-20 libraries are the ones the MPC itself builds.
    compiled, _, _, _ = compile_cached(graphs, config.compiler, config.compile_flags)
    assert [fn.name() for fn in compiled] == [fn.name() for fn in graphs]
    rng = np.random.default_rng(horizon)
    for _ in range(3):
        args = _qp_inputs(config, spec, rng)
        _assert_close(compiled[0], graphs[0], args)
        _assert_close(compiled[1], graphs[1],
                      {k: args[k] for k in ('x0', 'ubar', 'p', 'psi', 'theta') if k in args})
        n, nx, nu = horizon, MODEL.nx, MODEL.nu
        _assert_close(compiled[2], graphs[2],
                      {'xbar': args['xbar'], 'ubar': args['ubar'],
                       'phi': rng.normal(0, 0.1, (nx, n + 1)), 'gdu': rng.normal(0, 0.1, (nx, n + 1)),
                       'du': rng.normal(0, 0.05, nu * n)})


def _closed_loop(mpc: Mpc, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands and predicted trajectories of ``steps`` steps against the model's own RK4."""
    x = np.array([0.3, 0.0, 0.8, 0.0, 0.05, 0.0])
    rng = np.random.default_rng(7)
    fast = T2S.set_slices()['fast']
    us, xs = [], []
    for k in range(steps):
        if mpc.n_params and k % 10 == 5:  # a fast-set update every 10 steps
            mpc.set_weights(0.05 * rng.standard_normal(fast.stop - fast.start), start=fast.start)
        res = mpc.solve(x, 0.02 * k)
        assert res.status == STATUS_OK, res
        us.append(res.u)
        xs.append(res.x_pred)
        x = rk4_step(x, res.u, 0.02, PLANT, a_w=0.3)
    return np.array(us), np.array(xs)


def _t2s_mpc(**cfg) -> Mpc:
    config = MpcConfig(**cfg)
    mpc = Mpc(config, MODEL, Reference('figure8', 20.0).horizon,
              residual=casadi_residual_jac_map(T2S, config.horizon_steps),
              embedding=lambda t: time_embedding_batch(t, T2S.embed_dim), n_params=T2S.n_params)
    mpc.set_weights(_theta(T2S))
    return mpc


def test_compiled_and_uncompiled_closed_loops_agree():
    compiled = _t2s_mpc()
    if not compiled.build_info.compiled:
        pytest.skip(f'no C compiler: {compiled.build_info.error}')
    plain = _t2s_mpc(compile=False)
    assert not plain.build_info.compiled
    (u_c, x_c), (u_p, x_p) = _closed_loop(compiled, 25), _closed_loop(plain, 25)
    np.testing.assert_allclose(u_c, u_p, rtol=0, atol=1e-10)
    np.testing.assert_allclose(x_c, x_p, rtol=0, atol=1e-10)


def test_library_is_cached_per_problem(tmp_path, monkeypatch):
    monkeypatch.setenv('T2S_CACHE_DIR', str(tmp_path))
    config = MpcConfig(horizon_steps=4, horizon_s=0.2)
    first = Mpc(config, MODEL, Reference('stabilization', 20.0).horizon)
    if not first.build_info.compiled:
        pytest.skip(f'no C compiler: {first.build_info.error}')
    second = Mpc(config, MODEL, Reference('stabilization', 20.0).horizon)
    assert not first.build_info.cache_hit and first.build_info.compile_s > 0.0
    assert second.build_info.cache_hit and second.build_info.compile_s == 0.0
    assert second.build_info.library == first.build_info.library
    assert [p.name for p in tmp_path.iterdir()] == [os.path.basename(first.build_info.library)]
    # Another plant is another library (its constants are in the generated code).
    other = Mpc(config, mpc_model(PlanarPlant(params=PlantParams(iyy_kgm2=2e-5))),
                Reference('stabilization', 20.0).horizon)
    assert other.build_info.library != first.build_info.library
    assert not other.build_info.cache_hit


def test_a_weight_update_copies_numbers_into_the_compiled_step():
    mpc = _t2s_mpc()
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    u_before = mpc.solve(x, 0.0).u
    fast = T2S.set_slices()['fast']
    library = mpc._f_qp_data.fn
    mpc.set_weights(np.full(fast.stop - fast.start, 0.01), start=fast.start)
    assert mpc._f_qp_data.fn is library  # nothing rebuilt
    mpc.reset()
    assert not np.array_equal(mpc.solve(x, 0.0).u, u_before)


def test_a_corrupt_cached_library_is_rebuilt(tmp_path, monkeypatch):
    config = MpcConfig(horizon_steps=4, horizon_s=0.2)
    monkeypatch.setenv('T2S_CACHE_DIR', str(tmp_path / 'a'))
    first = Mpc(config, MODEL, Reference('stabilization', 20.0).horizon)
    if not first.build_info.compiled:
        pytest.skip(f'no C compiler: {first.build_info.error}')
    # The same library name in another cache, holding garbage (a loaded library cannot be
    # replaced in this process: the loader would hand out the loaded one).
    (tmp_path / 'b').mkdir()
    (tmp_path / 'b' / os.path.basename(first.build_info.library)).write_bytes(b'garbage')
    monkeypatch.setenv('T2S_CACHE_DIR', str(tmp_path / 'b'))
    again = Mpc(config, MODEL, Reference('stabilization', 20.0).horizon)
    assert again.build_info.compiled and not again.build_info.cache_hit
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    np.testing.assert_array_equal(again.solve(x, 0.0).u, first.solve(x, 0.0).u)


def test_a_failing_compiler_falls_back_to_the_graphs(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv('T2S_CACHE_DIR', str(tmp_path))
    config = MpcConfig(horizon_steps=4, horizon_s=0.2, compiler='false')
    with caplog.at_level('WARNING'):
        mpc = Mpc(config, MODEL, Reference('stabilization', 20.0).horizon)
    assert not mpc.build_info.compiled and 'false' in mpc.build_info.error
    assert 'compiling the step functions failed' in caplog.text
    plain = Mpc(MpcConfig(horizon_steps=4, horizon_s=0.2, compile=False), MODEL,
                Reference('stabilization', 20.0).horizon)
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    np.testing.assert_array_equal(mpc.solve(x, 0.0).u, plain.solve(x, 0.0).u)


# ------------------------------------------------------------------------------ condensing
def _brute_force_qp(args: dict, config: MpcConfig, model: MpcModel, residual: ca.Function):
    """The condensed QP built the straightforward way: stage Jacobians, dense G, H = 2 G'QG + 2R."""
    n, nx, nu = config.horizon_steps, model.nx, model.nu
    x0, xbar, ubar, p, xref = (np.array(args[k]) for k in ('x0', 'xbar', 'ubar', 'p', 'xref'))
    xbar, ubar, p, xref = xbar.T, ubar.T, p.T, xref.T
    lin = stage_linearisation(model, config.dt_s)
    r, jac = (np.array(v) for v in residual(xbar[:n].T, ubar.T, args['psi'], args['theta']))
    nv = nu * n
    g_mat = np.zeros((n + 1, nx, nv))
    phi = np.zeros((n + 1, nx))
    phi[0] = x0 - xbar[0]
    for k in range(n):
        f, fx, fu, fr = (np.array(v) for v in lin(xbar[k], ubar[k], p[k], r[:, k]))
        j_k = jac[:, (nx + nu) * k:(nx + nu) * (k + 1)]
        a, b = fx + fr @ j_k[:, :nx], fu + fr @ j_k[:, nx:]
        g_mat[k + 1] = a @ g_mat[k]
        g_mat[k + 1, :, nu * k:nu * (k + 1)] = b
        phi[k + 1] = a @ phi[k] + f.ravel() - xbar[k + 1]
    q, rr = np.diag(config.q_diag), np.tile(config.r_diag, n)
    h = 2.0 * sum(g.T @ q @ g for g in g_mat) + np.diag(2.0 * rr)
    grad = 2.0 * sum(g.T @ q @ e for g, e in zip(g_mat, xbar + phi - xref)) + 2.0 * rr * ubar.ravel()
    return h, grad, g_mat.reshape((n + 1) * nx, nv), phi


def test_condensing_equals_brute_force():
    config = MpcConfig()
    n = config.horizon_steps
    residual = casadi_residual_jac_map(T2S, n)
    args = _qp_inputs(config, T2S, np.random.default_rng(1))
    out = qp_data_function(config, MODEL, residual)(**args)
    h, g, g_mat, phi = _brute_force_qp(args, config, MODEL, residual)
    np.testing.assert_allclose(np.array(out['h']), h, rtol=1e-10, atol=1e-10 * np.abs(h).max())
    assert np.array_equal(np.array(out['h']), np.array(out['h']).T)  # exactly symmetric
    np.testing.assert_allclose(np.array(out['g']).ravel(), g, rtol=1e-10, atol=1e-10 * np.abs(g).max())
    np.testing.assert_allclose(np.array(out['gmat']), g_mat, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array(out['phi']).T, phi, rtol=1e-10, atol=1e-12)
    ubar = args['ubar'].T.ravel()
    np.testing.assert_allclose(np.array(out['lbx']).ravel(), np.tile(PLANT.u_min, n) - ubar)
    np.testing.assert_allclose(np.array(out['ubx']).ravel(), np.tile(PLANT.u_max, n) - ubar)


# ------------------------------------------------------------------------------ other plants
def _chain_model(nx: int, nu: int, nr: int, n_p: int = 1) -> MpcModel:
    """A lightly damped chain of integrators (nx states, nu inputs driving the last ones), a
    per-stage drift p[0] on the first state's derivative and the residual on the last nr states."""
    x, u = ca.SX.sym('x', nx), ca.SX.sym('u', nu)
    p, r = ca.SX.sym('p', n_p), ca.SX.sym('r', nr)
    xdot = [x[i + 1] - 0.1 * x[i] for i in range(nx - 1)] + [-0.1 * x[nx - 1]]
    for j in range(nu):
        xdot[nx - 1 - j] = xdot[nx - 1 - j] + u[j]
    xdot[0] = xdot[0] + p[0]
    for j in range(nr):
        xdot[nx - 1 - j] = xdot[nx - 1 - j] + ca.sin(x[j]) * r[j]
    return MpcModel(dynamics=ca.Function('chain', [x, u, p, r], [ca.vertcat(*xdot)]),
                    u_min=-np.ones(nu), u_max=np.ones(nu), u_safe=np.zeros(nu),
                    stage_params=np.zeros(n_p))


def _affine_residual(nx: int, nu: int, nr: int, n: int) -> ca.Function:
    """``r_k = W [x_k; u_k] + b`` (theta = [W row-major, b]) with its Jacobian, in the MPC's layout."""
    xs, us = ca.MX.sym('X', nx, n), ca.MX.sym('U', nu, n)
    psi, theta = ca.MX.sym('PSI', 1, n), ca.MX.sym('theta', nr * (nx + nu) + nr)
    w = ca.reshape(theta[:nr * (nx + nu)], nx + nu, nr).T
    b = theta[nr * (nx + nu):]
    r = ca.mtimes(w, ca.vertcat(xs, us)) + ca.repmat(b, 1, n)
    return ca.Function('affine', [xs, us, psi, theta], [r, ca.repmat(w, 1, n)])


@pytest.mark.parametrize('nx, nu, nr, compile_', [(3, 1, 2, True), (13, 4, 6, False)])
def test_the_mpc_is_generic_in_the_plant_dimensions(nx, nu, nr, compile_, tmp_path, monkeypatch):
    """A plant with another state, input and residual size (13, 4, 6: the size of a quaternion
    quadrotor) through the same MPC: the plan respects the bounds, the prediction is the model's
    rollout of the plan with the residual, and the compiled functions equal the graphs."""
    monkeypatch.setenv('T2S_CACHE_DIR', str(tmp_path))
    n = 8
    model = _chain_model(nx, nu, nr)
    residual = _affine_residual(nx, nu, nr, n)
    rng = np.random.default_rng(nx)
    theta = rng.normal(0.0, 0.2, residual.size1_in(3))
    config = MpcConfig(horizon_steps=n, horizon_s=0.8, q_diag=(1.0,) * nx, r_diag=(0.1,) * nu,
                       init_iterations=30, compile=compile_)
    mpc = Mpc(config, model, lambda t0, dt, k: np.zeros((k, nx)), residual=residual,
              embedding=lambda t: np.zeros((t.size, 1)), n_params=theta.size,
              stage_params=lambda tau: np.full((tau.size, 1), 0.2))
    assert mpc.build_info.compiled == compile_
    mpc.set_weights(theta)
    x0 = rng.uniform(-1.0, 1.0, nx)
    res = mpc.solve(x0, 0.0)
    assert res.status == STATUS_OK
    assert res.u.shape == (nu,) and res.u_plan.shape == (n, nu) and res.x_pred.shape == (n + 1, nx)
    assert np.all(res.u_plan >= -1.0) and np.all(res.u_plan <= 1.0)
    assert np.any(np.abs(res.u_plan) > 1e-3)
    f = model.dynamics
    w = theta[:nr * (nx + nu)].reshape(nr, nx + nu)
    b = theta[nr * (nx + nu):]
    h = config.dt_s
    x = x0.copy()
    for k, u in enumerate(res.u_plan):
        r = w @ np.concatenate([x, u]) + b

        def xdot(z, u=u, r=r):
            return np.array(f(z, u, 0.2, r)).ravel()
        k1 = xdot(x)
        k2 = xdot(x + 0.5 * h * k1)
        k3 = xdot(x + 0.5 * h * k2)
        k4 = xdot(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(res.x_pred[k + 1], x, rtol=0, atol=1e-8)
    if compile_:
        graph = qp_data_function(config, model, residual)
        args = {'x0': x0, 'xbar': res.x_pred.T, 'ubar': res.u_plan.T, 'p': np.full((1, n), 0.2),
                'xref': np.zeros((nx, n + 1)), 'psi': np.zeros((1, n)), 'theta': theta}
        _assert_close(mpc._qp_data_fn, graph, args)


def test_weights_of_the_wrong_length_for_the_model_are_rejected():
    with pytest.raises(ValueError, match='q_diag needs 6'):
        Mpc(MpcConfig(q_diag=(1.0,) * 5), MODEL, Reference('stabilization', 20.0).horizon)
    with pytest.raises(ValueError, match='r_diag 2'):
        Mpc(MpcConfig(r_diag=(0.1,) * 3), MODEL, Reference('stabilization', 20.0).horizon)
    with pytest.raises(ValueError, match='residual'):
        Mpc(MpcConfig(horizon_steps=5, horizon_s=0.25), MODEL,
            Reference('stabilization', 20.0).horizon,
            residual=casadi_residual_jac_map(T2S, 4), embedding=lambda t: t, n_params=T2S.n_params)


def test_a_model_with_inconsistent_sizes_is_rejected():
    x, u, p, r = (ca.SX.sym(name, size) for name, size in (('x', 3), ('u', 1), ('p', 1), ('r', 2)))
    f = ca.Function('f', [x, u, p, r], [x + u + p[0] + r[0]])
    ok = {'u_min': [-1.0], 'u_max': [1.0], 'u_safe': [0.0], 'stage_params': [0.0]}
    assert MpcModel(dynamics=f, **ok).nx == 3
    for field, value in (('u_min', [-1.0, -1.0]), ('u_safe', [2.0]), ('stage_params', [0.0, 1.0]),
                         ('u_max', [np.nan])):
        with pytest.raises(ValueError):
            MpcModel(dynamics=f, **{**ok, field: value})
    with pytest.raises(ValueError, match='dynamics'):
        MpcModel(dynamics=ca.Function('g', [x, u, p, r], [ca.vertcat(x, u)]), **ok)
