"""The sweep (t2s_tools.experiments.sweep): override grids, variants, the ranked table; one short
reference-loop sweep (no ROS)."""
from __future__ import annotations

import json
import math

import pytest
import yaml

from t2s_common.core.methods import METHODS, load_method, method_from_dict
from t2s_tools.experiments import sweep
from t2s_tools.experiments.tables import Condition


def test_parse_grid_reads_yaml_value_lists():
    assert sweep.parse_grid(['schedules.fast.lr=1e-3,1e-2', 'network.hidden=[32, 32],[64]']) == {
        'schedules.fast.lr': [1e-3, 1e-2], 'network.hidden': [[32, 32], [64]]}
    assert sweep.parse_grid(['schedules.fast.iterations=5']) == {'schedules.fast.iterations': [5]}
    for bad in (['no_equals'], ['a='], ['a=1', 'a=2']):
        with pytest.raises(ValueError):
            sweep.parse_grid(bad)


def test_grid_points_are_every_combination():
    points = sweep.grid_points({'a': [1, 2], 'b': ['x', 'y', 'z']})
    assert len(points) == 6 and {'a': 2, 'b': 'z'} in points
    assert sweep.grid_points({}) == [{}]


def test_overrides_apply_where_the_method_has_the_key():
    over = {'schedules.fast.every_steps': 10}
    assert sweep.method_overrides('t2s', over) == over
    assert sweep.method_overrides('neural', over) == {}      # neural has no 'fast' schedule
    with pytest.raises(ValueError):
        sweep.method_overrides('t2s', {'schedules.fast.every_steps': 0})
    items = sweep.entries(['t2s', 'neural'], {'schedules.fast.every_steps': [5, 10]})
    assert len(items) == 4 and len({e.variant for e in items if e.method == 't2s'}) == 2
    neural = [e for e in items if e.method == 'neural']
    assert all(e.partial and e.variant == '' for e in neural)   # unchanged: runs once


def test_a_variant_methods_file_holds_the_overridden_method():
    for name in METHODS:   # the entry round-trips
        assert method_from_dict(name, sweep.method_entry(load_method(name))) == load_method(name)
    text = sweep.variant_methods_yaml('t2s', {'schedules.fast.iterations': 5})
    doc = yaml.safe_load(text)
    assert method_from_dict('t2s', doc['methods']['t2s']).schedules[0].iterations == 5
    assert method_from_dict('neural', doc['methods']['neural']) == load_method('neural')


def test_the_methods_file_variable_is_what_the_nodes_load(tmp_path, monkeypatch):
    from t2s_common.core.methods import METHODS_FILE_ENV

    path = tmp_path / 'methods.yaml'
    path.write_text(sweep.variant_methods_yaml('t2s', {'schedules.fast.every_steps': 7}))
    monkeypatch.setenv(METHODS_FILE_ENV, str(path))
    assert load_method('t2s').schedules[0].every_steps == 7
    monkeypatch.delenv(METHODS_FILE_ENV)
    assert load_method('t2s').schedules[0].every_steps == 5


def _results(values: dict[tuple[str, str], float], conds, seeds=(42, 43)):
    out = {}
    for (method, variant), v in values.items():
        for cond in conds:
            for s in seeds:
                spec = sweep.EpisodeSpec('sweep', 'scaled', method, cond, s, variant=variant)
                out[spec.key] = {'ok': True, 'mean_error': v + 0.001 * (s - 42)}
    return out


def test_rank_orders_by_mean_captured_share_and_keeps_failures_visible():
    conds = [Condition('stabilization', 'linear')]
    items = [sweep.Entry('a=1', 't2s', {'a': 1}, 'v1', False),
             sweep.Entry('a=2', 't2s', {'a': 2}, 'v2', False),
             sweep.Entry('a=3', 't2s', {'a': 3}, 'v3', False)]
    results = _results({('nominal', ''): 0.03, ('oracle', ''): 0.01, ('t2s', 'v1'): 0.025,
                        ('t2s', 'v2'): 0.015, ('t2s', 'v3'): 0.012}, conds)
    failed = sweep.EpisodeSpec('sweep', 'scaled', 't2s', conds[0], 43, variant='v3').key
    results[failed] = {'ok': False, 'mean_error': math.nan}
    rows = sweep.rank(items, conds, [42, 43], 'scaled', results)
    assert [(r['label'], r['method']) for r in rows] == [
        ('a=2', 't2s'), ('a=1', 't2s'), ('a=3', 't2s'), ('as defined', 'nominal'),
        ('as defined', 'oracle')]
    assert rows[0]['mean_captured_share'] == pytest.approx(0.75)      # (0.0305-0.0155)/0.02
    assert not rows[2]['complete'] and rows[2]['mean_captured_share'] is None
    lines = sweep.markdown(rows, [42, 43], 'scaled', 'reference loop').splitlines()
    assert lines[4].startswith('| 1 | t2s | a=2 | 75 % |')
    assert lines[6].startswith('| 3 | t2s | a=3 | incomplete | incomplete |')
    assert lines[7].startswith('| (bound) | nominal |')


