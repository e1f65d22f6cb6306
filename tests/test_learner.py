"""Learner core: samples, buffer, scheduled updates, determinism (no ROS)."""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.methods import load_method, required_versions
from t2s_common.core.network import time_embedding
from t2s_common.core.network_casadi import casadi_residual
from t2s_common.core.network_torch import flatten_params
from t2s_common.core.weights import validate_weight_set
from t2s_common.plants.planar_model import NU, NX, VEL_IDX, InputIdx, PlantParams, StateIdx, accelerations, rk4_step
from t2s_learner.buffers import SampleBuffer
from t2s_learner.learner import Learner, LearnerConfig, input_normalisation, make_sample, sample_target

PLANT = PlantParams()
DT = 0.02
#: Sample sizes of the planar plant.
SIZES = {'nx': NX, 'nu': NU, 'n_target': len(VEL_IDX)}


def _learner(method: str = 't2s', seed: int = 0, **overrides) -> Learner:
    return Learner(LearnerConfig(method=load_method(method, overrides or None), dt_s=DT, seed=seed), PLANT)


def _synthetic_transitions(n: int, seed: int = 0):
    """n transitions (x_i, u_i, x_next, t_i) of the nominal plant plus a periodic a_w on ddx."""
    rng = np.random.default_rng(seed)
    lo = np.array([-1.0, -0.1, 0.5, -0.1, -0.2, -0.1])     # the initial-state box (docs/design.md)
    hi = np.array([1.0, 0.1, 1.5, 0.1, 0.2, 0.1])
    x = rng.uniform(lo, hi)
    out = []
    for i in range(n):
        t = i * DT
        u = PLANT.hover_thrust_n + rng.normal(0.0, 2e-3, size=2)
        x_next = rk4_step(x, u, DT, PLANT, a_w=0.3 * np.sin(np.pi * t) + 0.1)
        out.append((x, u, x_next, t))
        # Keep the state in the envelope: restart when it leaves.
        x = x_next if np.all(np.abs(x_next[[StateIdx.PHI, StateIdx.VPHI]]) < 1.0) else rng.uniform(lo, hi)
    return out


# ----------------------------------------------------------------------------------------------
def test_target_recovers_constant_disturbance_exactly_without_rotation():
    a_w = 0.3
    x = np.array([0.2, 0.05, 1.0, -0.02, 0.0, 0.0])
    u = np.full(2, PLANT.hover_thrust_n + 1e-3)           # T1 = T2: phi stays 0
    x_next = rk4_step(x, u, DT, PLANT, a_w=a_w)
    features, target = make_sample(x, u, x_next, 0.7, DT, PLANT)
    np.testing.assert_array_equal(features, np.concatenate([x, u, time_embedding(0.7)]))
    # phi(t) == 0 over the step, so the finite difference is exact up to rounding.
    np.testing.assert_allclose(target, [a_w, 0.0, 0.0], atol=1e-9)


def test_target_on_a_trajectory_equals_a_w_up_to_discretisation():
    """Over one step phi(t) = phi_i + vphi t + alpha t^2 / 2 (alpha constant), so with T = T1 + T2
    |target_x - a_w| = T/m |mean(sin phi(t)) - sin phi_i| <= T/m (|vphi| dt/2 + |alpha| dt^2/6),
    the same bound holds for |target_z| (cos), and target_phi = 0; plus 1e-9 for rounding."""
    a_w = 0.3
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.1, 0.3])
    rng = np.random.default_rng(3)
    worst = 0.0
    for i in range(100):
        u = PLANT.hover_thrust_n + rng.normal(0.0, 1e-4, size=2)
        x_next = rk4_step(x, u, DT, PLANT, a_w=a_w)
        _, target = make_sample(x, u, x_next, i * DT, DT, PLANT)
        thrust = u.sum()
        alpha = (u[InputIdx.T2] - u[InputIdx.T1]) * PLANT.moment_arm_m / PLANT.iyy_kgm2
        bound = thrust / PLANT.mass_kg * (abs(x[StateIdx.VPHI]) * DT / 2 + abs(alpha) * DT ** 2 / 6) + 1e-9
        assert abs(target[0] - a_w) <= bound
        assert abs(target[1]) <= bound
        assert abs(target[2]) <= 1e-9
        worst = max(worst, abs(target[0] - a_w))
        x = x_next
    assert worst > 1e-4  # the rotation really was there (the bound is not vacuous)


# ----------------------------------------------------------------------------------------------
def _fill(buffer: SampleBuffer, n: int) -> None:
    for i in range(n):
        buffer.add(np.full(6, i), np.full(2, -i), 0.02 * i, np.full(3, 10.0 * i))


