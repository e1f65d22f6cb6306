"""PyBullet plant against the analytic model of ``planar_model.py`` (no ROS).

PyBullet integrates with semi-implicit (symplectic) Euler: ``v += a dt; q += v dt``. So the body is
checked against that integration of :func:`model.accelerations` at the physics rate to round-off
over several control steps, and against :func:`model.rk4_step`: exactly in hover, and in free fall
with velocities exact and positions off by exactly the integrator's bias ``g dt_phys T_ctrl / 2``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from t2s_common.plants.planar_disturbance import Disturbance, make_disturbance_config
from t2s_common.plants.planar_model import VEL_IDX, PlantParams, StateIdx, accelerations, rk4_step
from t2s_sim.sim_base import SimConfig
from t2s_sim.simulator import (
    INITIAL_STATE_HIGH,
    INITIAL_STATE_LOW,
    Simulator,
    StepResult,
    sample_initial_state,
)

PLANT = PlantParams()
CONFIG = SimConfig()
DT_PHYS = CONFIG.physics_dt_s
DT_CTRL = CONFIG.control_dt_s
HOVER = PLANT.hover_thrust_n
POS = [int(StateIdx.X), int(StateIdx.Z), int(StateIdx.PHI)]
VEL = [int(i) for i in VEL_IDX]


def _sim(kind: str = 'none', seed: int = 0, config: SimConfig = CONFIG,
         plant: PlantParams = PLANT, **overrides) -> Simulator:
    dist = Disturbance(make_disturbance_config(kind, 'scaled', **overrides),
                       np.random.default_rng(seed))
    return Simulator(config, plant, dist)


@pytest.fixture
def sim():
    s = _sim()
    yield s
    s.close()


def _symplectic_euler(x: np.ndarray, u: np.ndarray, n: int, dt: float, a_w: float = 0.0,
                      mass_kg: float | None = None) -> np.ndarray:
    """``n`` steps of semi-implicit Euler of the model (PyBullet's integration scheme)."""
    x = x.copy()
    for _ in range(n):
        x[VEL] += dt * accelerations(x, u, PLANT, a_w, mass_kg)
        x[POS] += dt * x[VEL]
    return x


def _rk4(x: np.ndarray, u: np.ndarray, n: int, dt: float, a_w: float = 0.0) -> np.ndarray:
    for _ in range(n):
        x = rk4_step(x, u, dt, PLANT, a_w)
    return x


def test_config() -> None:
    assert (CONFIG.physics_rate_hz, CONFIG.control_rate_hz, CONFIG.duration_s, CONFIG.gui) == (
        250.0, 50.0, 20.0, False)
    assert (CONFIG.substeps, CONFIG.n_steps) == (5, 1000)
    assert SimConfig(physics_rate_hz=50.0).substeps == 1
    assert SimConfig(duration_s=0.1).n_steps == 5


@pytest.mark.parametrize('field, value', [
    ('physics_rate_hz', 260.0), ('physics_rate_hz', 25.0), ('physics_rate_hz', math.nan),
    ('control_rate_hz', 0.0), ('duration_s', -1.0)])
def test_config_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        SimConfig(**{field: value})


def test_sample_initial_state() -> None:
    x0 = sample_initial_state(np.random.default_rng(42))
    ref = np.random.default_rng(42)
    expected = [ref.uniform(lo, hi) for lo, hi in zip(INITIAL_STATE_LOW, INITIAL_STATE_HIGH)]
    assert x0.shape == (6,)
    assert np.array_equal(x0, expected)
    many = np.array([sample_initial_state(np.random.default_rng(s)) for s in range(200)])
    assert np.all(many >= INITIAL_STATE_LOW) and np.all(many <= INITIAL_STATE_HIGH)
    np.testing.assert_array_equal(INITIAL_STATE_LOW, [-1.0, -0.1, 0.5, -0.1, -0.2, -0.1])
    np.testing.assert_array_equal(INITIAL_STATE_HIGH, [1.0, 0.1, 1.5, 0.1, 0.2, 0.1])


def test_reset_and_state(sim: Simulator) -> None:
    x0 = np.array([0.3, -0.05, 1.2, 0.07, 0.15, -0.08])
    sim.reset(x0)
    assert np.array_equal(sim.state(), x0)
    assert (sim.t_s, sim.step_index, sim.done) == (0.0, 0, False)
    with pytest.raises(ValueError):
        sim.reset(np.zeros(5))
    with pytest.raises(ValueError):
        sim.reset(np.full(6, np.nan))


def test_hover_matches_rk4(sim: Simulator) -> None:
    x0 = np.array([0.2, 0.0, 1.0, 0.0, 0.0, 0.0])
    sim.reset(x0)
    u = np.array([HOVER, HOVER])
    for _ in range(5):
        res = sim.step(u)
    expected = _rk4(x0, u, 5 * CONFIG.substeps, DT_PHYS)
    assert np.max(np.abs(res.state - expected)) < 1e-12


def test_free_fall_matches_rk4(sim: Simulator) -> None:
    """Velocities exact; positions carry the symplectic-Euler bias g dt_phys T / 2 (3.9e-4 m)."""
    # The minimum thrust is 0.0563 N per side, so free fall = both rotors at their minimum (no
    # torque) and a downward net acceleration; a tilt makes x and z both accelerate.
    x0 = np.array([0.0, 0.05, 1.0, -0.02, 0.1, 0.0])
    sim.reset(x0)
    u = PLANT.u_min
    res = sim.step(u)
    expected = _rk4(x0, u, CONFIG.substeps, DT_PHYS)
    err = res.state - expected
    assert np.max(np.abs(err[VEL])) < 1e-12
    assert err[StateIdx.PHI] == 0.0
    acc = accelerations(x0, u, PLANT)
    bias = acc[:2] * DT_PHYS * DT_CTRL / 2.0  # (ddx, ddz) dt T / 2
    np.testing.assert_allclose(err[[StateIdx.X, StateIdx.Z]], bias, rtol=1e-9, atol=1e-15)
    assert abs(err[StateIdx.Z]) < 4e-4


def test_gravity_alone() -> None:
    """With zero thrust (lower bound 0) the body falls at exactly g."""
    with _sim(plant=dataclasses.replace(PLANT, thrust_min_n=0.0)) as s:
        s.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.3, 0.0]))
        res = s.step(np.zeros(2))
    assert res.state[StateIdx.VZ] / DT_CTRL == pytest.approx(-PLANT.gravity_mps2, rel=1e-12)
    assert abs(res.state[StateIdx.VX]) < 1e-15 and res.state[StateIdx.VPHI] == 0.0


