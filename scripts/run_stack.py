#!/usr/bin/env python3
"""Run one episode through the real nodes: simulator, controller, learner (learned methods only),
recorder; wait for the end, stop everything, print one summary line (JSON with ``--json``).

The arguments are validated with the nodes' own parameter tables before anything is spawned
(exit status 2 naming the parameter). Ctrl-C (SIGINT) or SIGTERM stops every node - the recorder
last, so its log is finished - and exits with status 130; a node that dies ends the run with its
log's tail.

``--seeds 42-44`` (or ``42,43,44``) runs those episodes one after the other on ONE set of node
processes started in serve mode (docs/performance.md, "Serve mode"): each episode gets fresh
nodes, its own log (``--record`` may contain ``{seed}``; default ``<log-dir>/run-s{seed}.mcap``)
and its own summary line (plus ``episode_index``). A node that dies or an episode that times out
fails the remaining episodes of the batch (a line each with ``"reason": "batch_failed"``), every
node is stopped and the exit status is 1.

Example::

    python scripts/run_stack.py --method t2s --task stabilization --disturbance periodic --seed 42 --json
    python scripts/run_stack.py --method t2s --seeds 42-44 --json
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
    ap.add_argument('--seeds', default=None,
                    help='several episodes on one set of node processes, e.g. 42-44 or 42,43,47')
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
    ap.add_argument('--record', default=None,
                    help='MCAP log path (default: <log-dir>/run.mcap); with --seeds it may '
                         'contain {seed} (default <log-dir>/run-s{seed}.mcap)')
    ap.add_argument('--no-record', action='store_true', help='do not record an MCAP log')
    ap.add_argument('--log-dir', default=None, help='node logs (default: runs/<timestamp>-<method>)')
    ap.add_argument('--timeout', type=float, default=600.0, help='give up after this long (wall s)')
    ap.add_argument('--json', action='store_true', help='print the summary as one JSON object')
    ap.add_argument('--ack-timeout', type=float, default=30.0,
                    help='--seeds: how long a served node may take to acknowledge the end of an '
                         'episode before it is replaced by a fresh process (wall s)')
    ap.add_argument('--composed', action='store_true',
                    help='run the simulator, controller and learner nodes in one process '
                         '(composition: intra-process delivery, one executor; single episodes)')
    ap.add_argument('--node-param', action='append', default=[], metavar='NODE.NAME=VALUE',
                    help='set one node parameter (NODE: sim, controller, learner; VALUE in YAML, '
                         'e.g. sim.realtime_priority=50 or learner.cpu_mask=2); repeatable')
    args = ap.parse_args(argv)
    try:
        args.node_param = parse_node_params(args.node_param)
    except ValueError as exc:
        ap.error(str(exc))
    if args.seeds is not None:
        from t2s_tools.experiments.tables import parse_seeds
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
        if args.composed:
            ap.error('--composed runs single episodes (--seed), not --seeds batches')
    return args


def parse_node_params(items: list[str]) -> dict[str, dict]:
    """``['sim.cpu_mask=1', ...]`` -> ``{'sim': {'cpu_mask': 1}, ...}`` (values parsed as YAML)."""
    import yaml

    out: dict[str, dict] = {'sim': {}, 'controller': {}, 'learner': {}}
    for item in items:
        key, sep, text = item.partition('=')
        node, dot, name = key.partition('.')
        if not (sep and dot and name) or node not in out:
            raise ValueError(f'--node-param {item!r}: expected NODE.NAME=VALUE with NODE one of '
                             f'{", ".join(out)}')
        out[node][name] = yaml.safe_load(text)
    return out


def node_params(args: argparse.Namespace) -> dict[str, dict]:
    """Parameters of each node for this run (validated against the nodes' own tables)."""
    from t2s_common.ros.params import plant_params
    from t2s_controller.controller_node import PARAMS as CONTROLLER_PARAMS
    from t2s_learner.learner_node import PARAMS as LEARNER_PARAMS
    from t2s_sim.sim_node import PARAMS as SIM_PARAMS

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
    extra = getattr(args, 'node_param', None) or {}
    for name, values in (('sim', sim), ('controller', ctrl), ('learner', learner)):
        values.update(extra.get(name, {}))
    tables = {'sim': SIM_PARAMS, 'controller': CONTROLLER_PARAMS, 'learner': LEARNER_PARAMS}
    checks = [(tables['sim'], sim), (tables['controller'], ctrl)]
    if load_method(args.method).network is not None:
        checks.append((tables['learner'], learner))
    for name, values in extra.items():
        unknown = sorted(set(values) - {spec.name for spec in tables[name]})
        if unknown:
            raise ParameterError(f'--node-param: {name} has no parameter {", ".join(unknown)}')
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

    from t2s_common.core.config import config_dir
    from t2s_tools.nodes.monitor import EpisodeMonitor
    from t2s_tools.stack.processes import REPO_ROOT, Stack, private_domain, ros_args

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
        _host_only_transport()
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
            episode = _handshake_params(params, learns, rec)
            if args.composed:
                _start_composed(stack, episode, pfile, learns, log_dir)
            else:
                stack.start('controller', 'controller_node.py', ros_args(episode['controller'],
                                                                         pfile['controller']))
                if learns:
                    stack.start('learner', 'learner_node.py',
                                ros_args(episode['learner'], pfile['learner']))
                stack.start('sim', 'sim_node.py', ros_args(episode['sim'], pfile['sim']))
            _wait_for_done(args, stack, executor, monitor, deadline=t_start + args.timeout)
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
        from t2s_tools.bag.reader import episode_from_log
        logged = episode_from_log(record)
        summary['monitor_mean_error'] = summary['mean_error']
        summary['mean_error'] = logged.mean_error
        summary['steps'] = logged.n_steps
        summary.update(_recorder_losses(args, summary, record))
    summary = {'method': args.method, 'task': args.task, 'disturbance': args.disturbance,
               'protocol': args.protocol, 'seed': args.seed, 'mode': args.mode, **summary,
               'wall_s': episode_wall, 'total_wall_s': time.monotonic() - t_start,
               'domain_id': domain, 'log': str(record) if record else None,
               'log_dir': str(log_dir), 'exit_codes': statuses}
    return summary


#: Wall time the served recorder may take to finish its file and acknowledge (the nodes:
#: ``--ack-timeout``).
ACK_TIMEOUT_S = 60.0
#: The stack's topics: between two served episodes none may have a publisher or subscriber left.
STACK_TOPICS = ('CLOCK', 'STATE', 'CMD', 'APPLIED_CMD', 'DISTURBANCE', 'SIM_STATUS', 'REFERENCE',
                'MPC_CONFIG', 'MPC_DIAGNOSTICS', 'WEIGHTS_FAST', 'WEIGHTS_SLOW',
                'LEARNER_DIAGNOSTICS')


def run_batch(args: argparse.Namespace, emit) -> int:
    """Run the episodes of ``args.seeds`` on one set of node processes in serve mode.

    ``emit(summary)`` is called once per episode, in order, as soon as its log is analysed; after a
    failure, once per remaining episode with ``reason`` ``batch_failed`` and the ``error``.
    Returns the exit status: 0 if every episode ran its full duration, else 1 (130: interrupted).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from t2s_common.core.config import config_dir
    from t2s_tools.stack.processes import REPO_ROOT, NodeFailure, Stack, private_domain, ros_args

    seeds = list(args.seeds)
    params = {seed: node_params(argparse.Namespace(**{**vars(args), 'seed': seed}))
              for seed in seeds}
    pfile = {name: config_dir(pkg, __import__(pkg).__file__) / f'{name}_node.yaml'
             for name, pkg in (('sim', 't2s_sim'), ('controller', 't2s_controller'),
                               ('learner', 't2s_learner'))}
    learns = load_method(args.method).network is not None
    stamp = time.strftime('%Y%m%d-%H%M%S')
    log_dir = Path(args.log_dir or REPO_ROOT / 'runs' /
                   f'{stamp}-{args.method}-{seeds[0]}-{seeds[-1]}')
    record = None if args.no_record else (args.record or str(log_dir / 'run-s{seed}.mcap'))
    rec = int(record is not None)
    names = ['sim', 'controller', *(['learner'] if learns else [])]
    status = 0
    index = 0
    with private_domain(args.domain_id) as domain:
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        _host_only_transport()
        stack = Stack(domain, log_dir)
        rclpy.init()
        graph = rclpy.create_node('t2s_run_stack')  # no topics of its own: sees the others' only
        try:
            child = {}
            if record is not None:
                child['recorder'] = stack.start('recorder', 'record.py', [], serve=True)
            for name in names[1:] + names[:1]:  # the simulator last, as in a single run
                child[name] = stack.start(name, f'{name}_node.py', ros_args({}, pfile[name]),
                                          serve=True)
            for index, seed in enumerate(seeds):
                if not rclpy.ok():  # SIGTERM: rclpy's handler shut the context down
                    raise ExternalShutdownException()
                t_start = time.monotonic()
                log = None if record is None else Path(record.format(seed=seed))
                summary, acks = _served_episode(args, stack, child, params[seed], log, learns,
                                                rec, graph)
                summary = _summarise(args, seed, summary, log, t_start, domain, log_dir, acks)
                summary['episode_index'] = index
                emit(summary)
                if not (summary['reason'] == 'duration_reached' and
                        summary['steps'] == int(round(args.duration * 50.0))):
                    status = 1
            index = len(seeds)
            if not rclpy.ok():
                raise ExternalShutdownException()
        except (KeyboardInterrupt, ExternalShutdownException):
            stack.stop()
            print(f'run_stack.py: interrupted; stopped every node; logs in {log_dir}',
                  file=sys.stderr, flush=True)
            status = 130
        except (NodeFailure, RuntimeError, TimeoutError, OSError, ValueError) as exc:
            status = 1
            stack.stop()
            error = f'episode seed {seeds[index]} (index {index}) failed: {exc}'
            print(f'run_stack.py: {error}; stopped every node; episodes not completed: '
                  f'seeds {seeds[index:]}', file=sys.stderr, flush=True)
            for i, seed in enumerate(seeds[index:], start=index):
                emit({'method': args.method, 'task': args.task, 'disturbance': args.disturbance,
                      'protocol': args.protocol, 'seed': seed, 'mode': args.mode,
                      'episode_index': i, 'steps': 0, 'mean_error': NAN, 'reason': 'batch_failed',
                      'error': error, 'domain_id': domain, 'log_dir': str(log_dir),
                      'exit_codes': {c.name: c.proc.returncode for c in stack.children}})
        finally:
            stack.stop()  # recorder last; a no-op for those already stopped
            graph.destroy_node()
            rclpy.try_shutdown()
    return status


def _start_composed(stack, episode: dict[str, dict], pfile: dict[str, Path], learns: bool,
                    log_dir: Path) -> None:
    """``--composed``: the controller, learner and simulator nodes in one process
    (t2s_tools.nodes.composed), each with its defaults file and this run's values from one params file.
    """
    import yaml

    names = ['controller', *(['learner'] if learns else []), 'sim']
    run_file = log_dir / 'composed_params.yaml'
    log_dir.mkdir(parents=True, exist_ok=True)
    run_file.write_text(yaml.safe_dump({f'{n}_node': {'ros__parameters': episode[n]} for n in names}))
    files = [a for n in names for a in ('--params-file', str(pfile[n]))]
    stack.start('composed', 'composed.py', ['--nodes', ','.join(names), '--ros-args', *files,
                                            '--params-file', str(run_file)])


def _handshake_params(params: dict[str, dict], learns: bool, rec: int) -> dict[str, dict]:
    """Each node's parameters with the start-up handshake counts: a node takes its inputs only once
    its outputs have their subscribers (the monitor, the recorder if ``rec``, the next node).
    """
    return {
        'controller': {**params['controller'], 'wait_output_subscribers': 1 + rec},
        'learner': {**params['learner'], 'wait_output_subscribers': 1 + rec},
        'sim': {**params['sim'], 'wait_subscribers': 2 + int(learns) + rec,  # ctrl, monitor
                'wait_applied_subscribers': int(learns) + rec, 'wait_output_subscribers': rec},
    }


def _served_episode(args, stack, child, params, log, learns, rec, graph):
    """One episode on the served nodes; returns (monitor summary + wall, {node: ack status})."""
    from rclpy.experimental import EventsExecutor

    from t2s_tools.nodes.monitor import EpisodeMonitor
    from t2s_tools.stack.processes import NodeFailure

    monitor = EpisodeMonitor()
    executor = EventsExecutor()  # one per episode: its shutdown() releases the monitor's handles
    executor.add_node(monitor)
    try:
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            child['recorder'].send({'output': str(log)})
        episode = _handshake_params(params, learns, rec)
        child['controller'].send({'params': episode['controller']})
        if learns:
            child['learner'].send({'params': episode['learner']})
        child['sim'].send({'params': episode['sim']})
        _wait_for_done(args, stack, executor, monitor)
        summary = monitor.summary()
        summary['wall_s'] = (monitor.done_wall - monitor.first_state_wall
                             if monitor.done and monitor.first_state_wall else None)
    finally:
        executor.shutdown()
        monitor.destroy_node()
    acks = {}
    ending = [n for n in ('sim', 'controller', 'learner') if n in child]
    for name in ending:
        child[name].send({'end': True})
    for name in [*ending, 'recorder']:
        if name == 'recorder':
            if 'recorder' not in child:
                break
            child[name].send({'end': True})  # only now: every other node's output is in
        try:
            reply = child[name].reply(ACK_TIMEOUT_S if name == 'recorder' else args.ack_timeout)
        except NodeFailure as exc:
            # Alive but silent after its episode ended (the monitor saw the end, so its data are
            # complete): a node stuck in its teardown (node_main._destroy_nodes). Replace it.
            if name == 'recorder' or child[name].proc.poll() is not None:
                raise
            print(f'run_stack.py: {exc}\nrun_stack.py: its episode is complete; killing it and '
                  'starting a fresh process for it', file=sys.stderr, flush=True)
            child[name] = stack.restart(child[name], timeout_s=0.0)
            acks[name] = 0
            continue
        acks[name] = int(reply.get('status', -1))
        if reply.get('restart'):  # its episode is complete, but the process cannot serve another
            print(f'run_stack.py: {name} cannot serve another episode (its node did not destroy); '
                  'starting a fresh process for it', file=sys.stderr, flush=True)
            child[name] = stack.restart(child[name])
    bad = {n: s for n, s in acks.items() if s != 0}
    if bad:
        raise RuntimeError(f'node(s) ended their episode with a non-zero status: {bad}')
    _wait_graph_clear(graph, stack)
    return summary, acks


def _wait_for_done(args, stack, executor, monitor, deadline: float | None = None) -> None:
    """Spin the monitor until the simulator reports the end, then let trailing messages in.

    ``deadline`` (monotonic s) defaults to ``args.timeout`` from now; a node that died or the
    deadline passing raise.
    """
    deadline = time.monotonic() + args.timeout if deadline is None else deadline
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


def _wait_graph_clear(graph, stack, timeout_s: float = 10.0) -> None:
    """Wait until no publisher or subscriber of the last episode is left in the graph.

    The next episode's start-up handshake counts matched subscribers: one of the last episode's
    that a node still believes in would let it start before its real reader is there.
    """
    from t2s_common.core import topics

    names = [getattr(topics, t) for t in STACK_TOPICS]
    deadline = time.monotonic() + timeout_s
    while any(graph.count_publishers(t) or graph.count_subscribers(t) for t in names):
        if stack.dead() or time.monotonic() > deadline:
            left = {t: (graph.count_publishers(t), graph.count_subscribers(t)) for t in names
                    if graph.count_publishers(t) or graph.count_subscribers(t)}
            raise TimeoutError(f'the last episode\'s endpoints are still in the graph after '
                               f'{timeout_s} s: {left}')
        time.sleep(0.01)


def _summarise(args, seed, summary, log, t_start, domain, log_dir, exit_codes) -> dict:
    """The summary line of one episode (the keys of a single run's)."""
    episode_wall = summary.pop('wall_s', None)
    if log is not None and log.exists():
        from t2s_tools.bag.reader import episode_from_log
        logged = episode_from_log(log)
        summary['monitor_mean_error'] = summary['mean_error']
        summary['mean_error'] = logged.mean_error
        summary['steps'] = logged.n_steps
        summary.update(_recorder_losses(args, summary, log))
    return {'method': args.method, 'task': args.task, 'disturbance': args.disturbance,
            'protocol': args.protocol, 'seed': seed, 'mode': args.mode, **summary,
            'wall_s': episode_wall, 'total_wall_s': time.monotonic() - t_start,
            'domain_id': domain, 'log': str(log) if log else None,
            'log_dir': str(log_dir), 'exit_codes': exit_codes}


def _host_only_transport() -> None:
    """Safety: this process's and the nodes' UDP on the loopback interface only (docs/safety.md)."""
    from t2s_common.ros.qos import PROFILES_ENV, profile_path

    os.environ.setdefault(PROFILES_ENV, profile_path())


def _recorder_losses(args, summary: dict, log: Path) -> dict:
    """The recorder's losses in ``log`` (t2s_tools.bag.recording.loss_report): sequence gaps, and
    for an episode that ran its full duration, the /clock messages the simulator published (one per
    step and the final one) against those recorded (a lost tail).
    """
    from t2s_common.core import topics
    from t2s_tools.bag.recording import loss_report

    expected = ({topics.CLOCK: int(round(args.duration * 50.0)) + 1}
                if summary.get('reason') == 'duration_reached' else {})
    report = loss_report(str(log), expected)
    if report['recorder_lost']:
        print(f"run_stack.py: the recorder lost {report['recorder_lost']} message(s): "
              f"{report['recorder_lost_topics'] or report.get('recorder_loss_error')}",
              file=sys.stderr, flush=True)
    return report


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


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        for seed in args.seeds or [args.seed]:
            node_params(argparse.Namespace(**{**vars(args), 'seed': seed}))
    except ParameterError as exc:
        print(f'run_stack.py: invalid argument: {exc}', file=sys.stderr)
        return 2
    from rclpy.executors import ExternalShutdownException
    if args.seeds is not None:
        return run_batch(args, lambda summary: print_summary(summary, args.json))
    try:
        summary = run(args)
    except (KeyboardInterrupt, ExternalShutdownException):
        print('run_stack.py: interrupted; every node was stopped', file=sys.stderr, flush=True)
        return 130
    print_summary(summary, args.json)
    complete = summary['steps'] == int(round(args.duration * 50.0))
    if not complete:
        print(f"run_stack.py: only {summary['steps']} of {int(round(args.duration * 50.0))} steps "
              'were observed', file=sys.stderr)
    return 0 if summary['reason'] == 'duration_reached' and complete else 1


if __name__ == '__main__':
    raise SystemExit(main())
