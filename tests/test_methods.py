"""Method parameter sets (methods.yaml) and the lockstep update timing (no ROS)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from t2s_common.core.methods import (
    LEARNED_METHODS,
    METHODS,
    MethodConfig,
    UpdateSchedule,
    config_dir,
    load_method,
    required_versions,
)
from t2s_common.core.network import NetworkSpec, feature_fields
from t2s_common.plants import get_plant
from t2s_common.plants.planar_model import NU, NX, VEL_IDX

#: The planar network sizes, the default plant's.
PLANAR_SIZES = {'n_out': len(VEL_IDX), 'nx': NX, 'nu': NU}
# The paper's schedules, written out independently of the YAML.
T2S_FAST_PAPER = UpdateSchedule(sets=('fast',), every_steps=10, batch_size=32, batch_mode='latest', lr=1e-2,
                               iterations=10)
T2S_SLOW_PAPER = UpdateSchedule(sets=('slow',), every_steps=25, batch_size=128, batch_mode='uniform', lr=1e-3,
                               iterations=20)
# The adopted deviation (docs/learning_investigation.md): exactly three numbers differ from the paper.
T2S_FAST = dataclasses.replace(T2S_FAST_PAPER, every_steps=5, iterations=20)
T2S_SLOW = dataclasses.replace(T2S_SLOW_PAPER, recent_fraction=0.25)
ALL_PARAMS = UpdateSchedule(sets=('fast', 'slow'), every_steps=25, batch_size=32, batch_mode='latest', lr=1e-3,
                            iterations=20)
EXPECTED_METHODS = {
    'nominal': (None, (), False),
    'neural': (NetworkSpec((64, 64, 64), use_time=False, **PLANAR_SIZES), (ALL_PARAMS,), False),
    't2s_no_time': (NetworkSpec((64, 64), use_time=False, **PLANAR_SIZES), (T2S_FAST, T2S_SLOW), False),
    't2s_one_scale': (NetworkSpec((64, 64), use_time=True, **PLANAR_SIZES), (ALL_PARAMS,), False),
    't2s': (NetworkSpec((64, 64), use_time=True, **PLANAR_SIZES), (T2S_FAST, T2S_SLOW), False),
    'oracle': (None, (), True),
    'dob': (None, (), False),
    'ssi': (NetworkSpec((50,), use_time=False, **PLANAR_SIZES, features='rff', length_scale=1.0,
                        **feature_fields(get_plant('planar'))),
            (UpdateSchedule(sets=('fast',), every_steps=1, batch_size=1, batch_mode='latest',
                            lr=0.5, iterations=1, optimizer='sgd'),), False),
    'stgp': (NetworkSpec((80,), use_time=False, **PLANAR_SIZES, features='rbf', length_scale=1.5,
                         **feature_fields(get_plant('planar'))),
             (UpdateSchedule(sets=('fast',), every_steps=1, batch_size=1, batch_mode='latest',
                             lr=1.0, iterations=1),), False),
}


def test_method_names():
    assert METHODS == ('nominal', 'neural', 't2s_no_time', 't2s_one_scale', 't2s', 'oracle',
                       'dob', 'ssi', 'stgp')
    doc = yaml.safe_load((config_dir() / 'methods.yaml').read_text())
    assert tuple(doc['methods']) == METHODS
    assert LEARNED_METHODS == tuple(m for m in METHODS if load_method(m).learns)


@pytest.mark.parametrize('plant', [None, 'quad3d'])
def test_dob_is_the_oracles_model_fed_the_estimate(plant):
    """dob: no network, no schedules, not the oracle, and holds the estimator's disturbance."""
    dob = load_method('dob', plant=plant)
    assert dob.estimated_disturbance and not dob.oracle and not dob.learns
    assert dob.network is None and dob.schedules == ()
    assert required_versions(dob, 100) == {}
    assert not any(load_method(m).estimated_disturbance for m in METHODS if m != 'dob')
    # an override turns it off, and a method cannot hold both the truth and the estimate
    assert not load_method('dob', {'estimated_disturbance': False}).estimated_disturbance
    with pytest.raises(ValueError, match='not both'):
        load_method('dob', {'oracle': True})


@pytest.mark.parametrize('name', METHODS)
def test_every_method_loads_with_the_spec_values(name):
    method = load_method(name)
    network, schedules, oracle = EXPECTED_METHODS[name]
    assert isinstance(method, MethodConfig)
    assert method.name == name
    assert method.network == network
    assert method.schedules == schedules
    assert method.oracle is oracle
    assert method.learns == bool(schedules)


