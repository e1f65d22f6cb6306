#!/usr/bin/env python3
"""Run one episode through the real nodes: simulator, controller, learner (learned methods only),
recorder; wait for the end, stop everything, print one summary line (JSON with ``--json``).

The arguments are validated with the nodes' own parameter tables before anything is spawned
(exit status 2 naming the parameter). Ctrl-C (SIGINT) or SIGTERM stops every node - the recorder
last, so its log is finished - and exits with status 130; a node that dies ends the run with its
log's tail.

Example::

    python scripts/run_stack.py --method t2s --task stabilization --disturbance periodic --seed 42 --json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_common.core.disturbance import DISTURBANCE_KINDS, PROTOCOLS  # noqa: E402
from t2s_common.core.methods import METHODS, load_method  # noqa: E402
from t2s_common.core.reference import TASKS  # noqa: E402
from t2s_common.ros.params import ParameterError, defaults, validate  # noqa: E402

NAN = float('nan')


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--method', default='nominal', choices=METHODS)
    ap.add_argument('--task', default='stabilization', choices=TASKS)
    ap.add_argument('--disturbance', default='periodic', choices=DISTURBANCE_KINDS)
    ap.add_argument('--protocol', default='scaled', choices=PROTOCOLS)
    ap.add_argument('--seed', type=int, default=42)
    ap.add_argument('--duration', type=float, default=20.0, help='episode length (s)')
    ap.add_argument('--mode', default='lockstep', choices=('lockstep', 'realtime'))
    ap.add_argument('--A', type=float, default=None, help='disturbance amplitude (m/s^2)')
    ap.add_argument('--period', type=float, default=None, help='disturbance period (s)')
    ap.add_argument('--slope', type=float, default=None, help='linear slope (m/s^3)')
    ap.add_argument('--noise-std', type=float, default=None, help='disturbance noise sigma (m/s^2)')
    ap.add_argument('--physics-rate', type=float, default=250.0, help='PyBullet rate (Hz)')
    ap.add_argument('--horizon-s', type=float, default=1.0, help='MPC horizon t_p (s)')
    ap.add_argument('--thrust-min', type=float, default=None,
                    help='lower thrust bound per side (N), plant and model (default 0.0563)')
    ap.add_argument('--thrust-max', type=float, default=None,
                    help='upper thrust bound per side (N), plant and model (default 0.2967)')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS domain (default: a free private one)')
    ap.add_argument('--record', default=None, help='MCAP log path (default: <log-dir>/run.mcap)')
    ap.add_argument('--no-record', action='store_true', help='do not record an MCAP log')
    ap.add_argument('--log-dir', default=None, help='node logs (default: runs/<timestamp>-<method>)')
    ap.add_argument('--timeout', type=float, default=600.0, help='give up after this long (wall s)')
    ap.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    return ap.parse_args(argv)


def node_params(args: argparse.Namespace) -> dict[str, dict]:
    """Parameters of each node for this run (validated against the nodes' own tables)."""
    from t2s_controller.controller_node import PARAMS as CONTROLLER_PARAMS
    from t2s_learner.learner_node import PARAMS as LEARNER_PARAMS
    from t2s_sim.sim_node import PARAMS as SIM_PARAMS

    from t2s_common.ros.params import plant_params

    dist = {'amplitude': NAN if args.A is None else float(args.A),
            'period_s': NAN if args.period is None else float(args.period),
            'slope': NAN if args.slope is None else float(args.slope)}
    sim = {'mode': args.mode, 'duration_s': float(args.duration), 'seed': int(args.seed),
           'physics_rate_hz': float(args.physics_rate), 'disturbance': args.disturbance,
           'protocol': args.protocol, **dist,
           'noise_std': NAN if args.noise_std is None else float(args.noise_std)}
    ctrl = {'method': args.method, 'task': args.task, 'mode': args.mode,
            'duration_s': float(args.duration), 'horizon_s': float(args.horizon_s),
            'disturbance': args.disturbance, 'protocol': args.protocol, **dist}
    bounds = {name: float(value) for name, value in (('thrust_min_n', args.thrust_min),
                                                      ('thrust_max_n', args.thrust_max))
              if value is not None}
    sim.update(bounds)
    ctrl.update(bounds)
    learner = {'method': args.method, 'seed': int(args.seed)}
    checks = [(SIM_PARAMS, sim), (CONTROLLER_PARAMS, ctrl)]
    if load_method(args.method).network is not None:
        checks.append((LEARNER_PARAMS, learner))
    for table, values in checks:
        validate(table, {**defaults(table), **values})
    for table, values in checks[:2]:  # what the sim and controller build their plant from
        plant_params({**defaults(table), **values})
    return {'sim': sim, 'controller': ctrl, 'learner': learner}


def run(args: argparse.Namespace) -> dict:
    """Start the stack, wait for the episode to end, stop it; returns the summary."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    from t2s_tools.monitor import EpisodeMonitor
    from t2s_tools.stack import REPO_ROOT, Stack, private_domain, ros_args

    from t2s_common.core.config import config_dir

    params = node_params(args)
    pfile = {name: config_dir(pkg, __import__(pkg).__file__) / f'{name}_node.yaml'
             for name, pkg in (('sim', 't2s_sim'), ('controller', 't2s_controller'),
                               ('learner', 't2s_learner'))}
    learns = load_method(args.method).network is not None
    stamp = time.strftime('%Y%m%d-%H%M%S')
    log_dir = Path(args.log_dir or REPO_ROOT / 'runs' / f'{stamp}-{args.method}-{args.seed}')
    record = None if args.no_record else Path(args.record or log_dir / 'run.mcap')
    t_start = time.monotonic()
    with private_domain(args.domain_id) as domain:
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        stack = Stack(domain, log_dir)
        rclpy.init()
        monitor = EpisodeMonitor()
        executor = EventsExecutor()
        executor.add_node(monitor)
        statuses = {}
        interrupted = False
        try:
            # Start-up handshake: every node takes its inputs only once its outputs have their
            # subscribers (the monitor, the recorder, the next node), so all see step 0.
            rec = int(record is not None)
            if record is not None:
                record.parent.mkdir(parents=True, exist_ok=True)
                stack.start('recorder', 'record.py', ['-o', str(record)])
            stack.start('controller', 'controller_node.py', ros_args(
                {**params['controller'], 'wait_output_subscribers': 1 + rec}, pfile['controller']))
            if learns:
                stack.start('learner', 'learner_node.py', ros_args(
                    {**params['learner'], 'wait_output_subscribers': 1 + rec}, pfile['learner']))
            stack.start('sim', 'sim_node.py', ros_args(
                {**params['sim'], 'wait_subscribers': 2 + int(learns) + rec,  # ctrl, monitor
                 'wait_applied_subscribers': int(learns) + rec, 'wait_output_subscribers': rec},
                pfile['sim']))
            deadline = t_start + args.timeout
            while not monitor.done:
                executor.spin_once(timeout_sec=0.05)
                dead = stack.dead()
                if dead:
                    names = ', '.join(f'{c.name} (exit {c.proc.returncode})' for c in dead)
                    raise RuntimeError(f'node(s) died: {names}\n' +
                                       '\n'.join(stack.tail(c.name) for c in dead))
                if time.monotonic() > deadline:
                    raise TimeoutError(f'episode did not finish within {args.timeout} s')
            # The last reference/diagnostics may trail the end-of-episode status a little.
            settle = time.monotonic() + 2.0
            n_expected = int(round(args.duration * 50.0))
            while time.monotonic() < settle and len(monitor.refs) < n_expected:
                executor.spin_once(timeout_sec=0.02)
            for _ in range(20):
                executor.spin_once(timeout_sec=0.01)
        except (KeyboardInterrupt, ExternalShutdownException):
            interrupted = True
            raise
        finally:
            try:
                statuses = stack.stop()  # recorder last: its log is finished
            except KeyboardInterrupt:    # a second Ctrl-C: stop() stopped everything first
                statuses = {c.name: c.proc.returncode for c in stack.children}
                interrupted = True
            summary = monitor.summary()
            episode_wall = (monitor.done_wall - monitor.first_state_wall
                            if monitor.done and monitor.first_state_wall else None)
            monitor.destroy_node()
            rclpy.try_shutdown()
            if interrupted:
                print(f'run_stack.py: interrupted; stopped every node (exit codes {statuses}); '
                      f'logs in {log_dir}', file=sys.stderr, flush=True)
                raise KeyboardInterrupt
    if record is not None and record.exists():
        # The recorded log is the authority: analyze.py recomputes exactly this number.
        from t2s_tools.logread import episode_from_log
        logged = episode_from_log(record)
        summary['monitor_mean_error'] = summary['mean_error']
        summary['mean_error'] = logged.mean_error
        summary['steps'] = logged.n_steps
    summary = {'method': args.method, 'task': args.task, 'disturbance': args.disturbance,
               'protocol': args.protocol, 'seed': args.seed, 'mode': args.mode, **summary,
               'wall_s': episode_wall, 'total_wall_s': time.monotonic() - t_start,
               'domain_id': domain, 'log': str(record) if record else None,
               'log_dir': str(log_dir), 'exit_codes': statuses}
    return summary


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        node_params(args)
    except ParameterError as exc:
        print(f'run_stack.py: invalid argument: {exc}', file=sys.stderr)
        return 2
    from rclpy.executors import ExternalShutdownException
    try:
        summary = run(args)
    except (KeyboardInterrupt, ExternalShutdownException):
        print('run_stack.py: interrupted; every node was stopped', file=sys.stderr, flush=True)
        return 130
    if args.json:
        print(json.dumps(summary))
    else:
        err = summary['mean_error']
        print(f"{summary['method']} {summary['task']} {summary['disturbance']} "
              f"({summary['protocol']}) seed {summary['seed']}: {summary['steps']} steps, "
              f"mean error {err:.5f} m, wall {summary['wall_s'] or math.nan:.2f} s, "
              f"updates fast {summary['fast_updates']} slow {summary['slow_updates']}, "
              f"log {summary['log']}")
    complete = summary['steps'] == int(round(args.duration * 50.0))
    if not complete:
        print(f"run_stack.py: only {summary['steps']} of {int(round(args.duration * 50.0))} steps "
              'were observed', file=sys.stderr)
    return 0 if summary['reason'] == 'duration_reached' and complete else 1


if __name__ == '__main__':
    raise SystemExit(main())
