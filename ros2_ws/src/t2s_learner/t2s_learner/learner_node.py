"""Learner node: turns (state k, command k - d, state k+1) into samples and publishes weight updates.

* Pairs the states the controller receives (``/t2s/state``: delayed by d =
  ``measurement_delay_steps`` control steps, noisy on the 3D plant) with the commands the simulator
  applied (``/t2s/sim/applied_cmd``), by stamp and aligned for the delay
  (:class:`t2s_learner.pairing.TransitionPairer`: the states of steps k and k+1 with the command of
  step k - d, at time t_{k-d}). With ``state_source:=estimate`` the states are the estimator
  node's (``/t2s/estimate``, each of its own step): the estimates of steps k and k+1 with the
  command of step k, at time t_k. Never the simulator's ground truth. Once state k+1 has arrived,
  sample k goes into the buffer (:meth:`Learner.add_transition`) and the updates due after it
  (:meth:`Learner.update`, the method's schedule) run immediately; each touched set is published on
  its own transient-local topic (version, step trained through, tensor layout: docs/interfaces.md).
* The vehicle (``plant``) and the delay follow the episode announcement unless set; the network,
  the targets and the message conversions are the plant's.
* The initial network (version 0 of both sets) is published at start-up, so a controller that
  (re)starts gets the current weights; with a delay it stands for samples 0..d-1, which cannot
  exist (no command before step 0). Versions only grow: a restarted learner is given a
  ``version_offset`` above the versions already in use, else the controller rejects its updates as
  stale.
* Invalid states or commands (NaN/Inf, wrong size, off the control grid, older than the next
  sample) and samples the core refuses (non-finite target) are logged, counted (``rejected``) and
  skipped; a sample whose state or command has not arrived after ``gap_timeout_s`` while a later
  one is complete is skipped (a lost message; the next complete sample is used). Waiting first
  keeps a stray message stamped ahead from making the learner skip the samples still coming.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from t2s_common.core import topics
from t2s_common.core.methods import load_method
from t2s_common.core.weights import WeightSet
from t2s_common.plants import PLANTS, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.managed import ManagedNode, follows, msg_to_episode
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import ParameterError, positive
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_learner.factory import make_learner
from t2s_learner.learner import LearnerConfig
from t2s_learner.learner_node_params import PARAMS
from t2s_learner.pairing import Gap, TransitionPairer, pairing_delay


def _or_none(value: float) -> float | None:
    """A parameter that follows the method (NaN) as None, else the number."""
    return None if follows(value) else float(value)

class LearnerNode(ManagedNode):
    """Thin adapter around :class:`t2s_learner.learner.Learner`; one episode per lifecycle cycle.

    configure: the parameters and the publishers; the network is built (and version 0 published)
    as soon as the episode is known too (its seed and rate, unless set). activate: take states
    and commands once the outputs are matched; deactivate: stop; cleanup: free the network.
    """

    episode_state = ('core', 'episode', 'pairer')

    def __init__(self) -> None:
        super().__init__('learner_node', PARAMS)
        self.core = None
        self.episode: dict | None = None
        self.create_subscription(String, topics.EPISODE, self._on_episode, LATCHED)

    def configure(self, p: dict) -> None:
        self.method = load_method(p['method'])
        if self.method.network is None:
            raise ParameterError(f'parameter \'method\' = {p["method"]!r} has nothing to learn')
        self.version_offset = int(p['version_offset'])
        self.pairer: TransitionPairer | None = None
        self.counts = {'samples': 0, 'rejected': 0, 'updates': 0}
        self.faults = FaultLog(self.get_logger())
        self.gap_timeout_s = float(p['gap_timeout_s'])
        self.pub = {'fast': self.create_publisher(Float32MultiArray, topics.WEIGHTS_FAST, LATCHED),
                    'slow': self.create_publisher(Float32MultiArray, topics.WEIGHTS_SLOW, LATCHED)}
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.LEARNER_DIAGNOSTICS, STREAM)
        self.need_subscribers = int(p['wait_output_subscribers'])
        if self.episode is not None or not any(
                follows(p[k]) for k in ('seed', 'control_rate_hz', 'plant', 'measurement_delay_steps')):
            self._build()
        else:
            self.get_logger().info(f'waiting for the episode on {topics.EPISODE}')

    def _on_episode(self, msg: String) -> None:
        try:
            episode = msg_to_episode(msg)
            plant = episode.get('plant', 'planar')
            delay = episode.get('measurement_delay_steps', 0)
            if not (isinstance(episode['seed'], int) and episode['seed'] >= 0
                    and positive(episode['control_rate_hz']) is None and plant in PLANTS
                    and isinstance(delay, int) and not isinstance(delay, bool) and delay >= 0):
                raise ValueError(f'seed {episode["seed"]!r}, rate {episode["control_rate_hz"]!r}, '
                                 f'plant {plant!r}, measurement delay {delay!r}')
            self.episode = {**episode, 'plant': plant, 'measurement_delay_steps': delay}
        except (ValueError, TypeError) as exc:
            self.get_logger().error(f'ignoring the episode announcement: {exc}')
            return
        if self.configured and self.core is None:
            self._build()

    def _build(self) -> None:
        """The network of this episode (its plant and seed), version 0 of both sets published."""
        p, ep = self.p, self.episode or {}

        def value(key: str, default=None):
            return ep.get(key, default) if follows(p[key]) else p[key]

        seed, rate = value('seed'), value('control_rate_hz')
        measured_delay = int(value('measurement_delay_steps', 0))
        delay = pairing_delay(p['state_source'], measured_delay)
        self.plant = get_plant(value('plant', 'planar'))
        self.method = load_method(p['method'], plant=self.plant)
        self.dt_s = 1.0 / rate
        self.period_ns = int(round(1e9 / rate))
        self.pairer = TransitionPairer(delay, self.dt_s, self.gap_timeout_s)
        self.core = make_learner(LearnerConfig(method=self.method, dt_s=self.dt_s,
                                               buffer_capacity=int(p['buffer_capacity']),
                                               seed=int(seed), torch_threads=int(p['torch_threads']),
                                               jacobian_penalty=_or_none(p['jacobian_penalty']),
                                               input_jacobian_penalty=_or_none(
                                                   p['input_jacobian_penalty'])),
                                 self.plant)
        for ws in self.core.initial_weight_sets(step=self.pairer.first_sample - 1):
            self._publish_weights(ws)
        method = self.method
        samples = 'the sensor\'s states' if p['state_source'] == 'sensor' else 'the estimates'
        self.get_logger().info(f'{method.name}: plant {self.plant.name}, measurement delay '
                               f'{measured_delay} steps, samples of {samples} paired {delay} steps '
                               f'apart from the commands, seed {seed}, {method.network.n_params} weights, '
                               f'schedules {[(s.sets, s.every_steps) for s in method.schedules]}; '
                               'initial weights published')

    def activate(self) -> None:
        self.subscribed = False
        self.startup_timer = self.create_timer(
            0.01, self._subscribe_inputs, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.inputs.append(self.startup_timer)

    def _subscribe_inputs(self) -> None:
        """Take states and commands once the network is built and every output topic has its
        subscribers.
        """
        if self.subscribed or self.core is None or any(
                pub.get_subscription_count() < self.need_subscribers
                for pub in (*self.pub.values(), self.pub_diag)):
            return
        self.startup_timer.cancel()
        self.subscribed = True
        self.inputs += [
            self.create_subscription(JointState, topics.APPLIED_CMD, self._on_command, BUFFERED),
            self.create_subscription(Odometry, topics.ESTIMATE if self.p['state_source'] == 'estimate'
                                     else topics.STATE, self._on_state, BUFFERED),
            self.create_timer(0.05, self._consume, clock=Clock(clock_type=ClockType.STEADY_TIME))]
        self.get_logger().info('ready: taking states and commands')

    def _on_state(self, msg: Odometry) -> None:
        self._take('state', conv.msg_to_state, msg, self.pairer.add_state)

    def _on_command(self, msg: JointState) -> None:
        self._take('command', conv.msg_to_command, msg, self.pairer.add_command)

    def _step_of(self, stamp_ns: int) -> int | None:
        step, rem = divmod(stamp_ns, self.period_ns)
        return int(step) if rem == 0 and step >= 0 else None

    def _take(self, kind: str, parse, msg, add: Callable[[int, np.ndarray], str | None]) -> None:
        """Parse a state or command with the plant, check its stamp, hand it to the pairer
        (which keeps the first one per step), consume.
        """
        try:
            value, stamp = parse(msg, self.plant)
        except ValueError as exc:
            self._reject(f'{kind}: {exc}')
            return
        step = self._step_of(stamp)
        if step is None:
            self._reject(f'{kind} stamp {stamp} ns off the control grid')
            return
        refused = add(step, value)
        if refused:
            self._reject(refused)
            return
        self._consume()

    def _reject(self, reason: str) -> None:
        self.counts['rejected'] += 1
        self.faults.report(f'ignoring {reason}')

    def _consume(self) -> None:
        """Insert every complete sample in order and run the updates due after each."""
        if self.pairer is None:
            return
        while True:
            # A gap (a lost message): the pairer skips ahead once a later sample is complete and
            # this one has stayed incomplete for gap_timeout_s.
            item = self.pairer.pop(time.monotonic())
            if item is None:
                return
            if isinstance(item, Gap):
                self.faults.report(f'sample {item.missing} incomplete for {self.gap_timeout_s} s; '
                                   f'resuming at {item.resume}')
                continue
            k = item.step
            try:
                i = self.core.add_transition(item.x, item.u, item.x_next, item.t_s)
            except ValueError as exc:  # e.g. a finite but absurd state: the target overflows
                self._reject(f'sample {k}: {exc}')
                continue
            self.counts['samples'] += 1
            for upd in self.core.update(i, step=k):
                self.counts['updates'] += 1
                for ws in upd.weight_sets:
                    publish_wall_ns = time.time_ns()  # bench_update.py: publish -> applied latency
                    self._publish_weights(ws)
                    values = {'set': ws.set_name, 'version': ws.version, 'step': ws.step,
                              'publish_wall_ns': publish_wall_ns,
                              'loss': upd.loss_after, 'loss_before': upd.loss_before,
                              'compute_ms': upd.compute_ms, 'batch': upd.batch_size,
                              'samples': len(self.core.buffer), **self.counts}
                    if upd.variance is not None:  # the GP's, at the newest sample, per output
                        values.update({f'variance_{j}': v for j, v in enumerate(upd.variance)})
                    self.pub_diag.publish(conv.diagnostics_to_msg(
                        't2s_learner', values, (k + 1) * self.period_ns))

    def _publish_weights(self, ws: WeightSet) -> None:
        if self.version_offset:
            ws = dataclasses.replace(ws, version=ws.version + self.version_offset)
        self.pub[ws.set_name].publish(conv.weights_to_msg(ws))


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_learner learner_node``."""
    return run_node(LearnerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
