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

A failed transition, a dead node or a timeout raises (:func:`run`) or fails the rest of the batch
(:func:`run_batch`, exit status 1). Ctrl-C or SIGTERM stops every node, the recorder last.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import rclpy
import yaml
from geometry_msgs.msg import Vector3Stamped
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from visualization_msgs.msg import Marker, MarkerArray

import t2s_tools.nodes.monitor as monitor_mod
from t2s_common.core import topics
from t2s_common.plants import get_plant
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, PROFILES_ENV, profile_path
from t2s_tools.bag.reader import episode_from_log
from t2s_tools.bag.recording import loss_report
from t2s_tools.stack.episode_params import (
    NAN,
    NODE_NAMES,
    handshake_params,
    method_learns,
    method_oracle_measured,
    node_params,
    param_files,
    param_tables,
    viewer_params,
)
from t2s_tools.stack.lifecycle_client import RESEND_S, TRANSITION_TIMEOUT_S, LifecycleClient, TransitionFailed
from t2s_tools.stack.processes import REPO_ROOT, NodeFailure, Stack, private_domain, ros_args

#: The stack's topics: between two episodes none may have a publisher (or a subscriber other than
#: the runner's monitor) left.
STACK_TOPICS = ('CLOCK', 'STATE', 'GROUND_TRUTH', 'CMD', 'APPLIED_CMD', 'DISTURBANCE',
                'DISTURBANCE_WRENCH', 'DISTURBANCE_ESTIMATE', 'SIM_STATUS', 'REFERENCE',
                'MPC_CONFIG', 'MPC_DIAGNOSTICS', 'WEIGHTS_FAST', 'WEIGHTS_SLOW',
                'LEARNER_DIAGNOSTICS', 'EPISODE')
#: Exit status of a single episode that ran to its end while a helper node had died (degraded).
EXIT_DEGRADED = 3
#: Nodes a single episode flies on without (their death reported); in a batch it fails the episode.
HELPERS = ('learner', 'recorder')
#: Nodes on the vehicle's side whose death a single realtime episode flies on through: the
#: simulated world does not stop, so the vehicle holds its last command, then the failsafe, until
#: the episode's end or a crash; the run then fails (exit status 1) with the crash reason.
VEHICLE_NODES = ('controller', 'estimator')
#: Wall time without a new state or status after which the runner looks at its other signals of
#: the end (s).
QUIET_S = 5.0
#: Wall time the recorder may take to finish its file after SIGINT (s).
RECORDER_STOP_S = 60.0


class EpisodeRunner:
    """The node processes of a run and the episodes on them (a context manager).

    ``with EpisodeRunner(args) as runner: summary = runner.episode(seed)``.
    """

    def __init__(self, args: argparse.Namespace, seeds: list[int]) -> None:
        self.args = args
        self.seeds = list(seeds)
        self.learns = method_learns(args.method)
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
        self.probes: list[str] = []   # unanswered readiness probes (since the last summary)
        sim = {**defaults(param_tables()['sim']), **self.params[seeds[0]]['sim']}
        self.rate_hz = float(sim['control_rate_hz'])
        self.n_steps = int(round(float(args.duration) * self.rate_hz))

    # ------------------------------------------------------------------------------ set-up
    def __enter__(self) -> 'EpisodeRunner':
        self._domain_cm = private_domain(self.args.domain_id)
        self.domain = self._domain_cm.__enter__()
        os.environ['ROS_DOMAIN_ID'] = str(self.domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        # this process's and the nodes' UDP on the loopback interface only (docs/safety.md)
        os.environ.setdefault(PROFILES_ENV, profile_path())
        self.stack = Stack(self.domain, self.log_dir)
        rclpy.init()
        self.monitor = monitor_mod.EpisodeMonitor()   # looked up now: bench_stack.py extends it
        self.graph = rclpy.create_node('t2s_run_stack')
        self.executor = EventsExecutor()
        self.executor.add_node(self.monitor)
        self.executor.add_node(self.graph)
        self.viz_drawn: list[int] | None = None   # --viz: vehicle markers seen (raw, not decoded)
        if self.args.viz or self.args.live is not None:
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
            self.clients = {name: LifecycleClient(self.graph, NODE_NAMES[name], self)
                            for name in self.names}
            for client in self.clients.values():
                client.wait_ready(TRANSITION_TIMEOUT_S)
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self

    def _start_nodes(self) -> None:
        pfile = param_files()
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
        oracle_measured = method_oracle_measured(self.args.method, plant, self.params[seed]['sim'])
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
        summary['readiness_probes'], self.probes = self.probes, []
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
        # sequence gaps, and for a full episode the /clock messages published (one per step and
        # the final one) against those recorded (a lost tail)
        expected = ({topics.CLOCK: self.n_steps + 1}
                    if summary.get('reason') == 'duration_reached' else {})
        summary.update(loss_report(str(log), expected))
        if summary['recorder_lost']:
            print(f"run_stack.py: the recorder lost {summary['recorder_lost']} message(s): "
                  f"{summary['recorder_lost_topics'] or summary.get('recorder_loss_error')}",
                  file=sys.stderr, flush=True)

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

    def probed(self, node: str, what: str, unanswered: int) -> None:
        """Report readiness probes that went unanswered before one was answered."""
        self.probes.append(f'{node}: {what} ({unanswered} unanswered)')
        print(f'run_stack.py: {node}: {unanswered} readiness probe(s) of {what} unanswered '
              f'before one was answered', file=sys.stderr, flush=True)

    def log_tail(self, node_name: str) -> str:
        """The last 20 lines of the log of the process that runs ``node_name``."""
        child = 'composed' if self.args.composed else node_name.removesuffix('_node')
        return self.stack.tail(child, 20)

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
        settle = time.monotonic() + 2.0   # the last references and true states may trail it
        while time.monotonic() < settle and self._trailing():
            self.spin(0.02)
        for _ in range(20):
            self.spin(0.01)
        return signal

    def _trailing(self) -> bool:
        """Whether a true state of a state received, or a step's reference, is still to come."""
        states = self.monitor.states
        return (not set(states) <= set(self.monitor.true_states)
                or len(self.monitor.refs) < min(self.n_steps, len(states) - 1))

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


def run(args: argparse.Namespace) -> dict:
    """Run the single episode of ``args.seed``; returns its summary (``exit_codes``: every
    process's exit status once stopped). Raises on a failure; KeyboardInterrupt on Ctrl-C.
    """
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
                if not episode_complete(summary):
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


def episode_complete(summary: dict) -> bool:
    """Whether an episode ran its full duration with every step observed."""
    return summary['reason'] == 'duration_reached' and summary['steps'] == summary['episode_steps']
