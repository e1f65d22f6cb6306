#!/usr/bin/env python3
"""Reproduce the paper's tables through the three-node stack (lockstep), every episode recorded.

    python scripts/run_experiment.py --table all --jobs 2            # both protocols, seeds 42-51
    python scripts/run_experiment.py --table 1 --protocol scaled --seeds 42-44

Each episode runs ``scripts/run_stack.py`` on its own private ROS domain, recorded to
``<out>/logs/<key>.mcap``; its ē is recomputed from the log with the analysis code
(:func:`t2s_tools.logread.episode_from_log`) and stored in ``<out>/episodes/<key>.json``. A rerun
skips episodes whose log and result exist (``--force`` redoes them); a failed episode is retried
once and otherwise reported and shown as incomplete in its cell - never dropped from a mean.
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

from t2s_tools.experiments import TABLES, EpisodeSpec, aggregate, episodes, markdown_table  # noqa: E402

SCRIPTS = Path(__file__).resolve().parent


def parse_seeds(text: str) -> list[int]:
    """``42-51`` or ``42,43,47`` -> list of ints."""
    out = []
    for part in text.split(','):
        if '-' in part:
            lo, hi = part.split('-')
            out += list(range(int(lo), int(hi) + 1))
        elif part:
            out.append(int(part))
    return out


def run_episode(spec: EpisodeSpec, out: Path, force: bool, timeout_s: float) -> dict:
    """Run (or reuse) one episode; returns its result dict (``ok`` False on failure)."""
    from t2s_tools.logread import episode_from_log

    log = out / 'logs' / f'{spec.key}.mcap'
    res_path = out / 'episodes' / f'{spec.key}.json'
    if not force and log.exists() and res_path.exists():
        return {**json.loads(res_path.read_text()), 'skipped': True}
    res_path.parent.mkdir(parents=True, exist_ok=True)
    error = ''
    for attempt in (1, 2):
        cmd = [sys.executable, str(SCRIPTS / 'run_stack.py'), *spec.run_stack_args(), '--json',
               '--record', str(log), '--log-dir', str(out / 'node_logs' / spec.key),
               '--timeout', str(timeout_s)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s + 60)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('{')]
        if proc.returncode == 0 and lines:
            summary = json.loads(lines[-1])
            episode = episode_from_log(log)
            result = {'key': spec.key, 'table': spec.table, 'protocol': spec.protocol,
                      'method': spec.method, 'task': spec.condition.task,
                      'disturbance': spec.condition.disturbance,
                      'amplitude': spec.condition.amplitude, 'period_s': spec.condition.period_s,
                      'seed': spec.seed, 'mean_error': episode.mean_error,
                      'steps': episode.n_steps, 'run_stack_mean_error': summary['mean_error'],
                      'fast_updates': summary['fast_updates'],
                      'slow_updates': summary['slow_updates'], 'wall_s': summary['wall_s'],
                      'attempts': attempt, 'ok': episode.n_steps == 1000}
            if result['ok']:
                res_path.write_text(json.dumps(result, indent=1))
                return result
            error = f'{episode.n_steps} steps in the log'
        else:
            error = (proc.stderr or proc.stdout)[-2000:]
    return {'key': spec.key, 'ok': False, 'error': error, 'mean_error': float('nan')}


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
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {pool.submit(run_episode, s, out, args.force, args.timeout): s
                   for s in unique.values()}
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # noqa: BLE001 - reported, never dropped silently
                res = {'key': spec.key, 'ok': False, 'error': repr(exc), 'mean_error': float('nan')}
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
    print(file=sys.stderr)
    for table in tables:
        cells = [c for p in protocols for c in aggregate(table, p, results, seeds)]
        (out / f'table{table}.json').write_text(json.dumps(
            {'table': table, 'seeds': seeds, 'cells': [c.to_dict() for c in cells]}, indent=1))
        (out / f'table{table}.md').write_text(markdown_table(table, cells))
        print(markdown_table(table, cells))
    if not args.no_figures:
        from t2s_tools.figures import make_figures
        for path in make_figures(out, results, seeds):
            print(f'figure: {path}')
    for res in failed:
        print(f'FAILED {res["key"]}: {res.get("error", "")[-300:]}', file=sys.stderr)
    print(f'total wall {(time.monotonic() - t0) / 60:.1f} min, {len(failed)} failed', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    raise SystemExit(main())
