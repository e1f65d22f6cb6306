"""The learned methods alone, beside their rows behind the safety net (ROS-free): episodes with
the nominal fallback disabled (keys, run_stack arguments, provenance), their table rows and
claims on synthetic results, ``run_experiment.py --check`` and ``--fallback``, and the reference
loop flying a forced failure through.
"""
from __future__ import annotations

import dataclasses
import json
import math

import pytest

from t2s_tools.experiments import cli, provenance, sweep
from t2s_tools.experiments.claims import check_claims, claims_markdown
from t2s_tools.experiments.runner import RunSettings, driver_env, paths
from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import (
    ALONE_NODE_PARAM,
    TABLE_DEFS,
    Cell,
    Condition,
    EpisodeSpec,
    TableDef,
    aggregate,
    conditions,
    episodes,
)

LEARNED = ('neural', 't2s_no_time', 't2s_one_scale', 't2s')


def test_an_episode_alone_is_another_episode_with_the_fallback_parameter():
    cond = Condition('circle', 'combined')
    net = EpisodeSpec('wind', '', 't2s', cond, 42, plant='quad3d')
    alone = dataclasses.replace(net, fallback=False)
    assert net.key == 'quad3d-circle-combined-t2s-s42'            # the stored episodes keep theirs
    assert alone.key == 'quad3d-circle-combined-t2s-alone-s42'
    assert alone.group != net.group
    assert ALONE_NODE_PARAM not in ' '.join(net.run_stack_args())
    args = alone.run_stack_args()
    assert args[args.index('--node-param') + 1] == 'controller.fallback_enabled=false'
    assert args[:args.index('--node-param')] == net.run_stack_args()
    rt = dataclasses.replace(alone, mode='realtime')
    assert rt.key == 'quad3d-circle-combined-t2s-alone-realtime-s42'
    assert rt.run_stack_args()[-2:] == ['--node-param', ALONE_NODE_PARAM]
    # a stored result of one is never taken for the other
    settings = RunSettings(plant='quad3d')
    assert settings.provenance(net)['config_hash'] != settings.provenance(alone)['config_hash']


def test_run_stack_takes_the_parameter_for_the_controller():
    from t2s_tools.stack.cli import parse_args
    from t2s_tools.stack.episode_params import node_params

    spec = EpisodeSpec('1', 'scaled', 't2s', Condition('stabilization', 'linear'), 42,
                       fallback=False)
    params = node_params(parse_args(spec.run_stack_args()))
    assert params['controller']['fallback_enabled'] is False
    net = node_params(parse_args(dataclasses.replace(spec, fallback=True).run_stack_args()))
    assert 'fallback_enabled' not in net['controller']        # the node's default: true


def test_which_tables_have_rows_alone():
    for name in ('1', '2', '3', 'wind', 'wind_none', 'wind_realtime'):
        tdef = TABLE_DEFS[name]
        assert tdef.alone == tuple(m for m in tdef.methods if m in LEARNED), name
        rows = list(tdef.rows)
        for m in tdef.alone:                        # each right below its row behind the net
            assert rows[rows.index((m, True)) + 1] == (m, False)
    assert TABLE_DEFS['payload'].alone == ()
    assert {s.fallback for s in episodes(['payload'], ['scaled'], [42])} == {True}
    specs = episodes(['2'], ['scaled'], [42])
    assert {s.method for s in specs if not s.fallback} == {'neural', 't2s'}
    with pytest.raises(ValueError, match='learned methods'):
        TableDef('x', 'planar', ('nominal', 't2s'), lambda _p: [], alone=('nominal',))


def _results(table: str, net: dict[str, float], alone: dict[str, float] | None,
             seeds=(42, 43), protocol='') -> dict[str, dict]:
    """Synthetic results of every cell of ``table``: ē = value + 0.001 (seed - 42); behind the net
    t2s flew 30 fallback steps in seed 43; alone, each episode degraded once."""
    tdef = TABLE_DEFS[table]
    out = {}
    for cond in conditions(table, protocol):
        for method, on in tdef.rows:
            values = net if on else alone
            if values is None or method not in values:
                continue
            for s in seeds:
                out[tdef.spec(protocol, method, cond, s, on).key] = {
                    'ok': True, 'mean_error': values[method] + 0.001 * (s - 42),
                    'mean_attitude_error_rad': 0.1, 'deadline_misses': 0,
                    'fallback_steps': 30 if on and method == 't2s' and s == 43 else 0,
                    'degradations': (1 if on and method == 't2s' and s == 43 else 0) if on else 1}
    return out


NET = {'nominal': 0.040, 'neural': 0.035, 't2s_no_time': 0.032, 't2s_one_scale': 0.033,
       't2s': 0.025, 'oracle': 0.020}


