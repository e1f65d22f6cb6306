"""The restructured RTI MPC (one CasADi function for linearisation + condensing, compiled and cached)
against the numpy-condensing implementation it replaced (no ROS).

* Golden closed loops (nominal, oracle, t2s residual with weight updates) recorded with the numpy
  implementation (commit 83d9549) at tight tolerance.
* The condensed QP data equal a brute-force construction from the per-stage Jacobians.
* Compiled and uncompiled functions give bit-identical closed loops (the reference loop and the
  nodes must agree exactly whichever path they take).
* A weight update copies numbers only; the compiled library is cached; a bad state gives the safe
  command and the next solve recovers.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from t2s_common.core.methods import load_method
from t2s_common.core.model import NU, NX, PlantParams
from t2s_common.core.reference import Reference
from t2s_common.core.residual import (
    casadi_residual_jac_map,
    flatten_params,
    make_torch_module,
    time_embedding_batch,
)
from t2s_controller.mpc import (
    STATUS_NONFINITE,
    STATUS_OK,
    Mpc,
    MpcConfig,
    qp_data_function,
    stage_linearisation,
)

PLANT = PlantParams()
SPEC = load_method('t2s').network
A_W_AMP, A_W_RATE, MASS_FACTOR = 0.8, 1.3, 1.15

# Closed loop of _closed_loop(case) with the numpy-condensing MPC (commit 83d9549): commands at
# GOLDEN_STEPS and the plant state after 40 steps.
GOLDEN_STEPS = (0, 1, 2, 5, 9, 10, 11, 15, 16, 25, 39)
GOLDEN = {
    'nominal': {
        'u': ((0.16854609975002774, 0.14784912769560704),
              (0.2154809050250621, 0.20575789419554785),
              (0.23282282691956563, 0.23042588391490162),
              (0.26812305984430324, 0.27346130947051356),
              (0.17193863943311596, 0.17556752692104444),
              (0.1482144327276549, 0.15111258427130578),
              (0.12918517171394664, 0.1314539860185431),
              (0.09784065341187212, 0.09861405904301529),
              (0.09801308489194907, 0.09858225821654074),
              (0.1341753497077436, 0.13374658035579765),
              (0.15260220350723053, 0.15204325776505564)),
        'x_end': (0.21688813825301792, -0.0018067349223157307, 1.1096058051356354,
                  0.11360837915230958, 0.007762293360134409, -0.054413166062922506),
    },
    'oracle': {
        'u': ((0.20705807795191114, 0.18556872669440203),
              (0.23087027131717633, 0.22033413948482825),
              (0.2364545780905966, 0.23314010868801943),
              (0.262026864187921, 0.26706776476072225),
              (0.1707656742176924, 0.174766725040453),
              (0.1468721000688514, 0.15017886936913188),
              (0.12761782922299814, 0.1303021181228193),
              (0.09616763921561254, 0.09730267867438282),
              (0.09643395823021049, 0.0973509315533366),
              (0.13439866100877568, 0.1341558451385455),
              (0.15411744760519452, 0.1534963480224399)),
        'x_end': (0.16492086863290303, -0.13725633486464264, 1.1197383811468455,
                  0.1375630036516273, 0.005073465836320888, 0.03539380892794729),
    },
    't2s': {
        'u': ((0.17187321748788795, 0.15140413361168661),
              (0.21692875786176993, 0.20735200299616924),
              (0.23439662748029988, 0.23204206907332275),
              (0.26417597519933556, 0.2689359446438137),
              (0.17313246969760576, 0.17679742420778538),
              (0.15029847605302363, 0.15327912140966962),
              (0.13152428763049565, 0.13389326034255192),
              (0.09658040901050302, 0.09812474973376455),
              (0.09885187814789871, 0.09984125607676997),
              (0.1365515694845296, 0.13513052673381343),
              (0.15265037081288904, 0.15213794006955839)),
        'x_end': (0.21801918253457014, -0.004177354846617012, 1.1096194381281705,
                  0.11285634810014684, 0.004653032031395829, -0.03006641952097267),
    },
}


def _plant_step(x: np.ndarray, u: np.ndarray, t_s: float, dt_s: float, substeps: int = 5) -> np.ndarray:
    """True plant of the golden loop: heavier body and a sinusoidal a_w, RK4 substeps."""
    mass = PLANT.mass_kg * MASS_FACTOR

    def f(x: np.ndarray, t: float) -> np.ndarray:
        thrust = u[0] + u[1]
        return np.array([x[1], np.sin(x[4]) * thrust / mass + A_W_AMP * np.sin(A_W_RATE * t), x[3],
                         np.cos(x[4]) * thrust / mass - PLANT.gravity_mps2, x[5],
                         (u[1] - u[0]) * PLANT.moment_arm_m / PLANT.iyy_kgm2])
    h = dt_s / substeps
    for _ in range(substeps):
        k1 = f(x, t_s)
        k2 = f(x + h / 2 * k1, t_s + h / 2)
        k3 = f(x + h / 2 * k2, t_s + h / 2)
        k4 = f(x + h * k3, t_s + h)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t_s += h
    return x


def _initial_theta() -> np.ndarray:
    net = make_torch_module(SPEC, generator=torch.Generator().manual_seed(3))
    return flatten_params(net, SPEC).astype(np.float64) * 0.3


def _make_mpc(case: str, **cfg) -> Mpc:
    config = MpcConfig(**cfg)
    ref = Reference('figure8', 20.0)
    if case == 'nominal':
        return Mpc(config, PLANT, ref.horizon)
    if case == 'oracle':
        return Mpc(config, PLANT, ref.horizon, stage_params=lambda tau: np.column_stack(
            [A_W_AMP * np.sin(A_W_RATE * tau), np.full(tau.size, PLANT.mass_kg * MASS_FACTOR)]))
    mpc = Mpc(config, PLANT, ref.horizon,
              residual=casadi_residual_jac_map(SPEC, config.horizon_steps),
              embedding=lambda t: time_embedding_batch(t, SPEC.embed_dim), n_params=SPEC.n_params,
              network=SPEC)
    mpc.set_weights(_initial_theta().astype(np.float32))
    return mpc


def _closed_loop(case: str, steps: int = 40, **cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Commands (steps, 2), predicted terminal states (steps, 6) and the final plant state."""
    mpc = _make_mpc(case, **cfg)
    rng = np.random.default_rng(7)
    theta = _initial_theta()
    fast = SPEC.set_slices()['fast']
    x = np.array([0.3, 0.0, 0.8, 0.0, 0.05, 0.0])
    us, x_ends = [], []
    for k in range(steps):
        t_s = 0.02 * k
        if case == 't2s' and k % 10 == 5:  # a fast-set update every 10 steps
            noise = 0.05 * rng.standard_normal(fast.stop - fast.start)
            mpc.set_weights((theta[fast] + noise).astype(np.float32), start=fast.start)
        res = mpc.solve(x, t_s)
        assert res.status == STATUS_OK, res
        us.append(res.u)
        x_ends.append(res.x_pred[-1])
        x = _plant_step(x, res.u, t_s, 0.02)
    return np.array(us), np.array(x_ends), x