def test_short_reference_sweep_writes_one_ranked_table(tmp_path, capsys):
    out = tmp_path / 'sweep'
    assert sweep.main(['--methods', 't2s', '--set', 'schedules.fast.iterations=5,20',
                       '--conditions', 'stabilization/periodic', '--seeds', '42', '--duration', '1.0',
                       '--jobs', '1', '--json', '--out', str(out)]) == 0
    rows = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith('{')]
    assert len(rows) == 4                                       # 2 variants + nominal + oracle
    t2s = [r for r in rows if r['method'] == 't2s']
    assert {r['updates']['fast'] for r in t2s} == {10}          # t_f = 5 over 50 steps
    assert t2s[0]['mean_error'] != t2s[1]['mean_error']        # the iterations matter
    table = json.loads((out / 'sweep.json').read_text())
    assert [r['method'] for r in table['rows']].count('t2s') == 2 and len(table['rows']) == 4
    assert (out / 'sweep.md').read_text().startswith('### Sweep')
    assert sweep.main(['--conditions', 'periodic']) == 2        # not task/disturbance


# -- the 3D quadrotor ---------------------------------------------------------------------------
def test_a_quad3d_variant_file_keeps_the_plant_layer_under_the_overrides(tmp_path, monkeypatch):
    from t2s_common.core.methods import METHODS_FILE_ENV

    base = load_method('t2s', plant='quad3d')
    assert base.schedules[1].batch_mode == 'fifo_reservoir'          # the plant's own schedule
    kept = sweep.method_overrides('t2s', {'schedules.slow.batch_size': 128}, plant='quad3d')
    text = sweep.variant_methods_yaml('t2s', kept, plant='quad3d')
    doc = yaml.safe_load(text)
    assert 't2s' not in doc['plant_overrides']['quad3d']             # baked into the entry
    assert 't2s_no_time' in doc['plant_overrides']['quad3d']         # the others' stay
    path = tmp_path / 'methods.yaml'
    path.write_text(text)
    monkeypatch.setenv(METHODS_FILE_ENV, str(path))
    got = load_method('t2s', plant='quad3d')
    assert got.schedules[1].batch_size == 128
    assert got == load_method('t2s', {'schedules.slow.batch_size': 128}, plant='quad3d')
    monkeypatch.delenv(METHODS_FILE_ENV)
    assert load_method('t2s_no_time', plant='quad3d').schedules == base.schedules


def test_quad3d_sweep_episodes_carry_the_plant_and_no_protocol():
    items = sweep.entries(['t2s'], sweep.parse_grid(['schedules.fast.iterations=5,10']), 'quad3d')
    conds = [Condition('circle', 'combined')]
    specs = sweep.sweep_specs(items, conds, [42], '', 'quad3d')
    keys = sorted(s.key for s in specs)
    assert len(keys) == 4 and 'quad3d-circle-combined-nominal-s42' in keys
    assert all(s.plant == 'quad3d' and '--protocol' not in s.run_stack_args() for s in specs)


def test_short_quad3d_reference_sweep(tmp_path, capsys):
    out = tmp_path / 'sweep'
    assert sweep.main(['--plant', 'quad3d', '--methods', 't2s',
                       '--set', 'schedules.fast.iterations=1,5', '--conditions', 'circle/combined',
                       '--seeds', '42', '--duration', '0.4', '--json', '--out', str(out)]) == 0
    rows = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith('{')]
    assert {r['plant'] for r in rows} == {'quad3d'} and len(rows) == 4
    t2s = [r for r in rows if r['method'] == 't2s']
    fast = {r['updates']['fast'] for r in t2s}
    assert len(fast) == 1 and 8 <= fast.pop() <= 10                   # t_f = 2 over 20 steps
    assert t2s[0]['mean_error'] != t2s[1]['mean_error']               # the iterations matter
    assert all(math.isfinite(r['mean_attitude_error_rad']) for r in rows)
    table = json.loads((out / 'sweep.json').read_text())
    assert table['plant'] == 'quad3d' and table['protocol'] == ''
    assert 'Plant quad3d' in (out / 'sweep.md').read_text()


def test_a_reference_sweep_flies_the_3d_plant_on_its_estimator_as_the_stack_does():
    from t2s_common.plants import get_plant
    from t2s_controller.estimator import estimator_config_for
    from t2s_tools.experiments.reference_loop import run_episode

    spec = sweep.EpisodeSpec('sweep', 'scaled', 'nominal', sweep.Condition('hover', 'mwi'), 100,
                             plant='quad3d')
    row = sweep.reference_episode(spec, {}, 0.5)
    plant = get_plant('quad3d')
    method = load_method('nominal', plant=plant)
    disturbance = plant.disturbance_config('mwi', 'scaled')
    on_estimate = run_episode(method, 'hover', disturbance, 100, 0.5, plant=plant,
                              estimator=estimator_config_for(plant, 0.02))
    on_sensor = run_episode(method, 'hover', disturbance, 100, 0.5, plant=plant)
    assert row['mean_error'] == on_estimate.mean_error != on_sensor.mean_error


@pytest.mark.parametrize('plant', [None, 'quad3d'])
def test_an_ssi_variant_file_holds_the_feature_model_and_its_sgd_schedule(tmp_path, monkeypatch,
                                                                         plant):
    from t2s_common.core.methods import METHODS_FILE_ENV

    grid = {'schedules.fast.lr': [0.1], 'network.length_scale': [2.0]}
    (entry,) = sweep.entries(['ssi'], grid, plant=plant)
    path = tmp_path / 'methods.yaml'
    path.write_text(sweep.variant_methods_yaml('ssi', entry.overrides, plant=plant))
    monkeypatch.setenv(METHODS_FILE_ENV, str(path))
    got = load_method('ssi', plant=plant)
    monkeypatch.delenv(METHODS_FILE_ENV)
    assert got == load_method('ssi', entry.overrides, plant=plant)
    assert (got.network.features, got.network.length_scale) == ('rff', 2.0)
    assert (got.schedules[0].optimizer, got.schedules[0].lr) == ('sgd', 0.1)