def test_the_rows_alone_sit_beside_those_behind_the_net_with_their_fallback_figures():
    alone = dict(NET, t2s=0.045)                          # t2s alone: worse than nominal
    cells = aggregate('wind', '', _results('wind', NET, alone), [42, 43])
    by = {(c.condition, c.method, c.fallback): c for c in cells}
    net, solo = by[('circle/mwi', 't2s', True)], by[('circle/mwi', 't2s', False)]
    assert net.mean == pytest.approx(0.0255) and solo.mean == pytest.approx(0.0455)
    assert solo.row == 't2s (alone)' and net.row == 't2s'
    assert net.fallback_steps_total == 30 and solo.fallback_steps_total == 0
    assert solo.degradations == [1, 1] and solo.degradations_total == 2
    assert solo.captured_share == pytest.approx((0.0405 - 0.0455) / (0.0405 - 0.0205))
    assert ('circle/mwi', 'nominal', False) not in by                    # nominal has one row
    text = markdown_table('wind', cells)
    rows = [line.split(' | ')[0] for line in text.splitlines() if line.startswith('| ')]
    assert rows[:11] == ['| method', '| nominal', '| neural', '| neural (alone)', '| t2s_no_time',
                         '| t2s_no_time (alone)', '| t2s_one_scale', '| t2s_one_scale (alone)',
                         '| t2s', '| t2s (alone)', '| oracle']
    assert '30 (max 30 / episode)' in text and '0 (disabled; 2 degradation(s))' in text
    assert '[fallback: 30 steps in 1 episode(s)]' in text
    planar = markdown_table('1', aggregate('1', 'scaled', _results(
        '1', NET, alone, protocol='scaled'), [42, 43]))
    assert '| t2s (alone) | 0.0455 ± 0.0005' in planar
    assert '[degraded 2 times in 2 episode(s)]' in planar and '"(alone)"' in planar


def test_a_table_without_its_episodes_alone_still_renders():
    cells = aggregate('wind', '', _results('wind', NET, None), [42, 43])
    solo = next(c for c in cells if c.method == 't2s' and not c.fallback)
    assert math.isnan(solo.mean) and solo.missing_seeds == [42, 43]
    assert solo.fallback_steps_total is None
    assert '| t2s (alone) | incomplete (missing seeds [42, 43])' in markdown_table('wind', cells)
    # a table file made before the rows alone existed: its cells are those behind the net
    old = {k: v for k, v in cells[0].to_dict().items()
           if k not in ('fallback', 'degradations', 'degradations_total')}
    assert Cell(**old).fallback is True


def test_every_claim_about_a_learned_method_says_if_it_holds_without_the_net_and_alone():
    alone = dict(NET, t2s=0.045)
    cells = aggregate('wind', '', _results('wind', NET, alone), [42, 43])
    by = {(c.condition, c.claim): c for c in check_claims('wind', cells)}
    beats = by[('circle/mwi', 't2s beats nominal')]
    assert beats.holds is True and beats.fallback_steps == 30 and beats.without_fallback is False
    assert beats.alone == 'fails' and beats.holds_alone is False
    assert 't2s 0.04550, nominal 0.04050' in beats.alone_detail
    lowest = by[('circle/mwi', 't2s lowest of the learned methods')]
    assert lowest.holds is True and lowest.holds_alone is False              # neural beats it alone
    text = claims_markdown(list(by.values()))
    assert ('| wind |  | circle/mwi | t2s beats nominal | holds | 30 | no (30 steps) | **fails** |'
            in text)
    assert 'with 0 fallback steps' in text and 'hold with 0 fallback steps' in text
    # alone as good as behind the net, where the net never flew: holds both ways
    clean = _results('wind', NET, NET)
    for res in clean.values():
        res['fallback_steps'] = 0
    by = {(c.condition, c.claim): c for c in check_claims(
        'wind', aggregate('wind', '', clean, [42, 43]))}
    assert all(c.without_fallback is True and c.holds_alone is True for c in by.values())


def test_claims_alone_are_not_run_or_incomplete_where_the_rows_alone_are():
    cells = aggregate('wind', '', _results('wind', NET, None), [42, 43])
    claims = check_claims('wind', cells)
    assert claims and all(c.alone == 'not run' and c.holds_alone is None for c in claims)
    assert '| not run |' in claims_markdown(claims)
    partial = _results('wind', NET, NET)
    gone = TABLE_DEFS['wind'].spec('', 't2s', Condition('circle', 'mwi'), 43, fallback=False)
    del partial[gone.key]
    by = {(c.condition, c.claim): c for c in check_claims(
        'wind', aggregate('wind', '', partial, [42, 43]))}
    assert by[('circle/mwi', 't2s beats nominal')].alone == 'incomplete'
    assert by[('circle/tii', 't2s beats nominal')].alone == 'holds'
    # the realtime table: the bounds' claims are not about a learned method
    rt = {c.claim: c for c in check_claims('wind_realtime', aggregate(
        'wind_realtime', '', _results('wind_realtime', NET, NET), [42, 43]))}
    assert rt['nominal: 0 deadline misses'].alone == 'n/a'
    assert rt['nominal: 0 deadline misses'].fallback_steps is None
    assert rt['t2s: 0 deadline misses'].alone == 'holds'
    assert '| nominal: 0 deadline misses | holds | n/a | n/a | n/a |' in claims_markdown(list(rt.values()))


