#!/usr/bin/env python3
"""Benchmark of the three nodes in lockstep: realtime factor of a t2s and a
nominal episode through ``scripts/run_stack.py``.

realtime_factor = episode duration (sim s) / episode wall (first state seen -> end-of-episode
status). Start-up (process start, imports, solver build, discovery, handshake) and shut-down are
reported separately. Each method runs ``--repeat`` times; the JSON gives the median and every run.

The run is instrumented from the outside only (this process hosts the episode monitor): the
monitor also stamps the wall time at which it sees every state, so the per-step wall times can be
split into steps with a fast update, a slow update and none (the learner's compute is on the
lockstep critical path).

Two layouts (``--layout``, default both): ``composed``, the three nodes in one process
(``run_stack.py --composed``, t2s_tools/nodes/composed.py: intra-process delivery, one executor), and
``processes``, one process per node. The numbers (ē, update counts) are the same in both.

Each run also gives the CPU time (user + system, all threads) every process spent from the first
state to the end of the episode (``cpu_s``: the nodes' processes and ``monitor``, this one): on a
loaded machine it compares variants much better than the wall time does.

Also the home of :func:`instrumented_run`, used by bench_update.py and bench_realtime.py.

Last line with ``--json``: ``{"t2s": {"realtime_factor", "wall_s", ...}, "nominal": {...},
"layout": "composed", "processes": {"t2s": {...}, "nominal": {...}}, "machine": {...}}``.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import run_stack  # noqa: E402
from bench_machine import machine_info, report_end  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

import t2s_tools.nodes.monitor as monitor_mod  # noqa: E402
import t2s_tools.stack.processes as stack_mod  # noqa: E402
from t2s_common.core import topics  # noqa: E402
from t2s_common.core.methods import load_method, required_versions  # noqa: E402
from t2s_common.ros import conversions as conv  # noqa: E402
from t2s_common.ros.qos import BUFFERED  # noqa: E402


def _proc_status(pid: int) -> dict[str, int]:
    """VmRSS / VmHWM (kB) of a live process from /proc."""
    out = {}
    try:
        with open(f'/proc/{pid}/status') as fh:
            for line in fh:
                if line.startswith(('VmRSS:', 'VmHWM:')):
                    key, value = line.split(':', 1)
                    out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


def _cpu_s(pid: int) -> float | None:
    """User + system CPU time (s) of every thread of a live process so far, from /proc."""
    try:
        with open(f'/proc/{pid}/stat') as fh:
            fields = fh.read().rpartition(')')[2].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def instrumented_run(argv: list[str], cmd_times: bool = False,
                     rss_period_s: float | None = None) -> dict:
    """``run_stack.run(parse_args(argv))`` with the monitor's data, wall stamps and memory captured.

    Returns ``{'summary': run_stack's summary, 'mpc': [controller diagnostics dicts],
    'learner': [learner diagnostics dicts], 'state_wall': {stamp_ns: monotonic s},
    'cmd_wall': {stamp_ns: monotonic s} (if ``cmd_times``), 'rss': {node: {'peak_mb', 'last_mb',
    'samples': [(t_s, mb)]}}, 'startup_s', 'shutdown_s', 'cpu_s': {process: CPU s from the first
    state to the end of the episode}}`` (``cpu_s``: every node process, and ``monitor`` for this
    one; CPU time moves much less than wall time with the machine's load).
    """
    captured: dict = {'state_wall': {}, 'cmd_wall': {}}
    children: list = []
    rss: dict[str, dict] = {}
    stop_sampling = threading.Event()
    base = monitor_mod.EpisodeMonitor

    def cpu_now() -> dict[str, float]:
        out = {child.name: _cpu_s(child.proc.pid) for child in children}
        times = os.times()
        out['monitor'] = times.user + times.system
        return {name: value for name, value in out.items() if value is not None}

    class TimedMonitor(base):
        def _taker(self, key: str):
            take = super()._taker(key)
            if key != 'state':
                return take

            def take_state(data: bytes) -> None:
                if self.first_state_wall is None:
                    captured['cpu_start'] = cpu_now()
                take(data)
            return take_state

        def _on_status(self, msg) -> None:
            super()._on_status(msg)
            if self.done_wall is not None and 'cpu_end' not in captured:
                captured['cpu_end'] = cpu_now()

        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            self.cmd_raw: list[tuple[float, bytes]] = []
            if cmd_times:
                self.create_subscription(JointState, topics.CMD,
                                         lambda data: self.cmd_raw.append((time.monotonic(), data)),
                                         BUFFERED, raw=True)

        def summary(self) -> dict:
            summary = super().summary()
            for wall, data in self.cmd_raw:
                stamp = deserialize_message(data, JointState).header.stamp
                captured['cmd_wall'].setdefault(conv.time_to_ns(stamp), wall)
            captured.update(mpc=list(self.mpc), learner=list(self.learner),
                            state_wall=dict(self.state_wall),
                            first_state_wall=self.first_state_wall, done_wall=self.done_wall)
            return summary

    def sample(final: bool = False) -> None:
        now = time.monotonic()
        for child in children:
            st = _proc_status(child.proc.pid)
            if not st:
                continue
            entry = rss.setdefault(child.name, {'peak_mb': 0.0, 'samples': []})
            entry['peak_mb'] = max(entry['peak_mb'], st.get('VmHWM', 0) / 1024.0)
            entry['last_mb'] = st.get('VmRSS', 0) / 1024.0
            if not final:
                entry['samples'].append((now - t_call, entry['last_mb']))

    def sampler() -> None:
        while not stop_sampling.wait(rss_period_s):
            sample()

    orig_start, orig_stop = stack_mod.Stack.start, stack_mod.Stack.stop

    def start(self, *a, **kw):
        child = orig_start(self, *a, **kw)
        children.append(child)
        return child

    def stop(self, *a, **kw):
        captured['stop_wall'] = time.monotonic()
        sample(final=True)  # VmHWM of every node before it exits
        return orig_stop(self, *a, **kw)

    monitor_mod.EpisodeMonitor = TimedMonitor
    stack_mod.Stack.start, stack_mod.Stack.stop = start, stop
    t_call = time.monotonic()
    thread = None
    if rss_period_s:
        thread = threading.Thread(target=sampler, daemon=True)
        thread.start()
    try:
        summary = run_stack.run(run_stack.parse_args(argv))
    finally:
        stop_sampling.set()
        monitor_mod.EpisodeMonitor = base
        stack_mod.Stack.start, stack_mod.Stack.stop = orig_start, orig_stop
    t_end = time.monotonic()
    first = captured.get('first_state_wall')
    start, end = captured.pop('cpu_start', {}), captured.pop('cpu_end', {})
    captured['cpu_s'] = {name: end[name] - start[name] for name in end if name in start}
    captured.update(summary=summary, rss=rss,
                    startup_s=(first - t_call) if first else None,
                    shutdown_s=t_end - captured.get('stop_wall', t_end))
    return captured


def step_walls(run: dict, method_name: str, period_ns: int = 20_000_000) -> dict:
    """Wall time per lockstep step (state k seen -> state k+1 seen), split by the updates due."""
    walls = run['state_wall']
    stamps = sorted(walls)
    dt = {s: (walls[b] - walls[s]) * 1e3 for s, b in zip(stamps, stamps[1:])}
    method = load_method(method_name)
    groups: dict[str, list[float]] = {'none': [], 'fast': [], 'slow': [], 'fast+slow': []}
    for s, ms in dt.items():
        k = s // period_ns
        if method.network is None:
            groups['none'].append(ms)
            continue
        # The update trained through sample k - 1 runs once state k is out and must arrive
        # before the controller answers state k: it lies in the interval state k -> state k + 1.
        before = required_versions(method, k - 1) if k else {}
        after = required_versions(method, k)
        due = [name for name in ('fast', 'slow') if after.get(name, 0) > before.get(name, 0)]
        groups['+'.join(due) if due else 'none'].append(ms)
    return {name: {'n': len(v), 'median_ms': float(np.median(v)), 'total_s': float(np.sum(v)) / 1e3}
            for name, v in groups.items() if v}


def run_once(method: str, duration_s: float, seed: int, node_params: list[str] = (),
             composed: bool = False, live: bool = False, episode: list[str] = ()) -> dict:
    """One lockstep episode of ``method``; ``episode``: more run_stack.py arguments (plant, task,
    disturbance).
    """
    extra = [a for item in node_params for a in ('--node-param', item)] + list(episode)
    extra += ['--live', '0'] if live else []  # markers node + Foxglove bridge on a free port
    run = instrumented_run(['--method', method, '--duration', str(duration_s), '--seed', str(seed),
                            '--no-record', *extra, *(['--composed'] if composed else [])])
    s = run['summary']
    if s.get('reason') != 'duration_reached':
        raise RuntimeError(f'{method} episode did not finish: {s.get("reason")!r}')
    learner_ms = [float(d['compute_ms']) for d in run['learner'] if 'compute_ms' in d]
    return {'realtime_factor': duration_s / s['wall_s'], 'wall_s': s['wall_s'],
            'startup_s': run['startup_s'], 'shutdown_s': run['shutdown_s'],
            'total_wall_s': s['total_wall_s'], 'mean_error': s['mean_error'], 'steps': s['steps'],
            'solve_ms_median': s['solve_ms_median'], 'solve_ms_p99': s['solve_ms_p99'],
            'fast_updates': s['fast_updates'], 'slow_updates': s['slow_updates'],
            'learner_compute_s': float(np.sum(learner_ms)) / 1e3,
            'mpc_total_s': float(np.sum([float(d['solve_ms']) for d in run['mpc']
                                         if 'solve_ms' in d])) / 1e3,
            'step_wall': step_walls(run, method), 'cpu_s': run['cpu_s'],
            'weight_timeouts': s.get('weight_timeouts'), 'sim_timeouts': s.get('sim_timeouts')}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--duration', type=float, default=20.0, help='episode length (sim s)')
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--plant', default=None, help="run_stack.py --plant (default: run_stack's)")
    ap.add_argument('--task', default=None, help="run_stack.py --task (default: the plant's)")
    ap.add_argument('--disturbance', default=None,
                    help="run_stack.py --disturbance (default: the plant's)")
    ap.add_argument('--repeat', type=int, default=3, help='episodes per method (median reported)')
    ap.add_argument('--methods', nargs='+', default=['t2s', 'nominal'])
    ap.add_argument('--node-param', action='append', default=[], metavar='NODE.NAME=VALUE',
                    help="passed to run_stack.py (e.g. sim.cpu_mask=1); repeatable")
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    ap.add_argument('--layout', default='both', choices=('composed', 'processes', 'both'),
                    help='composed: the three nodes in one process (run_stack.py --composed); '
                         'processes: one process per node; both (default): the composed figures '
                         'at the top level, the per-process ones under "processes"')
    ap.add_argument('--live', action='store_true',
                    help='run_stack.py --live: also the viewer markers node and the live Foxglove '
                         'bridge (docs/visualization.md)')
    args = ap.parse_args(argv)
    episode = [a for flag, value in (('--plant', args.plant), ('--task', args.task),
                                     ('--disturbance', args.disturbance)) if value is not None
               for a in (flag, value)]
    out: dict = {'machine': machine_info(), 'duration_s': args.duration,
                 'node_params': args.node_param, 'live': args.live, 'episode': episode}
    layouts = {'composed': [True], 'processes': [False], 'both': [True, False]}[args.layout]
    for composed in layouts:
        target = out if composed or args.layout == 'processes' else out.setdefault('processes', {})
        target['layout'] = 'composed' if composed else 'processes'
        for method in args.methods:
            runs = [run_once(method, args.duration, args.seed, args.node_param, composed, args.live,
                             episode) for _ in range(args.repeat)]
            med = {key: float(np.median([r[key] for r in runs]))
                   for key in ('realtime_factor', 'wall_s', 'startup_s', 'shutdown_s',
                               'total_wall_s', 'learner_compute_s', 'mpc_total_s')}
            cpu = {name: float(np.median([r['cpu_s'].get(name, np.nan) for r in runs]))
                   for name in runs[0]['cpu_s']}
            target[method] = {**med, 'cpu_s': cpu, 'mean_error': runs[0]['mean_error'],
                              'mean_error_identical': len({r['mean_error'] for r in runs}) == 1,
                              'runs': runs}
            print(f"{method} ({target['layout']}): realtime factor {med['realtime_factor']:.2f}x "
                  f"(episode wall {med['wall_s']:.2f} s, median of {args.repeat}; "
                  f"{[round(r['wall_s'], 2) for r in runs]}), start-up {med['startup_s']:.2f} s, "
                  f"shut-down {med['shutdown_s']:.2f} s; in the episode: MPC "
                  f"{med['mpc_total_s']:.2f} s, learner {med['learner_compute_s']:.2f} s; mean "
                  f"error {runs[0]['mean_error']!r}")
            print('    CPU time in the episode (s, median): '
                  + ', '.join(f'{name} {v:.2f}' for name, v in cpu.items()))
            for name, g in runs[0]['step_wall'].items():
                print(f"    steps with update {name:9s}: {g['n']:4d}, median {g['median_ms']:.2f} "
                      f"ms, total {g['total_s']:.2f} s")
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
