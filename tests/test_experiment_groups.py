"""The experiment runner's grouping and retry logic, without ROS: episodes that differ only in the
seed run through one ``run_stack.py --seeds`` call; what that call loses is retried alone, never
dropped; stored results are skipped; the environment of the call keeps discovery on the host."""
from __future__ import annotations

import json
import math

import pytest

from t2s_tools.experiments import cluster
from t2s_tools.experiments import runner as rx
from t2s_tools.experiments.dispatch import run_specs
from t2s_tools.experiments.runner import RunSettings
from t2s_tools.experiments.tables import EpisodeSpec, conditions, episodes, parse_seeds

SETTINGS = RunSettings(timeout_s=100.0)


def _spec(seed: int, method: str = 't2s') -> EpisodeSpec:
    return EpisodeSpec('1', 'scaled', method, conditions('1', 'scaled')[1], seed)


def _summary(seed: int, **extra) -> str:
    return json.dumps({'seed': seed, 'mean_error': 0.01 * seed, 'fast_updates': 200,
                       'slow_updates': 40, 'wall_s': 1.0, 'reason': 'duration_reached', **extra})


def _fake_result(spec, summary, log, attempt, steps=1000):
    return {'key': spec.key, 'seed': spec.seed, 'mean_error': summary['mean_error'],
            'steps': 1000, 'attempts': attempt, 'ok': True}


class Recorder:
    """``report`` and ``single`` stand-ins that remember their calls."""

    def __init__(self) -> None:
        self.reported: list[tuple[int, dict]] = []
        self.singles: list[tuple[int, tuple]] = []

    def report(self, spec, result) -> None:
        self.reported.append((spec.seed, result))

    def single(self, spec, out, force, settings, attempts=(1, 2)):
        self.singles.append((spec.seed, attempts))
        return {'key': spec.key, 'seed': spec.seed, 'mean_error': 1.0, 'ok': True,
                'attempts': attempts[0]}


