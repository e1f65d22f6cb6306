"""The 3D quadrotor's tables (ROS-free): episode lists, aggregation (ddof 1, captured share, attitude
error, deadline misses), the claims on synthetic results, check_claims' files and the command line's
wiring with a stand-in for the runner.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from t2s_common.plants import get_plant
from t2s_tools.experiments import cli
from t2s_tools.experiments.claims import check_claims, claims_markdown
from t2s_tools.experiments.claims import main as check_claims_main
from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import (
    PLANT_TABLES,
    REALTIME_NODE_PARAMS,
    TABLE_DEFS,
    Cell,
    aggregate,
    conditions,
    episodes,
    parse_seeds,
)

METHODS = ('nominal', 'neural', 't2s_no_time', 't2s_one_scale', 't2s', 'oracle')


def test_the_wind_table_is_every_task_scenario_method_and_seed():
    specs = episodes(['wind'], ['scaled', 'paper'], range(42, 52))   # one protocol of its own
    # 6 methods behind the safety net, the 4 learned ones alone too
    assert len(specs) == 3 * 3 * (6 + 4) * 10 == len({s.key for s in specs})
    plant = get_plant('quad3d')
    assert {s.condition.task for s in specs} == set(plant.tasks) == {'hover', 'circle', 'figure8'}
    assert {s.condition.disturbance for s in specs} == {'mwi', 'tii', 'combined'}
    assert set(plant.disturbances) >= {'mwi', 'tii', 'combined', 'none'}
    assert {s.method for s in specs} == set(METHODS)
    assert {(s.plant, s.mode, s.protocol) for s in specs} == {('quad3d', 'lockstep', '')}
    spec = specs[0]
    assert spec.key == 'quad3d-hover-mwi-nominal-s42'
    assert spec.run_stack_args() == ['--method', 'nominal', '--task', 'hover',
                                     '--disturbance', 'mwi', '--seed', '42']


def test_the_none_and_realtime_tables():
    none = episodes(['wind_none'], [], range(42, 52))
    assert {c.label for c in conditions('wind_none', '')} == {'hover/none', 'circle/none',
                                                             'figure8/none'}
    assert len(none) == 3 * (6 + 4) * 10
    rt = episodes(['wind_realtime'], [], parse_seeds(TABLE_DEFS['wind_realtime'].seeds))
    assert len(rt) == (6 + 4) * 3 and {s.seed for s in rt} == {42, 43, 44}
    assert {s.condition.label for s in rt} == {'circle/combined'}
    spec = next(s for s in rt if s.method == 't2s' and s.seed == 42 and s.fallback)
    assert spec.key == 'quad3d-circle-combined-t2s-realtime-s42'
    args = spec.run_stack_args()
    assert args[args.index('--mode') + 1] == 'realtime'
    params = [args[i + 1] for i, a in enumerate(args) if a == '--node-param']
    assert params == list(REALTIME_NODE_PARAMS) and 'learner.cpu_mask=2' in params
    # the lockstep cell of the same condition is another episode
    lock = episodes(['wind'], [], [42])
    assert spec.key not in {s.key for s in lock}
    assert spec.group != next(s for s in lock if s.method == 't2s' and s.fallback and
                              s.condition.label == 'circle/combined').group


def test_the_planar_tables_keep_their_keys_and_arguments():
    assert PLANT_TABLES['planar'] == ('1', '2', '3', 'payload')
    assert PLANT_TABLES['quad3d'] == ('wind', 'wind_none', 'wind_realtime')
    spec = episodes(['1'], ['scaled'], [42])[0]
    assert spec.key == 'scaled-stabilization-linear-nominal-s42'
    assert spec.run_stack_args() == ['--method', 'nominal', '--task', 'stabilization',
                                     '--disturbance', 'linear', '--protocol', 'scaled',
                                     '--seed', '42']
    assert TABLE_DEFS['1'].ddof == 0 and TABLE_DEFS['wind'].ddof == 1


def _wind_results(table: str, values: dict[tuple[str, str], float], seeds=(42, 43, 44),
                  misses: dict[str, int] | None = None,
                  alone: dict[tuple[str, str], float] | None = None) -> dict[str, dict]:
    """Per-episode results: ē = value + 0.001 (seed - 42) (the std over 42-44 is 0.001 with
    ddof 1), attitude 10 ē, misses per method (default 0); with ``alone``, the rows alone too
    (their values, one degradation each, no fallback step)."""
    out = {}
    tdef = TABLE_DEFS[table]
    for cond in conditions(table, ''):
        for method, on in tdef.rows:
            if not on and alone is None:
                continue
            for s in seeds:
                table_of = values if on else alone
                e = table_of.get((cond.label, method), table_of.get(('*', method)))
                out[tdef.spec('', method, cond, s, on).key] = {
                    'ok': True, 'mean_error': e + 0.001 * (s - 42),
                    'mean_attitude_error_rad': 10 * (e + 0.001 * (s - 42)),
                    'deadline_misses': (misses or {}).get(method, 0),
                    'fallback_steps': 0, 'degradations': 0 if on else 1}
    return out


GOOD = {('*', 'nominal'): 0.040, ('*', 'neural'): 0.035, ('*', 't2s_no_time'): 0.032,
        ('*', 't2s_one_scale'): 0.033, ('*', 't2s'): 0.025, ('*', 'oracle'): 0.020}


def test_aggregation_ddof_1_share_attitude_and_misses():
    results = _wind_results('wind', GOOD, misses={'t2s': 2})
    cells = aggregate('wind', '', results, [42, 43, 44])
    assert len(cells) == 9 * (6 + 4)
    by = {(c.condition, c.method): c for c in cells if c.fallback}
    t2s = by[('circle/combined', 't2s')]
    assert t2s.mean == pytest.approx(0.026)
    assert t2s.std == pytest.approx(0.001)                       # ddof 1 (ddof 0: 0.000816)
    assert t2s.std == pytest.approx(np.std(t2s.errors, ddof=1)) and t2s.ddof == 1
    assert t2s.captured_share == pytest.approx(0.75)             # (0.041 - 0.026) / (0.041 - 0.021)
    assert t2s.attitude_mean == pytest.approx(0.26) and t2s.attitude_std == pytest.approx(0.01)
    assert t2s.deadline_misses == [2, 2, 2] and t2s.misses_total == 6
    assert by[('circle/combined', 'nominal')].misses_total == 0
    text = markdown_table('wind', cells)
    assert '**Attitude error (rad)**' in text and '**Deadline misses**' in text
    assert '0.0260 ± 0.0010 (75 %)' in text and '6 (max 2 / episode)' in text
    assert 'ddof 1' in text


def test_a_missing_seed_or_miss_count_leaves_the_cell_incomplete():
    results = _wind_results('wind', GOOD)
    spec = TABLE_DEFS['wind'].spec('', 't2s', conditions('wind', '')[0], 43)
    del results[spec.key]
    other = TABLE_DEFS['wind'].spec('', 'neural', conditions('wind', '')[0], 44)
    results[other.key]['deadline_misses'] = None     # a result without the simulator's count
    by = {(c.condition, c.method): c for c in aggregate('wind', '', results, [42, 43, 44])
          if c.fallback}
    cell = by[('hover/mwi', 't2s')]
    assert math.isnan(cell.mean) and cell.missing_seeds == [43] and cell.misses_total is None
    neural = by[('hover/mwi', 'neural')]
    assert math.isfinite(neural.mean) and neural.misses_total is None
    assert 'incomplete (missing seeds [43])' in markdown_table('wind', list(by.values()))
    # one seed: the mean, no std with ddof 1
    one = aggregate('wind', '', _wind_results('wind', GOOD, seeds=(42,)), [42])
    assert all(math.isnan(c.std) for c in one) and '± n/a' in markdown_table('wind', one)


def _claims(table, values, seeds=(42, 43, 44), misses=None):
    cells = aggregate(table, '', _wind_results(table, values, seeds, misses), list(seeds))
    return check_claims(table, cells)


def test_the_wind_claims_hold_cell_by_cell_on_good_results():
    claims = _claims('wind', GOOD)
    names = [(c.condition, c.claim) for c in claims]
    lowest = [n for n in names if n[1] == 't2s lowest of the learned methods']
    assert sorted(c for c, _ in lowest) == ['circle/combined', 'circle/mwi', 'circle/tii']
    assert len([n for n in names if n[1] == 't2s beats nominal']) == 9
    share = [c for c, n in names if n.startswith('t2s captures')]
    assert sorted(share) == sorted(f'{t}/{d}' for t in ('hover', 'circle', 'figure8')
                                   for d in ('mwi', 'combined'))
    assert all(c.holds is True for c in claims), [c for c in claims if c.holds is not True]


def test_the_wind_claims_fail_where_the_numbers_say_so():
    bad = dict(GOOD)
    bad[('circle/tii', 't2s_no_time')] = 0.024              # beats t2s on one circle scenario
    bad[('hover/mwi', 't2s')] = 0.041                       # worse than nominal
    bad[('figure8/combined', 't2s')] = 0.035                # 25 % of the gain
    bad[('hover/combined', 'oracle')] = 0.045               # oracle no better than nominal
    bad[('figure8/mwi', 'oracle')] = 0.0395                 # gains 1.2 %: within noise
    by = {(c.condition, c.claim): c for c in _claims('wind', bad)}
    assert by[('circle/tii', 't2s lowest of the learned methods')].holds is False
    assert by[('circle/mwi', 't2s lowest of the learned methods')].holds is True
    assert by[('hover/mwi', 't2s beats nominal')].holds is False
    assert by[('figure8/combined', 't2s captures >= 50% of the oracle gain')].holds is False
    assert 'share 0.25' in by[('figure8/combined', 't2s captures >= 50% of the oracle gain')].detail
    undecided = by[('hover/combined', 't2s captures >= 50% of the oracle gain')]
    assert undecided.holds is None and 'not decidable' in undecided.detail
    noise = by[('figure8/mwi', 't2s captures >= 50% of the oracle gain')]
    assert noise.holds is None and 'gains 1.2 %' in noise.detail
    text = claims_markdown(list(by.values()))
    assert '**fails**' in text and 'incomplete' in text


def test_no_harm_under_no_wind_and_realtime_misses():
    ok = {('*', m): 0.020 for m in METHODS}
    ok[('*', 'neural')] = 0.0208                             # 4 % worse: holds
    claims = _claims('wind_none', ok)
    assert len(claims) == 3 and all(c.holds is True for c in claims)
    harm = dict(ok)
    harm[('circle/none', 't2s_one_scale')] = 0.0213          # 6.5 % worse: fails
    by = {c.condition: c for c in _claims('wind_none', harm)}
    assert by['circle/none'].holds is False and 't2s_one_scale' in by['circle/none'].detail
    assert by['hover/none'].holds is True
    rt = {c.claim: c for c in _claims('wind_realtime', GOOD, misses={'neural': 1})}
    assert len(rt) == 6
    assert rt['neural: 0 deadline misses'].holds is False
    assert rt['neural: 0 deadline misses'].detail.startswith('3 misses')
    assert all(c.holds for name, c in rt.items() if not name.startswith('neural'))


def test_an_incomplete_cell_is_never_a_pass():
    results = _wind_results('wind', GOOD)
    for key in [k for k in results if k.startswith('quad3d-circle-mwi-t2s_one_scale')]:
        del results[key]
    by = {(c.condition, c.claim): c
          for c in check_claims('wind', aggregate('wind', '', results, [42, 43, 44]))}
    assert by[('circle/mwi', 't2s lowest of the learned methods')].holds is None
    assert by[('circle/mwi', 't2s beats nominal')].holds is True


def _write_table(out, table, results, seeds):
    tdef = TABLE_DEFS[table]
    cells = aggregate(table, '', results, seeds)
    (out / f'{tdef.stem}.json').write_text(json.dumps(
        {'table': table, 'seeds': seeds, 'cells': [c.to_dict() for c in cells]}))


def test_check_claims_writes_a_section_per_plant(tmp_path, capsys):
    assert check_claims_main(['--out', str(tmp_path)]) == 2              # nothing to check
    planar = [Cell('scaled', 'stabilization/linear', m, [e], [42], [], e, 0.0, None, None, None)
              for m, e in (('nominal', 0.03), ('neural', 0.025), ('t2s_no_time', 0.022),
                           ('t2s_one_scale', 0.024), ('t2s', 0.02), ('oracle', 0.01))]
    (tmp_path / 'table1.json').write_text(json.dumps({'cells': [c.to_dict() for c in planar]}))
    _write_table(tmp_path, 'wind', _wind_results('wind', GOOD), [42, 43, 44])
    _write_table(tmp_path, 'wind_realtime', _wind_results('wind_realtime', GOOD,
                                                          misses={'t2s': 4}), [42, 43, 44])
    assert check_claims_main(['--out', str(tmp_path)]) == 0
    text = (tmp_path / 'claims.md').read_text()
    planar_part, quad3d_part = text.split('### Claims: quad3d')
    assert planar_part.startswith('### Claims\n') and '| 1 | scaled |' in planar_part
    assert '| wind |  | circle/combined | t2s lowest of the learned methods | holds |' in quad3d_part
    assert '| wind_realtime |  | circle/combined | t2s: 0 deadline misses | **fails** |' in quad3d_part
    stored = json.loads((tmp_path / 'claims.json').read_text())
    assert {c['table'] for c in stored} == {'1', 'wind', 'wind_realtime'}
    assert 't2s: 0 deadline misses' in capsys.readouterr().out


def test_run_experiment_runs_the_3d_tables_through_the_one_runner(tmp_path, monkeypatch):
    calls = []

    def fake_run_specs(specs, out, settings, backend, force=False, progress=None):
        specs = list(specs)
        calls.append((specs, settings.plant, backend.jobs))
        for s in specs:
            progress.report(s, {'ok': True, 'mean_error': 0.02, 'mean_attitude_error_rad': 0.1,
                                'deadline_misses': 0})
        return progress

    monkeypatch.setattr(cli, 'run_specs', fake_run_specs)
    with pytest.raises(SystemExit):                     # a quad3d table needs --plant quad3d
        cli.run_experiment_main(['--table', 'wind', '--out', str(tmp_path)])
    assert cli.run_experiment_main(['--plant', 'quad3d', '--table', 'wind', 'wind_realtime',
                                    '--methods', 'nominal', 'oracle', '--conditions',
                                    'circle/combined', '--jobs', '2', '--out', str(tmp_path),
                                    '--no-figures']) == 0
    (lock, plant, jobs), (timed, plant_rt, jobs_rt) = calls
    assert plant == plant_rt == 'quad3d' and jobs == 2 and jobs_rt == 1   # realtime alone
    assert {s.key for s in lock} == {f'quad3d-circle-combined-{m}-s{s}' for m in ('nominal', 'oracle')
                                     for s in range(42, 52)}
    assert {s.seed for s in timed} == {42, 43, 44} and {s.mode for s in timed} == {'realtime'}
    doc = json.loads((tmp_path / 'quad3d_wind.json').read_text())
    assert doc['plant'] == 'quad3d' and doc['ddof'] == 1 and doc['seeds'] == list(range(42, 52))
    cells = {(c['condition'], c['method']): c for c in doc['cells']}
    assert cells[('circle/combined', 'oracle')]['misses_total'] == 0
    assert math.isnan(cells[('circle/mwi', 'nominal')]['mean'])         # not run: incomplete
    assert (tmp_path / 'quad3d_wind_realtime.md').read_text().startswith('### 3D quadrotor: realtime')