def test_check_lists_the_missing_episodes_alone(tmp_path, capsys):
    settings = RunSettings(duration_s=20.0, env=driver_env(), plant='quad3d')
    specs = episodes(['wind_realtime'], [], [42, 43, 44])
    for spec in specs:
        if spec.fallback:                    # every episode behind the net is stored and current
            path = paths(tmp_path, spec)[1]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({'key': spec.key, 'ok': True, 'mean_error': 0.02,
                                        **provenance.stamp(spec, 'quad3d', 20.0, settings.env, '')}))
    assert cli.run_experiment_main(['--plant', 'quad3d', '--table', 'wind_realtime', '--check',
                                    '--out', str(tmp_path)]) == 1
    out = capsys.readouterr().out
    missing = sorted(line.split()[1] for line in out.splitlines() if line.startswith('missing'))
    assert missing == sorted(s.key for s in specs if not s.fallback) and len(missing) == 4 * 3
    assert all('-alone-realtime-s' in key for key in missing)
    assert '18 current, 0 stale, 12 missing (alone: 0 current, 0 stale, 12 missing' in out
    # --fallback on checks only the episodes behind the net
    assert cli.run_experiment_main(['--plant', 'quad3d', '--table', 'wind_realtime', '--check',
                                    '--fallback', 'on', '--out', str(tmp_path)]) == 0


def test_run_experiment_runs_the_rows_alone_or_only_them(tmp_path, monkeypatch):
    calls = []

    def fake_run_specs(specs, out, settings, backend, force=False, progress=None):
        specs = list(specs)
        calls.append(specs)
        for s in specs:
            progress.report(s, {'ok': True, 'mean_error': 0.03 if s.fallback else 0.05,
                                'fallback_steps': 0, 'degradations': 0 if s.fallback else 2})
        return progress

    monkeypatch.setattr(cli, 'run_specs', fake_run_specs)
    base = ['--table', '2', '--protocol', 'scaled', '--seeds', '42', '--conditions',
            'circle/linear', '--out', str(tmp_path), '--no-figures']
    assert cli.run_experiment_main(base) == 0
    assert {(s.method, s.fallback) for s in calls[-1]} == {
        ('nominal', True), ('neural', True), ('t2s', True), ('oracle', True),
        ('neural', False), ('t2s', False)}
    doc = json.loads((tmp_path / 'table2.json').read_text())
    solo = next(c for c in doc['cells'] if c['method'] == 't2s' and not c['fallback']
                and c['condition'] == 'circle/linear')
    assert solo['mean'] == pytest.approx(0.05) and solo['degradations_total'] == 2
    assert '| t2s (alone) | 0.0500 ± 0.0000' in (tmp_path / 'table2.md').read_text()
    assert cli.run_experiment_main(base + ['--fallback', 'off']) == 0
    assert {(s.method, s.fallback) for s in calls[-1]} == {('neural', False), ('t2s', False)}


def test_sweep_episodes_alone_keep_the_bounds_as_they_are():
    items = sweep.entries(['t2s'], {})
    specs = sweep.sweep_specs(items, [Condition('circle', 'linear')], [42], 'scaled', fallback=False)
    assert {(s.method, s.fallback) for s in specs} == {('t2s', False), ('nominal', True),
                                                       ('oracle', True)}
    results = {s.key: {'ok': True, 'mean_error': e} for s, e in zip(
        sorted(specs, key=lambda s: s.method), (0.03, 0.01, 0.02))}   # nominal, oracle, t2s
    (row, *_bounds) = sweep.rank(items, [Condition('circle', 'linear')], [42], 'scaled', results,
                                 fallback=False)
    assert row['conditions']['circle/linear']['captured_share'] == pytest.approx(0.5)


@pytest.mark.parametrize('fallback', [True, False])
def test_the_reference_loop_rescues_a_forced_failure_only_behind_the_net(monkeypatch, fallback):
    from t2s_controller.mpc import Mpc

    real = Mpc.solve

    def failing(self, x0, t_s):   # steps 20, 21 and 22 fail: 3 in a row degrade the flight
        out = real(self, x0, t_s)
        if round(t_s / 0.02) in (20, 21, 22):
            return dataclasses.replace(out, status=1, qp_status='injected failure')
        return out

    monkeypatch.setattr(Mpc, 'solve', failing)
    spec = EpisodeSpec('sweep', 'scaled', 't2s', Condition('stabilization', 'periodic'), 42,
                       fallback=fallback)
    res = sweep.reference_episode(spec, {}, duration_s=1.5)
    assert res['ok'] and res['fallback_enabled'] is fallback and res['failed_solves'] == 3
    assert res['degradations'] == 1
    if fallback:   # the net: nominal from step 23 for at least the gate's window (50 steps)
        assert res['fallbacks'] == 1 and res['fallback_steps'] >= 50
    else:          # alone: counted, not rescued
        assert res['fallbacks'] == 0 and res['fallback_steps'] == 0