@pytest.mark.parametrize('case', ['nominal', 'oracle', 't2s'])
def test_closed_loop_matches_the_numpy_condensing_implementation(case):
    us, _, x_end = _closed_loop(case)
    np.testing.assert_allclose(us[list(GOLDEN_STEPS)], GOLDEN[case]['u'], rtol=0, atol=1e-10)
    np.testing.assert_allclose(x_end, GOLDEN[case]['x_end'], rtol=0, atol=1e-10)


def test_compiled_and_uncompiled_are_bit_identical():
    mpc = _make_mpc('t2s')
    if not mpc.build_info.compiled:
        pytest.skip(f'no C compiler: {mpc.build_info.error}')
    compiled = _closed_loop('t2s', steps=25)
    plain = _closed_loop('t2s', steps=25, compile=False)
    for a, b in zip(compiled, plain):
        assert np.array_equal(a, b)


def _brute_force_qp(x0, xbar, ubar, p, xref, psi, theta, config):
    """The condensed QP built the straightforward way: stage Jacobians, dense G, H = 2 G'QG + 2R."""
    n = config.horizon_steps
    lin = stage_linearisation(PLANT, config.dt_s)
    res = casadi_residual_jac_map(SPEC, n)
    r, jac = (np.array(v) for v in res(xbar[:n].T, ubar.T, psi.T, theta))
    nv = NU * n
    g_mat = np.zeros((n + 1, NX, nv))
    phi = np.zeros((n + 1, NX))
    phi[0] = x0 - xbar[0]
    for k in range(n):
        f, fx, fu, fr = (np.array(v) for v in lin(xbar[k], ubar[k], p[k], r[:, k]))
        j_k = jac[:, (NX + NU) * k:(NX + NU) * (k + 1)]
        a, b = fx + fr @ j_k[:, :NX], fu + fr @ j_k[:, NX:]
        g_mat[k + 1] = a @ g_mat[k]
        g_mat[k + 1, :, NU * k:NU * (k + 1)] = b
        phi[k + 1] = a @ phi[k] + f.ravel() - xbar[k + 1]
    q, rr = np.diag(config.q_diag), np.tile(config.r_diag, n)
    h = 2.0 * sum(g.T @ q @ g for g in g_mat) + np.diag(2.0 * rr)
    grad = 2.0 * sum(g.T @ q @ e for g, e in zip(g_mat, xbar + phi - xref)) + 2.0 * rr * ubar.ravel()
    return h, grad, g_mat.reshape((n + 1) * NX, nv), phi


