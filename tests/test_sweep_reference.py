"""scripts/sweep_reference.py: override parsing and one short reference-loop sweep (no ROS)."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    'sweep_reference', Path(__file__).resolve().parents[1] / 'scripts' / 'sweep_reference.py')
sweep = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(sweep)


def test_parse_set_reads_yaml_values():
    assert sweep.parse_set(['schedules.fast.lr=1e-3', 'network.hidden=[32, 32]']) == {
        'schedules.fast.lr': 1e-3, 'network.hidden': [32, 32]}
    with pytest.raises(ValueError, match='KEY=VALUE'):
        sweep.parse_set(['no_equals'])


def test_overrides_apply_where_the_method_has_the_key():
    over = {'schedules.fast.every_steps': 10}
    t2s, partial = sweep._method('t2s', over)
    assert t2s.schedules[0].every_steps == 10 and not partial
    neural, partial = sweep._method('neural', over)          # neural has no 'fast' schedule
    assert partial and neural.schedules[0].every_steps == 25
    with pytest.raises(ValueError):
        sweep._method('t2s', {'schedules.fast.every_steps': 0})


def test_short_sweep_prints_a_row_per_episode(capsys):
    assert sweep.main(['--methods', 't2s', 'nominal', '--conditions', 'stabilization/periodic',
                       '--seeds', '42', '--duration', '1.0', '--jobs', '1', '--json']) == 0
    out = capsys.readouterr().out.splitlines()
    rows = [json.loads(ln) for ln in out if ln.startswith('{')]
    assert [r['method'] for r in rows] == ['t2s', 'nominal']
    assert rows[0]['updates'] == {'fast': 10, 'slow': 2}   # t_f = 5, t_s = 25 over 50 steps
    assert rows[0]['mean_error'] != rows[1]['mean_error']
    assert any(ln.startswith('t2s') and 'stabilization/periodic' in ln for ln in out)
    assert sweep.main(['--conditions', 'periodic']) == 2      # not task/disturbance
