#!/usr/bin/env python3
"""Benchmark of the weight updates: the learner's fast and slow updates
and the latency from the learner publishing an update to the controller solving with it.

* (a), (b) Update cost: the t2s :class:`~t2s_learner.learner.Learner` (torch, one thread, seed 42)
  replays the transitions of a real closed-loop episode (the ROS-free reference loop, seed 42,
  stabilization, periodic disturbance) on its schedule - 200 fast and 40 slow updates per replay -
  and each update's ``compute_ms`` (batch, Adam iterations, weight extraction) is collected.
* (c) Apply latency, from real runs of the three nodes (``run_stack.py``, no recording): the
  learner's diagnostics carry ``publish_wall_ns`` (wall clock just before the weight message is
  published), the controller's carry ``applied`` and ``apply_wall_ns`` (wall clock when the first
  solve with that update has returned). Lockstep, and realtime mode for ``--realtime-duration`` s.

Last line with ``--json``: ``{"fast": {"median_ms", "p99_ms"}, "slow": {...},
"apply_latency": {"p99_ms", "median_ms", ..., "lockstep": {...}, "realtime": {...}}, "machine": {...}}``
(``apply_latency`` at the top level is the worse of the two modes).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402
from bench_stack import instrumented_run  # noqa: E402

from t2s_common.core.disturbance import make_disturbance_config  # noqa: E402
from t2s_common.core.methods import load_method  # noqa: E402
from t2s_common.core.model import PlantParams  # noqa: E402


def update_costs(method_name: str, seed: int, replays: int) -> dict[str, list[float]]:
    """compute_ms of every update of ``replays`` replays of one reference-loop episode."""
    from t2s_learner.learner import Learner, LearnerConfig
    from t2s_tools.experiments.reference_loop import run_episode

    method = load_method(method_name)
    episode = run_episode(method, 'stabilization', make_disturbance_config('periodic', 'scaled'),
                          seed)
    dt_s = 0.02
    costs: dict[str, list[float]] = {'fast': [], 'slow': [], 'wall_fast': [], 'wall_slow': []}
    for _ in range(replays):
        learner = Learner(LearnerConfig(method=method, dt_s=dt_s, seed=seed, torch_threads=1),
                          PlantParams())
        for k in range(episode.commands.shape[0]):
            i = learner.add_transition(episode.states[k], episode.commands[k],
                                       episode.states[k + 1], k * dt_s)
            t0 = time.perf_counter()
            updates = learner.update(i, step=k)
            wall = (time.perf_counter() - t0) * 1e3
            for upd in updates:
                key = 'slow' if 'slow' in upd.schedule.sets else 'fast'
                costs[key].append(upd.compute_ms)
                if len(updates) == 1:  # the wall time of update() around this update alone
                    costs[f'wall_{key}'].append(wall)
    return costs


def apply_latencies(run: dict) -> list[float]:
    """publish -> applied latency (ms) of every update that the controller applied."""
    published = {}
    for d in run['learner']:
        if 'publish_wall_ns' in d:
            published[(d['set'], int(d['version']))] = int(d['publish_wall_ns'])
    out = []
    for d in run['mpc']:
        if 'apply_wall_ns' not in d:
            continue
        for item in filter(None, d.get('applied', '').split(',')):
            name, _, version = item.partition(':')
            key = (name, int(version))
            if key in published:
                out.append((int(d['apply_wall_ns']) - published[key]) * 1e-6)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--method', default='t2s')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--replays', type=int, default=2, help='replays of the episode for (a), (b)')
    ap.add_argument('--lockstep-duration', type=float, default=20.0,
                    help='lockstep episode for (c) (sim s; 0 skips)')
    ap.add_argument('--realtime-duration', type=float, default=20.0,
                    help='realtime episode for (c) (wall s; 0 skips)')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)
    out: dict = {'machine': machine_info(), 'method': args.method}

    costs = update_costs(args.method, args.seed, args.replays)
    for name in ('fast', 'slow'):
        out[name] = {**stats_ms(np.array(costs[name])),
                     'wall_alone': stats_ms(np.array(costs[f'wall_{name}']))
                     if costs[f'wall_{name}'] else None}
        print(f"{name} update: median {out[name]['median_ms']:.2f} ms, p99 "
              f"{out[name]['p99_ms']:.2f} ms over {out[name]['n']} updates")

    latency: dict = {}
    for mode, duration in (('lockstep', args.lockstep_duration),
                           ('realtime', args.realtime_duration)):
        if duration <= 0:
            continue
        run = instrumented_run(['--method', args.method, '--seed', str(args.seed), '--no-record',
                                '--mode', mode, '--duration', str(duration)])
        lat = apply_latencies(run)
        if not lat:
            raise RuntimeError(f'{mode}: no update was applied (is the learner running?)')
        hist_edges = [0, 1, 2, 5, 10, 15, 20, 30, 50, 1e9]
        counts, _ = np.histogram(lat, bins=hist_edges)
        latency[mode] = {**stats_ms(np.array(lat)),
                         'histogram_ms': {f'<{e}' if e < 1e9 else f'>={hist_edges[-2]}': int(c)
                                          for e, c in zip(hist_edges[1:], counts)},
                         'mean_error': run['summary']['mean_error'],
                         'fast_updates': run['summary']['fast_updates'],
                         'slow_updates': run['summary']['slow_updates']}
        print(f"apply latency ({mode}): median {latency[mode]['median_ms']:.2f} ms, p99 "
              f"{latency[mode]['p99_ms']:.2f} ms, max {latency[mode]['max_ms']:.2f} ms over "
              f"{latency[mode]['n']} updates")
    worst = max(latency.values(), key=lambda v: v['p99_ms']) if latency else {}
    out['apply_latency'] = {**{k: worst[k] for k in ('median_ms', 'p99_ms', 'max_ms', 'n')
                               if k in worst}, **latency}
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
