"""run_experiment.py's grouping and retry logic, without ROS: episodes that differ only in the seed
run through one ``run_stack.py --seeds`` call; what that call loses is retried alone, never
dropped; stored results are skipped."""
from __future__ import annotations

import importlib.util
import json
import math

import pytest

from t2s_tools.experiments.tables import EpisodeSpec, conditions, episodes, parse_seeds
from t2s_tools.stack.processes import SCRIPTS


def _load_run_experiment():
    spec = importlib.util.spec_from_file_location('run_experiment_under_test',
                                                  SCRIPTS / 'run_experiment.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


rx = _load_run_experiment()


def _spec(seed: int, method: str = 't2s') -> EpisodeSpec:
    return EpisodeSpec('1', 'scaled', method, conditions('1', 'scaled')[1], seed)


def _summary(seed: int, **extra) -> str:
    return json.dumps({'seed': seed, 'mean_error': 0.01 * seed, 'fast_updates': 200,
                       'slow_updates': 40, 'wall_s': 1.0, 'reason': 'duration_reached', **extra})


def _fake_result(spec, summary, log, attempt):
    return {'key': spec.key, 'seed': spec.seed, 'mean_error': summary['mean_error'],
            'steps': 1000, 'attempts': attempt, 'ok': True}


class Recorder:
    """``report`` and ``single`` stand-ins that remember their calls."""

    def __init__(self) -> None:
        self.reported: list[tuple[int, dict]] = []
        self.singles: list[tuple[int, tuple]] = []

    def report(self, spec, result) -> None:
        self.reported.append((spec.seed, result))

    def single(self, spec, out, force, timeout_s, attempts=(1, 2)):
        self.singles.append((spec.seed, attempts))
        return {'key': spec.key, 'seed': spec.seed, 'mean_error': 1.0, 'ok': True,
                'attempts': attempts[0]}


def _stream(lines: list[str], status: int, seen: list):
    def stream(cmd, stderr_path, timeout_s):
        seen.append(cmd)
        yield from lines
        return status, 'stderr tail'
    return stream


def test_parse_seeds():
    assert parse_seeds('42-44') == [42, 43, 44]
    assert parse_seeds('42,47') == [42, 47]
    assert parse_seeds('42-43,47') == [42, 43, 47]


def test_groups_are_everything_but_the_seed():
    specs = episodes(['1'], ['scaled'], [42, 43])
    groups = rx.groups(specs)
    assert len(groups) == len(specs) // 2
    for group in groups:
        assert [s.seed for s in group] == [42, 43]
        assert len({(s.method, s.condition, s.protocol) for s in group}) == 1
    assert _spec(42).key == _spec(42).key_template.format(seed=42)


def test_a_group_runs_as_one_call_and_reports_each_episode(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec, cmds = Recorder(), []
    specs = [_spec(s) for s in (42, 43, 44)]
    rx.run_group(specs, tmp_path, False, 100.0, rec.report,
                 stream=_stream([_summary(42) + '\n', 'not json\n', _summary(43) + '\n',
                                 _summary(44) + '\n'], 0, cmds), single=rec.single)
    assert len(cmds) == 1
    cmd = cmds[0]
    assert cmd[cmd.index('--seeds') + 1] == '42,43,44' and '--seed' not in cmd
    assert cmd[cmd.index('--record') + 1] == str(tmp_path / 'logs' /
                                                   f'{specs[0].key_template}.mcap')
    assert [s for s, _ in rec.reported] == [42, 43, 44] and not rec.singles
    for spec in specs:  # the per-episode result files
        stored = json.loads((tmp_path / 'episodes' / f'{spec.key}.json').read_text())
        assert stored['seed'] == spec.seed and stored['attempts'] == 1


def test_lost_and_failed_episodes_are_retried_alone_once(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec, cmds = Recorder(), []
    specs = [_spec(s) for s in (42, 43, 44, 45)]
    # 42 ok, 43 failed with the batch, 44 never reported (the run died), 45 ok.
    lines = [_summary(42), _summary(43, reason='batch_failed', error='learner died'),
             _summary(45)]
    rx.run_group(specs, tmp_path, False, 100.0, rec.report,
                 stream=_stream(lines, 1, cmds), single=rec.single)
    assert rec.singles == [(43, (2,)), (44, (2,))]
    assert sorted(s for s, _ in rec.reported) == [42, 43, 44, 45]


def test_a_retry_that_fails_too_is_reported_with_both_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec = Recorder()

    def failing_single(spec, out, force, timeout_s, attempts=(1, 2)):
        rec.singles.append((spec.seed, attempts))
        return {'key': spec.key, 'ok': False, 'error': 'died again', 'mean_error': math.nan}

    rx.run_group([_spec(42), _spec(43)], tmp_path, False, 100.0, rec.report,
                 stream=_stream([_summary(42)], 1, []), single=failing_single)
    result = dict(rec.reported)[43]
    assert not result['ok'] and 'died again' in result['error']
    assert 'group run exited 1' in result['error']


def test_a_crashing_group_run_retries_everything(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec = Recorder()

    def crashing(cmd, stderr_path, timeout_s):
        yield _summary(42)
        raise OSError('pipe broke')

    rx.run_group([_spec(s) for s in (42, 43, 44)], tmp_path, False, 100.0, rec.report,
                 stream=crashing, single=rec.single)
    assert rec.singles == [(43, (2,)), (44, (2,))]
    assert sorted(s for s, _ in rec.reported) == [42, 43, 44]


def test_only_missing_seeds_go_into_the_group(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    for seed in (42, 44):  # stored results
        log, res = rx._paths(tmp_path, _spec(seed))
        log.parent.mkdir(parents=True, exist_ok=True)
        res.parent.mkdir(parents=True, exist_ok=True)
        log.write_bytes(b'')
        res.write_text(json.dumps({'key': _spec(seed).key, 'ok': True, 'mean_error': 0.5}))
    rec, cmds = Recorder(), []
    rx.run_group([_spec(s) for s in (42, 43, 44, 45)], tmp_path, False, 100.0, rec.report,
                 stream=_stream([_summary(43), _summary(45)], 0, cmds), single=rec.single)
    assert cmds[0][cmds[0].index('--seeds') + 1] == '43,45'
    skipped = {s for s, r in rec.reported if r.get('skipped')}
    assert skipped == {42, 44} and len(rec.reported) == 4


def test_a_single_missing_seed_takes_the_single_episode_path(tmp_path):
    rec, cmds = Recorder(), []
    rx.run_group([_spec(42)], tmp_path, False, 100.0, rec.report,
                 stream=_stream([], 0, cmds), single=rec.single)
    assert not cmds and rec.singles == [(42, (1, 2))]


@pytest.mark.parametrize('bad', ['42-', 'x'])
def test_parse_seeds_rejects_garbage(bad):
    with pytest.raises(ValueError):
        parse_seeds(bad)
