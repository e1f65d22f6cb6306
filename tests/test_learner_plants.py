"""The residual network and the learner for both plants: sizes from the plant, targets from its
nominal model, the delay-aligned pairing of states and commands, the FIFO + reservoir replay (no ROS).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from t2s_common.core.methods import METHODS, UpdateSchedule, load_method
from t2s_common.core.network import NetworkSpec, network_input
from t2s_common.core.network_casadi import casadi_residual, casadi_residual_jac, casadi_residual_jac_map
from t2s_common.core.network_torch import flatten_params, make_torch_module
from t2s_common.core.weights import WeightSet, validate_weight_set
from t2s_common.plants import discretize, get_plant
from t2s_common.plants.quad3d import hover_state
from t2s_common.plants.quad3d_model import StateIdx as Q
from t2s_learner.buffers import Reservoir, SampleBuffer
from t2s_learner.learner import Learner, LearnerConfig, input_normalisation, sample_target
from t2s_learner.pairing import STATE_SOURCES, Gap, Transition, TransitionPairer, pairing_delay

DT = 0.02
QUAD = get_plant('quad3d')
PLANAR = get_plant('planar')
LEARNED = [m for m in METHODS if load_method(m).network is not None]


# ------------------------------------------------------------------------------ network sizes
@pytest.mark.parametrize('name', METHODS)
def test_planar_methods_are_the_same_with_and_without_the_plant(name):
    assert load_method(name, plant='planar') == load_method(name)
    assert load_method(name, plant=PLANAR) == load_method(name)


def test_for_plant_gives_the_planar_default_network_and_hash():
    spec = load_method('t2s').network
    assert NetworkSpec.for_plant(PLANAR, (64, 64), True, 32) == spec
    assert NetworkSpec.for_plant(PLANAR, (64, 64), True, 32).arch_hash() == spec.arch_hash()
    assert (spec.nx, spec.nu, spec.n_out, spec.input_dim) == (6, 2, 3, 40)


@pytest.mark.parametrize('name', LEARNED)
def test_quad3d_networks_take_the_plant_sizes(name):
    spec = load_method(name, plant='quad3d').network
    assert (spec.nx, spec.nu, spec.n_out) == (13, 4, 6)
    assert spec.input_dim == 17 + (spec.embed_dim if spec.use_time else 0)
    assert spec.arch_hash() != load_method(name).network.arch_hash()
    assert spec == spec.with_plant(QUAD)


def test_quad3d_schedule_is_the_plant_override():
    t2s = load_method('t2s', plant='quad3d')
    assert t2s.network.embed_dim == 16 and t2s.network.hidden == (64, 64)
    fast, slow = t2s.schedules
    assert (fast.sets, fast.every_steps, fast.batch_size, fast.batch_mode, fast.iterations,
            fast.lr) == (('fast',), 2, 4, 'latest', 5, 1e-3)
    assert (slow.sets, slow.every_steps, slow.batch_size, slow.batch_mode, slow.fifo_size,
            slow.reservoir_size, slow.iterations, slow.lr) == (
        ('slow',), 50, 64, 'fifo_reservoir', 50, 50, 20, 1e-3)
    # The user's overrides go over the plant's.
    over = load_method('t2s', {'schedules': {'slow': {'reservoir_size': 80}}}, plant='quad3d')
    assert over.schedules[1].reservoir_size == 80 and over.schedules[1].fifo_size == 50


def test_fifo_reservoir_schedule_validation():
    base = dict(sets=('slow',), every_steps=50, batch_size=64, lr=1e-3, iterations=20)
    s = UpdateSchedule(batch_mode='fifo_reservoir', fifo_size=50, reservoir_size=50, **base)
    assert (s.fifo_size, s.reservoir_size) == (50, 50)
    for bad in ({'fifo_size': 0, 'reservoir_size': 5}, {'fifo_size': 5}, {'fifo_size': 5, 'reservoir_size': 1.5},
                {'fifo_size': True, 'reservoir_size': 5}):
        with pytest.raises(ValueError, match='fifo_size|reservoir_size'):
            UpdateSchedule(batch_mode='fifo_reservoir', **{**{'reservoir_size': 0}, **bad}, **base)
    with pytest.raises(ValueError, match="fifo_reservoir' only"):
        UpdateSchedule(batch_mode='uniform', fifo_size=5, **base)
    method = load_method('t2s', plant='quad3d')
    with pytest.raises(ValueError, match='smaller than the buffer capacity'):
        LearnerConfig(method=method, buffer_capacity=50)


def test_learner_refuses_a_network_of_another_plant():
    with pytest.raises(ValueError, match="load_method\\(name, plant='quad3d'\\)"):
        Learner(LearnerConfig(method=load_method('t2s'), dt_s=DT), QUAD)


@pytest.mark.parametrize('name', ('t2s', 'neural'))
def test_quad3d_torch_and_casadi_agree_and_the_jacobian_is_the_ad_one(name):
    spec = load_method(name, plant='quad3d').network
    module = make_torch_module(spec, generator=torch.Generator().manual_seed(3))
    theta = flatten_params(module, spec).astype(float)
    rng = np.random.default_rng(0)
    x, u, t = hover_state() + rng.normal(0, 0.1, 13), QUAD.u_hover + rng.normal(0, 0.01, 4), 0.7
    psi = network_input(x, u, t, dataclass_with_time(spec))[17:]
    with torch.no_grad():
        expected = module(torch.from_numpy(network_input(x, u, t, spec)[None].astype(np.float32))).numpy()[0]
    r, jac = casadi_residual_jac(spec)(x, u, psi, theta)
    np.testing.assert_allclose(np.asarray(casadi_residual(spec)(x, u, psi, theta)).ravel(), expected,
                               rtol=1e-5, atol=1e-6)
    assert jac.shape == (6, 17)
    xs, us = ca.SX.sym('x', 13), ca.SX.sym('u', 4)
    ad = ca.Function('ad', [xs, us], [ca.jacobian(casadi_residual(spec, 'SX')(xs, us, psi, theta),
                                                   ca.vertcat(xs, us))])
    np.testing.assert_allclose(np.asarray(jac), np.asarray(ad(x, u)), rtol=1e-9, atol=1e-12)
    n = 4
    xs_n, us_n = rng.normal(0, 0.1, (13, n)) + hover_state()[:, None], np.tile(u[:, None], (1, n))
    psis = np.tile(psi[:, None], (1, n))
    rb, jb = casadi_residual_jac_map(spec, n)(xs_n, us_n, psis, theta)
    assert rb.shape == (6, n) and jb.shape == (6, 17 * n)
    for k in range(n):
        rk, jk = casadi_residual_jac(spec)(xs_n[:, k], us_n[:, k], psis[:, k], theta)
        np.testing.assert_allclose(np.asarray(rb[:, k]).ravel(), np.asarray(rk).ravel(), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(jb[:, 17 * k:17 * (k + 1)]), np.asarray(jk), rtol=1e-12)


def dataclass_with_time(spec: NetworkSpec) -> NetworkSpec:
    """The same network with the time embedding (to build psi for networks without time too)."""
    return NetworkSpec.for_plant(QUAD, spec.hidden, True, spec.embed_dim)


def test_quad3d_weight_sets_round_trip_and_are_refused_by_the_planar_network():
    spec = load_method('t2s', plant='quad3d').network
    theta = np.arange(spec.n_params, dtype=np.float32) * 1e-4
    for set_name in ('fast', 'slow'):
        ws = WeightSet.from_params(spec, set_name, theta, 1, 10, 't2s')
        back = WeightSet.from_layout(ws.layout_dims(), ws.data)
        validate_weight_set(back, spec, expected_method='t2s')
        assert back.tensors == tuple(spec.set_layout(set_name))
        with pytest.raises(ValueError, match='arch'):
            validate_weight_set(back, load_method('t2s').network)
    fast = WeightSet.from_params(spec, 'fast', theta, 1, 10, 't2s')
    assert fast.tensors == (('layer3.weight', (6, 64)), ('layer3.bias', (6,)))


# ------------------------------------------------------------------------------ targets
def test_quad3d_hover_transition_has_zero_target():
    x = hover_state((0.3, -0.2, 1.0))
    x_next = QUAD.nominal_step(x[None], QUAD.u_hover[None], DT)[0]
    np.testing.assert_array_equal(x_next, x)              # the nominal vehicle stays put
    for mode in ('rk4', 'finite_difference'):
        np.testing.assert_array_equal(sample_target(x, QUAD.u_hover, x_next, DT, QUAD, mode), np.zeros(6))


def test_quad3d_perfect_nominal_transition_has_zero_rk4_target_anywhere():
    rng = np.random.default_rng(4)
    x = hover_state() + np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 0.1, 4),
                                        rng.normal(0, 0.5, 3), rng.normal(0, 1.0, 3)])
    x[Q.QW:Q.QZ + 1] /= np.linalg.norm(x[Q.QW:Q.QZ + 1])
    u = QUAD.u_hover + rng.normal(0, 0.005, 4)
    target = sample_target(x, u, QUAD.nominal_step(x[None], u[None], DT)[0], DT, QUAD, 'rk4')
    np.testing.assert_allclose(target, np.zeros(6), atol=1e-9)
    assert np.linalg.norm(sample_target(x, u, QUAD.nominal_step(x[None], u[None], DT)[0], DT, QUAD,
                                        'finite_difference')) > 1e-3  # the change over the interval


def test_quad3d_constant_extra_acceleration_is_recovered_exactly_in_rk4_mode():
    """A constant extra [a (3), alpha (3)] on a level vehicle turning about z only: the nominal
    accelerations stay constant over the interval, so the rk4 target is exactly the extra."""
    extra = np.array([0.4, -0.3, 0.7, 0.0, 0.0, 2.5])
    truth = discretize(QUAD, DT)
    x = hover_state((0.5, 0.2, 1.1))
    x[Q.VX:Q.VZ + 1] = (0.3, -0.1, 0.2)
    x[Q.WZ] = 0.8
    u = np.full(4, 0.07)
    x_next = np.asarray(truth(x, u, QUAD.nominal_stage_params(), extra)).ravel()
    np.testing.assert_allclose(sample_target(x, u, x_next, DT, QUAD, 'rk4'), extra, rtol=1e-9, atol=1e-9)
    # The finite difference agrees here (the nominal acceleration is constant over the interval).
    np.testing.assert_allclose(sample_target(x, u, x_next, DT, QUAD, 'finite_difference'), extra,
                               rtol=1e-6, atol=1e-6)


def test_quad3d_input_normalisation_centres_on_hover():
    spec = load_method('t2s', plant='quad3d').network
    off, scale = input_normalisation(QUAD, spec.input_dim)
    np.testing.assert_array_equal(off[:13], hover_state((0.0, 0.0, 1.0)))
    np.testing.assert_array_equal(off[13:17], QUAD.u_hover)
    np.testing.assert_allclose(scale[13:17], 0.5 * (QUAD.u_max - QUAD.u_min))
    assert np.all(off[17:] == 0) and np.all(scale[:13] == 1) and np.all(scale[17:] == 1)


# ------------------------------------------------------------------------------ delay alignment
def _rollout(n: int, extra: np.ndarray, seed: int = 0):
    """Truth states x_0..x_n of the quad3d nominal model plus ``extra`` under collective commands
    that change every step (no torque: the vehicle stays level), and the commands u_0..u_{n-1}."""
    rng = np.random.default_rng(seed)
    truth = discretize(QUAD, DT)
    xs = [hover_state()]
    us = [np.full(4, QUAD.u_hover[0] * rng.uniform(0.8, 1.2)) for _ in range(n)]
    for u in us:
        xs.append(np.asarray(truth(xs[-1], u, QUAD.nominal_stage_params(), extra)).ravel())
    return np.array(xs), np.array(us)


def _messages(xs: np.ndarray, delay: int) -> list[np.ndarray]:
    """State messages m_k = x_{k-d} (x_0 before the delay line has filled)."""
    return [xs[max(k - delay, 0)] for k in range(len(xs))]


@pytest.mark.parametrize('delay', (0, 1, 3))
def test_pairer_pairs_message_k_with_the_command_of_step_k_minus_d(delay):
    xs, us = _rollout(12, np.zeros(6))
    msgs = _messages(xs, delay)
    pairer = TransitionPairer(delay, DT)
    out = []
    # Commands before states, states out of order: the pairer waits for each complete sample.
    for k in range(len(us)):
        assert pairer.add_command(k, us[k]) is None
    for k in reversed(range(len(msgs))):
        assert pairer.add_state(k, msgs[k]) is None
    while (item := pairer.pop(0.0)) is not None:
        out.append(item)
    assert [t.step for t in out] == list(range(delay, len(msgs) - 1))
    for t in out:
        assert isinstance(t, Transition)
        j = t.step - delay
        np.testing.assert_array_equal(t.x, xs[j])
        np.testing.assert_array_equal(t.u, us[j])
        np.testing.assert_array_equal(t.x_next, xs[j + 1])
        assert t.t_s == j * DT


def test_delay_aligned_samples_recover_a_constant_extra_acceleration_and_misaligned_do_not():
    extra = np.array([0.3, -0.2, 0.5, 0.0, 0.0, 1.0])
    xs, us = _rollout(30, extra, seed=1)
    msgs = _messages(xs, 1)
    pairer = TransitionPairer(1, DT)
    for k in range(len(us)):
        pairer.add_command(k, us[k])
        pairer.add_state(k, msgs[k])
    pairer.add_state(len(us), msgs[len(us)])
    targets, wrong = [], []
    while (t := pairer.pop(0.0)) is not None:
        targets.append(sample_target(t.x, t.u, t.x_next, DT, QUAD, 'rk4'))
        wrong.append(sample_target(t.x, us[t.step], t.x_next, DT, QUAD, 'rk4'))  # ignores the delay
    np.testing.assert_allclose(np.array(targets), np.tile(extra, (len(targets), 1)), rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.array(wrong) - extra)) > 1.0   # the collective thrust steps, ~m/s^2


def test_estimates_pair_each_with_the_command_applied_over_their_step():
    """An estimate is of its own step (the filter removed the sensor's delay): sample k pairs e_k,
    u_k and e_{k+1} at k dt, and only that pairing gives the extra acceleration back."""
    assert STATE_SOURCES == ('sensor', 'estimate')
    assert pairing_delay('sensor', 3) == 3 and pairing_delay('estimate', 3) == 0
    with pytest.raises(ValueError, match='state_source'):
        pairing_delay('truth', 1)
    extra = np.array([0.3, -0.2, 0.5, 0.0, 0.0, 1.0])
    xs, us = _rollout(20, extra, seed=2)
    estimates = list(xs)                       # e_k: the state of step k itself
    pairer = TransitionPairer(pairing_delay('estimate', 1), DT)
    for k in range(len(us)):
        pairer.add_state(k, estimates[k])
        pairer.add_command(k, us[k])
    pairer.add_state(len(us), estimates[len(us)])
    out = []
    while (t := pairer.pop(0.0)) is not None:
        out.append(t)
    assert [t.step for t in out] == list(range(len(us)))
    for t in out:
        np.testing.assert_array_equal(t.x, xs[t.step])
        np.testing.assert_array_equal(t.u, us[t.step])
        np.testing.assert_array_equal(t.x_next, xs[t.step + 1])
        assert t.t_s == t.step * DT
    targets = np.array([sample_target(t.x, t.u, t.x_next, DT, QUAD, 'rk4') for t in out])
    np.testing.assert_allclose(targets, np.tile(extra, (len(out), 1)), rtol=1e-9, atol=1e-9)
    # the sensor's pairing (the command one step earlier) is wrong for estimates
    wrong = np.array([sample_target(t.x, us[max(t.step - 1, 0)], t.x_next, DT, QUAD, 'rk4')
                      for t in out[1:]])
    assert np.max(np.abs(wrong - extra)) > 1.0


def test_pairer_refuses_late_messages_and_skips_a_lost_sample_after_the_timeout():
    pairer = TransitionPairer(1, DT, gap_timeout_s=0.5)
    x, u = np.zeros(13), np.ones(4)
    assert pairer.add_state(0, x) is None                       # before the first sample: dropped
    assert 0 not in pairer.states
    for k in (1, 2, 3):
        pairer.add_state(k, x + k)
    pairer.add_command(0, u)
    pairer.add_command(2, 2 * u)                                # the command of step 1 is lost
    first = pairer.pop(0.0)
    assert isinstance(first, Transition) and first.step == 1
    assert 'its sample is done' in pairer.add_state(1, x)
    assert 'its sample is done' in pairer.add_command(0, u)
    assert pairer.pop(0.0) is None                              # sample 2 waits for command 1
    assert pairer.pop(0.4) is None
    assert pairer.pop(0.5) is None                              # no later sample complete yet
    pairer.add_state(4, x + 4)
    pairer.add_command(3, 3 * u)
    assert pairer.pop(1.0) is None                              # starts the wait for sample 2
    gap = pairer.pop(1.6)
    assert gap == Gap(missing=2, resume=3)
    t = pairer.pop(1.6)
    assert t.step == 3 and np.all(t.u == 2 * u) and t.t_s == 2 * DT
    assert pairer.commands.keys() == {3} and pairer.states.keys() == {4}


# ------------------------------------------------------------------------------ reservoir
def test_reservoir_keeps_every_offered_sample_with_equal_probability():
    capacity, n, trials = 10, 60, 3000
    counts = np.zeros(n)
    for seed in range(trials):
        res = Reservoir(capacity, np.random.default_rng(seed), nx=1, nu=1, n_target=1)
        for i in range(n):
            res.offer(i, np.array([i]), np.array([0.0]), 0.0, np.array([0.0]))
        kept = res.indices()
        assert len(kept) == capacity and len(set(kept)) == capacity and res.n_seen == n
        counts[kept] += 1
    p = capacity / n
    expected = trials * p
    sigma = np.sqrt(trials * p * (1 - p))
    assert np.max(np.abs(counts - expected)) < 4.5 * sigma           # no sample favoured
    chi2 = np.sum((counts - expected) ** 2) / (expected * (1 - p))
    assert chi2 < n + 6 * np.sqrt(2 * n)                             # chi-square, ~n degrees of freedom
    # The early (first capacity) and late samples alike: no age bias.
    assert abs(counts[:capacity].mean() - counts[-capacity:].mean()) < 4 * sigma * np.sqrt(2 / capacity)


def test_reservoir_is_seeded_and_keeps_the_sample_data():
    def fill(seed):
        res = Reservoir(5, np.random.default_rng(seed), nx=2, nu=1, n_target=1)
        for i in range(40):
            res.offer(i, np.array([i, -i]), np.array([2.0 * i]), 0.1 * i, np.array([3.0 * i]))
        return res
    a, b, c = fill(7), fill(7), fill(8)
    np.testing.assert_array_equal(a.indices(), b.indices())
    assert not np.array_equal(a.indices(), c.indices())
    batch = a.sample(5, np.random.default_rng(0))
    i = batch.indices.astype(float)
    np.testing.assert_array_equal(batch.x, np.stack([i, -i], axis=1))
    np.testing.assert_array_equal(batch.u[:, 0], 2 * i)
    np.testing.assert_allclose(batch.t_s, 0.1 * i)
    np.testing.assert_array_equal(batch.target[:, 0], 3 * i)
    with pytest.raises(ValueError):
        Reservoir(0, np.random.default_rng(0), nx=1, nu=1, n_target=1)


def test_fifo_reservoir_batch_is_half_recent_half_older():
    buffer = SampleBuffer(capacity=200, nx=1, nu=1, n_target=1)
    res = Reservoir(50, np.random.default_rng(1), nx=1, nu=1, n_target=1)
    fifo = 40
    for i in range(150):
        buffer.add(np.array([i]), np.array([0.0]), 0.0, np.array([0.0]))
        if i >= fifo:
            b = buffer.get(np.array([i - fifo]))
            res.offer(int(b.indices[0]), b.x[0], b.u[0], 0.0, b.target[0])
    batch = buffer.sample_fifo_reservoir(64, np.random.default_rng(2), fifo, res)
    assert len(batch) == 64 and len(set(batch.indices)) == 64
    recent, older = batch.indices[:32], batch.indices[32:]
    assert np.all(recent >= 150 - fifo) and np.all(older < 150 - fifo)
    assert set(older) <= set(res.indices())
    np.testing.assert_array_equal(batch.x[:, 0], batch.indices)
    # Early on the reservoir is short: the FIFO gives the rest.
    small = SampleBuffer(capacity=200, nx=1, nu=1, n_target=1)
    for i in range(10):
        small.add(np.array([i]), np.array([0.0]), 0.0, np.array([0.0]))
    empty = Reservoir(30, np.random.default_rng(0), nx=1, nu=1, n_target=1)
    early = small.sample_fifo_reservoir(64, np.random.default_rng(2), fifo, empty)
    assert sorted(early.indices) == list(range(10))
    short = Reservoir(20, np.random.default_rng(0), nx=1, nu=1, n_target=1)
    for i in range(20):
        short.offer(i, np.array([i]), np.array([0.0]), 0.0, np.array([0.0]))
    mixed = buffer.sample_fifo_reservoir(64, np.random.default_rng(3), fifo, short)
    assert len(mixed) == 60 and np.sum(mixed.indices < 20) == 20   # all 20 old, 40 from the FIFO


def test_learner_feeds_the_reservoir_with_the_samples_that_leave_the_fifo():
    method = load_method('t2s', plant='quad3d')
    learner = Learner(LearnerConfig(method=method, dt_s=DT, seed=5), QUAD)
    assert learner.reservoir(0) is None
    res = learner.reservoir(1)
    x = hover_state()
    for k in range(120):
        learner.add_transition(x, QUAD.u_hover, x, k * DT)
    assert res.n_seen == 120 - 50 and len(res) == 50
    assert np.all(res.indices() < 70)


# ------------------------------------------------------------------------------ quad3d learning
def test_quad3d_learner_reduces_its_loss_and_publishes_raw_coordinate_weights():
    extra = np.array([0.3, -0.2, 0.5, 0.0, 0.0, 1.0])
    xs, us = _rollout(101, extra, seed=2)
    method = load_method('t2s', plant='quad3d')
    # the fit alone: the loss the updates report is the fit's, not that of the Jacobian penalties
    learner = Learner(LearnerConfig(method=method, dt_s=DT, seed=1, jacobian_penalty=0.0,
                                    input_jacobian_penalty=0.0), QUAD)
    ups = []
    for k in range(len(us)):
        i = learner.add_transition(xs[k], us[k], xs[k + 1], k * DT)
        ups += learner.update(i)
    fast = [u for u in ups if u.schedule.sets == ('fast',)]
    slow = [u for u in ups if u.schedule.sets == ('slow',)]
    assert len(fast) == 51 and len(slow) == 3
    assert all(u.loss_after < u.loss_before for u in slow + fast[:10])
    assert [u.batch_size for u in slow] == [1, 51, 64]          # FIFO + reservoir: 32 + 32 at 100
    assert max(u.loss_before for u in fast[-10:]) < 0.01 * fast[0].loss_before
    flat = learner.flat_params()
    spec = learner.spec
    for ws in ups[-1].weight_sets:
        validate_weight_set(ws, spec, expected_method='t2s')
    psi = network_input(xs[5], us[5], 5 * DT, spec)[17:]
    r = np.asarray(casadi_residual(spec)(xs[5], us[5], psi, flat.astype(float))).ravel()
    np.testing.assert_allclose(r, learner.predict(xs[5], us[5], 5 * DT), rtol=1e-4, atol=1e-5)
