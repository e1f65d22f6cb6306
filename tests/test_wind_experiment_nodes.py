"""One short quad3d episode of the wind table through run_experiment.py and the real nodes: the
episode's result (position and attitude error from the log's ground truth, deadline misses), the
table's files and its figures.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from t2s_tools.bag.metrics import SAFETY_COUNTS
from t2s_tools.bag.reader import episode_from_log
from t2s_tools.stack.processes import REPO_ROOT

pytestmark = pytest.mark.nodes


def test_one_wind_cell_through_the_runner(tmp_path):
    out = tmp_path / 'results'
    proc = subprocess.run(
        [sys.executable, str(REPO_ROOT / 'scripts' / 'run_experiment.py'), '--plant', 'quad3d',
         '--table', 'wind', '--methods', 'nominal', '--conditions', 'circle/combined',
         '--seeds', '42', '--duration', '2', '--out', str(out)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    key = 'quad3d-circle-combined-nominal-s42'
    result = json.loads((out / 'episodes' / f'{key}.json').read_text())
    assert result['ok'] and result['steps'] == 100 and result['plant'] == 'quad3d'
    assert result['deadline_misses'] == 0
    # the safety counts travel into the episode file and the table's cell (nominal: all 0)
    assert all(result[key] == 0 for key in SAFETY_COUNTS), result
    episode = episode_from_log(out / 'logs' / f'{key}.mcap')
    assert episode.state_topic == '/t2s/sim/ground_truth'
    assert result['mean_error'] == episode.mean_error
    assert result['mean_attitude_error_rad'] == pytest.approx(episode.mean_attitude_error)
    assert 0.0 < result['mean_error'] < 1.0 and result['mean_attitude_error_rad'] > 0.0
    doc = json.loads((out / 'quad3d_wind.json').read_text())
    cells = {(c['condition'], c['method']): c for c in doc['cells']}
    cell = cells[('circle/combined', 'nominal')]
    assert cell['mean'] == result['mean_error'] and cell['misses_total'] == 0
    assert cell['fallback_steps'] == [0] and cell['fallback_steps_total'] == 0
    assert math.isnan(cell['std'])                      # one seed, ddof 1
    assert math.isnan(cells[('circle/combined', 't2s')]['mean'])   # not run: incomplete
    assert '### 3D quadrotor: wind' in (out / 'quad3d_wind.md').read_text()
    for name in ('quad3d_wind_error.png', 'quad3d_wind_paths.png'):
        assert (out / 'figures' / name).stat().st_size > 10_000
