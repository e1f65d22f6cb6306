"""Integration: the methods that publish their fast set after every sample (ssi's gradient step,
stgp's GP) through the real nodes (run_stack.run, lockstep, a short planar episode) are the
reference loop's episode bit for bit.
"""
from __future__ import annotations

import pytest
from reference_support import reference_episode

from t2s_common.core.methods import load_method, required_versions
from t2s_tools.stack.cli import parse_args
from t2s_tools.stack.runner import run

pytestmark = pytest.mark.nodes

SEED = 42
DURATION_S = 1.0
STEPS = 50


@pytest.mark.parametrize('method', ['ssi', 'stgp'])
def test_run_stack_matches_the_reference_loop(tmp_path, method):
    with pytest.MonkeyPatch.context() as mp:
        for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
            mp.delenv(name, raising=False)  # run() sets them for its own rclpy context
        summary = run(parse_args([
            '--method', method, '--task', 'stabilization', '--disturbance', 'periodic',
            '--protocol', 'scaled', '--seed', str(SEED), '--duration', str(DURATION_S),
            '--mode', 'lockstep', '--no-record', '--log-dir', str(tmp_path / 'logs'),
            '--timeout', '180']))
    reference = reference_episode(method, SEED, DURATION_S)
    assert summary['exit_codes'] == {'controller': 0, 'learner': 0, 'sim': 0}
    assert summary['reason'] == 'duration_reached' and summary['steps'] == STEPS
    for key in ('rejected_weights', 'weight_timeouts', 'safe_commands', 'rejected_states'):
        assert summary[key] == 0, key
    assert summary['mean_error'] == reference.mean_error               # bit for bit
    due = required_versions(load_method(method), STEPS - 1)
    assert due == {'fast': STEPS - 1, 'slow': 0}                       # one update per sample
    assert (summary['fast_updates'], summary['slow_updates']) == (due['fast'], 0)
    assert reference.updates == due
