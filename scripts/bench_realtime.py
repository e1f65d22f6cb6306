#!/usr/bin/env python3
"""Benchmark of realtime mode (deadline misses, jitter, memory): a t2s episode at 50 Hz of wall time with
the learner training alongside.

* Deadline misses: the simulator's ``late`` count (a step taken before the command answering its
  state had arrived), plus the same seen from outside - a command for state k that the monitor
  receives after state k + 1, or never.
* Jitter of the control period: the deviation of the simulator's tick intervals from the nominal
  period, p99 and max, measured by the simulator itself (its final status) - the period the plant
  sees. Also the same from outside: the intervals between consecutive states as the monitor
  receives them (transport and the monitor's own scheduling on top: an upper bound).
* Scheduling (``--scheduling``, default ``pinned-fifo``): the simulator and the controller on CPU 0
  under SCHED_FIFO with locked memory, the learner on CPU 1 (node parameters ``cpu_mask``, ``realtime_priority``).
* Latency state k -> command k as seen by the monitor, with a histogram.
* Memory: peak resident size (VmHWM) of every node, and VmRSS sampled every ``--rss-period`` s, with
  its growth over the second half of the run.

Last line with ``--json``: ``{"deadline_misses", "jitter_p99_ms", "peak_rss_mb": {node: MB},
"latency_ms": {...}, "rss_growth_mb": {node: MB}, ...}``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_machine import machine_end, machine_info, stats_ms  # noqa: E402
from bench_stack import instrumented_run  # noqa: E402

from t2s_tools.experiments.tables import REALTIME_NODE_PARAMS  # noqa: E402

PERIOD_NS = 20_000_000
#: ``--scheduling`` choices: the node parameters (t2s_common.ros.scheduling) each one sets. The
#: control loop (simulator, controller) shares CPU 0 and the learner trains on CPU 1.
SCHEDULING = {
    'pinned-fifo': REALTIME_NODE_PARAMS,
    'pinned': ('sim.cpu_mask=1', 'controller.cpu_mask=1', 'estimator.cpu_mask=1',
               'learner.cpu_mask=2'),
    'none': (),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--duration', type=float, default=60.0, help='episode length (s of wall time)')
    ap.add_argument('--method', default='t2s')
    ap.add_argument('--plant', default='planar', help='planar or quad3d')
    ap.add_argument('--estimator', default=None, choices=('ekf', 'none'),
                    help="run_stack.py --estimator (default: the plant's)")
    ap.add_argument('--task', default=None, help="default: the plant's (planar stabilization)")
    ap.add_argument('--disturbance', default=None, help="default: the plant's")
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--rss-period', type=float, default=5.0, help='RSS sampling period (s)')
    ap.add_argument('--scheduling', default='pinned-fifo', choices=tuple(SCHEDULING),
                    help='pinned-fifo (default): simulator and controller on CPU 0 under '
                         'SCHED_FIFO with locked memory, the learner on CPU 1; pinned: the same CPUs, normal policy; '
                         'none: the nodes as they start by default')
    ap.add_argument('--no-gc-freeze', action='store_true',
                    help='run the nodes with gc_freeze:=false (the collector scans the whole heap: '
                         '50-65 ms full collections become possible again)')
    ap.add_argument('--stall-grace', type=float, default=None, metavar='S',
                    help="the simulator's stall_grace_s (default: its parameter file's; 0: a tick "
                         'after a stall of the simulator steps at once, without a delayed command)')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    ap.add_argument('--node-param', action='append', default=[], metavar='NODE.NAME=VALUE',
                    help='passed to run_stack.py after the scheduling ones; repeatable')
    ap.add_argument('--live', action='store_true',
                    help='run_stack.py --live: also the viewer markers node and the live Foxglove '
                         'bridge (docs/visualization.md)')
    args = ap.parse_args(argv)
    out: dict = {'machine': machine_info(), 'method': args.method, 'duration_s': args.duration,
                 'scheduling': args.scheduling, 'live': args.live}
    items = SCHEDULING[args.scheduling] + (
        tuple(f'{node}.gc_freeze=false' for node in ('sim', 'controller', 'learner'))
        if args.no_gc_freeze else ()) + (
        (f'sim.stall_grace_s={args.stall_grace}',) if args.stall_grace is not None else ())
    out['gc_freeze'] = not args.no_gc_freeze
    out['stall_grace_s'] = args.stall_grace
    node_args = [a for item in (*items, *args.node_param) for a in ('--node-param', item)]

    episode = [a for flag, value in (('--task', args.task), ('--disturbance', args.disturbance),
                                     ('--estimator', args.estimator))
               if value is not None for a in (flag, value)]
    run = instrumented_run(['--plant', args.plant, '--method', args.method, *episode,
                            '--seed', str(args.seed),
                            '--mode', 'realtime', '--duration', str(args.duration), '--no-record',
                            '--timeout', str(args.duration + 300.0), *node_args,
                            *(['--live', '0'] if args.live else [])],
                           cmd_times=True, rss_period_s=args.rss_period)
    s = run['summary']
    states, cmds = run['state_wall'], run['cmd_wall']
    stamps = sorted(states)
    n_steps = int(round(args.duration * 1e9 / PERIOD_NS))
    intervals = np.diff([states[k] for k in stamps]) * 1e3
    jitter = np.abs(intervals - PERIOD_NS * 1e-6)
    latency, late_seen, missing = [], 0, 0
    for a, b in zip(stamps, stamps[1:]):
        if a // PERIOD_NS >= n_steps:
            break
        if a not in cmds:
            missing += 1
            continue
        latency.append((cmds[a] - states[a]) * 1e3)
        if cmds[a] > states[b]:
            late_seen += 1
    edges = [0, 1, 2, 3, 5, 10, 15, 20, 1e9]
    counts, _ = np.histogram(latency, bins=edges)
    rss = run['rss']
    growth = {}
    for name, entry in rss.items():
        samples = entry.get('samples', [])
        # over the second half of the episode (sample times count from the launch; the samples
        # after the episode's end show the teardown)
        end = run['startup_s'] + args.duration
        half = [mb for t, mb in samples if end - args.duration / 2 <= t <= end]
        growth[name] = (half[-1] - half[0]) if len(half) >= 2 else None

    out.update({
        'deadline_misses': int(s.get('sim_late', -1)),
        # ... of which while the simulator, the loop's highest-priority thread, was stalled too:
        # its tick > 2 ms behind, or the state published < 18 ms before the tick (sim_node).
        'deadline_misses_while_stalled': int(s.get('sim_late_while_stalled', -1)),
        'rephased_ticks': int(s.get('sim_rephased', -1)),
        'early_ticks_skipped': int(s.get('sim_early_ticks', -1)),
        # Ticks after a stall of the simulator that waited (stall_grace_s) for the command the
        # stall had delayed, instead of stepping without it (a miss).
        'stall_waits': int(s.get('sim_stall_waits', -1)),
        'deadline_misses_seen_by_monitor': late_seen,
        'commands_not_seen': missing,
        # The control period as the plant sees it: the simulator's own tick times.
        'jitter_p99_ms': s.get('sim_period_jitter_p99_us', math.nan) * 1e-3,
        'jitter_max_ms': s.get('sim_period_jitter_max_us', math.nan) * 1e-3,
        # The simulator process's garbage-collection pauses (gc_control), from its final status.
        'sim_gc': {key: s.get(f'sim_gc_{key}') for key in ('full_collections', 'max_ms', 'long_pauses')},
        # The same intervals as the monitor (another process) receives the states: transport and
        # the monitor's own scheduling on top, an upper bound.
        'jitter_at_monitor_p99_ms': float(np.percentile(jitter, 99)),
        'jitter_at_monitor_max_ms': float(jitter.max()),
        'period_ms_at_monitor': stats_ms(intervals),
        'latency_ms': {**stats_ms(np.array(latency)),
                       'histogram': {(f'<{e:g}' if e < 1e9 else f'>={edges[-2]:g}'): int(c)
                                     for e, c in zip(edges[1:], counts)}},
        'peak_rss_mb': {name: round(entry['peak_mb'], 1) for name, entry in rss.items()},
        'rss_mb_last': {name: round(entry.get('last_mb', 0.0), 1) for name, entry in rss.items()},
        'rss_growth_mb_second_half': growth,
        'rss_samples': {name: [(round(t, 1), round(mb, 1)) for t, mb in entry.get('samples', [])]
                        for name, entry in rss.items()},
        'steps': s['steps'], 'mean_error': s['mean_error'], 'fast_updates': s['fast_updates'],
        'slow_updates': s['slow_updates'], 'sim_failsafe': s.get('sim_failsafe'),
        'solve_ms_median': s['solve_ms_median'], 'solve_ms_p99': s['solve_ms_p99'],
        'startup_s': run['startup_s'],
    })
    machine_end(out['machine'])
    print(f"realtime {args.method} {args.duration:g} s: {out['steps']} steps, deadline misses "
          f"{out['deadline_misses']} (sim; {out['deadline_misses_while_stalled']} while the simulator "
          f"itself was stalled, {out['rephased_ticks']} ticks rephased, {out['stall_waits']} "
          f"waited for their command after a stall), {late_seen} seen by the "
          f"monitor, {missing} commands "
          f"not seen; period p99 jitter {out['jitter_p99_ms']:.3f} ms (max "
          f"{out['jitter_max_ms']:.3f} ms) at the simulator, {out['jitter_at_monitor_p99_ms']:.2f} "
          f"ms (max {out['jitter_at_monitor_max_ms']:.2f} ms) at the monitor; scheduling "
          f"{args.scheduling}, gc_freeze {out['gc_freeze']}; simulator gc {out['sim_gc']}")
    lat = out['latency_ms']
    print(f"state -> command latency: median {lat['median_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, "
          f"max {lat['max_ms']:.2f} ms; histogram {lat['histogram']}")
    print(f"peak RSS (MB): {out['peak_rss_mb']}; growth over the second half (MB): {growth}")
    print(f"updates applied fast {out['fast_updates']} slow {out['slow_updates']}, mean error "
          f"{out['mean_error']:.5f}; load average {out['machine']['loadavg']} -> "
          f"{out['machine']['loadavg_end']}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