def test_buffer_ring_and_latest():
    buffer = SampleBuffer(capacity=5, **SIZES)
    assert len(buffer) == 0 and len(buffer.latest(3)) == 0
    _fill(buffer, 3)
    assert len(buffer) == 3
    np.testing.assert_array_equal(buffer.latest(10).indices, [0, 1, 2])
    added = [buffer.add(np.full(6, i), np.full(2, -i), 0.02 * i, np.full(3, 10.0 * i)) for i in range(3, 12)]
    assert added == list(range(3, 12))
    assert len(buffer) == 5 and buffer.n_added == 12 and buffer.capacity == 5
    batch = buffer.latest(3)
    np.testing.assert_array_equal(batch.indices, [9, 10, 11])
    np.testing.assert_array_equal(batch.x[:, 0], [9, 10, 11])
    np.testing.assert_array_equal(batch.u[:, 1], [-9, -10, -11])
    np.testing.assert_allclose(batch.t_s, [0.18, 0.2, 0.22])
    np.testing.assert_array_equal(batch.target[:, 2], [90, 100, 110])
    np.testing.assert_array_equal(buffer.latest(100).indices, [7, 8, 9, 10, 11])
    with pytest.raises(IndexError):
        buffer.get([6])                    # overwritten
    with pytest.raises(ValueError):
        SampleBuffer(0, **SIZES)


def test_buffer_uniform_without_replacement():
    buffer = SampleBuffer(capacity=50, **SIZES)
    _fill(buffer, 120)                    # holds samples 70..119
    rng = np.random.default_rng(0)
    counts = np.zeros(120)
    for _ in range(400):
        batch = buffer.sample_uniform(20, rng)
        assert len(np.unique(batch.indices)) == 20
        assert batch.indices.min() >= 70 and batch.indices.max() <= 119
        np.testing.assert_array_equal(batch.x[:, 0], batch.indices)   # rows belong to their index
        counts[batch.indices] += 1
    assert np.all(counts[:70] == 0)
    # Each kept sample is drawn with probability 20/50: 160 expected of 400, sd ~10.
    assert counts[70:].min() > 110 and counts[70:].max() < 210
    whole = buffer.sample_uniform(500, rng)      # capped by the buffer size: a permutation
    np.testing.assert_array_equal(np.sort(whole.indices), np.arange(70, 120))
    small = SampleBuffer(capacity=10, **SIZES)
    _fill(small, 4)
    assert sorted(small.sample_uniform(128, rng).indices) == [0, 1, 2, 3]


def test_buffer_uniform_with_a_recent_share():
    buffer = SampleBuffer(capacity=50, **SIZES)
    _fill(buffer, 120)                    # holds samples 70..119
    rng = np.random.default_rng(1)
    counts = np.zeros(120)
    for _ in range(400):
        batch = buffer.sample_uniform(20, rng, recent_fraction=0.25)
        np.testing.assert_array_equal(batch.indices[:5], np.arange(115, 120))  # the newest 5, in order
        rest = batch.indices[5:]
        assert len(np.unique(rest)) == 15 and rest.min() >= 70 and rest.max() <= 114
        np.testing.assert_array_equal(batch.x[:, 0], batch.indices)
        counts[rest] += 1
    # Each older sample is drawn with probability 15/45: 133 expected of 400, sd ~9.
    assert counts[70:115].min() > 90 and counts[70:115].max() < 180
    # Fewer samples than the batch: every sample once, the newest share first.
    small = SampleBuffer(capacity=10, **SIZES)
    _fill(small, 8)
    batch = small.sample_uniform(128, rng, recent_fraction=0.25)
    assert list(batch.indices[:2]) == [6, 7] and sorted(batch.indices) == list(range(8))
    # recent_fraction 0 is exactly the plain uniform draw (same generator state, same batch).
    a = buffer.sample_uniform(20, np.random.default_rng(5))
    b = buffer.sample_uniform(20, np.random.default_rng(5), recent_fraction=0.0)
    np.testing.assert_array_equal(a.indices, b.indices)


# ----------------------------------------------------------------------------------------------
def test_learner_requires_a_network_and_lockstep_calls():
    with pytest.raises(ValueError, match='no residual network'):
        LearnerConfig(method=load_method('nominal'))
    learner = _learner('t2s')
    for x, u, x_next, t in _synthetic_transitions(3):
        i = learner.add_transition(x, u, x_next, t)
    assert i == 2
    with pytest.raises(ValueError):
        learner.update(1)                # not the newest sample
    with pytest.raises(ValueError):
        learner.add_transition(np.full(6, np.nan), np.zeros(2), np.zeros(6), 0.0)
    assert learner.n_samples == 3


