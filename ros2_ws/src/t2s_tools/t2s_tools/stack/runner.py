"""The episode runner behind ``scripts/run_stack.py``: the real nodes, driven through their
lifecycle services, one or several episodes on one set of node processes.

The node processes (simulator, controller, learner for learned methods; or one composed process)
start once with ``autostart:=false`` on a private ROS domain. Each episode then is:

1. a fresh recorder process writing the episode's MCAP log (unless ``--no-record``);
2. the episode's parameters through each node's standard ``set_parameters`` service;
3. ``configure`` (simulator first: it announces the episode on ``/t2s/episode``, which the
   controller and learner follow), then ``activate`` (controller, learner, simulator last) through
   ``/<node>/change_state``; the start-up handshake makes every node take its inputs only once
   its outputs have their subscribers, so the monitor and the recorder see step 0;
4. the end, read from the simulator's status topic (``done``);
5. ``deactivate``, the recorder stopped (its log finished), ``cleanup``, and a wait until no
   endpoint of the episode is left in the graph.

A failed transition, a node that dies or an episode that times out raises (:func:`run`) or
fails the rest of the batch (:func:`run_batch`: a ``batch_failed`` line per remaining episode,
every node stopped, exit status 1). Ctrl-C (SIGINT) or SIGTERM stops every node - the recorder
last, so its log is finished.
"""
from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from t2s_common.core.disturbance import PROTOCOLS
from t2s_common.core.methods import METHODS, load_method
from t2s_common.plants import PLANTS, Plant, get_plant
from t2s_common.ros.params import ParameterError, defaults, validate

NAN = float('nan')
#: Node processes, in start order, and their ROS node names.
NODE_NAMES = {'controller': 'controller_node', 'learner': 'learner_node',
              'estimator': 'estimator_node', 'sim': 'sim_node'}
#: The stack's topics: between two episodes none may have a publisher (or a subscriber other than
#: the runner's monitor) left.
STACK_TOPICS = ('CLOCK', 'STATE', 'GROUND_TRUTH', 'CMD', 'APPLIED_CMD', 'DISTURBANCE',
                'DISTURBANCE_WRENCH', 'SIM_STATUS', 'REFERENCE',
                'MPC_CONFIG', 'MPC_DIAGNOSTICS', 'WEIGHTS_FAST', 'WEIGHTS_SLOW',
                'LEARNER_DIAGNOSTICS', 'EPISODE')
#: A request without an answer after this long (wall s) is sent once more (and reported).
RESEND_S = 5.0
#: Exit status of a single episode that ran to its end while a helper node had died (degraded).
EXIT_DEGRADED = 3
#: Nodes a single episode flies on without: their death is reported and the episode goes on. In a
#: batch (``--seeds``, the tables) it fails the episode as any other node's death does.
HELPERS = ('learner', 'recorder')
#: Nodes on the vehicle's side whose death a single realtime episode flies on through: the
#: simulated world does not stop, so the vehicle holds its last command, then the failsafe, until
#: the episode's end or a crash; the run then fails (exit status 1) with the crash reason.
VEHICLE_NODES = ('controller', 'estimator')
#: Wall time without a new state or status after which the runner looks at its other end-of-episode
#: signals (the last step's state, the simulator's lifecycle state), s.
QUIET_S = 5.0
#: The state a transition starts from and the one it ends in.
START = {'configure': 'unconfigured', 'activate': 'inactive', 'deactivate': 'active',
         'cleanup': 'inactive'}
GOAL = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
        'cleanup': 'unconfigured'}
