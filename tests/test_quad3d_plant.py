"""The plant contract and the 3D quadrotor's model, rotations and references (no ROS, no PyBullet).

Hand-derived cases: hover equilibrium, a pure yaw torque from differential thrusts of equal sum,
roll and pitch torques from the X layout, geodesic angles of known rotations, the references'
period and radius, and the RK4 interval keeping the quaternion on the unit sphere.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from t2s_common.plants import PLANTS, Plant, TaskReference, discretize, get_plant, rk4_expression, rotations
from t2s_common.plants.planar import INITIAL_STATE_HIGH, INITIAL_STATE_LOW, PlanarPlant
from t2s_common.plants.planar_model import PlantParams, dynamics
from t2s_common.plants.quad3d import InitialStateSpread, Quad3dPlant, hover_state, sample_initial_state
from t2s_common.plants.quad3d_model import NU, NX, POS, QUAT, RATE, RESIDUAL_IDX, VEL, InputIdx, Quad3dParams, StateIdx
from t2s_common.plants.quad3d_reference import TASKS, Quad3dReference
from t2s_sim import simulator

PARAMS = Quad3dParams()
PLANT = Quad3dPlant()
Z6 = np.zeros(6)


def _f(x: np.ndarray, u: np.ndarray, p: np.ndarray = Z6, r: np.ndarray = Z6) -> np.ndarray:
    return np.array(PLANT.dynamics()(x, u, p, r)).ravel()


# ------------------------------------------------------------------------------ contract
@pytest.mark.parametrize('name', PLANTS)
def test_registered_plants_satisfy_the_contract(name: str) -> None:
    plant = get_plant(name)
    assert isinstance(plant, Plant) and plant.name == name
    f = plant.dynamics()
    nr = len(plant.residual_idx)
    assert (f.size1_in(0), f.size1_in(1), f.size1_in(2), f.size1_in(3), f.size1_out(0)) == (
        plant.nx, plant.nu, plant.n_stage_params, nr, plant.nx)
    assert len(plant.state_idx) == plant.nx and len(plant.input_idx) == plant.nu
    assert plant.u_min.shape == plant.u_max.shape == plant.u_hover.shape == (plant.nu,)
    assert np.all(plant.u_min <= plant.u_hover) and np.all(plant.u_hover <= plant.u_max)
    assert plant.nominal_stage_params().shape == (plant.n_stage_params,)
    for task in plant.tasks:
        ref = plant.reference(task)
        assert isinstance(ref, TaskReference)
        assert ref.horizon(0.0, 0.05, 7).shape == (7, plant.nx)
        x0 = plant.sample_initial_state(np.random.default_rng(3), task)
        assert x0.shape == (plant.nx,) and np.all(np.isfinite(x0))
        err = plant.tracking_error(ref.horizon(0.0, 0.1, 4), ref.horizon(0.0, 0.1, 4))
        np.testing.assert_array_equal(err, np.zeros(4))
        np.testing.assert_array_equal(plant.attitude_error(ref.horizon(0.0, 0.1, 4), ref.horizon(0.0, 0.1, 4)),
                                      np.zeros(4))
    with pytest.raises(ValueError, match='plant must be one of'):
        get_plant('hexacopter')


@pytest.mark.parametrize('name', PLANTS)
def test_residual_enters_at_residual_idx(name: str) -> None:
    plant = get_plant(name)
    f = plant.dynamics()
    x = np.array(plant.reference(plant.tasks[0]).states(0.3)[0])
    p = plant.nominal_stage_params()
    r = np.arange(1.0, len(plant.residual_idx) + 1.0)
    diff = np.array(f(x, plant.u_hover, p, r) - f(x, plant.u_hover, p, np.zeros_like(r))).ravel()
    expected = np.zeros(plant.nx)
    expected[list(plant.residual_idx)] = r
    np.testing.assert_allclose(diff, expected, atol=1e-12)


def test_planar_plant_matches_core_model() -> None:
    plant = PlanarPlant()
    f = plant.dynamics()
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(INITIAL_STATE_LOW, INITIAL_STATE_HIGH)
        u = rng.uniform(plant.u_min, plant.u_max)
        a_w, mass = rng.normal(0.0, 0.3), plant.params.mass_kg * rng.uniform(1.0, 1.2)
        got = np.array(f(x, u, [a_w, mass], np.zeros(3))).ravel()
        np.testing.assert_allclose(got, dynamics(x, u, PlantParams(), a_w, mass), rtol=1e-13, atol=1e-13)


def test_planar_initial_state_is_the_simulators() -> None:
    np.testing.assert_array_equal(INITIAL_STATE_LOW, simulator.INITIAL_STATE_LOW)
    np.testing.assert_array_equal(INITIAL_STATE_HIGH, simulator.INITIAL_STATE_HIGH)
    got = PlanarPlant().sample_initial_state(np.random.default_rng(42), 'circle')
    np.testing.assert_array_equal(got, simulator.sample_initial_state(np.random.default_rng(42)))


def test_attitude_errors_agree_between_plants() -> None:
    """A pitch of 0.3 rad against level: 0.3 rad for both plants (and 2 pi - 0.3 wraps to 0.3)."""
    planar = PlanarPlant()
    xp = np.zeros((2, 6))
    xp[:, 4] = [0.3, 2 * math.pi - 0.3]
    np.testing.assert_allclose(planar.attitude_error(xp, np.zeros((2, 6))), [0.3, 0.3], rtol=1e-12)
    x3 = hover_state()
    x3[QUAT] = rotations.from_rotation_vector(np.array([0.0, 0.3, 0.0]))
    assert PLANT.attitude_error(x3, hover_state())[0] == pytest.approx(0.3, rel=1e-12)


def test_discretize_validates_dt() -> None:
    with pytest.raises(ValueError, match='dt_s'):
        discretize(PLANT, 0.0)


# ------------------------------------------------------------------------------ parameters
def test_crazyflie_parameters() -> None:
    assert PARAMS.hover_thrust_n == pytest.approx(0.0662, abs=1e-4)
    assert PARAMS.yaw_torque_coeff_m == pytest.approx(7.94e-12 / 3.16e-10, rel=1e-15)
    np.testing.assert_allclose(np.linalg.norm(PARAMS.rotor_positions_m, axis=1), 0.0397, rtol=1e-15)
    assert (PARAMS.thrust_min_n, PARAMS.thrust_max_n) == (0.0281, 0.1488)
    alloc = PARAMS.allocation_matrix
    assert np.linalg.matrix_rank(alloc) == 4
    np.testing.assert_allclose(alloc @ PARAMS.u_hover, [PARAMS.mass_kg * PARAMS.gravity_mps2, 0, 0, 0],
                               atol=1e-15)
    with pytest.raises(ValueError, match='thrust bounds'):
        Quad3dParams(thrust_min_n=0.2)
    with pytest.raises(ValueError, match='hover thrust'):
        Quad3dParams(mass_kg=0.1)
    with pytest.raises(ValueError, match='ixx_kgm2'):
        Quad3dParams(ixx_kgm2=0.0)


# ------------------------------------------------------------------------------ dynamics
def test_hover_equilibrium() -> None:
    x = hover_state((0.3, -0.2, 1.0))
    np.testing.assert_array_equal(_f(x, PLANT.u_hover), np.zeros(NX))
    step = discretize(PLANT, 0.05)
    np.testing.assert_allclose(np.array(step(x, PLANT.u_hover, Z6, Z6)).ravel(), x, atol=1e-15)


def test_pure_yaw_torque() -> None:
    """Differential thrusts with equal sum: only a yaw acceleration tau_z / Izz = 4 kappa delta / Izz."""
    delta = 0.01
    u = PLANT.u_hover + delta * np.array([-1.0, 1.0, -1.0, 1.0])
    xdot = _f(hover_state(), u)
    expected = np.zeros(NX)
    expected[StateIdx.WZ] = 4.0 * PARAMS.yaw_torque_coeff_m * delta / PARAMS.izz_kgm2
    np.testing.assert_allclose(xdot, expected, rtol=1e-12, atol=1e-12)


def test_roll_and_pitch_torques_of_the_x_layout() -> None:
    """More thrust on the left rotors (3, 4: +y) rolls about +x; more on the back rotors (2, 3: -x)
    pitches about +y (nose down, body z toward +x); neither yaws."""
    d, delta = PARAMS.moment_arm_m, 0.005
    left = PLANT.u_hover + delta * np.array([0.0, 0.0, 1.0, 1.0])
    xdot = _f(hover_state(), left)
    assert xdot[StateIdx.WX] == pytest.approx(2.0 * d * delta / PARAMS.ixx_kgm2, rel=1e-12)
    assert abs(xdot[StateIdx.WY]) < 1e-12 and abs(xdot[StateIdx.WZ]) < 1e-12
    back = PLANT.u_hover + delta * np.array([0.0, 1.0, 1.0, 0.0])
    xdot = _f(hover_state(), back)
    assert xdot[StateIdx.WY] == pytest.approx(2.0 * d * delta / PARAMS.iyy_kgm2, rel=1e-12)
    assert abs(xdot[StateIdx.WX]) < 1e-12 and abs(xdot[StateIdx.WZ]) < 1e-12
    # A pitch about +y tilts the thrust toward +x.
    x = hover_state()
    x[QUAT] = rotations.from_rotation_vector(np.array([0.0, 0.2, 0.0]))
    xdot = _f(x, PLANT.u_hover)
    assert xdot[StateIdx.VX] == pytest.approx(math.sin(0.2) * PARAMS.gravity_mps2, rel=1e-12)


def test_gyroscopic_term_and_external_wrench() -> None:
    x = hover_state()
    x[RATE] = [0.0, 2.0, 3.0]
    xdot = _f(x, PLANT.u_hover)
    # w x J w = (wy wz (Izz - Iyy), 0, 0) -> wx_dot = -(Izz - Iyy) wy wz / Ixx
    assert xdot[StateIdx.WX] == pytest.approx(
        -(PARAMS.izz_kgm2 - PARAMS.iyy_kgm2) * 6.0 / PARAMS.ixx_kgm2, rel=1e-12)
    # quaternion kinematics at identity: q_dot = [0, w / 2]
    np.testing.assert_allclose(xdot[QUAT], [0.0, 0.0, 1.0, 1.5], atol=1e-15)
    p = np.array([0.01, -0.02, 0.005, 1e-6, -2e-6, 3e-6])
    xdot = _f(hover_state(), PLANT.u_hover, p)
    np.testing.assert_allclose(xdot[VEL], p[:3] / PARAMS.mass_kg, rtol=1e-12)
    np.testing.assert_allclose(xdot[RATE], p[3:] / PARAMS.inertia_diag, rtol=1e-12)
    assert list(RESIDUAL_IDX) == [StateIdx.VX, StateIdx.VY, StateIdx.VZ, StateIdx.WX, StateIdx.WY,
                                  StateIdx.WZ]
    assert [i.name for i in InputIdx] == ['T1', 'T2', 'T3', 'T4'] and NU == 4


def test_the_oracle_models_the_rotor_gains_as_a_held_wrench() -> None:
    """The wrench the oracle adds for gains g makes the nominal model under command u move as the
    vehicle does under the thrusts g u, at any attitude; with no gains announced it adds nothing."""
    gains = PLANT.oracle_truth({'motor_gains': [1.04, 0.97, 1.01, 0.955]})
    x = hover_state((0.2, 0.1, 0.9))
    x[QUAT] = rotations.from_rotation_vector(np.array([0.15, -0.1, 0.4]))
    x[RATE] = [0.3, -0.2, 0.1]
    u = PLANT.u_hover * np.array([1.1, 0.9, 1.05, 0.97])
    wind = np.array([0.002, -0.001, 0.0005, 1e-6, -2e-6, 5e-7])
    held = PLANT.oracle_held(gains, wind, x, u)
    np.testing.assert_allclose(_f(x, u, held), _f(x, gains * u, wind), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(PLANT.oracle_held(gains, wind, x, None), wind)
    ones = PLANT.oracle_truth({'plant': 'quad3d'})
    np.testing.assert_array_equal(PLANT.oracle_held(ones, wind, x, u), wind)
    for bad in ([1.0, 1.0, 1.0], [1.0, 1.0, float('nan'), 1.0], [1.0, 0.0, 1.0, 1.0]):
        with pytest.raises(ValueError, match='motor_gains'):
            PLANT.oracle_truth({'motor_gains': bad})


def test_rk4_keeps_the_quaternion_unit() -> None:
    """The projected RK4 keeps |q| = 1 to round-off; the same RK4 without it drifts."""
    x = hover_state()
    x[QUAT] = rotations.from_euler_zyx(0.3, -0.2, 1.0)
    x[RATE] = [4.0, -3.0, 6.0]
    u = PLANT.u_hover + 0.002 * np.array([1.0, -1.0, 1.0, -1.0])
    step = discretize(PLANT, 0.05)
    sym_x, sym_u, sym_p, sym_r, _ = rk4_expression(PLANT, 0.05)
    f = PLANT.dynamics()
    k1 = f(sym_x, sym_u, sym_p, sym_r)
    k2 = f(sym_x + 0.025 * k1, sym_u, sym_p, sym_r)
    k3 = f(sym_x + 0.025 * k2, sym_u, sym_p, sym_r)
    k4 = f(sym_x + 0.05 * k3, sym_u, sym_p, sym_r)
    raw = ca.Function('raw', [sym_x, sym_u, sym_p, sym_r],
                      [sym_x + 0.05 / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])
    xp, xr = x.copy(), x.copy()
    for _ in range(200):
        xp = np.array(step(xp, u, Z6, Z6)).ravel()
        xr = np.array(raw(xr, u, Z6, Z6)).ravel()
    assert abs(np.linalg.norm(xp[QUAT]) - 1.0) < 1e-14
    assert abs(np.linalg.norm(xr[QUAT]) - 1.0) > 1e-8


def test_rk4_attitude_matches_rotation_about_a_fixed_axis() -> None:
    """With the rate along a principal axis (no gyroscopic coupling) and a balanced input, the
    attitude after t is exp(w t) exactly. RK4 truncates the series of exp(i w dt / 2) after the
    4th power: per interval the quaternion is off by (w dt / 2)^5 / 5!, the angle by twice that,
    1.04e-7 rad over 20 intervals of 50 ms at 2 rad/s."""
    x = hover_state()
    x[RATE] = [0.0, 0.0, 2.0]
    step = discretize(PLANT, 0.05)
    for _ in range(20):
        x = np.array(step(x, PLANT.u_hover, Z6, Z6)).ravel()
    expected = rotations.from_rotation_vector(np.array([0.0, 0.0, 2.0]))
    bound = 20 * 2.0 * (2.0 * 0.05 / 2.0) ** 5 / 120.0
    assert rotations.attitude_error(x[QUAT], expected) == pytest.approx(bound, rel=0.01)


# ------------------------------------------------------------------------------ rotations
def test_attitude_error_of_known_rotations() -> None:
    ident = rotations.IDENTITY_WXYZ
    cases = [([math.pi / 2, 0, 0], math.pi / 2), ([0, 0, math.pi], math.pi), ([0, 1e-9, 0], 1e-9),
             ([0.3, -0.4, 0.0], 0.5), ([0, 0, 3 * math.pi / 2], math.pi / 2)]
    for rotvec, angle in cases:
        q = rotations.from_rotation_vector(np.array(rotvec))
        assert rotations.attitude_error(q, ident) == pytest.approx(angle, rel=1e-12)
        assert rotations.attitude_error(-q, ident) == pytest.approx(angle, rel=1e-12)
        assert rotations.attitude_error(ident, q) == pytest.approx(angle, rel=1e-12)
    # Relative rotation of two rotations about the same axis.
    qa = rotations.from_rotation_vector(np.array([0.0, 0.0, 0.4]))
    qb = rotations.from_rotation_vector(np.array([0.0, 0.0, -0.3]))
    assert rotations.attitude_error(qa, qb) == pytest.approx(0.7, rel=1e-12)


def test_rotation_conversions_round_trip() -> None:
    rng = np.random.default_rng(7)
    q = rotations.normalize(rng.normal(size=(50, 4)))
    rot = rotations.to_rotation_matrix(q)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-14)
    np.testing.assert_allclose(rotations.from_rotation_matrix(rot), q, atol=1e-13)
    # near half turns every branch of Shepperd's method is used
    for axis in np.eye(3):
        qh = rotations.from_rotation_vector((math.pi - 1e-7) * axis)
        back = rotations.from_rotation_matrix(rotations.to_rotation_matrix(qh))
        assert rotations.attitude_error(back, qh) < 1e-9
    q2 = rotations.normalize(rng.normal(size=(50, 4)))
    np.testing.assert_allclose(
        rotations.rotation_matrix_error(rot, rotations.to_rotation_matrix(q2)),
        rotations.attitude_error(q, q2), atol=1e-7)  # arccos loses half the digits near 0 and pi
    np.testing.assert_allclose(rotations.to_rotation_vector(rotations.from_rotation_vector(
        np.array([0.1, -0.2, 0.3]))), [0.1, -0.2, 0.3], atol=1e-15)
    np.testing.assert_array_equal(rotations.xyzw_from_wxyz(np.array([1.0, 2.0, 3.0, 4.0])), [2, 3, 4, 1])
    np.testing.assert_array_equal(rotations.wxyz_from_xyzw(np.array([2.0, 3.0, 4.0, 1.0])), [1, 2, 3, 4])
    v = np.array([1.0, 0.0, 0.0])
    qz = rotations.from_rotation_vector(np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(rotations.to_rotation_matrix(qz) @ v, [0.0, 1.0, 0.0], atol=1e-15)
    rot_zyx = rotations.to_rotation_matrix(rotations.from_euler_zyx(0.1, 0.2, 0.3))
    rx = rotations.to_rotation_matrix(rotations.from_rotation_vector(np.array([0.1, 0, 0])))
    ry = rotations.to_rotation_matrix(rotations.from_rotation_vector(np.array([0, 0.2, 0])))
    rz = rotations.to_rotation_matrix(rotations.from_rotation_vector(np.array([0, 0, 0.3])))
    np.testing.assert_allclose(rot_zyx, rz @ ry @ rx, atol=1e-15)


def test_normalize() -> None:
    q = rotations.normalize(np.array([-2.0, 0.0, 0.0, 2.0]))
    np.testing.assert_allclose(q, [math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)], atol=1e-16)
    with pytest.raises(ValueError, match='zero or non-finite'):
        rotations.normalize(np.zeros(4))
    with pytest.raises(ValueError, match='axis of 4'):
        rotations.normalize(np.ones(3))


# ------------------------------------------------------------------------------ references
@pytest.mark.parametrize('task', TASKS)
def test_reference_is_periodic_with_analytic_velocity(task: str) -> None:
    ref = Quad3dReference(task)
    t = np.linspace(0.0, 8.0, 81)
    np.testing.assert_allclose(ref.states(t + 8.0), ref.states(t), atol=1e-12)
    pos, vel, acc = ref.kinematics(t)
    h = 1e-6
    pos_p, vel_p, _ = ref.kinematics(t + h)
    pos_m, vel_m, _ = ref.kinematics(t - h)
    np.testing.assert_allclose((pos_p - pos_m) / (2 * h), vel, atol=1e-8)
    np.testing.assert_allclose((vel_p - vel_m) / (2 * h), acc, atol=1e-7)
    states = ref.states(t)
    np.testing.assert_array_equal(states[:, StateIdx.PZ], 1.0)
    np.testing.assert_array_equal(states[:, QUAT], np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1)))
    np.testing.assert_array_equal(states[:, RATE], 0.0)
    np.testing.assert_array_equal(ref.horizon(0.4, 0.05, 5), ref.states(0.4 + 0.05 * np.arange(5)))


def test_reference_shapes() -> None:
    t = np.linspace(0.0, 8.0, 401)
    circle = Quad3dReference('circle').states(t)
    np.testing.assert_allclose(np.hypot(circle[:, StateIdx.PX], circle[:, StateIdx.PY]), 1.0, rtol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(circle[:, VEL], axis=1), 2 * math.pi / 8.0, rtol=1e-14)
    np.testing.assert_allclose(circle[0, POS], [1.0, 0.0, 1.0], atol=1e-15)
    eight = Quad3dReference('figure8').states(t)
    assert eight[:, StateIdx.PX].max() == pytest.approx(1.0, abs=1e-12)
    assert eight[:, StateIdx.PY].max() == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(eight[0, POS], [0.0, 0.0, 1.0], atol=1e-15)
    # It crosses the centre twice per lap (t = 0 and t = 4 s).
    np.testing.assert_allclose(Quad3dReference('figure8').position(4.0), [0.0, 0.0, 1.0], atol=1e-15)
    hover = Quad3dReference('hover').states(t)
    np.testing.assert_array_equal(hover, np.tile(hover_state(), (t.size, 1)))
    assert Quad3dReference('circle', period_s=4.0).omega_radps == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match='task'):
        Quad3dReference('stabilization')
    with pytest.raises(ValueError, match='period_s'):
        Quad3dReference('circle', period_s=0.0)


def test_initial_state_near_the_reference_start() -> None:
    spread = InitialStateSpread()
    for task in TASKS:
        start = Quad3dReference(task).state(0.0)
        xs = np.array([PLANT.sample_initial_state(np.random.default_rng(s), task) for s in range(100)])
        assert np.all(np.abs(xs[:, POS] - start[POS]) <= spread.position_m)
        assert np.all(np.abs(xs[:, VEL] - start[VEL]) <= spread.velocity_mps)
        assert np.all(np.abs(xs[:, RATE]) <= spread.rate_radps)
        np.testing.assert_allclose(np.linalg.norm(xs[:, QUAT], axis=1), 1.0, rtol=1e-15)
        assert np.all(rotations.attitude_error(xs[:, QUAT], start[QUAT]) <= math.sqrt(3) * spread.attitude_rad)
        assert np.all(xs[:, StateIdx.QW] > 0.0)
        # per seed: same seed, same state; different seeds, different states
        np.testing.assert_array_equal(xs[5], PLANT.sample_initial_state(np.random.default_rng(5), task))
        assert len({tuple(x) for x in xs}) == 100
    zero = sample_initial_state(np.random.default_rng(1), hover_state(), InitialStateSpread(0, 0, 0, 0))
    np.testing.assert_array_equal(zero, hover_state())


def test_linearisation_for_the_mpc() -> None:
    """The RK4 interval's Jacobians (through the normalisation) match central differences, and at
    hover the pair (A, B) is controllable on the 12-dimensional tangent space: the only direction
    no input reaches is the quaternion's norm, which the projection removes."""
    x, u, p, r, xn = rk4_expression(PLANT, 0.05)
    jac = ca.Function('lin', [x, u, p, r], [ca.jacobian(xn, x), ca.jacobian(xn, u)])
    step = discretize(PLANT, 0.05)
    x0 = hover_state()
    x0[QUAT] = rotations.from_euler_zyx(0.2, -0.1, 0.4)
    x0[VEL], x0[RATE] = [0.3, -0.2, 0.1], [0.4, 0.2, -0.3]
    u0 = PLANT.u_hover + np.array([0.004, -0.003, 0.002, 0.0])
    a_mat, b_mat = (np.array(m) for m in jac(x0, u0, Z6, Z6))
    def f(xx: np.ndarray, uu: np.ndarray) -> np.ndarray:
        return np.array(step(xx, uu, Z6, Z6)).ravel()

    h = 1e-6
    fd_a = np.column_stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h) for e in np.eye(NX)])
    fd_b = np.column_stack([(f(x0, u0 + 1e-7 * e) - f(x0, u0 - 1e-7 * e)) / 2e-7 for e in np.eye(NU)])
    np.testing.assert_allclose(a_mat, fd_a, atol=1e-7)
    np.testing.assert_allclose(b_mat, fd_b, rtol=1e-6, atol=1e-8)
    a_h, b_h = (np.array(m) for m in jac(hover_state(), PLANT.u_hover, Z6, Z6))
    ctrb = np.hstack([np.linalg.matrix_power(a_h, k) @ b_h for k in range(NX)])
    assert np.linalg.matrix_rank(ctrb, tol=1e-9 * np.abs(ctrb).max()) == 12
    # a normalised vector's derivative is orthogonal to it: q_next^T dq_next/d(x, u) = 0
    q_next = np.array(step(x0, u0, Z6, Z6)).ravel()[QUAT]
    np.testing.assert_allclose(q_next @ a_mat[QUAT], 0.0, atol=1e-12)
    np.testing.assert_allclose(q_next @ b_mat[QUAT], 0.0, atol=1e-12)
