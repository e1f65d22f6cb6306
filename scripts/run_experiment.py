#!/usr/bin/env python3
"""Reproduce the paper's tables through the three-node stack (lockstep), every episode recorded.

    python scripts/run_experiment.py --table all --jobs 2            # both protocols, seeds 42-51
    python scripts/run_experiment.py --table 1 --protocol scaled --seeds 42-44

The episodes that differ only in their seed (same method, task, disturbance, protocol, A, T) form a
group; each group runs through one ``scripts/run_stack.py --seeds ...`` call - one set of node
processes in serve mode on its own private ROS domain (``--jobs N``: N groups at a time). Every
episode is recorded to ``<out>/logs/<key>.mcap``; its ē is recomputed from the log with the analysis
code (:func:`t2s_tools.bag.reader.episode_from_log`) and stored in ``<out>/episodes/<key>.json``. A
rerun skips episodes whose log and result exist (``--force`` redoes them); only the missing seeds go
into a group. An episode that a group run lost or failed is retried once on its own (a single-episode
``run_stack.py --seed``) and otherwise reported and shown as incomplete in its cell - never dropped
from a mean.
Writes ``<out>/table{1,2,3,payload}.json`` and ``.md`` (paper values beside ours) and the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.experiments.tables import TABLES, EpisodeSpec, aggregate, episodes, markdown_table, parse_seeds  # noqa: E402

SCRIPTS = Path(__file__).resolve().parent
#: Steps of a complete episode (20 s at 50 Hz).
FULL_STEPS = 1000


def _paths(out: Path, spec: EpisodeSpec) -> tuple[Path, Path]:
    """(MCAP log, result JSON) of an episode."""
    return out / 'logs' / f'{spec.key}.mcap', out / 'episodes' / f'{spec.key}.json'


def _reuse(out: Path, spec: EpisodeSpec, force: bool) -> dict | None:
    """The stored result of an episode whose log and result exist (unless ``force``)."""
    log, res_path = _paths(out, spec)
    if not force and log.exists() and res_path.exists():
        return {**json.loads(res_path.read_text()), 'skipped': True}
    return None


def episode_result(spec: EpisodeSpec, summary: dict, log: Path, attempt: int) -> dict:
    """The result dict of a run_stack summary line, ē recomputed from the log."""
    from t2s_tools.bag.reader import episode_from_log

    episode = episode_from_log(log)
    return {'key': spec.key, 'table': spec.table, 'protocol': spec.protocol,
            'method': spec.method, 'task': spec.condition.task,
            'disturbance': spec.condition.disturbance,
            'amplitude': spec.condition.amplitude, 'period_s': spec.condition.period_s,
            'seed': spec.seed, 'mean_error': episode.mean_error,
            'steps': episode.n_steps, 'run_stack_mean_error': summary['mean_error'],
            'fast_updates': summary['fast_updates'],
            'slow_updates': summary['slow_updates'], 'wall_s': summary['wall_s'],
            'attempts': attempt, 'ok': episode.n_steps == FULL_STEPS}


def run_episode(spec: EpisodeSpec, out: Path, force: bool, timeout_s: float,
                attempts: tuple[int, ...] = (1, 2)) -> dict:
    """Run (or reuse) one episode on its own node processes, trying ``attempts``; returns its
    result dict (``ok`` False on failure).
    """
    reused = _reuse(out, spec, force)
    if reused is not None:
        return reused
    log, res_path = _paths(out, spec)
    res_path.parent.mkdir(parents=True, exist_ok=True)
    error = ''
    for attempt in attempts:
        cmd = [sys.executable, str(SCRIPTS / 'run_stack.py'), *spec.run_stack_args(), '--json',
               '--record', str(log), '--log-dir', str(out / 'node_logs' / spec.key),
               '--timeout', str(timeout_s)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s + 60)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('{')]
        if proc.returncode == 0 and lines:
            result = episode_result(spec, json.loads(lines[-1]), log, attempt)
            if result['ok']:
                res_path.write_text(json.dumps(result, indent=1))
                return result
            error = f'{result["steps"]} steps in the log'
        else:
            error = (proc.stderr or proc.stdout)[-2000:]
    return {'key': spec.key, 'ok': False, 'error': error, 'mean_error': float('nan')}


def groups(specs) -> list[list[EpisodeSpec]]:
    """``specs`` grouped by everything but the seed (first-seen order; seeds ascending)."""
    by: dict[tuple, list[EpisodeSpec]] = {}
    for spec in specs:
        by.setdefault(spec.group, []).append(spec)
    return [sorted(g, key=lambda s: s.seed) for g in by.values()]


def _stream_lines(cmd: list[str], stderr_path: Path, timeout_s: float):
    """Run ``cmd``, yield its stdout lines as they come; kill it after ``timeout_s``.

    Returns (as the generator's value) the exit status and the tail of its stderr.
    """
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    with open(stderr_path, 'w') as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        timer = threading.Timer(timeout_s, proc.kill)
        timer.start()
        try:
            for line in proc.stdout:
                yield line
            proc.wait()
        finally:
            timer.cancel()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return proc.returncode, stderr_path.read_text(errors='replace')[-2000:]


def run_group(specs: list[EpisodeSpec], out: Path, force: bool, timeout_s: float, report,
              stream=_stream_lines, single=run_episode) -> None:
    """Run the episodes of one group (same :attr:`EpisodeSpec.group`) through one
    ``run_stack.py --seeds`` call; ``report(spec, result)`` once per episode as its line arrives.

    Episodes with a stored result are reported as skipped and not run; an episode the group run
    lost (no line, a failed line, an incomplete log, the run died) is retried once on its own with
    ``single`` (attempt 2) - never dropped.
    """
    pending = []
    for spec in specs:
        reused = _reuse(out, spec, force)
        if reused is not None:
            report(spec, reused)
        else:
            pending.append(spec)
    if len(pending) <= 1:  # nothing to share: the single-episode path
        for spec in pending:
            report(spec, single(spec, out, True, timeout_s))
        return
    first = pending[0]
    by_seed = {s.seed: s for s in pending}
    seeds = ','.join(str(s) for s in by_seed)
    name = first.key_template.format(seed=f'{pending[0].seed}-{pending[-1].seed}')
    args = first.run_stack_args()
    i = args.index('--seed')
    args[i:i + 2] = ['--seeds', seeds]
    cmd = [sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--json',
           '--record', str(out / 'logs' / f'{first.key_template}.mcap'),
           '--log-dir', str(out / 'node_logs' / name), '--timeout', str(timeout_s)]
    (out / 'episodes').mkdir(parents=True, exist_ok=True)
    errors: dict[int, str] = {}
    lines = stream(cmd, out / 'node_logs' / name / 'run_stack.stderr',
                   timeout_s * len(pending) + 120)
    try:
        while True:
            line = next(lines)
            if not line.startswith('{'):
                continue
            summary = json.loads(line)
            spec = by_seed.pop(summary.get('seed'), None)
            if spec is None:
                continue
            result = None
            if summary.get('reason') != 'batch_failed':
                log, res_path = _paths(out, spec)
                try:
                    result = episode_result(spec, summary, log, 1)
                except Exception as exc:  # noqa: BLE001 - an unreadable log: retried below
                    errors[spec.seed] = f'log unreadable: {exc!r}'
                else:
                    if result['ok']:
                        res_path.write_text(json.dumps(result, indent=1))
                        report(spec, result)
                        continue
                    errors[spec.seed] = f'{result["steps"]} steps in the log'
            else:
                errors[spec.seed] = summary.get('error', 'batch failed')
            by_seed[spec.seed] = spec  # retried below
    except StopIteration as stop:
        status, tail = stop.value or (None, '')
        if by_seed and status not in (None, 0):
            for seed in by_seed:
                errors.setdefault(seed, f'group run exited {status}: {tail}')
    except Exception as exc:  # noqa: BLE001 - the group run itself failed: retry its episodes
        for seed in by_seed:
            errors.setdefault(seed, f'group run failed: {exc!r}')
    for spec in sorted(by_seed.values(), key=lambda s: s.seed):
        result = single(spec, out, True, timeout_s, attempts=(2,))
        if not result.get('ok'):
            result['error'] = (f'in the group run: {errors.get(spec.seed, "no summary line")}; '
                               f'retried alone: {result.get("error", "")}')
        report(spec, result)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--table', default='all', choices=(*TABLES, 'all'))
    ap.add_argument('--protocol', default='both', choices=('scaled', 'paper', 'both'))
    ap.add_argument('--seeds', default='42-51')
    ap.add_argument('--jobs', type=int, default=1)
    ap.add_argument('--out', default='results')
    ap.add_argument('--force', action='store_true', help='rerun episodes that already have results')
    ap.add_argument('--timeout', type=float, default=300.0, help='per-episode limit (s)')
    ap.add_argument('--no-figures', action='store_true')
    args = ap.parse_args(argv)

    tables = TABLES if args.table == 'all' else (args.table,)
    protocols = ('scaled', 'paper') if args.protocol == 'both' else (args.protocol,)
    seeds = parse_seeds(args.seeds)
    out = Path(args.out)
    todo = episodes(tables, protocols, seeds)
    # Identical episodes shared by two tables (e.g. nominal stabilization/linear) run once.
    unique: dict[str, EpisodeSpec] = {}
    for spec in todo:
        unique.setdefault(spec.key, spec)
    print(f'{len(unique)} episodes ({len(todo)} table entries), {args.jobs} job(s), out {out}',
          file=sys.stderr, flush=True)
    results: dict[str, dict] = {}
    failed = []
    t0 = time.monotonic()
    lock = threading.Lock()
    done = 0

    def report(spec: EpisodeSpec, res: dict) -> None:
        nonlocal done
        with lock:
            done += 1
            results[spec.key] = res
            if not res.get('ok'):
                failed.append(res)
            elapsed = time.monotonic() - t0
            eta = elapsed / done * (len(unique) - done)
            bar = '#' * int(30 * done / len(unique))
            status = 'skip' if res.get('skipped') else ('ok' if res.get('ok') else 'FAILED')
            print(f'\r[{bar:<30}] {done}/{len(unique)} ETA {eta / 60:5.1f} min  '
                  f'{spec.key} {status} ē={res.get("mean_error", float("nan")):.4f}',
                  file=sys.stderr, flush=True)

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {pool.submit(run_group, g, out, args.force, args.timeout, report): g
                   for g in groups(unique.values())}
        for fut in as_completed(futures):
            try:
                fut.result()
            except Exception as exc:  # noqa: BLE001 - reported, never dropped silently
                for spec in futures[fut]:
                    if spec.key not in results:
                        report(spec, {'key': spec.key, 'ok': False, 'error': repr(exc),
                                      'mean_error': float('nan')})
    print(file=sys.stderr)
    for table in tables:
        cells = [c for p in protocols for c in aggregate(table, p, results, seeds)]
        (out / f'table{table}.json').write_text(json.dumps(
            {'table': table, 'seeds': seeds, 'cells': [c.to_dict() for c in cells]}, indent=1))
        (out / f'table{table}.md').write_text(markdown_table(table, cells))
        print(markdown_table(table, cells))
    if not args.no_figures:
        from t2s_tools.figures.experiment import make_figures
        for path in make_figures(out, results, seeds):
            print(f'figure: {path}')
    for res in failed:
        print(f'FAILED {res["key"]}: {res.get("error", "")[-300:]}', file=sys.stderr)
    print(f'total wall {(time.monotonic() - t0) / 60:.1f} min, {len(failed)} failed', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    raise SystemExit(main())
