"""What the learner's samples are made of (``state_source``): the sensor's delayed states paired
with the command applied the delay earlier, or the estimator's estimates paired with the command
applied over their own step - in the reference loop as in the learner node, and as the stack sets
it for each plant (no ROS).
"""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_common.ros.params import ParameterError, defaults, validate
from t2s_controller.estimator import estimator_config_for
from t2s_learner.learner_node_params import PARAMS as LEARNER_PARAMS
from t2s_tools.experiments.reference_loop import learner_source, start_episode
from t2s_tools.stack.cli import parse_args
from t2s_tools.stack.episode_params import handshake_params, node_params

QUAD = get_plant('quad3d')
PLANAR = get_plant('planar')
N_STEPS = 8


def _fly(source: str):
    """The loop's steps and the learner of a short quad3d t2s episode with the estimator."""
    ep = start_episode(load_method('t2s', plant=QUAD), 'circle', 'combined', 100, duration_s=1.0,
                       plant=QUAD, estimator=estimator_config_for(QUAD, 0.02),
                       learner_state_source=source)
    with ep:
        steps = list(ep.steps(n_steps=N_STEPS))
    return ep, steps


def test_the_learner_pairs_each_estimate_with_the_command_applied_over_its_step():
    ep, steps = _fly('estimate')
    assert ep.learner_state_source == 'estimate' and ep.delay_steps == 1
    transitions = [t for s in steps for t in s.transitions]
    assert [t.step for t in transitions] == list(range(N_STEPS))      # sample 0 exists
    for t in transitions[:-1]:
        k = t.step
        np.testing.assert_array_equal(t.x, steps[k].x)                 # what the controller solved on
        np.testing.assert_array_equal(t.u, steps[k].outcome.applied_u)  # applied from e_k to e_k+1
        np.testing.assert_array_equal(t.x_next, steps[k + 1].x)
        assert t.t_s == pytest.approx(k * ep.dt_s, abs=1e-12)
        if k > 0:   # the filter starts at the first measurement, then leaves the sensor's
            assert not np.array_equal(t.x, steps[k].measured)
    # the learner core holds exactly these samples
    batch = ep.learner.buffer.latest(N_STEPS)
    np.testing.assert_array_equal(batch.x, np.array([steps[k].x for k in range(N_STEPS)]))
    np.testing.assert_array_equal(batch.u, np.array([steps[k].outcome.applied_u
                                                     for k in range(N_STEPS)]))


def test_the_learner_on_the_sensor_pairs_the_measurement_with_the_command_one_delay_earlier():
    ep, steps = _fly('sensor')
    transitions = [t for s in steps for t in s.transitions]
    assert [t.step for t in transitions] == list(range(1, N_STEPS))   # sample 0 cannot exist
    for t in transitions[:-1]:
        k = t.step
        np.testing.assert_array_equal(t.x, steps[k].measured)
        np.testing.assert_array_equal(t.u, steps[k - 1].outcome.applied_u)
        np.testing.assert_array_equal(t.x_next, steps[k + 1].measured)
        assert t.t_s == pytest.approx((k - 1) * ep.dt_s, abs=1e-12)


def test_the_learner_source_is_the_plants_with_the_estimator_and_the_sensor_without():
    assert learner_source(QUAD, True) == QUAD.learner_state_source
    assert learner_source(QUAD, False) == 'sensor'
    assert learner_source(PLANAR, True) == PLANAR.learner_state_source == 'sensor'
    assert learner_source(QUAD, True, 'sensor') == 'sensor'
    assert learner_source(QUAD, True, 'estimate') == 'estimate'
    with pytest.raises(ValueError, match='needs the estimator'):
        learner_source(QUAD, False, 'estimate')
    with pytest.raises(ValueError, match='must be one of'):
        learner_source(QUAD, True, 'truth')


def test_the_learner_parameter_is_declared_and_validated():
    spec = {s.name: s for s in LEARNER_PARAMS}['state_source']
    assert spec.default == 'sensor' and 'estimate' in spec.description
    for good in ('sensor', 'estimate'):
        validate(LEARNER_PARAMS, {**defaults(LEARNER_PARAMS), 'state_source': good})
    with pytest.raises(ParameterError, match='state_source'):
        validate(LEARNER_PARAMS, {**defaults(LEARNER_PARAMS), 'state_source': 'truth'})


@pytest.mark.parametrize('source', ['sensor', 'estimate'])
def test_the_stack_gives_the_learner_the_plants_source_and_counts_its_subscription(source):
    params = node_params(parse_args(['--plant', 'quad3d', '--method', 't2s']))
    assert params['controller']['state_source'] == 'estimate'
    assert params['learner']['state_source'] == QUAD.learner_state_source
    assert 'state_source' not in node_params(parse_args(['--method', 't2s']))['learner']
    params['learner']['state_source'] = source
    hs = handshake_params(params, learns=True, rec=1)
    on_estimate = int(source == 'estimate')
    # the state topic: estimator, monitor, recorder (and the learner on the sensor)
    assert hs['sim']['wait_subscribers'] == 4 - on_estimate
    # the estimate topic: controller, recorder (and the learner on the estimate)
    assert hs['estimator']['wait_output_subscribers'] == 2 + on_estimate
