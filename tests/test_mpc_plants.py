"""The MPC and the controller core built from a plant (t2s_common.plants), no ROS.

The 3D quadrotor's MPC against its own discretised model (one RK4 with the quaternion normalised),
compiled against uncompiled, at its hover equilibrium; the measurement-delay compensation against a
delay-free loop on the nominal model; the oracle fed the measured disturbance; the controller built
from node parameters for each plant.
"""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.plants import discretize, get_plant, rotations
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_model import PlantParams
from t2s_common.plants.quad3d import Quad3dPlant, hover_state
from t2s_common.plants.quad3d_model import QUAT, RATE, VEL
from t2s_controller.controller import Controller
from t2s_controller.factory import controller_from_params, mpc_config_for
from t2s_controller.mpc import STATUS_OK, Mpc, mpc_model
from t2s_controller.mpc_functions import stage_step
from t2s_controller.safety import residual_plant

QUAD = Quad3dPlant()
DT = 0.02


def _tilted_state() -> np.ndarray:
    x = hover_state((0.3, -0.2, 0.9))
    x[QUAT] = rotations.from_euler_zyx(0.1, -0.05, 0.2)
    x[VEL] = [0.2, -0.1, 0.05]
    x[RATE] = [0.3, -0.2, 0.1]
    return x


def _quad_mpc(**cfg) -> Mpc:
    config = mpc_config_for(QUAD, control_period_s=DT, **cfg)
    return Mpc(config, mpc_model(QUAD), QUAD.reference('circle').horizon)


# ---------------------------------------------------------------------------------- the model
def test_the_mpc_model_is_the_plants_dynamics_and_rk4():
    model = mpc_model(QUAD)
    assert (model.nx, model.nu, model.n_stage_params, model.n_residual) == (13, 4, 6, 6)
    np.testing.assert_array_equal(model.u_safe, QUAD.u_hover)
    np.testing.assert_array_equal(model.stage_params, np.zeros(6))
    step, plant_step = stage_step(model, 0.05), discretize(QUAD, 0.05)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, u = _tilted_state(), rng.uniform(QUAD.u_min, QUAD.u_max)
        p, r = rng.normal(0, 0.01, 6), rng.normal(0, 0.5, 6)
        got = np.asarray(step(x, u, p, r)).ravel()
        np.testing.assert_array_equal(got, np.asarray(plant_step(x, u, p, r)).ravel())
        assert np.linalg.norm(got[QUAT]) == pytest.approx(1.0, abs=1e-15)   # projected
    # planar: the MPC model of the planar plant is the plant's model (same dynamics, identity
    # projection)
    planar = mpc_model(PlanarPlant(params=PlantParams()))
    x, u = np.array([0.1, 0.2, 0.9, -0.1, 0.05, 0.3]), np.array([0.1, 0.15])
    np.testing.assert_array_equal(
        np.asarray(stage_step(planar, 0.05)(x, u, [0.2, 0.027], [0.1, 0.0, -1.0])),
        np.asarray(discretize(get_plant('planar'), 0.05)(x, u, [0.2, 0.027], [0.1, 0.0, -1.0])))


def test_quad3d_compiled_and_uncompiled_mpcs_agree():
    compiled, graph = _quad_mpc(), _quad_mpc(compile=False)
    if not compiled.build_info.compiled:
        pytest.skip(f'no C compiler: {compiled.build_info.error}')
    f = discretize(QUAD, DT)
    x = _tilted_state()
    for k in range(8):
        a, b = compiled.solve(x, DT * k), graph.solve(x, DT * k)
        assert a.status == b.status == STATUS_OK
        np.testing.assert_allclose(a.u, b.u, rtol=1e-12, atol=1e-12 * np.abs(b.u).max())
        np.testing.assert_allclose(a.x_pred, b.x_pred, rtol=1e-12, atol=1e-12)
        x = np.asarray(f(x, a.u, np.zeros(6), np.zeros(6))).ravel()


