"""The experiment definitions (ROS-free): episode lists, paper values, aggregation into cells."""
from __future__ import annotations

import math

import pytest

from t2s_tools.experiments.table_markdown import markdown_table
from t2s_tools.experiments.tables import (
    TABLE_METHODS,
    EpisodeSpec,
    aggregate,
    conditions,
    episodes,
    paper_value,
)


def test_episode_counts_per_table():
    seeds = list(range(42, 52))
    # every method behind the safety net, and the learned ones alone too (Tables 1-3)
    assert len(episodes(['1'], ['scaled'], seeds)) == (6 + 4) * 2 * 10
    assert len(episodes(['2'], ['paper'], seeds)) == (4 + 2) * 4 * 10
    assert len(episodes(['3'], ['scaled'], seeds)) == (4 + 2) * 8 * 10
    assert len(episodes(['payload'], ['paper'], seeds)) == 0  # payload exists only under scaled
    assert len(episodes(['payload'], ['scaled'], seeds)) == 6 * 2 * 10   # no rows alone


def test_table3_sweep_is_scaled_by_100_under_the_scaled_protocol():
    paper = [(c.amplitude, c.period_s) for c in conditions('3', 'paper')[:6]]
    scaled = [(c.amplitude, c.period_s) for c in conditions('3', 'scaled')[:6]]
    assert paper[0] == (0.001, 2.0) and scaled[0] == (0.1, 2.0)
    assert [a * 100 for a, _ in paper] == pytest.approx([a for a, _ in scaled])
    spec = EpisodeSpec('3', 'scaled', 't2s', conditions('3', 'scaled')[2], 42)
    assert spec.run_stack_args()[-4:] == ['--A', '0.3', '--period', '2.0']


def test_paper_values_are_the_spec_numbers():
    assert paper_value('1', 0, 't2s') == (0.0151, 0.0059)
    assert paper_value('1', 1, 'nominal') == (0.0376, 0.0056)
    assert paper_value('2', 3, 't2s') == (0.0280, None)
    assert paper_value('3', 7, 'neural') == (0.0266, None)
    assert paper_value('1', 0, 'oracle') is None


def _results(values: dict[str, float], protocol='scaled', seeds=(42, 43)):
    cond = conditions('1', protocol)[0]
    return {EpisodeSpec('1', protocol, m, cond, s).key: {'mean_error': v + 0.001 * (s - 42)}
            for m, v in values.items() for s in seeds}


def test_aggregate_mean_and_captured_share():
    values = {'nominal': 0.030, 'neural': 0.025, 't2s_no_time': 0.024, 't2s_one_scale': 0.023,
              't2s': 0.020, 'oracle': 0.010}
    cells = [c for c in aggregate('1', 'scaled', _results(values), [42, 43])
             if c.condition == 'stabilization/linear' and c.fallback]
    by = {c.method: c for c in cells}
    assert by['t2s'].mean == pytest.approx(0.0205)
    assert by['t2s'].captured_share == pytest.approx(0.5)
    assert by['t2s'].paper_mean == 0.0151
    assert '0.0205 ± 0.0005 (50 %) / paper 0.0151' in markdown_table('1', cells)


def test_a_missing_seed_makes_the_cell_incomplete_not_a_smaller_mean():
    values = {m: 0.02 for m in TABLE_METHODS['1']}
    results = _results(values)
    del results[EpisodeSpec('1', 'scaled', 't2s', conditions('1', 'scaled')[0], 43).key]
    cell = next(c for c in aggregate('1', 'scaled', results, [42, 43])
                if c.method == 't2s' and c.condition == 'stabilization/linear')
    assert math.isnan(cell.mean) and cell.missing_seeds == [43] and cell.seeds == [42]
    assert 'incomplete (missing seeds [43])' in markdown_table('1', [cell])


def test_no_captured_share_where_the_oracle_gain_is_within_noise():
    values = {'nominal': 0.0175, 'neural': 0.0176, 't2s_no_time': 0.0175, 't2s_one_scale': 0.0174,
              't2s': 0.0176, 'oracle': 0.0174}
    cells = aggregate('1', 'paper', _results(values, 'paper'), [42, 43])
    assert all(c.captured_share is None for c in cells if c.condition == 'stabilization/linear')


def _cells(protocol: str, condition: str, means: dict[str, float]):
    from t2s_tools.experiments.tables import Cell

    return [Cell(protocol, condition, m, [v], [42], [] if math.isfinite(v) else [42], v, 0.0,
                 None, None, None) for m, v in means.items()]


