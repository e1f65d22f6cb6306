"""The tuning screen (t2s_tools.experiments.screen, sweep.py --candidates / --rule clean_error): the
candidates file's validation, the committed 3D screen, candidates' overrides reaching the
episodes, the rule on synthetic results, the rows' safety columns and a sweep that resumes (no ROS).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml

from t2s_common.core.methods import load_method
from t2s_common.plants import get_plant
from t2s_tools.experiments import screen, sweep, sweep_reference
from t2s_tools.experiments.tables import Condition, EpisodeSpec

SCREEN_3D = Path(__file__).resolve().parents[1] / 'ros2_ws/src/t2s_tools/config/screen_quad3d.yaml'


def _cands(**methods):
    return {m: c for m, c in methods.items()}


@pytest.mark.parametrize('doc, plant, message', [
    (_cands(t2z={'a': {}}), 'quad3d', "unknown method 't2z'"),
    (_cands(nominal={'a': {}}), 'quad3d', "'nominal' is a bound"),
    (_cands(ssi={'a': {'metod': {}}}), 'quad3d', "candidate 'a' of 'ssi': unknown key(s) ['metod']"),
    (_cands(ssi={'a': {'method': {'schedules.fast.lrr': 0.1}}}), 'quad3d', "unknown key(s) ['lrr']"),
    (_cands(dob={'a': {'estimator': {'disturbance_sd': [1.0] * 6}}}), 'quad3d',
     "unknown estimator key(s) ['disturbance_sd']"),
    (_cands(dob={'a': {'estimator': {'disturbance_std': [1.0] * 3}}}), 'quad3d', 'disturbance_std'),
    (_cands(t2s={'a': {'estimator': {'disturbance_std': [1.0] * 3}}}), 'planar',
     'fly without an estimator on planar'),
    (_cands(ssi={'a': {}, 'b': {'method': {'schedules.fast.lr': 0.1}}},
            stgp={'c': {}}), 'quad3d', "same number of candidates, got {'ssi': 2, 'stgp': 1}"),
    (_cands(ssi={'a': {'method': {'schedules.fast.lr': 0.05}}, 'b': {}}), 'quad3d',
     "candidate 'b' of 'ssi': the same as candidate 'a'"),
    (_cands(ssi={}), 'quad3d', 'at least one candidate'),
    ([], 'quad3d', 'expected a mapping'),
])
def test_a_candidates_file_is_checked(doc, plant, message):
    with pytest.raises(ValueError) as err:
        screen.parse_candidates(doc, plant, sweep.BOUNDS)
    assert message in str(err.value)


def test_a_bad_candidates_file_is_named_and_stops_the_sweep(tmp_path, capsys):
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump({'ssi': {'a': {}}, 'stgp': {'b': {}, 'c': {
        'method': {'gp.noise_variance': 4.0}}}}))
    with pytest.raises(ValueError, match=f'{path}: .*same number'):
        screen.read_candidates(path, 'quad3d')
    assert sweep.main(['--plant', 'quad3d', '--candidates', str(path)]) == 2
    assert 'same number of candidates' in capsys.readouterr().err
    good = tmp_path / 'good.yaml'
    good.write_text(yaml.safe_dump({'ssi': {'a': {}}}))
    assert sweep.main(['--plant', 'quad3d', '--candidates', str(good), '--methods', 'stgp']) == 2
    assert "no candidates for ['stgp']" in capsys.readouterr().err
    assert sweep.main(['--plant', 'quad3d', '--candidates', str(good), '--set',
                       'schedules.fast.lr=0.1']) == 2


def test_the_3d_screen_has_three_candidates_per_method_around_the_current_ones():
    cands = screen.read_candidates(SCREEN_3D, 'quad3d', sweep.BOUNDS)
    by = {(c.method, c.name): c for c in cands}
    methods = {c.method for c in cands}
    assert methods == {'t2s', 't2s_no_time', 'neural', 't2s_one_scale', 'ssi', 'stgp', 'dob'}
    assert all(sum(c.method == m for c in cands) == 3 for m in methods)

    flown = {key: load_method(key[0], c.overrides or None, plant='quad3d') for key, c in by.items()}
    current = {m: load_method(m, plant='quad3d') for m in methods}

    def loaded(method, name):
        return flown[(method, name)]

    for (method, name), got in flown.items():   # every candidate keeps its Jacobian penalties
        assert (got.jacobian_penalty, got.input_jacobian_penalty) == (
            current[method].jacobian_penalty, current[method].input_jacobian_penalty), name
    # the current configuration is the screen's choice (docs/quad3d.md, "The tuning screen")
    for method, name in (('t2s', 'quad3d_fast_b4'), ('t2s_no_time', 'quad3d_fast_b4'),
                         ('neural', 'all_params'), ('t2s_one_scale', 'all_params'),
                         ('ssi', 'lr_0.05'), ('stgp', 'noise_40')):
        assert loaded(method, name) == current[method], (method, name)
    for method in ('t2s', 't2s_no_time'):
        assert loaded(method, 'quad3d').schedules[0].batch_size == 16
        assert loaded(method, 'planar').schedules == load_method(method).schedules
        b4 = loaded(method, 'quad3d_fast_b4').schedules
        assert b4[0].batch_size == 4 and b4[1] == loaded(method, 'quad3d').schedules[1]
    b = loaded('t2s', 'quad3d').schedules
    for method in ('neural', 't2s_one_scale'):
        assert loaded(method, 'all_params').schedules == load_method('neural').schedules
        (slow,) = loaded(method, 'slow_all').schedules
        assert slow.sets == ('fast', 'slow') and slow.batch_size == b[1].batch_size == 64
        (fast,) = loaded(method, 'fast_all_e10').schedules
        assert fast.every_steps == 10 and (fast.batch_size, fast.iterations) == (16, 5)
    assert [loaded('ssi', n).schedules[0].lr for n in ('lr_0.02', 'lr_0.05', 'lr_0.1')] == [
        0.02, 0.05, 0.1]
    assert [dict(loaded('stgp', n).gp)['noise_variance'] for n in (
        'noise_4', 'noise_40', 'noise_400')] == [4.0, 40.0, 400.0]
    plant_std = get_plant('quad3d').estimator_defaults['disturbance_std']
    for name, factor in (('dist_x0.3', 0.3), ('dist_x1', 1.0), ('dist_x3', 3.0)):
        got = screen.estimator_for(get_plant('quad3d'), 0.02, by[('dob', name)].estimator)
        assert got.disturbance_std == pytest.approx([factor * v for v in plant_std])


# -- the rule on synthetic results --------------------------------------------------------------
COND = Condition('circle', 'combined')
SEEDS = [100, 101]


def _screen_results(values: dict[tuple[str, str], tuple[float, dict]]) -> dict[str, dict]:
    """ē = value + 0.001 (seed - 100); ``extra`` (a field -> value on seed 101) on top."""
    out = {}
    for (method, variant), (value, extra) in values.items():
        for s in SEEDS:
            spec = EpisodeSpec('sweep', '', method, COND, s, variant=variant, plant='quad3d')
            out[spec.key] = {'ok': True, 'mean_error': value + 0.001 * (s - 100),
                             'fallback_steps': 0, 'failed_solves': 0, 'gate_refusals': 2,
                             'reason': 'duration_reached', 'thrust_rate_rms': 0.1 + 0.01 * (s - 100),
                             **(extra if s == 101 else {})}
    return out


def _items():
    return [sweep.Entry(n, m, {}, f'v{m}{n}', False) for m, n in (
        ('ssi', 'low_dirty'), ('ssi', 'mid'), ('ssi', 'high'), ('stgp', 'crash'), ('stgp', 'solve'),
        ('stgp', 'gone'))]


def test_the_clean_error_rule_never_chooses_a_dirty_candidate():
    results = _screen_results({
        ('nominal', ''): (0.05, {}), ('oracle', ''): (0.02, {}),
        ('ssi', 'vssilow_dirty'): (0.01, {'fallback_steps': 30}),
        ('ssi', 'vssimid'): (0.03, {}), ('ssi', 'vssihigh'): (0.04, {}),
        ('stgp', 'vstgpcrash'): (0.01, {'reason': 'attitude_limit'}),
        ('stgp', 'vstgpsolve'): (0.02, {'failed_solves': 1})})      # 'gone': no results
    rows = sweep.rank(_items(), [COND], SEEDS, '', results, 'quad3d', rule='clean_error')
    assert [(r['method'], r['label']) for r in rows] == [
        ('ssi', 'mid'), ('ssi', 'high'), ('ssi', 'low_dirty'), ('stgp', 'crash'),
        ('stgp', 'solve'), ('stgp', 'gone'), ('nominal', 'as defined'), ('oracle', 'as defined')]
    assert [r['chosen'] for r in rows[:6]] == [True, False, False, False, False, False]
    assert rows[2]['dirty'] == ['30 fallback steps'] and rows[3]['dirty'] == ['1 crashes']
    assert rows[4]['dirty'] == ['1 failed solves'] and rows[5]['dirty'] == ['incomplete']
    assert screen.choices(rows) == {'ssi': 'mid', 'stgp': None}
    assert rows[0]['gate_refusals'] == 4 and rows[0]['crashes'] == 0
    text = sweep.markdown(rows, SEEDS, '', 'reference loop', 'quad3d', rule='clean_error')
    assert '| 1 | ssi | mid |' in text and text.splitlines()[4].endswith('| **chosen** |')
    assert '| 3 | ssi | low_dirty |' in text and 'dirty: 30 fallback steps |' in text
    assert '| stgp | none clean |' in text and '| ssi | mid |' in text
    # the default ranking stays the captured share's: the dirty, lowest-ē rows first
    share = sweep.rank(_items(), [COND], SEEDS, '', results, 'quad3d')
    assert [r['label'] for r in share[:2]] == ['low_dirty', 'crash'] and 'chosen' not in share[0]
    with pytest.raises(ValueError, match='rule must be one of'):
        sweep.rank(_items(), [COND], SEEDS, '', results, 'quad3d', rule='best')


def test_a_bound_on_the_chatter_makes_a_smoother_candidate_the_choice():
    """With ``max_thrust_rate_rms`` a candidate whose commands chatter more than the bound in a
    condition (the mean over its seeds) is dirty, however low its ē; without it, it is chosen.
    """
    results = _screen_results({
        ('ssi', 'vssilow_dirty'): (0.01, {'thrust_rate_rms': 0.2}),   # seeds: 0.1, 0.2 -> 0.15
        ('ssi', 'vssimid'): (0.03, {}), ('ssi', 'vssihigh'): (0.04, {})})   # 0.1, 0.11 -> 0.105
    items = _items()[:3]
    assert screen.choices(sweep.rank(items, [COND], SEEDS, '', results, 'quad3d',
                                     rule='clean_error')) == {'ssi': 'low_dirty'}
    rows = sweep.rank(items, [COND], SEEDS, '', results, 'quad3d', rule='clean_error',
                      max_thrust_rate_rms=0.12)
    assert screen.choices(rows) == {'ssi': 'mid'}
    assert rows[2]['dirty'] == ['thrust_rate_rms 0.1500 > 0.12 in circle/combined']
    tight = sweep.rank(items, [COND], SEEDS, '', results, 'quad3d', rule='clean_error',
                       max_thrust_rate_rms=0.1)
    assert screen.choices(tight) == {'ssi': None}


def test_a_row_whose_episodes_lack_the_counts_is_not_clean():
    results = _screen_results({('ssi', 'vssimid'): (0.03, {})})
    for res in results.values():
        del res['fallback_steps']
    (row, *_) = sweep.rank(_items()[1:2], [COND], SEEDS, '', results, 'quad3d', rule='clean_error')
    assert row['fallback_steps'] is None and row['dirty'] == ['fallback steps unknown']
    assert not row['chosen']


def test_the_rows_carry_the_safety_columns():
    results = _screen_results({('ssi', 'vssimid'): (0.03, {'fallback_steps': 7, 'gate_refusals': 1})})
    (row, *_) = sweep.rank(_items()[1:2], [COND], SEEDS, '', results, 'quad3d')
    assert (row['fallback_steps'], row['failed_solves'], row['gate_refusals'], row['crashes']) == (
        7, 0, 3, 0)
    assert row['thrust_rate_rms'] == pytest.approx(0.105)
    per = row['conditions']['circle/combined']['episodes']
    assert [e['seed'] for e in per] == SEEDS and per[1]['fallback_steps'] == 7
    lines = sweep.markdown([row], SEEDS, '', 'reference loop', 'quad3d').splitlines()
    assert lines[2].endswith('| fallback steps | failed solves | gate refusals | crashes | '
                             'thrust rate rms |')
    assert lines[4].endswith('| 7 | 0 | 3 | 0 | 0.1050 |')


# -- candidates flown -----------------------------------------------------------------------------
def test_a_screen_flies_each_candidates_method_overrides_and_resumes(tmp_path, monkeypatch, capsys):
    path = tmp_path / 'screen.yaml'
    path.write_text(yaml.safe_dump({'t2s': {
        'f2': {'method': {'schedules.fast.every_steps': 2}},
        'f10': {'method': {'schedules': {'fast': {'every_steps': 10}}}}}}))
    seen = []
    real = sweep_reference.run_episode

    def spy(method, *args, **kw):
        seen.append((method.name, method.schedules[0].every_steps if method.schedules else None))
        return real(method, *args, **kw)

    monkeypatch.setattr(sweep_reference, 'run_episode', spy)
    out = tmp_path / 'run'
    args = ['--candidates', str(path), '--conditions', 'stabilization/periodic', '--seeds', '100',
            '--duration', '0.5', '--rule', 'clean_error', '--json', '--out', str(out)]
    assert sweep.main(args) == 0
    assert sorted(seen, key=str) == sorted([('t2s', 2), ('t2s', 10), ('nominal', None),
                                            ('oracle', None)], key=str)
    episodes = {r['variant']: r for r in map(json.loads, (
        ln for ln in capsys.readouterr().out.splitlines() if ln.startswith('{')))}
    table = json.loads((out / 'sweep.json').read_text())
    rows = {r['label']: r for r in table['rows']}
    assert episodes[rows['f2']['variant']]['updates']['fast'] == 12      # t_f = 2 over 25 steps
    assert episodes[rows['f10']['variant']]['updates']['fast'] == 3       # t_f = 10
    assert all(math.isfinite(r['thrust_rate_rms']) and r['crashes'] == 0 for r in rows.values())
    assert table['rule'] == 'clean_error' and set(table['choices']) == {'t2s'}
    assert table['choices']['t2s'] in ('f2', 'f10')
    stored = sorted((out / 'reference').glob('*.json'))
    assert len(stored) == 4 and all(json.loads(p.read_text())['source_hash'] for p in stored)
    # a rerun reuses every stored episode; one made with another configuration runs again
    seen.clear()
    stale = next(p for p in stored if 'nominal' in p.name)
    stale.write_text(json.dumps({**json.loads(stale.read_text()), 'config_hash': 'other'}))
    assert sweep.main(args) == 0
    assert seen == [('nominal', None)]
    assert json.loads((out / 'sweep.json').read_text())['rows'] == table['rows']


def test_a_candidates_estimator_overrides_reach_the_episode(tmp_path, monkeypatch):
    path = tmp_path / 'screen.yaml'
    path.write_text(yaml.safe_dump({'dob': {
        'quiet': {'estimator': {'disturbance_std': [0.02] * 3 + [0.5] * 3}},
        'loud': {'estimator': {'disturbance_std': [2.0] * 3 + [50.0] * 3}}}}))
    seen = []
    real = sweep_reference.run_episode

    def spy(method, *args, **kw):
        seen.append((method.name, kw['estimator'].disturbance_std))
        return real(method, *args, **kw)

    monkeypatch.setattr(sweep_reference, 'run_episode', spy)
    out = tmp_path / 'run'
    assert sweep.main(['--plant', 'quad3d', '--candidates', str(path), '--conditions',
                       'circle/combined', '--seeds', '100', '--duration', '0.3', '--out',
                       str(out)]) == 0
    plant_std = get_plant('quad3d').estimator_defaults['disturbance_std']
    assert sorted(seen) == sorted([('dob', (0.02,) * 3 + (0.5,) * 3), ('dob', (2.0,) * 3 + (50.0,) * 3),
                                   ('nominal', plant_std), ('oracle', plant_std)])
    rows = {r['label']: r for r in json.loads((out / 'sweep.json').read_text())['rows']}
    assert rows['quiet']['mean_error'] != rows['loud']['mean_error']
    assert rows['quiet']['estimator'] == {'disturbance_std': [0.02] * 3 + [0.5] * 3}
    assert rows['quiet']['variant'] != rows['loud']['variant']
    assert sweep.main(['--plant', 'quad3d', '--candidates', str(path), '--through', 'stack',
                       '--out', str(out)]) == 2          # the stack takes method overrides only