def test_quad3d_hover_equilibrium():
    """At the hover state with the hover reference, the MPC answers the hover input and predicts
    the vehicle at rest."""
    mpc = Mpc(mpc_config_for(QUAD, control_period_s=DT), mpc_model(QUAD),
              QUAD.reference('hover').horizon)
    x = hover_state((0.0, 0.0, 1.0))
    for k in range(3):
        res = mpc.solve(x, DT * k)
        assert res.status == STATUS_OK
        np.testing.assert_allclose(res.u, QUAD.u_hover, atol=1e-9)
        np.testing.assert_allclose(res.x_pred, np.tile(x, (res.x_pred.shape[0], 1)), atol=1e-9)


# ---------------------------------------------------------------------------- delay compensation
def _loop(ctrl: Controller, delay: int, steps: int, x0: np.ndarray) -> np.ndarray:
    """Commands of ``steps`` steps against the nominal model, the state received ``delay`` steps
    late (the first state while the delay line fills, as the sensor does)."""
    f = discretize(QUAD, DT)
    truth = [x0]
    us = []
    for k in range(steps):
        received = truth[max(k - delay, 0)]
        res, _ = ctrl.solve(received, DT * k)
        us.append(res.u)
        truth.append(np.asarray(f(truth[k], res.u, np.zeros(6), np.zeros(6))).ravel())
    return np.array(us)


def test_delay_compensation_recovers_the_delay_free_loop():
    """On the nominal model the prediction is exact: a controller told the delay answers what the
    delay-free controller answers; one not told it answers differently."""
    nominal = load_method('nominal')
    config = mpc_config_for(QUAD, control_period_s=DT)
    x0 = _tilted_state()
    free = _loop(Controller(config, QUAD, nominal, 'circle', 20.0), 0, 30, x0)
    for delay in (1, 2):
        comp = _loop(Controller(config, QUAD, nominal, 'circle', 20.0,
                                measurement_delay_steps=delay), delay, 30, x0)
        np.testing.assert_allclose(comp, free, rtol=1e-9, atol=1e-12)
    blind = _loop(Controller(config, QUAD, nominal, 'circle', 20.0), 1, 30, x0)
    assert np.abs(blind - free).max() > 1e-4


def test_delay_compensation_predicts_with_the_commands_answered():
    ctrl = Controller(mpc_config_for(QUAD, control_period_s=DT), QUAD, load_method('nominal'),
                      'hover', 20.0, measurement_delay_steps=1)
    x = _tilted_state()
    np.testing.assert_array_equal(ctrl.predict_received(x, 0), x)   # nothing answered yet
    res, _ = ctrl.solve(x, 0.0)
    np.testing.assert_array_equal(ctrl.last_predicted_state, x)
    want = np.asarray(discretize(QUAD, DT)(x, res.u, np.zeros(6), np.zeros(6))).ravel()
    np.testing.assert_array_equal(ctrl.predict_received(x, 1), want)
    ctrl.reset()   # a time jump: the commands are forgotten
    np.testing.assert_array_equal(ctrl.predict_received(x, 1), x)
    with pytest.raises(ValueError, match='measurement_delay_steps'):
        Controller(mpc_config_for(QUAD), QUAD, load_method('nominal'), 'hover', 20.0,
                   measurement_delay_steps=-1)


# ------------------------------------------------------------------------------------- oracle
def test_the_quad3d_oracle_holds_the_measured_wrench():
    config = mpc_config_for(QUAD, control_period_s=DT)
    oracle = Controller(config, QUAD, load_method('oracle'), 'hover', 20.0)
    nominal = Controller(config, QUAD, load_method('nominal'), 'hover', 20.0)
    assert oracle.oracle_measured and not nominal.oracle_measured
    x = hover_state()
    push = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])   # 0.74 m/s^2 along +x
    a, _ = oracle.solve(x, 0.0, push)
    b, _ = nominal.solve(x, 0.0, push)              # ignored by the nominal method
    np.testing.assert_allclose(b.u, QUAD.u_hover, atol=1e-9)
    assert np.abs(a.u - QUAD.u_hover).max() > 1e-4  # leans against the push
    assert a.x_pred[-1, 0] == pytest.approx(0.0, abs=0.05)
    c, _ = oracle.solve(x, DT)                      # none given: the last one is held
    assert np.abs(c.u - QUAD.u_hover).max() > 1e-4
    with pytest.raises(ValueError, match='stage_params'):
        oracle.solve(x, 2 * DT, np.zeros(3))