def test_general_motion_matches_symplectic_euler() -> None:
    """Tilted, spinning, asymmetric thrust and a disturbance, over 10 control steps.

    Also guards against PyBullet's stale link transform after stepSimulation: a LINK_FRAME thrust
    mapped with the previous substep's pitch is off by ~1e-2 m/s in vx here.
    """
    with _sim('linear', noise_std=0.0, slope=5.0) as s:
        x0 = np.array([0.4, -0.1, 0.8, 0.1, 0.2, -0.1])
        s.reset(x0)
        x_ref = x0.copy()
        u = np.array([0.12, 0.14])
        for _ in range(10):
            res = s.step(u)
            x_ref = _symplectic_euler(x_ref, u, CONFIG.substeps, DT_PHYS, a_w=res.a_w)
        assert np.max(np.abs(res.state - x_ref)) < 1e-12
        rk4 = x0.copy()
        s.reset(x0)
        for _ in range(10):
            res = s.step(u)
            rk4 = _rk4(rk4, u, CONFIG.substeps, DT_PHYS, a_w=res.a_w)
        assert np.max(np.abs(res.state[VEL] - rk4[VEL])) < 1e-3


def test_pitch_from_differential_thrust(sim: Simulator) -> None:
    sim.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    t1, t2 = HOVER - 0.005, HOVER + 0.005
    res = sim.step(np.array([t1, t2]))
    ddphi = res.state[StateIdx.VPHI] / DT_CTRL
    assert ddphi > 0.0
    assert ddphi == pytest.approx((t2 - t1) * PLANT.moment_arm_m / PLANT.iyy_kgm2, rel=1e-12)
    assert res.state[StateIdx.PHI] > 0.0
    # The total thrust still balances gravity at phi = 0 (first substep), and the tilt toward +x
    # then pushes +x.
    assert res.state[StateIdx.VX] > 0.0


def test_tilted_thrust_accelerates_along_x(sim: Simulator) -> None:
    phi = 0.2
    sim.reset(np.array([0.5, 0.0, 1.0, 0.0, phi, 0.0]))
    u = np.array([0.15, 0.15])
    res = sim.step(u)
    assert res.state[StateIdx.PHI] == phi and res.state[StateIdx.VPHI] == 0.0
    assert res.state[StateIdx.VX] / DT_CTRL == pytest.approx(
        math.sin(phi) * u.sum() / PLANT.mass_kg, rel=1e-12)
    assert res.state[StateIdx.VZ] / DT_CTRL == pytest.approx(
        math.cos(phi) * u.sum() / PLANT.mass_kg - PLANT.gravity_mps2, rel=1e-12)


