"""The PyBullet 3D quadrotor against the nominal model and hand-derived cases (no ROS).

PyBullet integrates with semi-implicit Euler at the 2 ms physics step, so the body is checked
against that scheme applied to the CasADi model (to ~1e-8: PyBullet's quaternion update differs
from ``q += dt q_dot`` at second order) and against the model's RK4 interval at the 20 ms control
period (to the Euler scheme's own error, ~1e-4 per step at the rates used).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2s_common.plants import discretize, rotations
from t2s_common.plants.quad3d import Quad3dPlant, hover_state
from t2s_common.plants.quad3d_model import NX, POS, QUAT, RATE, VEL, Quad3dParams, StateIdx
from t2s_sim.quad3d_effects import IDEAL_EFFECTS, Quad3dEffectsConfig, make_effects_config
from t2s_sim.quad3d_sim import QUAD3D_SIM_CONFIG, Quad3dSimulator, Quad3dStepResult, WorldConfig

PARAMS = Quad3dParams()
PLANT = Quad3dPlant()
HOVER = PARAMS.u_hover
DT_CTRL = QUAD3D_SIM_CONFIG.control_dt_s
Z6 = np.zeros(6)


def _sim(effects: Quad3dEffectsConfig = IDEAL_EFFECTS, seed: int = 0) -> Quad3dSimulator:
    return Quad3dSimulator(QUAD3D_SIM_CONFIG, PARAMS, effects, np.random.default_rng(seed))


@pytest.fixture
def sim():
    s = _sim()
    yield s
    s.close()


def _moving_state() -> np.ndarray:
    x = hover_state((0.2, -0.1, 1.1))
    x[QUAT] = rotations.from_euler_zyx(0.1, -0.2, 0.3)
    x[VEL] = [0.2, 0.1, -0.1]
    x[RATE] = [0.5, -0.3, 0.8]
    return x


def test_timing_and_reset(sim: Quad3dSimulator) -> None:
    assert (QUAD3D_SIM_CONFIG.physics_rate_hz, QUAD3D_SIM_CONFIG.control_rate_hz) == (500.0, 50.0)
    assert (QUAD3D_SIM_CONFIG.substeps, QUAD3D_SIM_CONFIG.n_steps) == (10, 1000)
    x0 = _moving_state()
    y0 = sim.reset(x0)
    np.testing.assert_allclose(sim.state(), x0, atol=1e-15)
    np.testing.assert_allclose(y0, x0, atol=1e-15)
    assert (sim.t_s, sim.step_index, sim.done) == (0.0, 0, False)
    res = sim.step(HOVER)
    assert isinstance(res, Quad3dStepResult) and (res.step, res.t_s, sim.t_s) == (0, 0.0, DT_CTRL)
    flipped = x0.copy()
    flipped[QUAT] *= -2.0  # any scale and sign: the body takes the unit, w >= 0 representative
    sim.reset(flipped)
    np.testing.assert_allclose(sim.state(), x0, atol=1e-15)
    for bad in (np.zeros(12), np.full(NX, np.nan), np.zeros(NX)):
        with pytest.raises(ValueError):
            sim.reset(bad)
    with pytest.raises(ValueError, match='finite thrusts'):
        sim.step(np.zeros(3))


def test_hover_holds_for_two_seconds(sim: Quad3dSimulator) -> None:
    x0 = hover_state((0.5, -0.5, 1.0))
    sim.reset(x0)
    for _ in range(100):
        res = sim.step(HOVER)
    assert np.max(np.abs(res.state[POS] - x0[POS])) < 1e-3
    np.testing.assert_allclose(res.state, x0, atol=1e-12)  # in fact exactly
    assert not res.clipped
    np.testing.assert_allclose(res.rotor_thrusts_n, HOVER, rtol=1e-15)
    np.testing.assert_array_equal(res.wind_force_n, np.zeros(3))


def test_hover_with_drag_and_motor_lag_but_no_errors() -> None:
    """No wind and the motors starting at the hover thrust: drag and lag have nothing to act on."""
    effects = make_effects_config('none', motor_gain_error=False, thrust_noise=False,
                                  measurement_noise=False)
    with _sim(effects) as s:
        x0 = hover_state()
        s.reset(x0)
        for _ in range(100):
            res = s.step(HOVER)
        assert np.max(np.abs(res.state[POS] - x0[POS])) < 1e-3
        np.testing.assert_allclose(res.state, x0, atol=1e-12)


def test_pure_yaw_torque(sim: Quad3dSimulator) -> None:
    """Differential thrusts, equal sum: yaw acceleration tau_z / Izz, no translation, no tilt."""
    delta = 0.01
    u = HOVER + delta * np.array([-1.0, 1.0, -1.0, 1.0])
    x0 = hover_state()
    sim.reset(x0)
    res = sim.step(u)
    wz_dot = 4.0 * PARAMS.yaw_torque_coeff_m * delta / PARAMS.izz_kgm2
    assert res.state[StateIdx.WZ] == pytest.approx(wz_dot * DT_CTRL, rel=1e-9)
    np.testing.assert_allclose(res.state[[StateIdx.WX, StateIdx.WY]], 0.0, atol=1e-12)
    np.testing.assert_allclose(res.state[POS], x0[POS], atol=1e-12)
    np.testing.assert_allclose(res.state[VEL], 0.0, atol=1e-12)
    tilt = rotations.to_rotation_matrix(res.state[QUAT])[:, 2]
    np.testing.assert_allclose(tilt, [0.0, 0.0, 1.0], atol=1e-12)
    yaw = rotations.to_rotation_vector(res.state[QUAT])[2]
    assert yaw > 0.0


def test_body_follows_the_nominal_model(sim: Quad3dSimulator) -> None:
    """Tilted, spinning (gyroscopic coupling on) and an unbalanced input, 5 control steps."""
    x0 = _moving_state()
    u = HOVER + np.array([0.003, -0.002, 0.001, 0.0])
    f = PLANT.dynamics()
    rk4 = discretize(PLANT, DT_CTRL)
    sim.reset(x0)
    x_euler, x_rk4 = x0.copy(), x0.copy()
    dt = QUAD3D_SIM_CONFIG.physics_dt_s
    vel = list(range(StateIdx.VX, NX))
    for _ in range(5):
        res = sim.step(u)
        x_rk4 = np.array(rk4(x_rk4, u, Z6, Z6)).ravel()
        for _ in range(QUAD3D_SIM_CONFIG.substeps):  # semi-implicit Euler: velocities first
            x_euler[vel] += dt * np.array(f(x_euler, u, Z6, Z6)).ravel()[vel]
            xdot = np.array(f(x_euler, u, Z6, Z6)).ravel()
            x_euler[:StateIdx.VX] += dt * xdot[:StateIdx.VX]
            x_euler[QUAT] /= np.linalg.norm(x_euler[QUAT])
    assert np.max(np.abs(res.state - x_euler)) < 1e-7
    assert np.max(np.abs(res.state - x_rk4)) < 1e-3
    assert np.max(np.abs(res.state - x0)) > 1e-2  # it did move


def test_steady_wind_pushes_downwind_and_drag_opposes_motion() -> None:
    """A steady 1 m/s wind along +x (no turbulence, no gradient): the drag force is along +x,
    about 4 c_xy omega_hover w, and accelerates the hovering body by F / m."""
    effects = make_effects_config('mwi', motor_lag=False, motor_gain_error=False, thrust_noise=False,
                                  measurement_noise=False, mean_start_mps=(1.0, 0.0, 0.0),
                                  mean_end_mps=(1.0, 0.0, 0.0), sigma_start_mps=(0.0, 0.0, 0.0),
                                  sigma_end_mps=(0.0, 0.0, 0.0), gradient_per_m=(0.0, 0.0, 0.0))
    with _sim(effects) as s:
        s.reset(hover_state())
        res = s.step(HOVER)
        omega = np.sqrt(HOVER[0] / 3.16e-10) * 2 * np.pi / 60
        # The body picks up speed downwind, v_j = j v_end / 10 at substep j: the mean relative
        # airflow over the step is 1 - 0.45 v_end.
        v_end = res.state[StateIdx.VX]
        assert res.wind_force_n[0] == pytest.approx(4 * 9.1785e-7 * omega * (1.0 - 0.45 * v_end), rel=1e-5)
        assert abs(res.wind_force_n[1]) < 1e-9 and abs(res.wind_force_n[2]) < 1e-9
        np.testing.assert_allclose(res.wind_velocity_mps, [1.0, 0.0, 0.0])
        assert res.state[StateIdx.VX] == pytest.approx(res.wind_force_n[0] / PARAMS.mass_kg * DT_CTRL,
                                                       rel=1e-3)
    # Still air, flying at +y: drag along -y.
    with _sim(make_effects_config('none', motor_lag=False, motor_gain_error=False, thrust_noise=False)) as s:
        x0 = hover_state()
        x0[VEL] = [0.0, 2.0, 0.0]
        s.reset(x0)
        res = s.step(HOVER)
        assert res.wind_force_n[1] < 0.0 and abs(res.wind_force_n[0]) < 1e-9
        assert res.state[StateIdx.VY] < 2.0


def test_measured_state_is_one_step_late(sim: Quad3dSimulator) -> None:
    effects = make_effects_config('combined', measurement_noise=False)
    with _sim(effects, seed=3) as s:
        x0 = _moving_state()
        np.testing.assert_allclose(s.reset(x0), x0, atol=1e-15)
        prev = s.state()
        u = HOVER + np.array([0.002, 0.0, -0.002, 0.0])
        for _ in range(10):
            res = s.step(u)
            np.testing.assert_array_equal(res.measured_state, prev)
            np.testing.assert_array_equal(s.measured_state(), prev)
            prev = res.state
    with _sim(make_effects_config('combined')) as s:  # noise on: near the delayed state, not equal
        s.reset(x0)
        prev = s.state()
        res = s.step(u)
        err = res.measured_state - prev
        assert 0.0 < np.max(np.abs(err[POS])) < 0.06


def test_episodes_are_seeded_and_effects_have_their_own_streams() -> None:
    u = HOVER + np.array([0.001, -0.001, 0.0005, 0.0])
    full = make_effects_config('combined')

    def run(effects: Quad3dEffectsConfig, seed: int) -> list[Quad3dStepResult]:
        with _sim(effects, seed) as s:
            s.reset(hover_state())
            return [s.step(u) for _ in range(20)]

    a, b, c = run(full, 42), run(full, 42), run(full, 43)
    assert all(np.array_equal(x.state, y.state) and np.array_equal(x.measured_state, y.measured_state)
               for x, y in zip(a, b))
    assert not np.array_equal(a[-1].state, c[-1].state)
    # Switching the sensor noise off changes no other stream: the true trajectory is the same.
    quiet = run(make_effects_config('combined', measurement_noise=False), 42)
    np.testing.assert_array_equal(quiet[-1].state, a[-1].state)
    assert not np.array_equal(quiet[-1].measured_state, a[-1].measured_state)
    # Re-seeding on reset starts a new episode; without a generator the streams go on.
    with _sim(full, 42) as s:
        s.reset(hover_state())
        first = [s.step(u) for _ in range(20)]
        gains = s.motor_gains
        s.reset(hover_state(), np.random.default_rng(42))
        np.testing.assert_array_equal(s.motor_gains, gains)
        again = [s.step(u) for _ in range(20)]
        s.reset(hover_state())
        on = s.step(u)
    np.testing.assert_array_equal(again[-1].state, first[-1].state)
    assert not np.array_equal(on.state, first[0].state)


def test_thrusts_are_clipped_and_reported(sim: Quad3dSimulator) -> None:
    sim.reset(hover_state())
    res = sim.step(np.array([0.0, 0.2, HOVER[2], HOVER[3]]))
    assert res.clipped
    np.testing.assert_array_equal(res.applied_u, [PARAMS.thrust_min_n, PARAMS.thrust_max_n, HOVER[2], HOVER[3]])
    with _sim(make_effects_config('none', thrust_noise=False, motor_lag=False), seed=5) as s:
        s.reset(hover_state())
        res = s.step(HOVER)
        np.testing.assert_allclose(res.rotor_thrusts_n, s.motor_gains * HOVER, rtol=1e-12)


# ------------------------------------------------------------------------------ closed loop
class _GeometricHover:
    """A test-only geometric controller (position PID, SO(3) attitude PD) on the measured state."""

    def __init__(self, target: np.ndarray) -> None:
        self.target = target
        self.integral = np.zeros(3)
        self.alloc_inv = np.linalg.inv(PARAMS.allocation_matrix)

    def __call__(self, y: np.ndarray) -> np.ndarray:
        err = y[POS] - self.target
        self.integral += DT_CTRL * err
        # PID poles at -2, -2, -2 1/s: (s + 2)^3 = s^3 + 6 s^2 + 12 s + 8
        acc = -12.0 * err - 6.0 * y[VEL] - 8.0 * self.integral + [0.0, 0.0, PARAMS.gravity_mps2]
        rot = rotations.to_rotation_matrix(y[QUAT])
        thrust = PARAMS.mass_kg * float(acc @ rot[:, 2])
        z_d = acc / np.linalg.norm(acc)
        y_d = np.cross(z_d, [1.0, 0.0, 0.0])
        y_d /= np.linalg.norm(y_d)
        rot_d = np.column_stack([np.cross(y_d, z_d), y_d, z_d])
        e_mat = 0.5 * (rot_d.T @ rot - rot.T @ rot_d)
        e_rot = np.array([e_mat[2, 1], e_mat[0, 2], e_mat[1, 0]])
        torque = PARAMS.inertia_diag * (-200.0 * e_rot - 25.0 * y[RATE])
        return self.alloc_inv @ np.concatenate([[thrust], torque])


def test_closed_loop_hover_under_the_protocol_without_wind() -> None:
    """Motors (lag, gain error, noise), drag and delayed noisy sensing on, no wind: a geometric
    controller on the measured state holds the hover point to a few centimetres over 6 s."""
    with _sim(make_effects_config('none'), seed=42) as s:
        x0 = PLANT.sample_initial_state(np.random.default_rng(42), 'hover')
        y = s.reset(x0)
        ctrl = _GeometricHover(np.array([0.0, 0.0, 1.0]))
        errs, tilts = [], []
        for _ in range(300):
            res = s.step(ctrl(y))
            y = res.measured_state
            errs.append(np.linalg.norm(res.state[POS] - ctrl.target))
            tilts.append(np.arccos(rotations.to_rotation_matrix(res.state[QUAT])[2, 2]))
    errs, tilts = np.array(errs), np.array(tilts)
    assert errs[0] > 0.05 and np.max(errs[100:]) < 0.05 and np.mean(errs[200:]) < 0.02
    # Level on average (its yaw is a PD: the motors' gain errors leave a yaw offset, not checked).
    assert np.mean(tilts[200:]) < 0.08


def test_delay_is_compensated_by_predicting_with_the_applied_command() -> None:
    """With ideal motors, no drag and a noiseless one-step-late sensor, one RK4 interval of the
    nominal model over the control period from the measured state with the command applied since
    recovers the true state, up to PyBullet's Euler error (1.2e-4 here); the stale measurement itself
    is 3e-2 to 7e-2 off (in the body rates)."""
    effects = make_effects_config('none', rotor_drag=False, motor_lag=False, motor_gain_error=False,
                                  thrust_noise=False, measurement_noise=False)
    predict = discretize(PLANT, DT_CTRL)
    with _sim(effects) as s:
        s.reset(_moving_state())
        u = HOVER + np.array([0.002, -0.001, 0.0, 0.001])
        s.step(u)
        for k in range(5):
            u_next = HOVER + 0.001 * np.array([np.sin(k), 0.0, -np.sin(k), 0.0])
            res = s.step(u_next)
            predicted = np.array(predict(res.measured_state, u_next, Z6, Z6)).ravel()
            assert np.max(np.abs(predicted - res.state)) < 5e-4
            assert np.max(np.abs(res.measured_state - res.state)) > 2e-2


def test_step_before_any_reset_starts_from_hover() -> None:
    with _sim(make_effects_config('none', measurement_noise=False)) as s:
        np.testing.assert_array_equal(s.measured_state(), hover_state())
        res = s.step(HOVER)
        np.testing.assert_array_equal(res.measured_state, hover_state())
        assert res.step == 0


# --- the ground and the crash limits ------------------------------------------------------------
def _fly(sim: Quad3dSimulator, x0: np.ndarray, u: np.ndarray, steps: int) -> list:
    sim.reset(x0)
    out = []
    for _ in range(steps):
        out.append(sim.step(u))
        if sim.crash is not None:
            break
    return out


def test_a_vehicle_without_thrust_falls_to_the_ground_and_crashes() -> None:
    with _sim() as sim:
        steps = _fly(sim, hover_state(), np.full(4, PARAMS.thrust_min_n), 200)
        assert sim.crash == 'ground_impact'
        # from 1 m at a little under g (the minimum thrust still lifts): about 0.5 s
        assert 20 <= sim.crash_step <= 35 and len(steps) == sim.crash_step + 1
        z = [r.state[StateIdx.PZ] for r in steps]
        assert min(z) >= 0.0 and steps[-1].state[StateIdx.PZ] < 0.05
        assert np.all(np.diff(z) <= 1e-9)   # it fell, nothing held it up before the ground


def test_a_gentle_touchdown_is_not_a_crash_and_the_ground_holds_the_vehicle() -> None:
    with _sim() as sim:
        x0 = hover_state((0.0, 0.0, 0.05))
        steps = _fly(sim, x0, 0.9 * HOVER, 100)     # sinks slowly onto the ground and sits there
        assert sim.crash is None and len(steps) == 100
        assert abs(steps[-1].state[StateIdx.PZ] - 0.01) < 0.005   # resting on its frame
        assert np.linalg.norm(steps[-1].state[VEL]) < 0.05


def test_tilt_past_the_limit_and_leaving_the_geofence_are_crashes() -> None:
    with _sim() as sim:
        x0 = hover_state((0.0, 0.0, 5.0))
        x0[QUAT] = rotations.from_euler_zyx(math.radians(100.0), 0.0, 0.0)
        _fly(sim, x0, HOVER, 5)
        assert (sim.crash, sim.crash_step) == ('flipped', 0)
        _fly(sim, hover_state((9.99, 0.0, 1.0)) + np.eye(NX)[StateIdx.VX], HOVER, 20)
        assert sim.crash == 'geofence' and sim.crash_step is not None
        _fly(sim, hover_state(), HOVER, 3)          # a reset starts a flight without a crash
        assert sim.crash is None


def test_the_world_is_a_parameter() -> None:
    with Quad3dSimulator(QUAD3D_SIM_CONFIG, PARAMS, IDEAL_EFFECTS, np.random.default_rng(0),
                         WorldConfig(ground=False)) as sim:
        steps = _fly(sim, hover_state(), np.full(4, PARAMS.thrust_min_n), 40)
        assert sim.crash is None and steps[-1].state[StateIdx.PZ] < 0.0   # nothing to stop it
    with pytest.raises(ValueError, match='touchdown_speed_mps'):
        WorldConfig(touchdown_speed_mps=0.0)