#: Default task and disturbance of ``run_stack.py`` per plant (the first task of the plant; the
#: planar stack's periodic disturbance, no wind for quad3d).
DEFAULT_TASK = {name: get_plant(name).tasks[0] for name in PLANTS}
DEFAULT_DISTURBANCE = {'planar': 'periodic', 'quad3d': 'none'}
_ALL_TASKS = tuple(dict.fromkeys(t for n in PLANTS for t in get_plant(n).tasks))
_ALL_DISTURBANCES = tuple(dict.fromkeys(d for n in PLANTS for d in get_plant(n).disturbances))
#: Wall time the recorder may take to finish its file after SIGINT (s).
RECORDER_STOP_S = 60.0
#: Wall time a transition other than configure may take (s); configure gets ``--timeout``
#: (a cold compile cache builds the MPC library first).
TRANSITION_TIMEOUT_S = 60.0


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
    ap.add_argument('--task', default=None, choices=_ALL_TASKS,
                    help='default: the plant\'s first task (planar stabilization, quad3d hover)')
    ap.add_argument('--disturbance', default=None, choices=_ALL_DISTURBANCES,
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
    """The command line of ``run_stack.py`` (``description``: its help text)."""
    ap = _parser(description or __doc__)
    args = ap.parse_args(argv)
    plant = get_plant(args.plant)
    if args.task is None:
        args.task = DEFAULT_TASK[args.plant]
    if args.disturbance is None:
        args.disturbance = DEFAULT_DISTURBANCE[args.plant]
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
        from t2s_tools.live.throttle import parse_max_rates
        parse_max_rates(args.max_rate)
    except ValueError as exc:
        ap.error(str(exc))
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
    return args


def parse_node_params(items: list[str]) -> dict[str, dict]:
    """``['sim.cpu_mask=1', ...]`` -> ``{'sim': {'cpu_mask': 1}, ...}`` (values parsed as YAML)."""
    import yaml

    out: dict[str, dict] = {'sim': {}, 'controller': {}, 'learner': {}, 'estimator': {}}
    for item in items:
        key, sep, text = item.partition('=')
        node, dot, name = key.partition('.')
        if not (sep and dot and name) or node not in out:
            raise ValueError(f'--node-param {item!r}: expected NODE.NAME=VALUE with NODE one of '
                             f'{", ".join(out)}')
        out[node][name] = yaml.safe_load(text)
    return out


def param_tables() -> dict[str, tuple]:
    """The nodes' parameter tables."""
    from t2s_controller.controller_node import PARAMS as CONTROLLER_PARAMS
    from t2s_controller.estimator_node import PARAMS as ESTIMATOR_PARAMS
    from t2s_learner.learner_node import PARAMS as LEARNER_PARAMS
    from t2s_sim.sim_node import PARAMS as SIM_PARAMS
    return {'sim': SIM_PARAMS, 'controller': CONTROLLER_PARAMS, 'learner': LEARNER_PARAMS,
            'estimator': ESTIMATOR_PARAMS}


def node_params(args: argparse.Namespace) -> dict[str, dict]:
    """Parameters of each node for this episode (validated against the nodes' own tables).

    The episode (mode, length, seed, task, disturbance) goes to the simulator only; the controller
    and learner follow its announcement. Raises :class:`ParameterError` naming a bad value.
    """
    from t2s_common.ros.params import thrust_bounds
    from t2s_sim.sim_node import resolve_params

    physics = getattr(args, 'physics_rate', None)
    sim = {'plant': getattr(args, 'plant', 'planar'), 'mode': args.mode,
           'duration_s': float(args.duration), 'seed': int(args.seed),
           'task': args.task, 'physics_rate_hz': NAN if physics is None else float(physics),
           'disturbance': args.disturbance, 'protocol': args.protocol,
           'amplitude': NAN if args.A is None else float(args.A),
           'period_s': NAN if args.period is None else float(args.period),
           'slope': NAN if args.slope is None else float(args.slope),
           'noise_std': NAN if args.noise_std is None else float(args.noise_std)}
    ctrl = {'method': args.method, 'horizon_s': float(args.horizon_s)}
    bounds = {name: float(value) for name, value in (('thrust_min_n', args.thrust_min),
                                                      ('thrust_max_n', args.thrust_max))
              if value is not None}
    sim.update(bounds)
    ctrl.update(bounds)
    learner = {'method': args.method}
    estimates = getattr(args, 'estimator', 'none') == 'ekf'
    if estimates:
        ctrl['state_source'] = 'estimate'
    tables = param_tables()
    extra = getattr(args, 'node_param', None) or {}
    for name, values in extra.items():
        unknown = sorted(set(values) - {spec.name for spec in tables[name]})
        if unknown:
            raise ParameterError(f'--node-param: {name} has no parameter {", ".join(unknown)}')
    out = {'sim': sim, 'controller': ctrl, 'learner': learner,
           **({'estimator': {}} if estimates else {})}
    for name, values in out.items():
        values.update(extra.get(name, {}))
        kinds = {spec.name: type(spec.default) for spec in tables[name]}
        for key, value in values.items():  # 500 for a float parameter: 500.0
            if kinds.get(key) is float and isinstance(value, int) and not isinstance(value, bool):
                values[key] = float(value)
    checks = ['sim', 'controller'] + (['learner'] if _learns(args.method) else []) \
        + (['estimator'] if estimates else [])
    for name in checks:
        validate(tables[name], {**defaults(tables[name]), **out[name]})
    # what the sim and controller build their plant from (NaN bounds: the plant's)
    plant = get_plant(out['sim']['plant'])
    resolve_params({**defaults(tables['sim']), **out['sim']}, plant)
    thrust_bounds({**defaults(tables['controller']), **out['controller']},
                  float(plant.u_min[0]), float(plant.u_max[0]))
    return out


def _learns(method: str) -> bool:
    return load_method(method).network is not None


def _oracle_measured(method: str, plant: Plant, sim_params: dict) -> bool:
    """Whether the controller of ``method`` takes the disturbance topic: an oracle without a
    disturbance schedule (:meth:`~t2s_common.plants.Plant.oracle_schedule`).
    """
    return (load_method(method).oracle
            and plant.oracle_schedule(plant.oracle_truth(sim_params)) is None)


def handshake_params(params: dict[str, dict], learns: bool, rec: int,
                     oracle_measured: bool = False) -> dict[str, dict]:
    """Each node's parameters with the start-up handshake counts: a node takes its inputs only once
    its outputs have all their subscribers (the monitor, the recorder if ``rec``, the next node),
    so each of them sees step 0. With an estimator node it takes the states in the controller's
    place and the applied commands too, and its estimate waits for the controller (and the
    recorder). ``oracle_measured``: the controller takes the disturbance topic (an oracle of a
    plant without a disturbance schedule).
    """
    est = int('estimator' in params)
    out = {
        'controller': {**params['controller'], 'wait_output_subscribers': 1 + rec},
        'learner': {**params['learner'], 'wait_output_subscribers': 1 + rec},
        'sim': {**params['sim'], 'wait_subscribers': 2 + int(learns) + rec,  # ctrl/est, monitor
                'wait_applied_subscribers': 1 + int(learns) + rec + est,     # monitor
                'wait_output_subscribers': rec,                               # /clock
                'wait_truth_subscribers': 1 + rec,                            # monitor
                'wait_disturbance_subscribers': rec + int(oracle_measured)},
    }
    if est:
        out['estimator'] = {**params['estimator'], 'wait_output_subscribers': 1 + rec}
    return out


def viewer_params(args: argparse.Namespace, params: dict[str, dict]) -> dict[str, dict]:
    """``--viz``/``--live``: the handshake parameters counting the markers node and the live bridge
    as subscribers (so the simulator waits for them and they see step 0, and none of them stands
    in for the monitor or recorder).
    """
    if not (args.viz or args.live is not None):
        return params
    live = int(args.live is not None)
    sim = params['sim']
    return {**params,
            'controller': {**params['controller'], 'wait_output_subscribers':
                           params['controller']['wait_output_subscribers'] + live},
            'learner': {**params['learner'], 'wait_output_subscribers':
                        params['learner']['wait_output_subscribers'] + live},
            'sim': {**sim, 'wait_subscribers': sim['wait_subscribers'] + live,
                    'wait_applied_subscribers': sim['wait_applied_subscribers'] + 1 + live,
                    'wait_output_subscribers': sim['wait_output_subscribers'] + live,
                    'wait_truth_subscribers': sim['wait_truth_subscribers'] + 1 + live,
                    'wait_disturbance_subscribers':
                        sim['wait_disturbance_subscribers'] + 1 + live}}


class TransitionFailed(RuntimeError):
    """A lifecycle transition or a parameter change was refused by a node."""


class EpisodeRunner:
    """The node processes of a run and the episodes on them (a context manager).

    ``with EpisodeRunner(args) as runner: summary = runner.episode(seed)``.
    """

    def __init__(self, args: argparse.Namespace, seeds: list[int]) -> None:
        from t2s_tools.stack.processes import REPO_ROOT

        self.args = args
        self.seeds = list(seeds)
        self.learns = _learns(args.method)
        self.names = ['controller', *(['learner'] if self.learns else []),
                      *(['estimator'] if args.estimator == 'ekf' else []), 'sim']
        stamp = time.strftime('%Y%m%d-%H%M%S')
        span = f'{seeds[0]}' if len(seeds) == 1 else f'{seeds[0]}-{seeds[-1]}'
        self.log_dir = Path(args.log_dir or REPO_ROOT / 'runs' / f'{stamp}-{args.method}-{span}')
        if args.no_record:
            self.record = None
        elif args.seeds is None:
            self.record = args.record or str(self.log_dir / 'run.mcap')
        else:
            self.record = args.record or str(self.log_dir / 'run-s{seed}.mcap')
        self.params = {seed: node_params(argparse.Namespace(**{**vars(args), 'seed': seed}))
                       for seed in seeds}
        self.index = 0
        self.stopped: dict[str, int] = {}   # exit status of the last recorder
        self.died: dict[str, dict] = {}   # helper -> {'exit', 'step'}: died, the episode went on
        self.resends: list[str] = []   # lifecycle requests sent a second time (since the last summary)
        sim = {**defaults(param_tables()['sim']), **self.params[seeds[0]]['sim']}
        self.rate_hz = float(sim['control_rate_hz'])
        self.n_steps = int(round(float(args.duration) * self.rate_hz))

    # ------------------------------------------------------------------------------ set-up
    def __enter__(self) -> 'EpisodeRunner':
        import rclpy
        from rclpy.experimental import EventsExecutor

        import t2s_tools.nodes.monitor as monitor_mod
        from t2s_tools.stack.processes import Stack, private_domain

        self._domain_cm = private_domain(self.args.domain_id)
        self.domain = self._domain_cm.__enter__()
        os.environ['ROS_DOMAIN_ID'] = str(self.domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        _host_only_transport()
        self.stack = Stack(self.domain, self.log_dir)
        rclpy.init()
        self.monitor = monitor_mod.EpisodeMonitor()   # looked up now: bench_stack.py extends it
        self.graph = rclpy.create_node('t2s_run_stack')
        self.executor = EventsExecutor()
        self.executor.add_node(self.monitor)
        self.executor.add_node(self.graph)
        self.viz_drawn: list[int] | None = None   # --viz: vehicle markers seen (raw, not decoded)
        if self.args.viz or self.args.live is not None:
            from geometry_msgs.msg import Vector3Stamped
            from visualization_msgs.msg import Marker, MarkerArray

            from t2s_common.core import topics
            from t2s_common.ros.qos import BUFFERED

            # One subscription on each of its outputs (it waits for one more subscriber on each).
            self.viz_drawn = [0]
            self.graph.create_subscription(
                MarkerArray, topics.VEHICLE_MARKERS,
                lambda _: self.viz_drawn.__setitem__(0, self.viz_drawn[0] + 1), BUFFERED, raw=True)
            self.graph.create_subscription(Marker, topics.WIND_MARKER, lambda _: None, BUFFERED,
                                           raw=True)
            self.graph.create_subscription(Vector3Stamped, topics.TRACKING_ERROR, lambda _: None,
                                           BUFFERED, raw=True)
        self.recorder = None
        try:
            self._start_nodes()
            self.clients = {name: LifecycleClient(self, NODE_NAMES[name]) for name in self.names}
            for client in self.clients.values():
                client.wait_ready(TRANSITION_TIMEOUT_S)
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    def _start_nodes(self) -> None:
        from t2s_tools.stack.processes import ros_args

        pfile = _param_files()
        off = {'autostart': False}
        args = self.args
        if args.live is not None:   # the viewer first: the nodes' handshakes count it
            self.stack.start('live', 'live.py', ['--port', str(args.live),
                                                 *[f'--max-rate={r}' for r in args.max_rate],
                                                 *(['--use-sim-time'] if args.mode == 'lockstep' else [])])
        if args.viz or args.live is not None:
            self.stack.start('viz', 'viz_node.py',
                             ros_args({'wait_output_subscribers': 1 + int(self.record is not None),
                                       'plant': args.plant}))
        if self.args.composed:
            import yaml

            run_file = self.log_dir / 'composed_params.yaml'
            self.log_dir.mkdir(parents=True, exist_ok=True)
            run_file.write_text(yaml.safe_dump(
                {NODE_NAMES[n]: {'ros__parameters': dict(off)} for n in self.names}))
            files = [a for n in self.names for a in ('--params-file', str(pfile[n]))]
            self.stack.start('composed', 'composed.py', ['--nodes', ','.join(self.names),
                                                         '--ros-args', *files,
                                                         '--params-file', str(run_file)])
        else:
            for name in self.names:
                self.stack.start(name, f'{name}_node.py', ros_args(off, pfile[name]))

    def __exit__(self, exc_type, exc, tb) -> None:
        import rclpy
        from rclpy.executors import ExternalShutdownException

        interrupted = exc_type is not None and issubclass(
            exc_type, (KeyboardInterrupt, ExternalShutdownException))
        try:
            self.exit_codes = {**self.stopped, **self.stack.stop()}   # the recorder last
        except KeyboardInterrupt:   # a second Ctrl-C: stop() stopped everything first
            self.exit_codes = {**self.stopped,
                               **{c.name: c.proc.returncode for c in self.stack.children}}
            interrupted = True
            raise
        finally:
            if interrupted:
                print(f'run_stack.py: interrupted; stopped every node (exit codes '
                      f'{self.exit_codes}); logs in {self.log_dir}', file=sys.stderr, flush=True)
            self.executor.shutdown()
            self.monitor.destroy_node()
            self.graph.destroy_node()
            rclpy.try_shutdown()
            self._domain_cm.__exit__(None, None, None)

    # ------------------------------------------------------------------------------ episodes
    def episode(self, seed: int) -> dict:
        """Run the episode of ``seed``; returns its summary (the keys of ``run_stack.py --json``)."""
        t_start = time.monotonic()
        plant = get_plant(self.args.plant)
        oracle_measured = _oracle_measured(self.args.method, plant, self.params[seed]['sim'])
        params = viewer_params(self.args, handshake_params(self.params[seed], self.learns,
                                                           int(self.record is not None),
                                                           oracle_measured))
        log = None if self.record is None else Path(self.record.format(seed=seed))
        self.monitor.reset()
        self.died = {}
        self.monitor.plant = get_plant(self.args.plant)
        self.monitor.task = self.args.task
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
            self.recorder = self.stack.start(
                'recorder', 'record.py',
                ['-o', str(log), *(['--use-sim-time'] if self.args.mode == 'lockstep' else [])],
                log_name='recorder' if self.args.seeds is None else f'recorder-s{seed}')
        for name in self.names:
            self.clients[name].set_parameters(params[name])
        configure = self.args.timeout
        self.clients['sim'].change('configure', configure)
        pending = [self.clients[n].change_async('configure') for n in self.names if n != 'sim']
        for client, future in pending:
            client.finish(future, 'configure', configure)
        for name in self.names:   # the simulator last: it starts the episode
            self.clients[name].change('activate', TRANSITION_TIMEOUT_S)
        end_signal = self._wait_for_done(deadline=t_start + self.args.timeout)
        summary = self.monitor.summary()
        wall = (self.monitor.done_wall - self.monitor.first_state_wall
                if self.monitor.done and self.monitor.first_state_wall else None)
        self._change_all('deactivate')   # each waits until the recorder has its messages
        self._wait_for_viewer(summary.get('steps', 0))
        self._stop_recorder()
        self._change_all('cleanup')
        if self.index + 1 < len(self.seeds):   # another episode follows on these processes
            self._wait_graph_clear()
        summary['monitor_steps'] = summary['steps']
        summary['monitor_mean_error'] = summary['mean_error']
        if log is not None and log.exists() and 'recorder' not in self.died:
            self._take_log(summary, log)
        elif log is not None:
            summary['steps_source'] = 'monitor'
            summary['log_error'] = ('the recorder died: the log was not finished '
                                    '(scripts/mcap_recover.py rebuilds it)')
        if not summary.get('reason') and end_signal != 'status':
            summary['reason'] = f'unknown: the final status was not received ({end_signal})'
        summary['end_signal'] = end_signal
        summary['episode_steps'] = self.n_steps
        summary['died'] = self.died
        summary['lifecycle_resends'], self.resends = self.resends, []
        args = self.args
        self.index += 1
        return {'plant': args.plant, 'method': args.method, 'task': args.task,
                'disturbance': args.disturbance, 'protocol': args.protocol, 'seed': seed,
                'mode': args.mode, **summary,
                'wall_s': wall, 'total_wall_s': time.monotonic() - t_start,
                'domain_id': self.domain, 'log': str(log) if log else None,
                'log_dir': str(self.log_dir),
                'exit_codes': {**self.stopped,
                               **{c.name: c.proc.returncode for c in self.stack.children}}}

    def _take_log(self, summary: dict, log: Path) -> None:
        """The recorded log is the authority (``analyze.py`` recomputes exactly these numbers):
        its steps and errors replace the monitor's, and a disagreement is said, never hidden.
        """
        from t2s_tools.bag.reader import episode_from_log

        logged = episode_from_log(log)
        summary['mean_error'] = logged.mean_error
        summary['mean_attitude_error_rad'] = logged.mean_attitude_error
        rate = logged.thrust_rate_rms
        summary['thrust_rate_rms'] = None if math.isnan(rate) else rate
        summary['steps'] = logged.n_steps
        summary['steps_source'] = 'log'
        if logged.n_steps != summary['monitor_steps']:
            note = (f"the monitor saw {summary['monitor_steps']} steps and the log holds "
                    f"{logged.n_steps}: the log's are counted")
            summary['steps_disagree'] = note
            print(f'run_stack.py: {note}', file=sys.stderr, flush=True)
        summary.update(_recorder_losses(self.args, summary, log, self.n_steps))

    def _wait_for_viewer(self, steps: int, stall_s: float = 10.0) -> None:
        """``--viz``: wait until the markers node, a plain low-priority node the lifecycle does
        not flush, has drawn every applied command, so the recorder gets them all. It runs at a
        high niceness and may trail a fast lockstep episode by many steps on a loaded machine, so
        the wait ends when it is done or has drawn nothing for ``stall_s`` (then it says so).
        """
        if self.viz_drawn is None:
            return
        last, last_change = self.viz_drawn[0], time.monotonic()
        while self.viz_drawn[0] < steps and time.monotonic() - last_change < stall_s:
            self.spin(0.01)
            if self.viz_drawn[0] != last:
                last, last_change = self.viz_drawn[0], time.monotonic()
        if self.viz_drawn[0] < steps:
            print(f'run_stack.py: the markers node drew {self.viz_drawn[0]} of {steps} steps '
                  f'(nothing more for {stall_s:g} s)', file=sys.stderr, flush=True)

    def _change_all(self, transition: str) -> None:
        """Request ``transition`` of every live node at once (the simulator first), wait for all."""
        pending = [self.clients[name].change_async(transition) for name in reversed(self.names)
                   if name not in self.died]
        for client, future in pending:
            client.finish(future, transition, TRANSITION_TIMEOUT_S)

    def spin(self, timeout_s: float = 0.05) -> None:
        """Spin the monitor and the clients once; raise :class:`NodeFailure` if a node died."""
        from t2s_tools.stack.processes import NodeFailure

        self.executor.spin_once(timeout_sec=timeout_s)
        dead = [c for c in self.stack.dead() if c.name not in self.died
                and (c is not self.recorder or c.proc.returncode)]
        fly_on = HELPERS + (VEHICLE_NODES if self.args.mode == 'realtime' else ())
        fatal = [c for c in dead if self.args.seeds is not None or c.name not in fly_on]
        for child in dead:
            if child not in fatal:
                self._helper_died(child)
        if fatal:
            names = ', '.join(f'{c.name} (exit {c.proc.returncode})' for c in fatal)
            raise NodeFailure(f'node(s) died: {names}\n' +
                              '\n'.join(c.tail() for c in fatal))

    def resent(self, node: str, what: str, sent: bool = True) -> None:
        """Report a lifecycle request that got no answer in time (``sent``: sent once more)."""
        self.resends.append(f'{node}: {what}')
        print(f"run_stack.py: {node}: no answer to {what} within {RESEND_S:g} s"
              f"{'; sent once more' if sent else ''}", file=sys.stderr, flush=True)

    def _helper_died(self, child) -> None:
        """A helper (learner, recorder) of a single episode died: say so, note the step, fly on."""
        stamps = self.monitor.states
        step = int(max(stamps) // int(round(1e9 / self.rate_hz))) if stamps else None
        self.died[child.name] = {'exit': child.proc.returncode, 'step': step}
        outcome = ('the vehicle flies on without it (the simulator\'s failsafe) until the '
                   'episode ends; the run fails' if child.name in VEHICLE_NODES else
                   f'the episode goes on without it (degraded, exit status {EXIT_DEGRADED})')
        print(f'run_stack.py: the {child.name} died (exit {child.proc.returncode}) at step {step}; '
              f'{outcome}', file=sys.stderr, flush=True)

    def _wait_for_done(self, deadline: float) -> str:
        """Spin until the episode has ended, then let trailing messages in; returns the signal
        that said so: ``status`` (the simulator's latched status says done), ``last_state`` (the
        state of the last step is in and nothing new came for :data:`QUIET_S`) or
        ``sim_<state>`` (the simulator left the active lifecycle state). At ``deadline`` it raises
        a TimeoutError that says which of them was missing.
        """
        final_ns = self.n_steps * int(round(1e9 / self.rate_hz))
        seen, last_new, sim_state = None, time.monotonic(), 'not asked'
        signal = 'status'
        while not self.monitor.done:
            self.spin()
            now = time.monotonic()
            progress = self.monitor.received
            if progress != seen:
                seen, last_new = progress, now
            elif now - last_new >= QUIET_S:
                if final_ns in self.monitor.states:
                    signal = 'last_state'
                    break
                try:
                    sim_state = self.clients['sim'].state(RESEND_S)
                except TimeoutError:
                    sim_state = 'no answer'
                if sim_state not in ('active', 'no answer'):
                    signal = f'sim_{sim_state}'
                    break
                last_new = time.monotonic()
            if now > deadline:
                raise TimeoutError(self._missing(sim_state, now - last_new))
        if signal != 'status':
            print(f'run_stack.py: the simulator\'s final status was not received; the episode '
                  f'ended by {signal}', file=sys.stderr, flush=True)
        # The last reference/diagnostics may trail the end-of-episode status a little.
        settle = time.monotonic() + 2.0
        while time.monotonic() < settle and len(self.monitor.refs) < self.n_steps:
            self.spin(0.02)
        for _ in range(20):
            self.spin(0.01)
        return signal

    def _missing(self, sim_state: str, quiet_s: float) -> str:
        """What the runner was missing when it gave up waiting for the end of the episode."""
        status = self.monitor.status
        stamps = self.monitor.states
        last = int(max(stamps) // int(round(1e9 / self.rate_hz))) if stamps else None
        return (f'episode did not finish within {self.args.timeout} s: the simulator\'s status '
                f'never said done (last status: step {status.get("step", "none")}, reason '
                f'{status.get("reason") or "none"}); states of {len(stamps)} steps received, the '
                f'last of step {last} (the episode has {self.n_steps}); nothing new for '
                f'{quiet_s:.0f} s; the simulator\'s lifecycle state: {sim_state}')

    def _stop_recorder(self) -> None:
        """SIGINT the episode's recorder and wait until it has finished its log."""
        from t2s_tools.stack.processes import NodeFailure

        rec, self.recorder = self.recorder, None
        if rec is None:
            return
        self.stopped['recorder'] = self.stack.stop_child(rec, RECORDER_STOP_S)
        if rec.proc.returncode != 0 and 'recorder' not in self.died:
            raise NodeFailure(f'the recorder exited with status {rec.proc.returncode}:\n'
                              f'{rec.tail()}')

    def _wait_graph_clear(self, timeout_s: float = 10.0) -> None:
        """Wait until no endpoint of the last episode is left in the graph (the next episode's
        start-up handshake counts matched subscribers).
        """
        from t2s_common.core import topics

        own: dict[str, int] = {}
        for sub in self.monitor.subscriptions:
            own[sub.topic_name] = own.get(sub.topic_name, 0) + 1
        names = [getattr(topics, t) for t in STACK_TOPICS]

        def left() -> dict[str, tuple[int, int]]:
            out = {}
            for t in names:
                pubs = self.graph.count_publishers(t)
                subs = 0 if t == topics.EPISODE else self.graph.count_subscribers(t) - own.get(t, 0)
                if pubs or subs:
                    out[t] = (pubs, subs)
            return out

        deadline = time.monotonic() + timeout_s
        while left():
            self.spin(0.01)
            if time.monotonic() > deadline:
                raise TimeoutError(f'the last episode\'s endpoints are still in the graph after '
                                   f'{timeout_s} s: {left()}')


class LifecycleClient:
    """The standard services of one managed node: parameters, ``change_state``, ``get_state``."""

    def __init__(self, runner: EpisodeRunner, node_name: str) -> None:
        from lifecycle_msgs.srv import ChangeState, GetState
        from rcl_interfaces.srv import SetParameters

        self.runner = runner
        self.name = node_name
        self._last_state = 'not asked'
        node = runner.graph
        self.change_client = node.create_client(ChangeState, f'/{node_name}/change_state')
        self.state_client = node.create_client(GetState, f'/{node_name}/get_state')
        self.params_client = node.create_client(SetParameters, f'/{node_name}/set_parameters')

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the node's services are there."""
        deadline = time.monotonic() + timeout_s
        clients = (self.change_client, self.state_client, self.params_client)
        while not all(c.service_is_ready() for c in clients):
            self.runner.spin()
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.name}: its lifecycle services did not appear within '
                                   f'{timeout_s} s')
        if self.state() != 'unconfigured':
            raise TransitionFailed(f'{self.name} is {self.state()}, not unconfigured (autostart?)')

    def _call(self, client, request, timeout_s: float, what: str):
        """An idempotent request; without an answer after :data:`RESEND_S` it is sent once more
        and the resend reported (rmw_fastrtps drops a response when the server has not matched
        the client's response reader within 100 ms: seen under load). Raises TimeoutError.
        """
        deadline = time.monotonic() + timeout_s
        futures = [client.call_async(request)]
        if not self._wait(futures, min(deadline, time.monotonic() + RESEND_S)):
            if time.monotonic() < deadline:
                self.runner.resent(self.name, what)
                futures.append(client.call_async(request))
            if not self._wait(futures, deadline):
                for future in futures:
                    client.remove_pending_request(future)
                raise TimeoutError(f'{self.name}: no answer to {what} within {timeout_s} s '
                                   f'({len(futures)} request(s) sent)')
        return next(f for f in futures if f.done()).result()

    def _wait(self, futures, until: float) -> bool:
        """Spin until one of ``futures`` (or the one future) is done; False at ``until``."""
        futures = futures if isinstance(futures, list) else [futures]
        while not any(f.done() for f in futures):
            self.runner.spin(0.02)
            if time.monotonic() > until:
                return False
        return True

    def set_parameters(self, values: dict) -> None:
        """Set parameters (the node must be unconfigured); raises :class:`TransitionFailed`."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                    for k, v in values.items()])
        response = self._call(self.params_client, request, TRANSITION_TIMEOUT_S, 'set_parameters')
        refused = [f'{k}: {r.reason}' for k, r in zip(values, response.results) if not r.successful]
        if refused:
            raise TransitionFailed(f'{self.name} refused parameters: {"; ".join(refused)}')

    def change_async(self, transition: str):
        """Request a transition by label (configure, activate, deactivate, cleanup)."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        tid = getattr(Transition, f'TRANSITION_{transition.upper()}')
        return self, self.change_client.call_async(
            ChangeState.Request(transition=Transition(id=tid)))

    def finish(self, future, transition: str, timeout_s: float) -> None:
        """Wait for a requested transition; raises :class:`TransitionFailed` if it failed.

        Without an answer for :data:`RESEND_S`, the node's state says whether the transition
        happened (its answer was lost), is still running, or must be requested again: that is
        done once, and reported.
        """
        deadline = time.monotonic() + timeout_s
        futures = [future]
        while not self._wait(futures, min(deadline, time.monotonic() + RESEND_S)):
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.name}: {transition} did not end within {timeout_s} s '
                                   f'({len(futures)} request(s) sent; state {self._last_state})')
            try:
                state = self.state(RESEND_S)
            except TimeoutError:   # busy in the transition (a long configure): wait on
                continue
            self._last_state = state
            if any(f.done() for f in futures):   # answered while the state was asked
                break
            if state == GOAL[transition]:
                self.runner.resent(self.name, f'{transition} (done, its answer lost)', sent=False)
                return
            if state == START[transition] and len(futures) == 1:   # the request was lost
                self.runner.resent(self.name, transition)
                futures.append(self.change_async(transition)[1])
        if not any(f.result().success for f in futures if f.done()):
            state = self.state()
            raise TransitionFailed(f'{self.name}: {transition} failed (now {state}); its log:\n'
                                   f'{self._log_tail()}')

    def change(self, transition: str, timeout_s: float) -> None:
        """Run a transition and wait for it."""
        _, future = self.change_async(transition)
        self.finish(future, transition, timeout_s)

    def state(self, timeout_s: float = TRANSITION_TIMEOUT_S) -> str:
        """The node's lifecycle state label (``unconfigured``, ``inactive``, ``active``...)."""
        from lifecycle_msgs.srv import GetState

        return self._call(self.state_client, GetState.Request(), timeout_s,
                          'get_state').current_state.label

    def _log_tail(self) -> str:
        child = 'composed' if self.runner.args.composed else self.name.removesuffix('_node')
        return self.runner.stack.tail(child, 20)