def test_initial_weight_sets():
    learner = _learner('t2s')
    fast, slow = learner.initial_weight_sets()
    for ws in (fast, slow):
        validate_weight_set(ws, learner.spec, expected_method='t2s')
        assert ws.version == 0 and ws.step == -1
    assert fast.set_name == 'fast' and np.all(fast.data == 0.0)      # zero_output_init in methods.yaml
    np.testing.assert_array_equal(np.concatenate([slow.data, fast.data]), learner.flat_params())


def test_only_the_scheduled_set_changes():
    # The paper's t_f = 10, so that steps with only one of the two updates exist.
    learner = _learner('t2s', schedules={'fast': {'every_steps': 10}})
    spec = learner.spec
    fast_sl, slow_sl = spec.set_slices()['fast'], spec.set_slices()['slow']
    seen = {}
    for x, u, x_next, t in _synthetic_transitions(26):
        i = learner.add_transition(x, u, x_next, t)
        before = learner.flat_params()
        updates = learner.update(i)
        after = learner.flat_params()
        seen[i] = [u_.schedule.sets for u_ in updates]
        if i == 10:                                      # fast only
            assert seen[i] == [('fast',)]
            assert not np.array_equal(after[fast_sl], before[fast_sl])
            assert np.array_equal(after[slow_sl], before[slow_sl])
            (ws,) = updates[0].weight_sets
            assert (ws.set_name, ws.version, ws.step) == ('fast', 2, 10)
            np.testing.assert_array_equal(ws.data, after[fast_sl])
        if i == 25:                                      # slow only
            assert seen[i] == [('slow',)]
            assert np.array_equal(after[fast_sl], before[fast_sl])
            assert not np.array_equal(after[slow_sl], before[slow_sl])
            (ws,) = updates[0].weight_sets
            assert (ws.set_name, ws.version, ws.step) == ('slow', 2, 25)
        for upd in updates:
            for ws in upd.weight_sets:
                validate_weight_set(ws, spec, expected_method='t2s')
    assert seen[0] == [('fast',), ('slow',)]             # fast before slow
    assert {i for i, s in seen.items() if s} == {0, 10, 20, 25}


def test_all_parameter_update_touches_both_sets():
    learner = _learner('neural')
    (x, u, x_next, t), = _synthetic_transitions(1)
    before = learner.flat_params()
    (upd,) = learner.update(learner.add_transition(x, u, x_next, t))
    after = learner.flat_params()
    assert [ws.set_name for ws in upd.weight_sets] == ['fast', 'slow']
    assert [ws.version for ws in upd.weight_sets] == [1, 1]
    for sl in learner.spec.set_slices().values():
        assert not np.array_equal(after[sl], before[sl])
    assert upd.batch_size == 1


@pytest.mark.parametrize('method', ('t2s', 'neural'))
def test_loss_decreases_on_a_fixed_target(method):
    learner = _learner(method)
    rng = np.random.default_rng(5)
    r_true = np.array([0.3, -0.1, 0.05])
    losses = []
    for i in range(200):
        x = rng.uniform(-0.2, 0.2, size=6) + np.array([0, 0, 1, 0, 0, 0])
        u = np.full(2, PLANT.hover_thrust_n)
        # Build x_next so that the target is exactly r_true: v_next = v + dt (nominal + r_true).
        x_next = x.copy()
        x_next[list(VEL_IDX)] += DT * (accelerations(x, u, PLANT) + r_true)
        j = learner.add_transition(x, u, x_next, i * DT)
        for upd in learner.update(j):
            losses.append((upd.schedule.sets, upd.loss_before, upd.loss_after))
    # Every schedule's first updates reduce the loss on their batch (later ones jitter around the
    # Adam noise floor), and the loss ends far below where it started.
    for sets in {s for s, _, _ in losses}:
        first = [(b, a) for s, b, a in losses if s == sets][:3]
        assert all(a < b for b, a in first), (sets, first)
    assert losses[-1][2] < 0.01 * losses[0][1]
    pred = learner.predict(np.array([0, 0, 1, 0, 0, 0.0]), np.full(2, PLANT.hover_thrust_n), 199 * DT)
    np.testing.assert_allclose(pred, r_true, atol=0.05)


def test_determinism_same_seed_bit_identical():
    data = _synthetic_transitions(120, seed=1)

    def run(seed: int):
        learner = _learner('t2s', seed=seed)
        log = []
        for x, u, x_next, t in data:
            for upd in learner.update(learner.add_transition(x, u, x_next, t)):
                log.append((upd.schedule.sets, upd.loss_before, upd.loss_after,
                            [ws.data.tobytes() for ws in upd.weight_sets]))
        return learner.flat_params(), log

    flat_a, log_a = run(7)
    flat_b, log_b = run(7)
    assert flat_a.tobytes() == flat_b.tobytes()
    assert log_a == log_b
    flat_c, _ = run(8)
    assert not np.array_equal(flat_a, flat_c)


