"""The command line of ``scripts/run_stack.py``: its arguments, its summary lines and its exit
status; the episodes run in :mod:`t2s_tools.stack.runner`.
"""
from __future__ import annotations

import argparse
import faulthandler
import json
import math
import signal
import sys

import yaml

from t2s_common.core.methods import METHODS
from t2s_common.plants import PLANTS, get_plant
from t2s_common.plants.planar_disturbance import PROTOCOLS
from t2s_common.ros.params import ParameterError
from t2s_tools.experiments.tables import parse_seeds
from t2s_tools.live.throttle import parse_max_rates
from t2s_tools.stack import runner
from t2s_tools.stack.episode_params import ALL_DISTURBANCES, ALL_TASKS, node_params
from t2s_tools.stack.runner import EXIT_DEGRADED, VEHICLE_NODES, episode_complete, run, run_batch


def _parser(description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--plant', default='planar', choices=PLANTS,
                    help='the vehicle (every node follows the simulator\'s announcement)')
    ap.add_argument('--method', default='nominal', choices=METHODS)
    ap.add_argument('--estimator', default=None, choices=('ekf', 'none'),
                    help='ekf: the controller flies on the estimator node\'s estimate of the '
                         'current state; none: on the sensor (default: the plant\'s, quad3d ekf, '
                         'planar none)')
    ap.add_argument('--task', default=None, choices=ALL_TASKS,
                    help='default: the plant\'s first task (planar stabilization, quad3d hover)')
    ap.add_argument('--disturbance', default=None, choices=ALL_DISTURBANCES,
                    help='planar: the disturbance kind (default periodic); quad3d: the wind '
                         'scenario (default none)')
    ap.add_argument('--protocol', default='scaled', choices=PROTOCOLS)
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--seeds', default=None,
                    help='several episodes on one set of node processes, e.g. 42-44 or 42,43,47')
    ap.add_argument('--duration', type=float, default=20.0, help='episode length (s)')
    ap.add_argument('--mode', default='lockstep', choices=('lockstep', 'realtime'))
    ap.add_argument('--A', type=float, default=None, help='disturbance amplitude (m/s^2)')
    ap.add_argument('--period', type=float, default=None, help='disturbance period (s)')
    ap.add_argument('--slope', type=float, default=None, help='linear slope (m/s^3)')
    ap.add_argument('--noise-std', type=float, default=None, help='disturbance noise sigma (m/s^2)')
    ap.add_argument('--physics-rate', type=float, default=None,
                    help='PyBullet rate (Hz; default the plant\'s: planar 250, quad3d 500)')
    ap.add_argument('--horizon-s', type=float, default=1.0, help='MPC horizon t_p (s)')
    ap.add_argument('--thrust-min', type=float, default=None,
                    help='lower thrust bound per side (N), plant and model (default 0.0563)')
    ap.add_argument('--thrust-max', type=float, default=None,
                    help='upper thrust bound per side (N), plant and model (default 0.2967)')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS domain (default: a free private one)')
    ap.add_argument('--record', default=None,
                    help='MCAP log path (default: <log-dir>/run.mcap); with --seeds it may '
                         'contain {seed} (default <log-dir>/run-s{seed}.mcap)')
    ap.add_argument('--no-record', action='store_true', help='do not record an MCAP log')
    ap.add_argument('--log-dir', default=None, help='node logs (default: runs/<timestamp>-<method>)')
    ap.add_argument('--timeout', type=float, default=600.0,
                    help='give up on an episode after this long (wall s)')
    ap.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    ap.add_argument('--composed', action='store_true',
                    help='run the simulator, controller and learner nodes in one process '
                         '(composition: intra-process delivery, one executor)')
    ap.add_argument('--node-param', action='append', default=[], metavar='NODE.NAME=VALUE',
                    help='set one node parameter (NODE: sim, controller, learner; VALUE in YAML, '
                         'e.g. sim.realtime_priority=50 or learner.cpu_mask=2); repeatable')
    # Viewer (docs/visualization.md): markers node and live Foxglove bridge.
    ap.add_argument('--viz', action='store_true',
                    help='also run the viewer markers node (vehicle and wind; single episodes)')
    ap.add_argument('--live', nargs='?', type=int, const=8765, default=None, metavar='PORT',
                    help='serve the run live to Foxglove/Lichtblick on ws://127.0.0.1:PORT '
                         '(default 8765; implies --viz; single episodes)')
    ap.add_argument('--max-rate', action='append', default=[], metavar='[TOPIC=]HZ',
                    help='--live: forward at most HZ messages per second of TOPIC (repeatable)')
    return ap