def test_network_sizes():
    assert load_method('t2s').network.n_params == 6979                       # 40-64-64-3
    assert load_method('t2s_no_time').network.n_params == 6979 - 32 * 64     # 8-64-64-3
    assert load_method('neural').network.n_params == 8 * 64 + 64 + 2 * (64 * 64 + 64) + 64 * 3 + 3


def test_config_dir_is_the_package_config():
    assert config_dir() == Path(__file__).resolve().parents[1] / 'ros2_ws/src/t2s_common/config'


def test_unknown_method_raises():
    with pytest.raises(ValueError, match='unknown method'):
        load_method('t2s_fancy')


def test_overrides_nested_dotted_and_invalid():
    swapped = load_method('t2s', {'schedules': {'fast': {'lr': 1e-3}, 'slow': {'lr': 1e-2}}})
    assert [s.lr for s in swapped.schedules] == [1e-3, 1e-2]
    dotted = load_method('t2s', {'schedules.fast.lr': 1e-3, 'schedules.slow.lr': 1e-2, 'network.hidden': [32, 32]})
    assert dotted.schedules == swapped.schedules and dotted.network.hidden == (32, 32)
    assert load_method('neural', {'schedules': {0: {'every_steps': 5}}}).schedules[0].every_steps == 5
    assert load_method('neural', {'schedules.fast+slow.batch_size': 64}).schedules[0].batch_size == 64
    assert load_method('t2s', {'zero_output_init': False}).zero_output_init is False
    assert load_method('t2s').schedules == (T2S_FAST, T2S_SLOW)  # the file is not modified by overrides
    for bad in ({'network.width': 3}, {'schedules.middle.lr': 1.0}, {'schedules.fast.lr': -1.0},
                {'schedules.fast.batch_mode': 'random'}, {'learning_rate': 1.0}, {'schedules.slow.sets': ['mid']}):
        with pytest.raises(ValueError):
            load_method('t2s', bad)
    with pytest.raises(ValueError, match='no network'):
        load_method('nominal', {'schedules': [dict(sets=['fast'], every_steps=1, batch_size=1,
                                                   batch_mode='latest', lr=1.0, iterations=1)]})


def _simulate_versions(method: MethodConfig, n_steps: int) -> list[dict[str, int]]:
    """Algorithm 1 in lockstep, literally: versions in use at each control step 0..n_steps."""
    versions = {'fast': 0, 'slow': 0}
    in_use = [dict(versions)]            # step 0: initial weights
    for i in range(n_steps):             # sample i exists after state i+1 is observed
        for schedule in method.schedules:
            if i % schedule.every_steps == 0:
                for s in schedule.sets:
                    versions[s] += 1
        in_use.append(dict(versions))    # used from step i+1 on
    return in_use


@pytest.mark.parametrize('name', METHODS)
def test_required_versions_follow_algorithm_1(name):
    method = load_method(name)
    expected = _simulate_versions(method, 1000)
    for step in range(1001):
        assert required_versions(method, step) == ({} if method.network is None else expected[step])


def test_required_version_counts():
    assert required_versions('t2s', 1000) == {'fast': 200, 'slow': 40}         # t_f = 5 (adopted)
    assert required_versions('t2s_no_time', 1000) == {'fast': 200, 'slow': 40}
    assert required_versions('neural', 1000) == {'fast': 40, 'slow': 40}
    assert required_versions('t2s_one_scale', 1000) == {'fast': 40, 'slow': 40}
    assert required_versions('nominal', 1000) == {} and required_versions('oracle', 1000) == {}
    assert required_versions('ssi', 1000) == {'fast': 1000, 'slow': 0}      # every step
    assert required_versions('t2s', 0) == {'fast': 0, 'slow': 0}
    assert required_versions('t2s', 1) == {'fast': 1, 'slow': 1}     # the update after sample 0
    assert required_versions('t2s', 5) == {'fast': 1, 'slow': 1}
    assert required_versions('t2s', 6) == {'fast': 2, 'slow': 1}     # after sample 5
    assert required_versions('t2s', 26) == {'fast': 6, 'slow': 2}
    spec = load_method('t2s', {'schedules': {'fast': {'every_steps': 10}}})
    assert required_versions(spec, 10) == {'fast': 1, 'slow': 1}
    assert required_versions(spec, 11) == {'fast': 2, 'slow': 1}
    with pytest.raises(ValueError):
        required_versions('t2s', -1)


def test_schedule_validation():
    with pytest.raises(ValueError):
        UpdateSchedule(sets=(), every_steps=1, batch_size=1, batch_mode='latest', lr=1.0, iterations=1)
    with pytest.raises(ValueError):
        UpdateSchedule(sets=('fast',), every_steps=0, batch_size=1, batch_mode='latest', lr=1.0, iterations=1)
    s = UpdateSchedule(sets=('slow', 'fast'), every_steps=25, batch_size=1, batch_mode='latest', lr=1, iterations=1)
    assert s.sets == ('fast', 'slow') and s.key == 'fast+slow' and isinstance(s.lr, float)
    assert [i for i in range(100) if s.is_due(i)] == [0, 25, 50, 75]