@pytest.mark.parametrize('method, expected', [('t2s', {('fast',): 200, ('slow',): 40}),
                                              ('neural', {('fast', 'slow'): 40})])
def test_update_counts_over_1000_samples(method, expected):
    learner = _learner(method)
    counts: dict[tuple[str, ...], int] = {}
    last_usable = {'fast': 0, 'slow': 0}
    for i, (x, u, x_next, t) in enumerate(_synthetic_transitions(1000, seed=2)):
        assert learner.add_transition(x, u, x_next, t) == i
        for upd in learner.update(i):
            counts[upd.schedule.sets] = counts.get(upd.schedule.sets, 0) + 1
            for ws in upd.weight_sets:
                if ws.step <= 998:                    # used from step ws.step + 1 <= 999
                    last_usable[ws.set_name] = ws.version
    assert counts == expected
    assert last_usable == required_versions(learner.config.method, 1000)


def test_rk4_target_is_exact_for_a_constant_disturbance_on_a_rotating_trajectory():
    """The 'rk4' target removes the finite difference's discretisation artefact: on the nominal
    plant + constant a_w (integrated by the same RK4), it recovers a_w to rounding while
    'finite_difference' is off by ~(T/m) vphi dt/2."""
    a_w = 0.3
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.1, 0.5])
    u = np.array([0.130, 0.134])
    x_next = rk4_step(x, u, DT, PLANT, a_w=a_w)
    fd = sample_target(x, u, x_next, DT, PLANT, 'finite_difference')
    rk = sample_target(x, u, x_next, DT, PLANT, 'rk4')
    np.testing.assert_allclose(rk, [a_w, 0.0, 0.0], atol=1e-9)
    assert abs(fd[0] - a_w) > 1e-2
    with pytest.raises(ValueError):
        sample_target(x, u, x_next, DT, PLANT, 'euler')


def test_learner_config_defaults_and_validation():
    cfg = LearnerConfig(method=load_method('t2s'))
    assert cfg.target == 'rk4' and cfg.normalize_inputs is True
    with pytest.raises(ValueError):
        LearnerConfig(method=load_method('t2s'), target='bogus')


def test_learner_uses_the_configured_target():
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.1, 0.5])
    u = np.array([0.130, 0.134])
    x_next = rk4_step(x, u, DT, PLANT, a_w=0.3)
    for mode in ('rk4', 'finite_difference'):
        learner = Learner(LearnerConfig(method=load_method('t2s'), dt_s=DT, target=mode), PLANT)
        learner.add_transition(x, u, x_next, 0.0)
        np.testing.assert_array_equal(learner.buffer.latest(1).target[0],
                                      sample_target(x, u, x_next, DT, PLANT, mode))


@pytest.mark.parametrize('method', ('t2s', 'neural', 't2s_no_time'))
def test_normalised_training_publishes_raw_coordinate_weights(method):
    """With normalize_inputs the published theta (folded layer 1) evaluated by the controller's
    CasADi network on raw inputs equals the learner's prediction, after training."""
    learner = Learner(LearnerConfig(method=load_method(method), dt_s=DT, seed=3), PLANT)
    for x, u, x_next, t in _synthetic_transitions(60, seed=2):
        learner.update(learner.add_transition(x, u, x_next, t))
    theta = learner.flat_params()
    f = casadi_residual(learner.spec)
    rng = np.random.default_rng(9)
    for _ in range(5):
        x = rng.uniform(-0.2, 0.2, size=6) + np.array([0, 0, 1, 0, 0, 0])
        u = PLANT.hover_thrust_n + rng.normal(0.0, 5e-3, size=2)
        t = float(rng.uniform(0, 20))
        r_ca = np.asarray(f(x, u, time_embedding(t, learner.spec.embed_dim), theta)).ravel()
        r_torch = learner.predict(x[None], u[None], np.array([t]))[0]
        np.testing.assert_allclose(r_ca, r_torch, rtol=1e-4, atol=1e-5)
    # The fast set is untouched by the folding; the slow set is the folded layer 1 (+ layer 2).
    fast_sl = learner.spec.set_slices()['fast']
    raw = flatten_params(learner.module, learner.spec)
    np.testing.assert_array_equal(theta[fast_sl], raw[fast_sl])


def test_normalisation_makes_thrust_visible():
    """The thrust enters layer 1 scaled by half the thrust range (not raw ~0.13 N)."""
    off, scale = input_normalisation(PLANT, 40)
    assert off[6] == off[7] == PLANT.hover_thrust_n
    np.testing.assert_allclose(scale[6:8], 0.5 * (PLANT.thrust_max_n - PLANT.thrust_min_n))
    assert np.all(scale[8:] == 1.0) and np.all(off[8:] == 0.0) and off[StateIdx.Z] == 1.0