def parse_args(argv: list[str] | None = None,
               description: str | None = None) -> argparse.Namespace:
    """The command line of ``run_stack.py`` (``description``: its help text; default the
    runner's).
    """
    ap = _parser(description or runner.__doc__)
    args = ap.parse_args(argv)
    plant = get_plant(args.plant)
    if args.task is None:
        args.task = plant.tasks[0]
    if args.disturbance is None:
        args.disturbance = plant.default_disturbance
    if args.estimator is None:
        args.estimator = plant.default_estimator
    if args.task not in plant.tasks:
        ap.error(f'--task {args.task}: not a task of plant {args.plant} ({", ".join(plant.tasks)})')
    if args.disturbance not in plant.disturbances:
        ap.error(f'--disturbance {args.disturbance}: not a disturbance of plant {args.plant} '
                 f'({", ".join(plant.disturbances)})')
    if (args.viz or args.live is not None) and args.seeds is not None:
        ap.error('--viz and --live run with single episodes (--seed), not --seeds batches')
    try:
        parse_max_rates(args.max_rate)
    except ValueError as exc:
        ap.error(str(exc))
    try:
        args.node_param = parse_node_params(args.node_param)
    except ValueError as exc:
        ap.error(str(exc))
    if args.seeds is not None:
        try:
            args.seeds = parse_seeds(args.seeds)
        except ValueError:
            ap.error(f'--seeds {args.seeds!r}: expected e.g. 42-44 or 42,43,47')
        if not args.seeds:
            ap.error('--seeds: no seed given')
        if len(set(args.seeds)) != len(args.seeds):
            ap.error('--seeds: a seed is repeated')
        if args.record and len(args.seeds) > 1 and '{seed}' not in args.record:
            ap.error('--record with several --seeds must contain {seed}')
        args.seed = args.seeds[0]
    return args


def parse_node_params(items: list[str]) -> dict[str, dict]:
    """``['sim.cpu_mask=1', ...]`` -> ``{'sim': {'cpu_mask': 1}, ...}`` (values parsed as YAML)."""
    out: dict[str, dict] = {'sim': {}, 'controller': {}, 'learner': {}, 'estimator': {}}
    for item in items:
        key, sep, text = item.partition('=')
        node, dot, name = key.partition('.')
        if not (sep and dot and name) or node not in out:
            raise ValueError(f'--node-param {item!r}: expected NODE.NAME=VALUE with NODE one of '
                             f'{", ".join(out)}')
        out[node][name] = yaml.safe_load(text)
    return out


def print_summary(summary: dict, as_json: bool) -> None:
    """One summary line: JSON, or the human-readable form."""
    if as_json:
        print(json.dumps(summary), flush=True)
    elif summary.get('reason') == 'batch_failed':
        print(f"{summary['method']} {summary['task']} {summary['disturbance']} "
              f"({summary['protocol']}) seed {summary['seed']}: not run ({summary['error']})",
              flush=True)
    else:
        err = summary['mean_error']
        print(f"{summary['method']} {summary['task']} {summary['disturbance']} "
              f"({summary['protocol']}) seed {summary['seed']}: {summary['steps']} steps, "
              f"mean error {err:.5f} m, wall {summary['wall_s'] or math.nan:.2f} s, "
              f"updates fast {summary['fast_updates']} slow {summary['slow_updates']}, "
              f"log {summary['log']}", flush=True)


def main(argv: list[str] | None = None, description: str | None = None) -> int:
    """``run_stack.py``: exit status 0 if every episode ran its full duration, 1 if not, 2 for
    an invalid argument (nothing spawned), :data:`EXIT_DEGRADED` (3) for a single episode that
    ran its full duration after a helper node (learner, recorder) died, 130 when interrupted. A
    realtime episode whose controller or estimator died runs to the simulator's end (the
    duration or a crash) and exits with 1. SIGUSR2 prints every thread's Python stack on stderr
    (a run that seems stuck: ``kill -USR2 <pid>``).
    """
    faulthandler.register(signal.SIGUSR2, all_threads=True)
    args = parse_args(argv, description)
    try:
        for seed in args.seeds or [args.seed]:
            node_params(argparse.Namespace(**{**vars(args), 'seed': seed}))
    except ParameterError as exc:
        print(f'run_stack.py: invalid argument: {exc}', file=sys.stderr)
        return 2
    if args.seeds is not None:
        return run_batch(args, lambda summary: print_summary(summary, args.json))
    try:
        summary = run(args)
    except KeyboardInterrupt:
        print('run_stack.py: interrupted; every node was stopped', file=sys.stderr, flush=True)
        return 130
    print_summary(summary, args.json)
    n_steps = summary['episode_steps']
    if summary['steps'] != n_steps:
        lost = summary.get('recorder_lost_topics') or {}
        print(f"run_stack.py: only {summary['steps']} of {n_steps} steps were observed (the "
              f"{summary.get('steps_source', 'monitor')}'s count; the monitor saw "
              f"{summary['monitor_steps']}; recorder losses {lost or 'none'}; the episode "
              f"ended by {summary['end_signal']}, reason {summary['reason']!r})", file=sys.stderr)
    if not episode_complete(summary) or set(summary['died']) & set(VEHICLE_NODES):
        return 1
    return EXIT_DEGRADED if summary['died'] else 0