def _stream(lines: list[str], status: int, seen: list):
    def stream(cmd, stderr_path, timeout_s, env=None):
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
    rx.run_group(specs, tmp_path, False, SETTINGS, rec.report,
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
    rx.run_group(specs, tmp_path, False, SETTINGS, rec.report,
                 stream=_stream(lines, 1, cmds), single=rec.single)
    assert rec.singles == [(43, (2,)), (44, (2,))]
    assert sorted(s for s, _ in rec.reported) == [42, 43, 44, 45]


def test_a_retry_that_fails_too_is_reported_with_both_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec = Recorder()

    def failing_single(spec, out, force, settings, attempts=(1, 2)):
        rec.singles.append((spec.seed, attempts))
        return {'key': spec.key, 'ok': False, 'error': 'died again', 'mean_error': math.nan}

    rx.run_group([_spec(42), _spec(43)], tmp_path, False, SETTINGS, rec.report,
                 stream=_stream([_summary(42)], 1, []), single=failing_single)
    result = dict(rec.reported)[43]
    assert not result['ok'] and 'died again' in result['error']
    assert 'group run exited 1' in result['error']


def test_a_crashing_group_run_retries_everything(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    rec = Recorder()

    def crashing(cmd, stderr_path, timeout_s, env=None):
        yield _summary(42)
        raise OSError('pipe broke')

    rx.run_group([_spec(s) for s in (42, 43, 44)], tmp_path, False, SETTINGS, rec.report,
                 stream=crashing, single=rec.single)
    assert rec.singles == [(43, (2,)), (44, (2,))]
    assert sorted(s for s, _ in rec.reported) == [42, 43, 44]


def test_only_missing_seeds_go_into_the_group(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    for seed in (42, 44):  # stored results
        log, res = rx.paths(tmp_path, _spec(seed))
        log.parent.mkdir(parents=True, exist_ok=True)
        res.parent.mkdir(parents=True, exist_ok=True)
        log.write_bytes(b'')
        res.write_text(json.dumps({'key': _spec(seed).key, 'ok': True, 'mean_error': 0.5,
                                   'steps': 1000, **SETTINGS.provenance(_spec(seed))}))
    rec, cmds = Recorder(), []
    rx.run_group([_spec(s) for s in (42, 43, 44, 45)], tmp_path, False, SETTINGS, rec.report,
                 stream=_stream([_summary(43), _summary(45)], 0, cmds), single=rec.single)
    assert cmds[0][cmds[0].index('--seeds') + 1] == '43,45'
    skipped = {s for s, r in rec.reported if r.get('skipped')}
    assert skipped == {42, 44} and len(rec.reported) == 4


def test_a_single_missing_seed_takes_the_single_episode_path(tmp_path):
    rec, cmds = Recorder(), []
    rx.run_group([_spec(42)], tmp_path, False, SETTINGS, rec.report,
                 stream=_stream([], 0, cmds), single=rec.single)
    assert not cmds and rec.singles == [(42, (1, 2))]


@pytest.mark.parametrize('bad', ['42-', 'x'])
def test_parse_seeds_rejects_garbage(bad):
    with pytest.raises(ValueError):
        parse_seeds(bad)


def test_the_group_call_carries_the_duration_and_a_host_only_environment(tmp_path, monkeypatch):
    monkeypatch.setattr(rx, 'episode_result', _fake_result)
    monkeypatch.setenv('ROS_STATIC_PEERS', '192.0.2.7')
    monkeypatch.setenv('OMP_NUM_THREADS', '4')
    monkeypatch.setenv('RAY_AUTH_TOKEN', 'secret')
    seen_env = {}

    def stream(cmd, stderr_path, timeout_s, env=None):
        seen_env.update(env)
        seen_env['cmd'] = cmd
        yield _summary(42)
        yield _summary(43)
        return 0, ''

    settings = RunSettings(timeout_s=50.0, duration_s=2.0, env=(('OMP_NUM_THREADS', None),
                                                              ('MKL_CBWR', 'COMPATIBLE')))
    rx.run_group([_spec(42), _spec(43)], tmp_path, False, settings, Recorder().report, stream=stream)
    cmd = seen_env['cmd']
    assert cmd[cmd.index('--duration') + 1] == '2.0' and cmd[cmd.index('--timeout') + 1] == '50.0'
    assert seen_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert seen_env['ROS_STATIC_PEERS'] == ''
    assert 'OMP_NUM_THREADS' not in seen_env and seen_env['MKL_CBWR'] == 'COMPATIBLE'
    assert 'RAY_AUTH_TOKEN' not in seen_env and rx.METHODS_FILE_ENV not in seen_env
    assert settings.steps == 100


def test_a_variant_group_names_its_methods_file(tmp_path):
    spec = EpisodeSpec('sweep', 'scaled', 't2s', conditions('1', 'scaled')[0], 42, variant='v01')
    settings = RunSettings(variants={'v01': 'methods: {}\n'})
    env = rx.child_env(spec, tmp_path, settings)
    assert env[rx.METHODS_FILE_ENV] == str((tmp_path / 'variants' / 'v01.yaml').resolve())
    assert (tmp_path / 'variants' / 'v01.yaml').read_text() == 'methods: {}\n'
    assert spec.key.startswith('v01-') and spec.group != _spec(42).group


def test_a_stored_result_of_another_length_or_failed_is_not_reused(tmp_path):
    spec = _spec(42)
    log, res = rx.paths(tmp_path, spec)
    log.parent.mkdir(parents=True)
    res.parent.mkdir(parents=True)
    log.write_bytes(b'')
    res.write_text(json.dumps({'key': spec.key, 'ok': True, 'steps': 100, 'mean_error': 0.5,
                               **RunSettings(duration_s=2.0).provenance(spec)}))
    assert rx.stored_result(tmp_path, spec, RunSettings()) is None            # 1000 steps wanted
    assert rx.stored_result(tmp_path, spec, RunSettings(duration_s=2.0))['skipped']
    assert rx.stored_result(tmp_path, spec, RunSettings(duration_s=2.0), force=True) is None
    log.unlink()   # the log stays on the machine that flew it; the result is the record
    assert rx.stored_result(tmp_path, spec, RunSettings(duration_s=2.0))['mean_error'] == 0.5


def test_groups_are_cut_to_max_size():
    specs = episodes(['1'], ['scaled'], [42, 43, 44, 45, 46])
    cut = rx.groups(specs, max_size=2)
    assert [len(g) for g in cut[:3]] == [2, 2, 1]
    assert [s.seed for s in cut[0]] == [42, 43] and [s.seed for s in cut[2]] == [46]


def test_the_local_backend_reports_every_episode_once_even_when_a_group_crashes(tmp_path, monkeypatch):
    def crash(specs, out, force, settings, report):
        if specs[0].method == 'oracle':
            raise OSError('no such file')
        for spec in specs:
            report(spec, {'key': spec.key, 'ok': True, 'mean_error': 0.1})

    monkeypatch.setattr(rx, 'run_group', crash)
    progress = run_specs(episodes(['1'], ['scaled'], [42, 43]), tmp_path, SETTINGS,
                         rx.Backend('local', jobs=2), progress=rx.Progress(40, stream=open(
                             tmp_path / 'progress.txt', 'w')))
    assert len(progress.results) == (6 + 4) * 2 * 2          # 6 methods, 4 of them alone too
    failed = [r for r in progress.results.values() if not r['ok']]
    assert len(failed) == 4 and all('no such file' in r['error'] for r in failed)
    lines = (tmp_path / 'progress.txt').read_text().splitlines()
    assert len(lines) == 40 and 'ETA' in lines[-1] and '40/40' in lines[-1]


def test_the_ray_driver_stores_returned_logs_before_results(tmp_path):
    spec = _spec(42)
    reply = {'results': [(spec.key, {'key': spec.key, 'ok': True, 'mean_error': 0.2, 'steps': 1000,
                                     **RunSettings().provenance(spec)})],
             'files': {f'logs/{spec.key}.mcap': b'MCAP', f'node_logs/{spec.key}/sim.log': b'x'},
             'host': {}}
    cluster._store(tmp_path, reply)
    assert (tmp_path / 'logs' / f'{spec.key}.mcap').read_bytes() == b'MCAP'
    assert rx.stored_result(tmp_path, spec, RunSettings())['mean_error'] == 0.2


def test_a_stored_result_of_other_source_or_configuration_is_stale(tmp_path, capsys):
    from t2s_tools.experiments import provenance
    from t2s_tools.experiments.cli import check_stored

    specs = [_spec(42), _spec(43), _spec(44)]
    settings = RunSettings(duration_s=2.0)
    for spec in specs[:2]:
        log, res = rx.paths(tmp_path, spec)
        log.parent.mkdir(parents=True, exist_ok=True)
        res.parent.mkdir(parents=True, exist_ok=True)
        log.write_bytes(b'')
        res.write_text(json.dumps({'key': spec.key, 'ok': True, 'steps': 100, 'mean_error': 0.5,
                                   **settings.provenance(spec)}))
    stamp = settings.provenance(specs[0])
    assert stamp['source_hash'] == provenance.source_hash() and stamp['commit']
    assert rx.stored_result(tmp_path, specs[0], settings)['skipped']
    # the same episode under another configuration, made by other source, or without provenance
    assert rx.stored_result(tmp_path, specs[0], RunSettings(duration_s=2.0, env=(('X', '1'),))) is None
    res = rx.paths(tmp_path, specs[1])[1]
    res.write_text(json.dumps({**json.loads(res.read_text()), 'source_hash': '0' * 16}))
    assert rx.stored_result(tmp_path, specs[1], settings) is None
    assert 'other source' in provenance.stale_reason(json.loads(res.read_text()),
                                                     settings.provenance(specs[1]))
    assert provenance.stale_reason({'ok': True}, stamp) == 'no provenance recorded'
    assert check_stored(specs, tmp_path, settings) == 1
    out = capsys.readouterr().out
    assert f'stale    {specs[1].key}: made by other source' in out
    assert f'missing  {specs[2].key}' in out and '1 current, 1 stale, 1 missing' in out
    assert check_stored(specs[:1], tmp_path, settings) == 0


def test_the_source_hash_covers_what_flies_an_episode_and_not_what_reads_it(tmp_path):
    """Every script the stack starts is hashed; a change of a claim check, the Markdown or a
    bench script leaves the stored episodes current, a change of a node or a method file does not.
    """
    import re
    import shutil

    from t2s_tools.experiments import provenance
    from t2s_tools.stack.processes import REPO_ROOT

    runner = (REPO_ROOT / 'ros2_ws/src/t2s_tools/t2s_tools/stack/runner.py').read_text()
    started = set(re.findall(r"'(\w+\.py)'", runner)) | {
        p.name for p in (REPO_ROOT / 'scripts').glob('*_node.py')}
    assert started <= set(provenance.FLYING_SCRIPTS), started - set(provenance.FLYING_SCRIPTS)
    assert all((REPO_ROOT / 'scripts' / s).is_file() for s in provenance.FLYING_SCRIPTS)
    for top in provenance.SOURCE_DIRS:
        shutil.copytree(REPO_ROOT / top, tmp_path / top,
                        ignore=shutil.ignore_patterns('__pycache__', '*.egg-info', 'build'))
    before = provenance._digest(tmp_path)
    assert before == provenance.source_hash()
    tools = tmp_path / 'ros2_ws/src/t2s_tools/t2s_tools'
    for path in (tools / 'experiments/claims.py', tools / 'experiments/table_markdown.py',
                 tmp_path / 'scripts/bench_mpc.py', tmp_path / 'scripts/check_claims.py'):
        path.write_text(path.read_text() + '\n# shown, not flown\n')
        assert provenance._digest(tmp_path) == before, path
    for path in (tmp_path / 'ros2_ws/src/t2s_common/config/methods.yaml',
                 tmp_path / 'scripts/learner_node.py', tools / 'bag/metrics.py'):
        text = path.read_text()
        path.write_text(text + '\n# flown\n')
        assert provenance._digest(tmp_path) != before, path
        path.write_text(text)