def test_claims_table1_scaled_hold_and_fail():
    from t2s_tools.experiments.claims import check_claims

    good = {'nominal': 0.030, 'neural': 0.018, 't2s_no_time': 0.017, 't2s_one_scale': 0.0175,
            't2s': 0.016, 'oracle': 0.015}
    by = {c.claim: c for c in check_claims('1', _cells('scaled', 'stabilization/linear', good))}
    assert all(c.holds is True for c in by.values()), by
    assert 'share 0.93' in by['t2s captures >= 50% of the gain'].detail
    bad = dict(good, t2s=0.0225, t2s_one_scale=0.031)
    by = {c.claim: c for c in check_claims('1', _cells('scaled', 'stabilization/linear', bad))}
    assert by['t2s lowest of the five'].holds is False            # neural/no_time lower
    assert by['t2s_one_scale better than nominal'].holds is False
    assert by['t2s captures >= 50% of the gain'].holds is True    # (0.030-0.0225)/0.015 = 0.5
    missing = dict(good, oracle=math.nan)
    by = {c.claim: c for c in check_claims('1', _cells('scaled', 'stabilization/linear', missing))}
    assert by['t2s captures >= 50% of the gain'].holds is None     # undecidable, not 'holds'
    assert by['t2s lowest of the five'].holds is True              # does not need the oracle


def test_claims_other_tables_and_paper_protocol():
    from t2s_tools.experiments.claims import check_claims, claims_markdown

    cells = _cells('scaled', 'circle/linear', {'nominal': 0.03, 'neural': 0.0141, 't2s': 0.0142,
                                                'oracle': 0.013})
    (c,) = check_claims('2', cells)
    assert c.claim == 't2s beats nominal and neural' and c.holds is False
    paper = _cells('paper', 'circle/linear', {'nominal': 0.0150, 'neural': 0.0151, 't2s': 0.0158,
                                               'oracle': 0.0149})
    (c,) = check_claims('2', paper)
    assert c.holds is False and 't2s +5.3 %' in c.detail and 'oracle gains 0.7 %' in c.detail
    text = claims_markdown(check_claims('2', cells + paper))
    assert text.count('**fails**') == 2 and '0 hold, 2 fail' in text


def test_fallback_steps_are_shown_per_cell_and_carried_by_the_claims():
    from t2s_tools.experiments.claims import check_claims, claims_markdown

    values = {'nominal': 0.030, 'neural': 0.025, 't2s_no_time': 0.024, 't2s_one_scale': 0.023,
              't2s': 0.020, 'oracle': 0.010}
    results = _results(values)
    for key, res in results.items():
        res['fallback_steps'] = 0
    cond = conditions('1', 'scaled')[0]
    results[EpisodeSpec('1', 'scaled', 't2s', cond, 43).key]['fallback_steps'] = 120
    cells = [c for c in aggregate('1', 'scaled', results, [42, 43])
             if c.condition == 'stabilization/linear']
    by = {c.method: c for c in cells if c.fallback}
    assert by['t2s'].fallback_steps == [0, 120] and by['t2s'].fallback_steps_total == 120
    assert by['neural'].fallback_steps_total == 0
    text = markdown_table('1', cells)
    assert '[fallback: 120 steps in 1 episode(s)]' in text
    assert text.count('steps in ') == 1                           # only the cell that fell back
    by = {c.claim: c for c in check_claims('1', cells)}
    # each claim carries the steps of its own learned methods, and says if it held without them
    lowest, share = by['t2s lowest of the five'], by['t2s captures >= 50% of the gain']
    no_time = by['t2s_no_time better than nominal']
    assert lowest.holds and lowest.fallback_steps == 120 and lowest.without_fallback is False
    assert share.fallback_steps == 120 and share.without_fallback is False
    assert no_time.holds and no_time.fallback_steps == 0 and no_time.without_fallback is True
    assert all(c.alone == 'not run' and c.holds_alone is None for c in by.values())
    text = claims_markdown(list(by.values()))
    assert '| holds | 120 | no (120 steps) | not run |' in text and '| holds | 0 | yes |' in text
    # a result without the count (an older run) is "not recorded", never a 0
    del results[EpisodeSpec('1', 'scaled', 'neural', cond, 42).key]['fallback_steps']
    cells = [c for c in aggregate('1', 'scaled', results, [42, 43])
             if c.condition == 'stabilization/linear']
    assert {c.method: c for c in cells if c.fallback}['neural'].fallback_steps_total is None
    by = {c.claim: c for c in check_claims('1', cells)}
    assert by['t2s lowest of the five'].fallback_steps is None          # neural is one of them
    assert by['t2s lowest of the five'].without_fallback is None
    assert by['t2s_no_time better than nominal'].fallback_steps == 0
    assert 'not recorded' in claims_markdown(list(by.values()))


def test_safety_counts_of_the_diagnostics_never_guess_a_zero():
    from t2s_tools.bag.metrics import SAFETY_COUNTS, safety_counts

    last = {'gate_refusals': '3', 'fallbacks': 1.0, 'fallback_steps': '57', 'degradations': '1',
            'failed_solves': 'nan'}
    assert safety_counts(last) == {'gate_refusals': 3, 'fallbacks': 1, 'fallback_steps': 57,
                                   'degradations': 1, 'failed_solves': None}
    assert safety_counts({}) == dict.fromkeys(SAFETY_COUNTS)