def test_condensing_equals_brute_force():
    config = MpcConfig()
    n = config.horizon_steps
    rng = np.random.default_rng(1)
    x0 = rng.uniform(-0.3, 0.3, NX) + [0, 0, 1, 0, 0, 0]
    xbar = x0 + rng.uniform(-0.1, 0.1, (n + 1, NX))
    ubar = rng.uniform(PLANT.thrust_min_n, PLANT.thrust_max_n, (n, NU))
    p = np.column_stack([rng.uniform(-1, 1, n), np.full(n, PLANT.mass_kg)])
    xref = np.tile([0.1, 0, 1.0, 0, 0, 0], (n + 1, 1))
    tau = 3.0 + config.dt_s * np.arange(n)
    psi = time_embedding_batch(tau, SPEC.embed_dim)
    theta = _initial_theta()
    fn = qp_data_function(config, PLANT, casadi_residual_jac_map(SPEC, n))
    out = fn(x0=x0, xbar=xbar.T, ubar=ubar.T, p=p.T, xref=xref.T, psi=psi.T, theta=theta)
    h, g, g_mat, phi = _brute_force_qp(x0, xbar, ubar, p, xref, psi, theta, config)
    np.testing.assert_allclose(np.array(out['h']), h, rtol=1e-10, atol=1e-10 * np.abs(h).max())
    assert np.array_equal(np.array(out['h']), np.array(out['h']).T)  # exactly symmetric
    np.testing.assert_allclose(np.array(out['g']).ravel(), g, rtol=1e-10, atol=1e-10 * np.abs(g).max())
    np.testing.assert_allclose(np.array(out['gmat']), g_mat, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array(out['phi']).T, phi, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.array(out['lbx']).ravel(), np.tile(PLANT.u_min, n) - ubar.ravel())
    np.testing.assert_allclose(np.array(out['ubx']).ravel(), np.tile(PLANT.u_max, n) - ubar.ravel())


def test_weight_update_copies_numbers_and_library_is_cached():
    first = _make_mpc('t2s')
    second = _make_mpc('t2s')
    if not second.build_info.compiled:
        pytest.skip(f'no C compiler: {second.build_info.error}')
    assert second.build_info.cache_hit and second.build_info.compile_s == 0.0
    assert second.build_info.library == first.build_info.library
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    u_before = second.solve(x, 0.0).u
    fast = SPEC.set_slices()['fast']
    library = second._f_qp_data.fn
    second.set_weights(np.full(fast.stop - fast.start, 0.01), start=fast.start)
    assert second._f_qp_data.fn is library  # nothing rebuilt
    second.reset()
    assert not np.array_equal(second.solve(x, 0.0).u, u_before)
    assert np.array_equal(second.weights()[fast], np.full(fast.stop - fast.start, 0.01))


def test_nonfinite_state_gives_safe_command_then_recovers():
    mpc = _make_mpc('t2s')
    x = np.array([0.1, 0.0, 0.9, 0.0, 0.02, 0.0])
    assert mpc.solve(x, 0.0).status == STATUS_OK
    bad = mpc.solve(np.full(NX, np.nan), 0.02)
    assert bad.status == STATUS_NONFINITE
    assert np.array_equal(bad.u, mpc.safe_command)
    assert mpc.solve(x, 0.04).status == STATUS_OK
