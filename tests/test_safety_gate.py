"""Safety gate of learned updates and the nominal fallback (t2s_controller.safety, ROS-free).

The genuine updates come from the real learner flying the real controller on the simulator for a few
seconds in the reference loop; the harmful ones are built from them as a careless or hostile
node would: the latest fast set scaled up, a network trained on shuffled targets.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from safety_support import DT, PLANT, Flight, fly, forged, latest, shuffled_target_weights

from t2s_common.core.methods import load_method
from t2s_common.core.network import network_input, time_embedding
from t2s_common.core.network_casadi import casadi_residual
from t2s_common.core.weights import WeightSet
from t2s_common.plants import get_plant
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_controller.controller import Controller
from t2s_controller.factory import mpc_config_for, safety_config_from_params
from t2s_controller.mpc import MpcConfig, MpcResult
from t2s_controller.safety import (
    FlightMonitor,
    SafetyConfig,
    SampleWindow,
    UpdateGate,
    probe_inputs,
    residual_forward,
    residual_plant,
)
from t2s_learner.learner import sample_target


@pytest.fixture(scope='module')
def flight() -> Flight:
    return fly()


# ------------------------------------------------------------------------------ evaluation
def test_numpy_forward_matches_the_casadi_residual(flight):
    spec = flight.controller.method.network
    theta = flight.controller.mpc.weights()
    rng = np.random.default_rng(0)
    f = casadi_residual(spec)
    for _ in range(5):
        x, u, t = rng.normal(size=6), rng.uniform(0.06, 0.29, 2), float(rng.uniform(0, 20))
        expected = np.array(f(x, u, time_embedding(t, spec.embed_dim), theta)).ravel()
        got = residual_forward(spec, theta, network_input(x, u, t, spec)[None, :])[0]
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


def test_the_window_holds_the_learners_targets_of_consecutive_steps_only():
    spec = load_method('t2s').network
    plant = residual_plant(PlanarPlant(params=PLANT))
    window = SampleWindow(plant, spec, DT, capacity=3)
    rng = np.random.default_rng(1)
    xs = rng.normal(0, 0.1, (6, 6))
    u = np.full(2, PLANT.hover_thrust_n)
    for k in range(4):
        window.add(xs[k], u, k * DT)
    assert len(window) == 3
    window.add(xs[4], u, 6 * DT)      # a skipped state: no transition 3 -> 4
    assert len(window) == 3
    window.add(xs[5], u, 7 * DT)
    inputs, targets = window.arrays()
    assert inputs.shape == (3, spec.input_dim) and targets.shape == (3, 3)
    np.testing.assert_allclose(targets[-1], sample_target(xs[4], u, xs[5], DT, PLANT, 'rk4'))
    np.testing.assert_allclose(inputs[-1], network_input(xs[4], u, 6 * DT, spec))


# ------------------------------------------------------------------------------ the gate
def test_genuine_updates_pass_and_the_reference_loop_numbers_hold(flight):
    """Every genuine update of 120 steps passed (fly() asserts it); nothing was rejected."""
    ctrl = flight.controller
    assert len(flight.genuine) > 20
    assert ctrl.gate_refusals == 0 and ctrl.fallbacks == 0 and not ctrl.fallback


@pytest.mark.parametrize('factor', [30.0, 1000.0])
def test_a_scaled_up_fast_set_is_rejected_and_does_not_move_the_version(flight, factor):
    ctrl = flight.controller
    before = dict(ctrl.versions), ctrl.gate_refusals, ctrl.mpc.weights()
    version = ctrl.versions['fast'] + 1                # the next one: judged on its numbers
    bogus = forged(latest(flight, 'fast'), latest(flight, 'fast').data * factor, version)
    reason = ctrl.offer(bogus)
    assert reason is not None and reason.startswith('safety gate:')
    assert ('envelope' in reason) if factor == 1000.0 else ('worse than the weights in use' in reason)
    assert ctrl.gate_refusals == before[1] + 1
    assert f'fast version {version}' in ctrl.last_gate_rejection
    ctrl.apply_queued()
    assert ctrl.versions == before[0]
    np.testing.assert_array_equal(ctrl.mpc.weights(), before[2])
    # the genuine learner's next version is still newer than what the controller expects
    nxt = forged(latest(flight, 'fast'), latest(flight, 'fast').data, ctrl.versions['fast'] + 1)
    assert ctrl.offer(nxt) is None
    ctrl.apply_queued()
    assert ctrl.versions['fast'] == before[0]['fast'] + 1


def test_weights_trained_on_shuffled_targets_are_rejected(flight):
    """A second learner on the same transitions, its targets shuffled across samples; it publishes
    both of its sets with versions far ahead."""
    ctrl = flight.controller
    before = ctrl.gate_refusals, dict(ctrl.versions)
    for ws in shuffled_target_weights(flight, version=max(ctrl.versions.values()) + 1):
        reason = ctrl.offer(ws)
        assert reason is not None and 'worse than the weights in use' in reason, reason
    assert ctrl.gate_refusals == before[0] + 2 and ctrl.versions == before[1]


def test_a_version_far_ahead_is_refused_while_updates_flow_and_followed_after_a_pause(flight):
    """Even harmless weights (a copy of the genuine ones) with a spoofed version far ahead would
    lock the genuine learner out; a restarted learner (versions offset) is followed once the
    updates paused."""
    ctrl = Controller(MpcConfig(), PLANT, load_method('t2s'), 'stabilization', 20.0)
    genuine = flight.genuine
    for ws in flight.learner.initial_weight_sets():
        assert ctrl.offer(ws) is None
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for k in range(10):
        ctrl.solve(x, k * DT)
    fast = [ws for ws in genuine if ws.set_name == 'fast']
    assert ctrl.offer(forged(fast[0], fast[0].data, 1)) is None
    reason = ctrl.offer(forged(fast[0], fast[0].data, 1_000_000))
    assert reason is not None and 'jumps' in reason and ctrl.gate_refusals == 1
    assert ctrl.offer(forged(fast[0], fast[0].data, 2)) is None     # the genuine learner goes on
    for k in range(10, 10 + ctrl.safety.window):                     # the updates pause
        ctrl.solve(x, k * DT)
    assert ctrl.offer(forged(fast[0], fast[0].data, 1000)) is None   # a restarted learner
    ctrl.stop_waiting()
    assert ctrl.offer(forged(fast[0], fast[0].data, 5000)) is None   # or: updates stopped


def test_before_any_sample_only_the_envelope_is_checked():
    spec = load_method('t2s').network
    ctrl = Controller(MpcConfig(), PLANT, load_method('t2s'), 'stabilization', 20.0)
    theta = np.zeros(spec.n_params, dtype=np.float32)
    sl = spec.set_slices()['fast']
    theta[sl.stop - 3:sl.stop] = [5.0, -5.0, 50.0]       # output biases: within the envelope
    assert ctrl.offer(WeightSet.from_params(spec, 'fast', theta, 0, -1, 't2s')) is None
    theta[sl.stop - 2] = 40.0                            # ddz residual 40 m/s^2 > 3 g
    reason = ctrl.offer(WeightSet.from_params(spec, 'fast', theta, 1, -1, 't2s'))
    assert reason is not None and 'envelope' in reason and 'output 1' in reason


def test_gate_verdict_rules_on_synthetic_samples():
    spec = load_method('t2s_no_time').network
    plant = residual_plant(PlanarPlant(params=PLANT))
    window = SampleWindow(plant, spec, DT, capacity=50)
    cfg = SafetyConfig(margin_mps2=0.25, margin_ratio=0.5)
    gate = UpdateGate(cfg, plant, spec, probe_inputs(spec, [np.zeros(6)], np.full(2, 0.13), [0.0]))
    # hovering samples whose true residual is +1 m/s^2 in x
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    u = np.full(2, PLANT.hover_thrust_n)
    for k in range(20):
        window.add(x, u, k * DT)
        x = x.copy()
        x[1] += 1.0 * DT
    _, targets = window.arrays()
    np.testing.assert_allclose(targets[:, 0], 1.0, atol=1e-9)

    def bias(bx: float) -> np.ndarray:
        theta = np.zeros(spec.n_params)
        theta[spec.n_params - 3] = bx
        return theta

    assert gate.check(bias(1.0), None, window).accepted                   # exact
    assert gate.check(bias(1.2), None, window).accepted                   # within 0.25 + 0.5*1
    verdict = gate.check(bias(3.0), None, window)                         # error 2 > 1.75
    assert not verdict.accepted and verdict.error == pytest.approx(2.0)
    assert verdict.error_in_use == pytest.approx(1.0)
    verdict = gate.check(bias(1.5), bias(1.0), window)                    # in use is exact
    assert not verdict.accepted and 'weights in use' in verdict.reason
    assert not gate.check(bias(40.0), bias(1.0), window).accepted
    assert 'envelope' in gate.check(bias(40.0), None, window).reason
    nan = bias(1.0)
    nan[0] = np.nan
    assert not gate.check(nan, None, window).accepted


def test_safety_config_checks_and_params():
    with pytest.raises(ValueError):
        SafetyConfig(max_linear_mps2=0.0)
    with pytest.raises(ValueError):
        SafetyConfig(window=0)
    with pytest.raises(ValueError):
        SafetyConfig(margin_ratio=-1.0)
    cfg = safety_config_from_params({'gate_margin_mps2': 0.1, 'safety_gate': False,
                                     'gate_window': 20})
    assert cfg == SafetyConfig(margin_mps2=0.1, enabled=False, window=20)
    assert SafetyConfig().max_linear_mps2 == pytest.approx(3 * 9.80665)


def test_the_error_growth_that_ends_a_learned_flight_is_the_plants_unless_given():
    """NaN (the default) takes the plant's: 0.5 m planar, 0.1 m for the 3D quadrotor, whose
    degrading learned flights saturate their rotors before the error reaches 0.5 m."""
    assert math.isnan(SafetyConfig().fallback_error_growth_m)
    for plant, want in ((get_plant('planar'), 0.5), (get_plant('quad3d'), 0.1)):
        for safety, expected in ((None, want), (SafetyConfig(fallback_error_growth_m=0.3), 0.3)):
            ctrl = Controller(mpc_config_for(plant), plant, load_method('t2s', plant=plant),
                              plant.tasks[-1], 2.0, safety=safety)
            assert ctrl.safety.fallback_error_growth_m == expected, (plant, safety)
    with pytest.raises(ValueError):
        SafetyConfig(fallback_error_growth_m=0.0)


def test_gate_disabled_accepts_what_validation_accepts(flight):
    ctrl = Controller(MpcConfig(), PLANT, load_method('t2s'), 'stabilization', 20.0,
                      safety=SafetyConfig(enabled=False))
    bogus = forged(latest(flight, 'fast'), latest(flight, 'fast').data * 1000.0, 3)
    assert ctrl.offer(bogus) is None and ctrl.gate_refusals == 0


# ------------------------------------------------------------------------------ fallback
def test_flight_monitor_rules():
    mon = FlightMonitor(SafetyConfig(fallback_qp_failures=3, fallback_error_growth_m=0.5))
    assert mon.observe(0, 1.0) == '' and mon.observe(0, 0.2) == ''
    assert mon.observe(1, 0.2) == '' and mon.observe(1, 0.2) == ''
    assert '3 failed solves in a row' in mon.observe(1, 0.2)
    mon.rearm(0.2)
    assert mon.observe(0, 0.65) == ''
    assert 'grew to 0.750 m' in mon.observe(0, 0.75)
    assert mon.observe(0, math.nan) == ''


def test_flight_monitor_holds_the_fallback_for_the_gate_window():
    mon = FlightMonitor(SafetyConfig(window=50))
    assert mon.may_return(0)                       # no switch yet
    mon.rearm(0.6, step=100)
    assert not mon.may_return(100) and not mon.may_return(149)
    assert mon.may_return(150) and mon.may_return(400)
    mon.rearm(0.3)                                 # no step given: the switch step stays
    assert mon.switched_step == 100


def test_failed_solves_switch_to_nominal_for_the_window_then_until_an_update_passes(monkeypatch):
    flight = fly(steps=60, seed=44)
    ctrl = flight.controller
    learned = ctrl.mpc.weights()
    assert np.any(learned != 0)
    real_solve = ctrl.mpc.solve

    def failing(x0, t_s):
        out = real_solve(x0, t_s)
        return dataclasses.replace(out, status=1, qp_status='injected failure')

    monkeypatch.setattr(ctrl.mpc, 'solve', failing)
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    failed_before = ctrl.failed_solves
    assert ctrl.fallback_steps == 0
    for k in range(60, 63):
        result, _ = ctrl.solve(x, k * DT)
        assert isinstance(result, MpcResult)
    assert ctrl.fallback and ctrl.fallbacks == 1 and ctrl.degradations == 1
    assert ctrl.failed_solves == failed_before + 3
    assert ctrl.fallback_steps == 0                    # the third solve still had the residual
    assert '3 failed solves in a row' in ctrl.safety_events[-1]
    np.testing.assert_array_equal(ctrl.mpc.weights(), 0.0)      # residual off
    status = ctrl.safety_status()
    assert status['nominal_fallback'] is True and status['fallbacks'] == 1
    monkeypatch.setattr(ctrl.mpc, 'solve', real_solve)
    ctrl.solve(x, 63 * DT)
    assert ctrl.fallbacks == 1                                    # no second switch while in it
    assert ctrl.fallback_steps == 1 and ctrl.safety_status()['fallback_steps'] == 1
    # a harmful update does not end the fallback
    fast = latest(flight, 'fast')
    assert ctrl.offer(forged(fast, fast.data * 1000.0, ctrl.versions['fast'] + 1)) is not None
    ctrl.apply_queued()
    assert ctrl.fallback
    # a sane one (judged against nominal) is taken, but ends the fallback only once it has lasted
    # the gate's window (the switch was at step 62)
    assert ctrl.offer(forged(fast, fast.data, ctrl.versions['fast'] + 1)) is None
    ctrl.apply_queued()
    assert ctrl.fallback and ctrl.versions['fast'] == fast.version + 1
    np.testing.assert_array_equal(ctrl.mpc.weights(), 0.0)
    hold_end = 62 + ctrl.safety.window
    for k in range(65, hold_end, 2):   # every other step: the gate's samples stay those above
        ctrl.solve(x, k * DT)
    assert ctrl.offer(forged(fast, fast.data, ctrl.versions['fast'] + 1)) is None
    ctrl.apply_queued()
    assert ctrl.fallback                                           # one step short of the window
    ctrl.solve(x, (hold_end + 1) * DT)
    assert ctrl.fallback
    assert ctrl.offer(forged(fast, fast.data, ctrl.versions['fast'] + 1)) is None
    ctrl.apply_queued()
    assert not ctrl.fallback and 'back in use' in ctrl.safety_events[-1]
    assert ctrl.fallbacks == 1
    np.testing.assert_allclose(ctrl.mpc.weights(), learned)
    flown_on_nominal = 1 + len(range(65, hold_end, 2)) + 1       # steps 63, 65.., hold_end + 1
    assert ctrl.fallback_steps == flown_on_nominal
    ctrl.solve(x, (hold_end + 2) * DT)                            # the residual is back
    assert ctrl.fallback_steps == flown_on_nominal and ctrl.failed_solves == failed_before + 3


def test_with_the_fallback_disabled_a_degraded_flight_is_counted_and_flies_on(monkeypatch):
    flight = fly(steps=60, seed=44, safety=SafetyConfig(fallback=False))
    ctrl = flight.controller
    learned = ctrl.mpc.weights().copy()
    real_solve = ctrl.mpc.solve
    monkeypatch.setattr(ctrl.mpc, 'solve', lambda x0, t_s: dataclasses.replace(
        real_solve(x0, t_s), status=1, qp_status='injected failure'))
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for k in range(60, 66):
        ctrl.solve(x, k * DT)
    assert not ctrl.fallback and ctrl.fallbacks == 0 and ctrl.fallback_steps == 0
    assert ctrl.degradations == 2                  # 3 failed solves in a row, twice
    assert 'the fallback is disabled' in ctrl.safety_events[-1]
    np.testing.assert_array_equal(ctrl.mpc.weights(), learned)    # the method alone: residual on
    status = ctrl.safety_status()
    assert (status['degradations'], status['fallbacks']) == (2, 0) and status['failed_solves'] >= 6


def test_growing_tracking_error_switches_to_nominal():
    flight = fly(steps=60, seed=45)
    ctrl = flight.controller
    for k, z in enumerate((1.0, 1.0, 1.3, 1.6, 1.7)):   # hover reference at z = 1 m
        ctrl.solve(np.array([0.0, 0.0, z, 0.0, 0.0, 0.0]), (60 + k) * DT)
    assert ctrl.fallback and 'position error grew' in ctrl.fallback


@pytest.mark.parametrize('method', ['nominal', 'oracle'])
def test_methods_without_a_residual_have_no_gate(method):
    cfg = load_method(method)
    truth = make_disturbance_config('periodic', 'scaled') if cfg.oracle else None
    ctrl = Controller(MpcConfig(), PLANT, cfg, 'stabilization', 20.0, truth)
    for k in range(5):
        ctrl.solve(np.array([0.0, 0.0, 3.0 + k, 0.0, 0.0, 0.0]), k * DT)
    assert ctrl.safety_status()['fallbacks'] == 0 and not ctrl.fallback
