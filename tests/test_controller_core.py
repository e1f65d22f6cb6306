"""Controller core (t2s_controller.controller): weight validation, versions and lockstep readiness.

No ROS: weight sets are built here as the learner would send them (WeightSet, float32).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from t2s_common.core.methods import load_method, required_versions
from t2s_common.core.weights import WeightSet
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_common.plants.planar_model import PlantParams
from t2s_controller.controller import AppliedUpdate, Controller
from t2s_controller.mpc import MpcConfig

PLANT = PlantParams()
X = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])


def make_controller(method: str = 't2s') -> Controller:
    cfg = load_method(method)
    truth = make_disturbance_config('periodic', 'scaled') if cfg.oracle else None
    return Controller(MpcConfig(), PLANT, cfg, 'stabilization', 20.0, truth)


@pytest.fixture(scope='module')
def spec():
    return load_method('t2s').network


@pytest.fixture
def ctrl() -> Controller:
    return make_controller('t2s')


def weight_set(spec, set_name: str, version: int, step: int, seed: int = 0,
               method: str = 't2s') -> WeightSet:
    """A valid weight set of ``set_name`` with random values (what the learner publishes)."""
    theta = np.random.default_rng(seed).normal(0.0, 0.05, spec.n_params).astype(np.float32)
    return WeightSet.from_params(spec, set_name, theta, version=version, step=step, method=method)


def offer_ok(ctrl: Controller, ws: WeightSet) -> None:
    reason = ctrl.offer(ws)
    assert reason is None, reason


def initialised(ctrl: Controller, spec) -> Controller:
    """Offer and apply the initial network (version 0 of both sets, step -1)."""
    for name in ('fast', 'slow'):
        offer_ok(ctrl, weight_set(spec, name, version=0, step=-1, seed=1))
    ctrl.apply_queued()
    return ctrl


# ------------------------------------------------------------------------------ offer
def _bad_sets(spec):
    """(label, weight set, a word the reason must contain) of every kind of bad update."""
    good = weight_set(spec, 'fast', version=1, step=0, seed=2)
    nan_data = np.array(good.data)
    nan_data[5] = np.nan
    other_net = load_method('t2s_no_time').network            # 8-64-64-3: another arch hash
    return [
        ('too_few', dataclasses.replace(good, data=good.data[:-1]), 'floats'),
        ('too_many', dataclasses.replace(good, data=np.append(good.data, 0.0)), 'floats'),
        ('nan', dataclasses.replace(good, data=nan_data), 'non-finite'),
        ('inf', dataclasses.replace(good, data=np.full(good.data.size, np.inf)), 'non-finite'),
        ('wrong_arch', dataclasses.replace(good, arch=other_net.arch_hash()), 'arch'),
        ('wrong_layout', dataclasses.replace(good, tensors=good.tensors[::-1]), 'tensors'),
        ('wrong_method', dataclasses.replace(good, method='t2s_one_scale'), 'method'),
        ('slow_as_fast', dataclasses.replace(weight_set(spec, 'slow', 1, 0), set_name='fast'),
         'tensors'),
    ]


BAD_CASES = ('too_few', 'too_many', 'nan', 'inf', 'wrong_arch', 'wrong_layout', 'wrong_method',
             'slow_as_fast')


@pytest.mark.parametrize('label', BAD_CASES)
def test_offer_rejects_a_bad_update_with_a_reason_and_keeps_the_weights(ctrl, spec, label):
    initialised(ctrl, spec)
    cases = {name: (ws, word) for name, ws, word in _bad_sets(spec)}
    assert tuple(cases) == BAD_CASES
    bad, word = cases[label]
    before, versions = ctrl.mpc.weights(), dict(ctrl.versions)
    reason = ctrl.offer(bad)
    assert isinstance(reason, str) and word in reason, (label, reason)
    assert ctrl.apply_queued() == []                          # nothing was queued
    np.testing.assert_array_equal(ctrl.mpc.weights(), before)
    assert ctrl.versions == versions
    # The controller still takes a good update afterwards.
    offer_ok(ctrl, weight_set(spec, 'fast', version=1, step=0, seed=3))


def test_offer_rejects_stale_and_repeated_versions(ctrl, spec):
    initialised(ctrl, spec)
    offer_ok(ctrl, weight_set(spec, 'fast', version=2, step=10, seed=4))
    # Repeated while queued, and older than the queued one.
    for version in (2, 1):
        reason = ctrl.offer(weight_set(spec, 'fast', version=version, step=10, seed=5))
        assert reason is not None and 'not newer' in reason
    applied = ctrl.apply_queued()
    assert applied == [AppliedUpdate('fast', 2, 10)]
    in_use = ctrl.mpc.weights()
    # Repeated after it was applied, stale, and the initial version again.
    for version in (2, 1, 0):
        reason = ctrl.offer(weight_set(spec, 'fast', version=version, step=10, seed=6))
        assert reason is not None and 'not newer' in reason, version
        assert ctrl.apply_queued() == []
        np.testing.assert_array_equal(ctrl.mpc.weights(), in_use)
    assert ctrl.versions['fast'] == 2
    # Versions are per set: slow version 1 is new although fast is at 2.
    offer_ok(ctrl, weight_set(spec, 'slow', version=1, step=0, seed=7))


def test_a_newer_queued_update_replaces_the_older_queued_one(ctrl, spec):
    initialised(ctrl, spec)
    offer_ok(ctrl, weight_set(spec, 'fast', version=1, step=0, seed=8))
    newer = weight_set(spec, 'fast', version=2, step=10, seed=9)
    offer_ok(ctrl, newer)
    assert ctrl.apply_queued() == [AppliedUpdate('fast', 2, 10)]
    np.testing.assert_array_equal(ctrl.mpc.weights()[spec.set_slices()['fast']], newer.data)


@pytest.mark.parametrize('method', ['nominal', 'oracle'])
def test_methods_without_a_network_reject_every_update(method, spec):
    ctrl = make_controller(method)
    assert not ctrl.learns
    reason = ctrl.offer(weight_set(spec, 'fast', version=1, step=0))
    assert reason is not None and 'no residual' in reason
    assert ctrl.ready(0) and ctrl.ready(500)
    assert required_versions(ctrl.method, 11) == {}
    assert ctrl.weights_age_steps(10) == -1


# ------------------------------------------------------------------------------ readiness
# Algorithm 1 for t2s (fast every 5, slow every 25 samples; sample i is used from step i + 1):
# at step s the fast version is the number of multiples of 5 in 0..s-1, the slow one of 25.
T2S_REQUIRED = {0: {'fast': 0, 'slow': 0}, 1: {'fast': 1, 'slow': 1}, 5: {'fast': 1, 'slow': 1},
                6: {'fast': 2, 'slow': 1}, 11: {'fast': 3, 'slow': 1}, 26: {'fast': 6, 'slow': 2}}


@pytest.mark.parametrize('step', sorted(T2S_REQUIRED))
def test_required_versions_of_t2s(step):
    assert required_versions(load_method('t2s'), step) == T2S_REQUIRED[step]
    assert required_versions('t2s', step) == T2S_REQUIRED[step]


def test_ready_follows_the_lockstep_schedule(ctrl, spec):
    assert not ctrl.ready(0)                                  # no initial weights yet
    offer_ok(ctrl, weight_set(spec, 'fast', 0, -1))
    assert not ctrl.ready(0)                                  # slow v0 missing
    offer_ok(ctrl, weight_set(spec, 'slow', 0, -1))
    assert ctrl.ready(0)                                      # queued counts as arrived
    ctrl.apply_queued()
    assert ctrl.ready(0) and not ctrl.ready(1)
    # Feed the updates in the learner's order and check every step of interest.
    updates = {i: [s.sets[0] for s in ctrl.method.schedules if s.is_due(i)] for i in range(26)}
    assert updates[0] == ['fast', 'slow'] and updates[5] == ['fast'] and updates[25] == ['fast', 'slow']
    version = {'fast': 0, 'slow': 0}
    for sample in range(26):
        for name in updates.get(sample, []):
            step = sample + 1
            assert not ctrl.ready(step)
            version[name] += 1
            offer_ok(ctrl, weight_set(spec, name, version[name], sample, seed=sample))
        if sample + 1 in T2S_REQUIRED:
            assert ctrl.ready(sample + 1), sample + 1
            assert version == T2S_REQUIRED[sample + 1]
        ctrl.solve(X, sample * 0.02)                            # applies what is queued
    assert ctrl.versions == {'fast': 6, 'slow': 2}
    assert not ctrl.ready(31)                                 # sample 30's fast update is due


def test_ready_is_not_fooled_by_a_rejected_update(ctrl, spec):
    initialised(ctrl, spec)
    bad = dataclasses.replace(weight_set(spec, 'fast', 1, 0), arch='0' * 12)
    assert ctrl.offer(bad) is not None
    offer_ok(ctrl, weight_set(spec, 'slow', 1, 0))
    assert not ctrl.ready(1)


def test_an_update_the_safety_gate_refuses_counts_as_arrived(ctrl, spec):
    """Lockstep does not wait for an update the gate refused: the weights in use stay, and the
    next due update is waited for as usual."""
    initialised(ctrl, spec)
    in_use = ctrl.mpc.weights()
    wild = weight_set(spec, 'fast', 1, 0, seed=3)
    wild = dataclasses.replace(wild, data=(wild.data * 1e6).astype(np.float32))
    offer_ok(ctrl, weight_set(spec, 'slow', 1, 0))
    assert not ctrl.ready(1)
    reason = ctrl.offer(wild)
    assert reason is not None and reason.startswith('safety gate:'), reason
    assert ctrl.gate_refusals == 1 and ctrl.ready(1)
    ctrl.solve(X, 0.0)
    np.testing.assert_array_equal(ctrl.mpc.weights()[spec.set_slices()['fast']],
                                  in_use[spec.set_slices()['fast']])
    assert ctrl.versions['fast'] == 0 and not ctrl.ready(6)   # sample 5's update is due next
    offer_ok(ctrl, weight_set(spec, 'fast', 2, 5, seed=4))
    assert ctrl.ready(6)


# ------------------------------------------------------------------------------ applying
@pytest.mark.parametrize('set_name', ['fast', 'slow'])
def test_apply_queued_changes_only_the_slice_of_that_set(ctrl, spec, set_name):
    initialised(ctrl, spec)
    before = ctrl.mpc.weights()
    ws = weight_set(spec, set_name, version=1, step=0, seed=11)
    offer_ok(ctrl, ws)
    np.testing.assert_array_equal(ctrl.mpc.weights(), before)  # queued, not yet in use
    assert ctrl.apply_queued() == [AppliedUpdate(set_name, 1, 0)]
    after = ctrl.mpc.weights()
    sl = spec.set_slices()[set_name]
    other = spec.set_slices()['slow' if set_name == 'fast' else 'fast']
    np.testing.assert_array_equal(after[sl], ws.data.astype(np.float64))
    np.testing.assert_array_equal(after[other], before[other])
    assert not np.array_equal(after[sl], before[sl])
    assert ctrl.versions[set_name] == 1
    assert ctrl.apply_queued() == []                          # applied once


def test_resolve_applies_what_arrived_since_the_solve(ctrl, spec):
    initialised(ctrl, spec)
    assert ctrl.resolve() is None                     # nothing solved yet
    first, _ = ctrl.solve(X, 0.02)
    assert ctrl.resolve() is None                     # nothing queued: nothing to do
    offer_ok(ctrl, weight_set(spec, 'fast', 1, 0, seed=14))
    result, applied = ctrl.resolve()
    assert applied == [AppliedUpdate('fast', 1, 0)] and result.status == 0
    assert ctrl.versions['fast'] == 1
    assert not np.array_equal(result.u, first.u)      # the new weights are in the command
    assert ctrl.resolve() is None                     # applied once


def test_solve_applies_the_queue_first_and_reports_it(ctrl, spec):
    initialised(ctrl, spec)
    offer_ok(ctrl, weight_set(spec, 'fast', 1, 0, seed=12))
    offer_ok(ctrl, weight_set(spec, 'slow', 1, 0, seed=13))
    result, applied = ctrl.solve(X, 0.02)
    assert applied == [AppliedUpdate('fast', 1, 0), AppliedUpdate('slow', 1, 0)]
    assert result.status == 0
    assert ctrl.solve(X, 0.04)[1] == []


def test_weights_age_steps(ctrl, spec):
    initialised(ctrl, spec)                                   # trained through step -1
    assert ctrl.weights_age_steps(0) == 0
    assert ctrl.weights_age_steps(7) == 7
    offer_ok(ctrl, weight_set(spec, 'fast', 1, 10))
    ctrl.apply_queued()
    assert ctrl.weights_age_steps(11) == 0                    # the lockstep ideal
    assert ctrl.weights_age_steps(15) == 4
    offer_ok(ctrl, weight_set(spec, 'slow', 1, 5))            # older data on the other set
    ctrl.apply_queued()
    assert ctrl.weights_age_steps(15) == 4                    # the newest data counts
    offer_ok(ctrl, weight_set(spec, 'slow', 2, 12))
    ctrl.apply_queued()
    assert ctrl.weights_age_steps(15) == 2
