"""The ROS-free reference loop on the 3D quadrotor under the wind protocol (PyBullet, no ROS).

The controller gets what the state topic carries (one step late, noisy) and compensates the delay;
the metrics use the true states. The short loop is a unit test; the protocol's targets over whole
20 s episodes are ``slow`` (``make test``).
"""
from __future__ import annotations

import numpy as np
import pytest

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_tools.experiments.reference_loop import run_episode

QUAD = get_plant('quad3d')


def _run(method: str, task: str, wind: str, seed: int = 42, **kw):
    return run_episode(load_method(method, plant=QUAD), task, wind, seed, plant=QUAD, **kw)


def test_a_short_quad3d_loop_the_oracle_beats_nominal():
    nominal = _run('nominal', 'circle', 'combined', duration_s=4.0)
    oracle = _run('oracle', 'circle', 'combined', duration_s=4.0)
    assert nominal.states.shape == (201, 13) and nominal.commands.shape == (200, 4)
    assert nominal.refs.shape == (200, 3) and nominal.measured.shape == (200, 13)
    # the controller received the delayed, noisy state, not the truth
    assert not np.allclose(nominal.measured[1:], nominal.states[1:-1], atol=1e-4)
    assert nominal.max_error < 0.3
    assert oracle.mean_error_after(1.0) < nominal.mean_error_after(1.0)


def test_a_learning_method_needs_the_network_of_the_plant():
    with pytest.raises(ValueError, match='no residual network for this plant'):
        run_episode(load_method('t2s'), 'hover', 'none', 42, duration_s=0.1, plant=QUAD)


@pytest.mark.slow
@pytest.mark.parametrize('task', QUAD.tasks)
def test_nominal_without_wind_tracks_within_3_cm(task):
    """Motors and sensing as in the protocol, no wind: the time-mean position error after the
    first 2 s stays below 3 cm on every task (the one-step delay compensated)."""
    result = _run('nominal', task, 'none')
    assert result.mean_error_after(2.0) < 0.03


@pytest.mark.slow
def test_combined_wind_circle_stays_in_the_tube_and_the_oracle_is_better_in_every_wind():
    nominal = _run('nominal', 'circle', 'combined')
    assert nominal.max_error < 1.0
    for wind in ('mwi', 'tii', 'combined'):
        base = nominal if wind == 'combined' else _run('nominal', 'circle', wind)
        assert _run('oracle', 'circle', wind).mean_error < base.mean_error, wind