def test_recent_fraction_is_validated_and_only_for_uniform_batches():
    base = dict(sets=('slow',), every_steps=25, batch_size=128, lr=1e-3, iterations=20)
    assert UpdateSchedule(batch_mode='uniform', **base).recent_fraction == 0.0
    assert UpdateSchedule(batch_mode='uniform', recent_fraction=0.5, **base).recent_fraction == 0.5
    for bad in (-0.1, 1.0, float('nan'), True, 'a'):
        with pytest.raises(ValueError, match='recent_fraction'):
            UpdateSchedule(batch_mode='uniform', recent_fraction=bad, **base)
    with pytest.raises(ValueError, match="uniform' only"):
        UpdateSchedule(batch_mode='latest', recent_fraction=0.25, **base)
    # Optional in the YAML and in overrides.
    assert load_method('t2s', {'schedules': {'slow': {'recent_fraction': 0.0}}}).schedules[1] == T2S_SLOW_PAPER
    assert load_method('t2s', {'schedules': {'fast': {'every_steps': 10, 'iterations': 10},
                                             'slow': {'recent_fraction': 0.0}}}).schedules == (
        T2S_FAST_PAPER, T2S_SLOW_PAPER)


def test_optimizer_and_target_are_schedule_and_method_settings():
    from t2s_learner.learner import LearnerConfig

    base = dict(sets=('fast',), every_steps=1, batch_size=1, batch_mode='latest', lr=0.1, iterations=1)
    assert UpdateSchedule(**base).optimizer == 'adam'
    with pytest.raises(ValueError, match='optimizer'):
        UpdateSchedule(**base, optimizer='rmsprop')
    assert all(s.optimizer == 'adam' for m in METHODS if m != 'ssi' for s in load_method(m).schedules)
    assert {load_method(m).target for m in METHODS} == {'rk4'}
    fd = load_method('t2s', {'target': 'finite_difference'})
    assert fd.target == 'finite_difference' and LearnerConfig(method=fd).target == 'finite_difference'
    assert LearnerConfig(method=fd, target='rk4').target == 'rk4'     # the learner's own wins
    with pytest.raises(ValueError, match='target'):
        load_method('t2s', {'target': 'euler'})


def test_jacobian_penalties_are_method_settings_the_learner_follows():
    from t2s_learner.learner import LearnerConfig

    plain = load_method('t2s')
    assert plain.jacobian_penalty == 0.0 and plain.input_jacobian_penalty == 0.0
    method = load_method('t2s', {'jacobian_penalty': 10, 'input_jacobian_penalty': 0.01})
    assert (method.jacobian_penalty, method.input_jacobian_penalty) == (10.0, 0.01)
    config = LearnerConfig(method=method)
    assert (config.jacobian_penalty, config.input_jacobian_penalty) == (10.0, 0.01)
    # the learner's own setting (a node parameter) wins over the method's
    assert LearnerConfig(method=method, jacobian_penalty=0.0).jacobian_penalty == 0.0
    for bad in (-1.0, float('nan'), 'x', True):
        with pytest.raises(ValueError, match='jacobian_penalty'):
            load_method('t2s', {'jacobian_penalty': bad})


@pytest.mark.parametrize('plant', [None, 'quad3d'])
def test_stgp_is_the_gp_trainer_with_one_prior_variance_per_output(plant):
    method = load_method('stgp', plant=plant)
    assert method.trainer == 'stgp' and method.network.features == 'rbf'
    gp = dict(method.gp)
    n_out = len(get_plant(plant or 'planar').residual_idx)
    assert gp['output_variances'] == ((1.0, 1.0, 4.0) if plant is None else (1.0,) * 3 + (4.0,) * 3)
    assert len(gp['output_variances']) == n_out
    # the noise variance of each plant's tuning screen
    assert (gp['temporal_length_scale_s'], gp['noise_variance']) == (5.0, 0.036 if plant is None else 40.0)
    assert all(load_method(m).trainer == 'gradient' for m in METHODS if m != 'stgp')
    assert dict(load_method('stgp', {'gp.noise_variance': 0.25}).gp)['noise_variance'] == 0.25
    for bad in ({'gp.length': 1.0}, {'trainer': 'kalman'}, {'trainer': 'stgp', 'network.features': 'rff'}):
        with pytest.raises(ValueError):
            load_method('stgp', bad)
