"""The methods table (ROS-free): its parts' episodes (counts, the methods each plant flies, the rows
alone, the episodes it shares with the other tables and the realtime pass's lockstep comparison),
every column of its Markdown and the cost block with and without benchmark files, its claims on
synthetic results, and the command line's ``--table methods`` with a stand-in for the runner.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from t2s_common.core.methods import METHODS, method_estimated_disturbance
from t2s_common.plants import get_plant
from t2s_tools.experiments import cli
from t2s_tools.experiments.claims import check_claims, claims_markdown
from t2s_tools.experiments.claims import main as check_claims_main
from t2s_tools.experiments.methods_table import (
    bench_path,
    cost_markdown,
    lockstep_beside,
    methods_document,
)
from t2s_tools.experiments.runner import RunSettings, driver_env
from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import (
    PLANT_TABLES,
    TABLE_DEFS,
    TABLE_GROUPS,
    aggregate,
    episodes,
    flown_methods,
    parse_seeds,
    tables_of,
)

PARTS = ('methods_planar', 'methods_quad3d', 'methods_realtime')
LEARNED = ('neural', 't2s_no_time', 't2s_one_scale', 't2s', 'ssi', 'stgp')
WIND = ('mwi', 'combined', 'strong')


def _specs(part, seeds=None):
    return episodes([part], [], parse_seeds(seeds or TABLE_DEFS[part].seeds))


def test_the_parts_every_method_each_plant_flies_and_the_episode_count():
    assert TABLE_GROUPS['methods'] == PARTS
    assert TABLE_DEFS['methods_quad3d'].methods == METHODS                     # all nine
    assert flown_methods('planar') == tuple(m for m in METHODS if m != 'dob')
    with pytest.raises(ValueError, match='planar plant has no estimator'):
        method_estimated_disturbance('dob', 'planar')     # why dob is not in the planar part
    assert method_estimated_disturbance('dob', 'quad3d') is True
    for part in PARTS:
        tdef = TABLE_DEFS[part]
        assert tdef.alone == tuple(m for m in tdef.methods if m in LEARNED)
        assert 'ssi' in tdef.alone and 'stgp' in tdef.alone and 'dob' not in tdef.alone
    planar, lock, rt = (_specs(p) for p in PARTS)
    assert len(planar) == 2 * (8 + 6) * 10                       # 280
    assert len(lock) == 2 * 4 * (9 + 6) * 10                     # 1200
    assert len(rt) == 1 * (9 + 6) * 3                            # 45
    keys = [s.key for s in planar + lock + rt]
    assert len(keys) == len(set(keys)) == 1525                   # none runs twice
    assert {(s.protocol, s.condition.label) for s in planar} == {
        ('scaled', 'stabilization/linear'), ('scaled', 'stabilization/periodic')}
    assert {s.condition.disturbance for s in lock} == {'none', 'mwi', 'combined', 'strong'}
    assert {s.condition.task for s in lock} == {'circle', 'figure8'}
    assert set(get_plant('quad3d').disturbances) >= {'none', 'mwi', 'combined', 'strong'}
    assert {(s.mode, s.seed in (42, 43, 44)) for s in rt} == {('realtime', True)}
    assert {(s.plant, s.mode) for s in lock} == {('quad3d', 'lockstep')}


def test_the_parts_share_their_episodes_with_the_other_tables_and_stay_out_of_all():
    assert PLANT_TABLES == {'planar': ('1', '2', '3', 'payload'),
                            'quad3d': ('wind', 'wind_none', 'wind_realtime')}
    assert tables_of('all', 'quad3d') == PLANT_TABLES['quad3d']
    assert tables_of('methods', 'planar') == ('methods_planar',)
    assert tables_of('methods', 'quad3d') == ('methods_quad3d', 'methods_realtime')
    seeds = range(42, 52)
    planar = {s.key for s in _specs('methods_planar')}
    assert {s.key for s in episodes(['1'], ['scaled'], seeds)} < planar
    lock = {s.key for s in _specs('methods_quad3d')}
    wind = {s.key for s in episodes(['wind', 'wind_none'], [], seeds)
            if s.condition.task != 'hover' and s.condition.disturbance != 'tii'}
    assert wind < lock and len(lock - wind) == 600
    rt = {s.key for s in _specs('methods_realtime')}
    assert {s.key for s in episodes(['wind_realtime'], [], [42, 43, 44])} < rt
    # a shared episode is the same episode to the runner: the same key and configuration hash
    table1 = episodes(['1'], ['scaled'], [42])[0]
    ours = next(s for s in _specs('methods_planar', '42') if s.key == table1.key)
    settings = RunSettings(plant='planar', env=driver_env())
    assert ours.table != table1.table
    assert settings.provenance(ours) == settings.provenance(table1)
    # dob flies with the 3D plant's estimator (its default): the episode needs no extra argument
    from t2s_tools.stack.cli import parse_args
    from t2s_tools.stack.episode_params import node_params

    spec = next(s for s in _specs('methods_quad3d') if s.method == 'dob')
    params = node_params(parse_args(spec.run_stack_args() + ['--plant', 'quad3d']))
    assert params['estimator']['publish_disturbance'] is True


def test_the_realtime_lockstep_comparison_is_the_lockstep_parts_own_episodes():
    rt, lock = _specs('methods_realtime'), {s.key for s in _specs('methods_quad3d')}
    beside = {s.key.replace('-realtime-', '-') for s in rt}
    assert beside < lock                                   # the same seeds' lockstep episodes
    assert not beside & {s.key for s in rt}
    assert all(s.mode == 'realtime' for s in rt)           # the pass runs no lockstep episode


def _value(cond: str, method: str, on: bool) -> float:
    """A synthetic ē where every methods claim holds: the wind raises nominal, the learned
    methods and dob get 75 % of the oracle's gain (alone: 50 %)."""
    nom = 0.050 if cond.endswith('strong') else 0.020 if cond.endswith('none') else 0.030
    orc = 0.6 * nom
    if method == 'nominal':
        return nom
    if method == 'oracle':
        return orc
    return nom - (0.75 if on else 0.5) * (nom - orc)