def test_disturbance_force_along_world_x() -> None:
    with _sim('periodic', seed=1, amplitude=0.5, period_s=4.0) as s:
        phi = -0.15
        s.reset(np.array([0.7, 0.0, 1.3, 0.0, phi, 0.0]))
        u = np.array([0.13, 0.13])
        for _ in range(3):
            v0 = s.state()
            res = s.step(u)
            ddx = (res.state[StateIdx.VX] - v0[StateIdx.VX]) / DT_CTRL
            assert ddx == pytest.approx(math.sin(phi) * u.sum() / PLANT.mass_kg + res.a_w,
                                        rel=1e-12)
            assert res.state[StateIdx.VPHI] == 0.0  # through the centre of mass: no torque
            assert res.a_w != res.a_w_deterministic


def test_a_w_sampled_once_per_step_at_its_start_time() -> None:
    with _sim('linear', seed=7) as s:
        s.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
        twin = Disturbance(make_disturbance_config('linear', 'scaled'), np.random.default_rng(7))
        for k in range(4):
            res = s.step(np.array([HOVER, HOVER]))
            assert (res.step, res.t_s) == (k, k * DT_CTRL)
            assert res.a_w_deterministic == twin.deterministic(k / 50.0)
            assert res.a_w == twin.sample(k / 50.0)


def test_payload_switches_the_mass_and_keeps_the_inertia() -> None:
    with _sim('payload', payload_time_s=0.04, noise_std=0.0) as s:
        s.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
        u = np.array([HOVER, HOVER])
        masses = [s.step(u).mass_kg for _ in range(2)]
        assert masses == [PLANT.mass_kg, PLANT.mass_kg]
        assert s.mass_kg == PLANT.mass_kg
        v0 = s.state()
        res = s.step(u)  # t = 0.04 s: payload on
        assert res.mass_kg == pytest.approx(1.2 * PLANT.mass_kg, rel=1e-15)
        ddz = (res.state[StateIdx.VZ] - v0[StateIdx.VZ]) / DT_CTRL
        assert ddz == pytest.approx(u.sum() / (1.2 * PLANT.mass_kg) - PLANT.gravity_mps2,
                                    rel=1e-12)
        v0 = s.state()
        res = s.step(np.array([HOVER - 0.005, HOVER + 0.005]))
        ddphi = (res.state[StateIdx.VPHI] - v0[StateIdx.VPHI]) / DT_CTRL
        assert ddphi == pytest.approx(0.01 * PLANT.moment_arm_m / PLANT.iyy_kgm2, rel=1e-12)
        s.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
        assert s.mass_kg == PLANT.mass_kg


def test_clipping_is_reported(sim: Simulator) -> None:
    sim.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    res = sim.step(np.array([HOVER, HOVER]))
    assert not res.clipped and np.array_equal(res.applied_u, [HOVER, HOVER])
    res = sim.step(np.array([0.5, 0.0]))
    assert res.clipped
    assert np.array_equal(res.applied_u, [PLANT.thrust_max_n, PLANT.thrust_min_n])
    res = sim.step([PLANT.thrust_min_n, PLANT.thrust_max_n])  # the bounds themselves are fine
    assert not res.clipped


@pytest.mark.parametrize('u', [[np.nan, 0.1], [0.1, np.inf], [0.1], [0.1, 0.1, 0.1], []])
def test_invalid_command_raises_and_changes_nothing(sim: Simulator, u: list[float]) -> None:
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    sim.reset(x0)
    with pytest.raises(ValueError):
        sim.step(np.array(u))
    assert sim.step_index == 0 and np.array_equal(sim.state(), x0)


def test_time_and_done() -> None:
    with _sim(config=SimConfig(duration_s=0.1)) as s:
        s.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
        results = []
        while not s.done:
            results.append(s.step(np.array([HOVER, HOVER])))
        assert [r.step for r in results] == [0, 1, 2, 3, 4]
        assert [r.t_s for r in results] == [k / 50.0 for k in range(5)]
        assert s.step_index == 5 and s.t_s == pytest.approx(0.1)
        assert isinstance(results[0], StepResult)
        with pytest.raises(dataclasses.FrozenInstanceError):
            results[0].step = 3  # type: ignore[misc]


def test_determinism_same_seed() -> None:
    def run(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        with _sim('periodic', seed=seed) as s:
            s.reset(sample_initial_state(rng))
            out = []
            for k in range(50):
                u = np.array([HOVER + 0.002 * math.sin(0.3 * k), HOVER - 0.001])
                out.append(s.step(u).state)
            return np.array(out)
    a, b = run(42), run(42)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(43))


def test_simulators_are_independent() -> None:
    with _sim() as a, _sim() as b:
        assert a.physics_client_id != b.physics_client_id
        x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        a.reset(x0)
        b.reset(x0)
        a.step(np.array([0.2, 0.2]))
        assert np.array_equal(b.state(), x0)
        b.close()
        b.close()  # idempotent
        a.step(np.array([0.2, 0.2]))