# ----------------------------------------------------------------------------- from parameters
NODE = {'method': 'nominal', 'task': 'circle', 'duration_s': 20.0, 'control_rate_hz': 50.0,
        'horizon_steps': 20, 'horizon_s': 1.0, 'qp_solver': 'daqp', 'init_iterations': 10,
        'disturbance': 'none', 'protocol': 'scaled'}


def test_controller_from_params_for_each_plant():
    planar = controller_from_params({**NODE, 'thrust_min_n': float('nan')})
    assert planar.plant.name == 'planar' and planar.measurement_delay_steps == 0
    assert planar.mpc.config.q_diag == get_plant('planar').mpc_defaults['q_diag']
    np.testing.assert_array_equal(planar.mpc.model.u_min, PlantParams().u_min)
    quad = controller_from_params({**NODE, 'plant': 'quad3d', 'measurement_delay_steps': 1,
                                   'disturbance': 'combined', 'thrust_max_n': 0.12,
                                   'q_diag': ','.join(['2'] * 13), 'r_diag': '1,2,3,4',
                                   'method': 'oracle'})
    assert quad.plant.name == 'quad3d' and quad.measurement_delay_steps == 1
    assert quad.mpc.config.q_diag == (2.0,) * 13 and quad.mpc.config.r_diag == (1, 2, 3, 4)
    assert quad.mpc.config.input_cost_about_safe
    np.testing.assert_array_equal(quad.mpc.model.u_max, np.full(4, 0.12))
    np.testing.assert_array_equal(quad.mpc.model.u_min, QUAD.u_min)
    assert quad.oracle_measured
    with pytest.raises(ValueError, match='q_diag needs 13'):
        controller_from_params({**NODE, 'plant': 'quad3d', 'q_diag': '1,2'})
    with pytest.raises(ValueError, match='task'):
        controller_from_params({**NODE, 'plant': 'quad3d', 'task': 'stabilization'})
    with pytest.raises(ValueError, match='no residual network for this plant'):
        # a network of the planar sizes (load_method without the plant)
        Controller(mpc_config_for(QUAD), QUAD, load_method('t2s'), 'hover', 20.0)


def test_the_gate_target_of_a_nominal_transition_is_zero():
    gate = residual_plant(QUAD)
    assert gate.output_kinds == ('linear',) * 3 + ('angular',) * 3
    assert gate.pos_idx == (0, 1, 2)
    x, u = _tilted_state()[None, :], np.full((1, 4), 0.07)
    x_next = QUAD.nominal_step(x, u, DT)
    np.testing.assert_allclose(gate.target(x, u, x_next, DT), 0.0, atol=1e-12)
    x_push = x_next.copy()
    x_push[0, VEL] += [0.002, 0.0, 0.0]
    np.testing.assert_allclose(gate.target(x, u, x_push, DT)[0], [0.1, 0, 0, 0, 0, 0], atol=1e-9)


def test_priming_keeps_the_solution_as_the_warm_start_of_the_first_solve():
    """Realtime start (:meth:`Mpc.prime`): after priming at the reference's first state, a solve
    at the same state and time is one Gauss-Newton step from the converged, unshifted solution
    (the same answer), and a solve from a nearby state is one step too (not a cold start), nearer
    the full cold start's answer than a cold start of one step."""
    x_ref = QUAD.reference('circle').state(0.0)
    mpc = _quad_mpc()
    primed = mpc.prime(x_ref, 0.0)
    assert primed.status == STATUS_OK and not mpc.can_resolve
    again = mpc.solve(x_ref, 0.0)
    np.testing.assert_allclose(again.u, primed.u, atol=1e-7)

    x0 = x_ref.copy()
    x0[0] += 0.05
    x0[VEL] += [0.05, -0.03, 0.02]
    cold = _quad_mpc().solve(x0, 0.0)
    one = _quad_mpc(init_iterations=1).solve(x0, 0.0)
    mpc.prime(x_ref, 0.0)
    first = mpc.solve(x0, 0.0)
    assert first.status == STATUS_OK and cold.status == STATUS_OK
    near = np.abs(first.u - cold.u).max()
    assert 1e-6 < near < np.abs(one.u - cold.u).max()