def _results(part, value=_value, seeds=None, misses=None, crashed=(), fallback=None):
    """Per-episode results of ``part``: ē = value + 0.001 (seed - 42), attitude 10 ē, thrust rate
    0.1 + ē, misses per method, ``crashed`` (method, seed) pairs, fallback steps per method."""
    tdef = TABLE_DEFS[part]
    protocol = tdef.protocols_for(('scaled',))[0]
    out = {}
    for cond in tdef.conditions(protocol):
        for method, on in tdef.rows:
            for s in parse_seeds(seeds or tdef.seeds):
                e = value(cond.label, method, on)
                if e is None:
                    continue
                e += 0.001 * (s - 42)
                out[tdef.spec(protocol, method, cond, s, on).key] = {
                    'ok': True, 'mean_error': e, 'mean_attitude_error_rad': 10 * e,
                    'thrust_rate_rms': 0.1 + e, 'deadline_misses': (misses or {}).get(method, 0),
                    'crashed': (method, s) in crashed,
                    'fallback_steps': (fallback or {}).get(method, 0) if on else 0,
                    'degradations': 0 if on else 1}
    return out


def _cells(part, results, seeds=None):
    tdef = TABLE_DEFS[part]
    seeds = parse_seeds(seeds or tdef.seeds)
    return [c for p in tdef.protocols_for(('scaled',)) for c in aggregate(part, p, results, seeds)]


def _write(out, part, cells, seeds=None):
    tdef = TABLE_DEFS[part]
    (out / f'{tdef.stem}.json').write_text(json.dumps(
        {'table': part, 'seeds': parse_seeds(seeds or tdef.seeds),
         'cells': [c.to_dict() for c in cells]}))