def _host_only_transport() -> None:
    """This process's and the nodes' UDP on the loopback interface only (docs/safety.md)."""
    from t2s_common.ros.qos import PROFILES_ENV, profile_path

    os.environ.setdefault(PROFILES_ENV, profile_path())


def _recorder_losses(args: argparse.Namespace, summary: dict, log: Path, n_steps: int) -> dict:
    """The recorder's losses in ``log`` (t2s_tools.bag.recording.loss_report): sequence gaps, and
    for an episode that ran its full duration, the /clock messages the simulator published (one per
    step and the final one) against those recorded (a lost tail).
    """
    from t2s_common.core import topics
    from t2s_tools.bag.recording import loss_report

    expected = ({topics.CLOCK: n_steps + 1}
                if summary.get('reason') == 'duration_reached' else {})
    report = loss_report(str(log), expected)
    if report['recorder_lost']:
        print(f"run_stack.py: the recorder lost {report['recorder_lost']} message(s): "
              f"{report['recorder_lost_topics'] or report.get('recorder_loss_error')}",
              file=sys.stderr, flush=True)
    return report


def _param_files() -> dict[str, Path]:
    from t2s_common.core.config import config_dir

    return {name: config_dir(pkg, __import__(pkg).__file__) / f'{name}_node.yaml'
            for name, pkg in (('sim', 't2s_sim'), ('controller', 't2s_controller'),
                              ('learner', 't2s_learner'), ('estimator', 't2s_controller'))}