def test_every_column_of_a_cell(tmp_path):
    results = _results('methods_quad3d', misses={'stgp': 1}, crashed={('ssi', 43), ('ssi', 47)},
                       fallback={'t2s': 12})
    cells = _cells('methods_quad3d', results)
    by = {(c.condition, c.row): c for c in cells}
    dob = by[('circle/mwi', 'dob')]
    assert dob.mean == pytest.approx(0.03 - 0.75 * 0.012 + 0.0045)
    assert dob.std == pytest.approx(np.std(np.arange(10) * 0.001, ddof=1))
    assert dob.captured_share == pytest.approx(0.75)
    text = markdown_table('methods_quad3d', cells)
    for section in ('**Position error ē (m)**', '**Attitude error (rad)**', '**Command chatter**',
                    '**Fallback steps**', '**Deadline misses**', '**Crashes**'):
        assert text.count(section) == 1, section
    rows = [line.split(' | ')[0] for line in text.split('**Crashes**')[1].splitlines()
            if line.startswith('| ')]
    assert rows == ['| method', '| nominal', '| neural', '| neural (alone)', '| t2s_no_time',
                    '| t2s_no_time (alone)', '| t2s_one_scale', '| t2s_one_scale (alone)', '| t2s',
                    '| t2s (alone)', '| oracle', '| dob', '| ssi', '| ssi (alone)', '| stgp',
                    '| stgp (alone)']
    assert '| ssi | 2 of 10 (seeds [43, 47])' in text and '| dob | 0 of 10 |' in text
    assert '[2 crashed: seeds [43, 47]]' in text
    assert '(75 %)' in text and '(50 %)' in text                      # behind the net, alone
    assert '10 (max 1 / episode)' in text                             # stgp's misses
    assert '120 (max 12 / episode)' in text                           # t2s's fallback steps
    assert '0 (disabled; 10 degradation(s))' in text
    calm = by[('circle/none', 'dob')]                 # the first column
    assert f'| dob | {calm.attitude_mean:.4f} ± {calm.attitude_std:.4f} |' in text
    assert calm.attitude_mean == pytest.approx(10 * calm.mean)
    assert f'| dob | {calm.thrust_rate_mean:.3f} |' in text and 'Seeds [42, 43, 44, 45, 46, 47, 48, 49, 50, 51]' in text
    planar = markdown_table('methods_planar', _cells('methods_planar', _results('methods_planar')))
    assert '| method | scaled: stabilization/linear | scaled: stabilization/periodic |' in planar
    assert '**Crashes**' in planar and '**Attitude error' not in planar and 'dob' not in planar
    assert '| stgp (alone) |' in planar


def test_the_document_puts_the_realtime_pass_beside_the_same_seeds_lockstep_cells(tmp_path):
    assert 'No results (`methods_planar.json`)' in methods_document(tmp_path)
    _write(tmp_path, 'methods_planar', _cells('methods_planar', _results('methods_planar')))
    lock_cells = _cells('methods_quad3d', _results('methods_quad3d'))
    _write(tmp_path, 'methods_quad3d', lock_cells)
    rt = _cells('methods_realtime', _results('methods_realtime', misses={'neural': 2}))
    _write(tmp_path, 'methods_realtime', rt)
    beside = {c.row: c for c in lockstep_beside(lock_cells, [42, 43, 44])}
    assert set(beside) == {c.row for c in rt}
    t2s = beside['t2s']
    assert t2s.seeds == [42, 43, 44] and t2s.condition == 'circle/combined'
    assert t2s.mean == pytest.approx(0.03 - 0.75 * 0.012 + 0.001)      # not the 42-51 mean
    assert t2s.captured_share == pytest.approx(0.75) and t2s.ddof == 1
    assert t2s.attitude_mean == pytest.approx(10 * t2s.mean)
    assert t2s.thrust_rate_mean == pytest.approx(0.1 + t2s.mean)
    assert t2s.fallback_steps == [0, 0, 0] and beside['t2s (alone)'].degradations_total == 3
    assert beside['neural'].misses_total == 0
    doc = methods_document(tmp_path)
    assert doc.count('### Methods:') == 3 and '### Cost per method' in doc
    head = next(line for line in doc.split('### Methods: 3D quadrotor, realtime')[1].splitlines()
                if line.startswith('| method'))
    assert head == '| method | circle/combined, realtime | circle/combined, lockstep |'
    assert 'realtime beside lockstep' in doc and '| neural | 6 (max 2 / episode) | 0 (max 0' in doc
    # a lockstep part without results: its column is incomplete, never made up
    (tmp_path / 'methods_quad3d.json').unlink()
    assert 'incomplete (missing seeds [42, 43, 44])' in methods_document(tmp_path)


def _bench(out, plant, method, kind, doc, noise=True):
    path = bench_path(out, plant, method, kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(('residual: median ... (the summary lines)\n' if noise else '') + json.dumps(doc))


def test_the_cost_block_with_and_without_benchmark_files(tmp_path):
    text = cost_markdown(tmp_path)
    rows = [line for line in text.splitlines() if line.startswith('| planar') or
            line.startswith('| quad3d')]
    assert len(rows) == 8 + 9
    assert '| quad3d | dob | not measured | no learner | not measured |' in rows
    assert '| planar | t2s | not measured | not measured | not measured |' in rows
    stats = {'median_ms': 1.234, 'p99_ms': 2.5, 'mean_ms': 1.3, 'max_ms': 3.0, 'n': 999}
    _bench(tmp_path, 'quad3d', 't2s', 'mpc', {'plant': 'quad3d', 'method': 't2s',
                                             'residual': stats, 'nominal': dict(stats, median_ms=0.8)})
    _bench(tmp_path, 'quad3d', 'nominal', 'mpc', {'plant': 'quad3d', 'method': 't2s',
                                                 'residual': stats, 'nominal': dict(stats, median_ms=0.8)})
    _bench(tmp_path, 'quad3d', 't2s', 'update', {'plant': 'quad3d', 'method': 't2s',
                                                'fast': dict(stats, median_ms=0.61),
                                                'slow': dict(stats, median_ms=4.2)}, noise=False)
    _bench(tmp_path, 'quad3d', 'ssi', 'update', {'plant': 'quad3d', 'method': 'ssi',
                                                'fast': dict(stats, median_ms=0.05), 'slow': None})
    _bench(tmp_path, 'quad3d', 't2s', 'realtime', {'method': 't2s',
                                                  'peak_rss_mb': {'learner': 412.3, 'controller': 201.0}})
    _bench(tmp_path, 'planar', 'ssi', 'mpc', {'plant': 'planar', 'method': 't2s', 'residual': stats,
                                             'nominal': stats})
    bad = bench_path(tmp_path, 'planar', 'stgp', 'update')
    bad.write_text('no JSON here\n')
    text = cost_markdown(tmp_path)
    assert ('| quad3d | t2s | 1.23 ms (p99 2.50) | fast 0.61 ms, slow 4.20 ms | controller 201 MB, '
            'learner 412 MB |') in text
    assert '| quad3d | nominal | 0.80 ms (p99 2.50) | no learner | not measured |' in text
    assert '| quad3d | ssi | not measured | fast 0.05 ms, no slow update | not measured |' in text
    assert '| planar | ssi | wrong file (method t2s) |' in text      # another method's file
    assert '| planar | stgp | not measured | unreadable (' in text
    assert 'bench/<plant>_<method>_{mpc,update,realtime}.json' in text
    assert '### Cost per method' in methods_document(tmp_path)


def _claims(part, value=_value, **kw):
    return check_claims(part, _cells(part, _results(part, value, **kw)))


def test_the_methods_claims_hold_on_good_results():
    claims = _claims('methods_quad3d') + _claims('methods_realtime')
    names = sorted((c.table, c.condition, c.claim) for c in claims)
    dob = [n for n in names if n[2] == 'dob captures >= 50% of the oracle gain']
    assert sorted(n[1] for n in dob) == ['circle/combined', 'circle/mwi', 'figure8/combined',
                                         'figure8/mwi']
    beats = [n for n in names if n[2] in ('ssi beats nominal', 'stgp beats nominal')]
    assert len(beats) == 2 * 2 * 3 and {n[1].split('/')[1] for n in beats} == set(WIND)
    strong = [n for n in names if n[2].startswith('nominal: ē under strong')]
    assert [n[1] for n in strong] == ['circle/strong']
    misses = [n for n in names if n[2].endswith('0 deadline misses')]
    assert len(misses) == 9 and {n[0] for n in misses} == {'methods_realtime'}
    assert len(claims) == 4 + 12 + 1 + 9
    assert all(c.holds is True for c in claims), [c for c in claims if c.holds is not True]
    by = {(c.condition, c.claim): c for c in claims}
    ssi = by[('circle/strong', 'ssi beats nominal')]
    assert ssi.fallback_steps == 0 and ssi.without_fallback is True and ssi.alone == 'holds'
    assert by[('circle/mwi', 'dob captures >= 50% of the oracle gain')].alone == 'n/a'
    assert 'x2.22' in by[('circle/strong', 'nominal: ē under strong >= 2x without wind')].detail
    assert _claims('methods_planar') == []


def test_the_methods_claims_fail_where_the_numbers_say_so():
    def bad(cond, method, on):
        if (cond, method) == ('figure8/combined', 'dob'):
            return 0.027                                   # 25 % of the gain
        if (cond, method) == ('circle/strong', 'stgp') and on:
            return 0.051                                   # worse than nominal
        if (cond, method) == ('figure8/mwi', 'ssi') and not on:
            return 0.031                                   # alone: worse than nominal
        if (cond, method) == ('circle/none', 'nominal'):
            return 0.030                                   # strong only 1.58 x
        if (cond, method) == ('circle/mwi', 'oracle'):
            return 0.0297                                  # gains 1 %: within noise
        return _value(cond, method, on)

    by = {(c.condition, c.claim): c for c in _claims('methods_quad3d', bad, fallback={'ssi': 7})}
    share = by[('figure8/combined', 'dob captures >= 50% of the oracle gain')]
    assert share.holds is False and 'share 0.25' in share.detail
    assert share.without_fallback is None                 # not about a learned method
    noise = by[('circle/mwi', 'dob captures >= 50% of the oracle gain')]
    assert noise.holds is None and 'not decidable' in noise.detail
    stgp = by[('circle/strong', 'stgp beats nominal')]
    assert stgp.holds is False and stgp.without_fallback is False and 'stgp 0.05550' in stgp.detail
    ssi = by[('figure8/mwi', 'ssi beats nominal')]
    assert ssi.holds is True and ssi.fallback_steps == 70 and ssi.without_fallback is False
    assert ssi.alone == 'fails' and ssi.holds_alone is False
    strong = by[('circle/strong', 'nominal: ē under strong >= 2x without wind')]
    assert strong.holds is False and 'x1.58' in strong.detail
    rt = {c.claim: c for c in _claims('methods_realtime', misses={'dob': 1})}
    assert rt['dob: 0 deadline misses'].holds is False
    assert rt['dob: 0 deadline misses'].detail.startswith('3 misses')
    assert rt['stgp: 0 deadline misses'].holds is True and rt['stgp: 0 deadline misses'].alone == 'holds'
    text = claims_markdown(list(by.values()) + list(rt.values()))
    assert '**fails**' in text and 'no (70 steps)' in text


def test_an_incomplete_cell_leaves_its_methods_claims_undecided():
    def gap(cond, method, on):
        return None if (cond, method) in (('figure8/strong', 'ssi'), ('circle/none', 'nominal')) \
            else _value(cond, method, on)

    by = {(c.condition, c.claim): c for c in _claims('methods_quad3d', gap)}
    assert by[('figure8/strong', 'ssi beats nominal')].holds is None
    assert by[('figure8/strong', 'stgp beats nominal')].holds is True
    assert by[('circle/strong', 'nominal: ē under strong >= 2x without wind')].holds is None
    assert math.isnan(next(c.mean for c in _cells('methods_quad3d', _results('methods_quad3d', gap))
                           if c.condition == 'circle/none' and c.method == 'nominal'))


def test_check_claims_reads_the_methods_parts(tmp_path):
    _write(tmp_path, 'methods_quad3d', _cells('methods_quad3d', _results('methods_quad3d')))
    _write(tmp_path, 'methods_realtime', _cells('methods_realtime', _results(
        'methods_realtime', misses={'ssi': 2})))
    assert check_claims_main(['--out', str(tmp_path)]) == 0
    text = (tmp_path / 'claims.md').read_text()
    assert text.startswith('### Claims: quad3d')
    assert '| methods_quad3d |  | circle/mwi | dob captures >= 50% of the oracle gain | holds |' in text
    assert '| methods_realtime |  | circle/combined | ssi: 0 deadline misses | **fails** |' in text
    assert '25 hold, 1 fail, 0 incomplete' in text


def test_run_experiment_runs_the_methods_parts_of_the_plant(tmp_path, monkeypatch):
    calls = []

    def fake_run_specs(specs, out, settings, backend, force=False, progress=None):
        specs = list(specs)
        calls.append((specs, settings.plant))
        for s in specs:
            progress.report(s, {'ok': True, 'mean_error': 0.02, 'mean_attitude_error_rad': 0.1,
                                'deadline_misses': 0, 'fallback_steps': 0, 'degradations': 0})
        return progress

    monkeypatch.setattr(cli, 'run_specs', fake_run_specs)
    base = ['--out', str(tmp_path), '--no-figures']
    assert cli.run_experiment_main(['--plant', 'quad3d', '--table', 'methods', '--methods',
                                    'nominal', 'dob', '--conditions', 'circle/combined'] + base) == 0
    (lock, plant), (timed, plant_rt) = calls
    assert plant == plant_rt == 'quad3d'
    assert {s.key for s in lock} == {f'quad3d-circle-combined-{m}-s{s}' for m in ('nominal', 'dob')
                                     for s in range(42, 52)}
    assert {s.key for s in timed} == {f'quad3d-circle-combined-{m}-realtime-s{s}'
                                      for m in ('nominal', 'dob') for s in (42, 43, 44)}
    for stem in ('methods_quad3d', 'methods_quad3d_realtime'):
        assert (tmp_path / f'{stem}.json').exists() and (tmp_path / f'{stem}.md').exists()
    doc = (tmp_path / 'methods.md').read_text()
    assert 'No results (`methods_planar.json`)' in doc and '| quad3d | dob | not measured |' in doc
    assert '| dob | 0.0200 ± 0.0000 | 0.0200 ± 0.0000 |' in doc        # realtime | lockstep
    calls.clear()
    assert cli.run_experiment_main(['--table', 'methods', '--seeds', '42'] + base) == 0
    ((planar, plant),) = calls
    assert plant == 'planar' and {s.protocol for s in planar} == {'scaled'}
    assert {s.method for s in planar} == set(METHODS) - {'dob'} and len(planar) == 2 * 14
    assert 'No results' not in (tmp_path / 'methods.md').read_text()
    calls.clear()
    assert cli.run_experiment_main(['--plant', 'quad3d', '--table', 'all', '--seeds', '42',
                                    '--methods', 'nominal'] + base) == 0
    ran = [s for specs, _plant in calls for s in specs]
    assert {s.condition.disturbance for s in ran} == {'mwi', 'tii', 'combined', 'none'}  # no strong
    with pytest.raises(SystemExit):
        cli.run_experiment_main(['--table', 'methods_quad3d'] + base)    # a quad3d table