def run(args: argparse.Namespace) -> dict:
    """Run the single episode of ``args.seed``; returns its summary (``exit_codes``: every
    process's exit status once stopped). Raises on a failure; KeyboardInterrupt on Ctrl-C.
    """
    from rclpy.executors import ExternalShutdownException

    runner = EpisodeRunner(args, [args.seed])
    try:
        with runner:
            summary = runner.episode(args.seed)
    except ExternalShutdownException:   # SIGTERM / SIGINT through rclpy's handler
        raise KeyboardInterrupt from None
    summary['exit_codes'] = runner.exit_codes
    return summary


def run_batch(args: argparse.Namespace, emit) -> int:
    """Run the episodes of ``args.seeds`` on one set of node processes.

    ``emit(summary)`` is called once per episode, in order, as soon as its log is analysed (plus
    ``episode_index``); after a failure, once per remaining episode with ``reason``
    ``batch_failed`` and the ``error``. Returns the exit status: 0 if every episode ran its full
    duration, else 1 (130: interrupted).
    """
    from rclpy.executors import ExternalShutdownException

    from t2s_tools.stack.processes import NodeFailure

    seeds = list(args.seeds)
    status = 0
    runner = EpisodeRunner(args, seeds)
    index = 0
    try:
        with runner:
            for index, seed in enumerate(seeds):
                summary = runner.episode(seed)
                summary['episode_index'] = index
                emit(summary)
                if not _complete(summary):
                    status = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        print(f'run_stack.py: interrupted; stopped every node; logs in {runner.log_dir}',
              file=sys.stderr, flush=True)
        return 130
    except (NodeFailure, TransitionFailed, RuntimeError, TimeoutError, OSError, ValueError) as exc:
        error = f'episode seed {seeds[index]} (index {index}) failed: {exc}'
        print(f'run_stack.py: {error}; stopped every node; episodes not completed: '
              f'seeds {seeds[index:]}', file=sys.stderr, flush=True)
        for i, seed in enumerate(seeds[index:], start=index):
            emit({'plant': args.plant, 'method': args.method, 'task': args.task,
                  'disturbance': args.disturbance,
                  'protocol': args.protocol, 'seed': seed, 'mode': args.mode,
                  'episode_index': i, 'steps': 0, 'mean_error': NAN, 'reason': 'batch_failed',
                  'error': error, 'domain_id': getattr(runner, 'domain', None),
                  'log_dir': str(runner.log_dir),
                  'exit_codes': getattr(runner, 'exit_codes', {})})
        return 1
    return status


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
    if not _complete(summary) or set(summary['died']) & set(VEHICLE_NODES):
        return 1
    return EXIT_DEGRADED if summary['died'] else 0


def _complete(summary: dict) -> bool:
    """Whether an episode ran its full duration with every step observed."""
    return summary['reason'] == 'duration_reached' and summary['steps'] == summary['episode_steps']
