"""Learner node: turns (state k, command k, state k+1) into samples and publishes weight updates.

* Pairs the state and the applied command (``/t2s/sim/applied_cmd``) of every step by stamp; once
  state k+1 has arrived, sample k
  goes into the buffer (:meth:`Learner.add_transition`) and the updates due after it
  (:meth:`Learner.update`, the method's schedule) run immediately; each touched set is published on
  its own transient-local topic (version, step trained through, tensor layout: docs/interfaces.md).
* The initial network (version 0 of both sets) is published at start-up, so a controller that
  (re)starts gets the current weights. Versions only grow: a restarted learner is given a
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

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from t2s_common.core import topics
from t2s_common.core.methods import METHODS, load_method
from t2s_common.core.model import PlantParams
from t2s_common.core.residual import WeightSet
from t2s_common.ros import conversions as conv
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import ParameterError, ParamSpec, declare, non_negative, one_of, positive
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_common.ros.scheduling import SCHEDULING_PARAMS, apply_node_scheduling
from t2s_learner.learner import Learner, LearnerConfig

LEARNED = tuple(m for m in METHODS if m not in ('nominal', 'oracle'))

PARAMS = (
    ParamSpec('method', 't2s', 'learned method: ' + ', '.join(LEARNED), one_of(*LEARNED)),
    ParamSpec('seed', 42, 'episode seed: network initialisation and batch sampling', non_negative),
    ParamSpec('control_rate_hz', 50.0, 'rate of states and commands (finite-difference step)',
              positive),
    ParamSpec('buffer_capacity', 5000, 'samples kept (the latest)', positive),
    ParamSpec('torch_threads', 1, 'torch intra-op threads', positive),
    ParamSpec('wait_output_subscribers', 0, 'take states only once each output topic (weights, '
              'diagnostics) has this many subscribers (lockstep start-up handshake)', non_negative),
    ParamSpec('gap_timeout_s', 0.5, 'skip an incomplete sample after this long (wall s) once a '
              'later one is complete', positive),
    ParamSpec('version_offset', 0, 'added to every published version (a restarted learner starts '
              'above the versions already in use)', non_negative),
    *SCHEDULING_PARAMS,
)


class LearnerNode(Node):
    """Thin adapter around :class:`t2s_learner.learner.Learner`."""

    def __init__(self, parameter_overrides: list[Parameter] | None = None) -> None:
        """``parameter_overrides`` replace the command line's values (serve mode: one episode's)."""
        super().__init__('learner_node', parameter_overrides=parameter_overrides)
        p = declare(self, PARAMS)
        apply_node_scheduling(self, p)
        method = load_method(p['method'])
        if method.network is None:
            raise ParameterError(f'parameter \'method\' = {p["method"]!r} has nothing to learn')
        self.dt_s = 1.0 / p['control_rate_hz']
        self.period_ns = int(round(1e9 / p['control_rate_hz']))
        self.core = Learner(LearnerConfig(method=method, dt_s=self.dt_s,
                                          buffer_capacity=int(p['buffer_capacity']),
                                          seed=int(p['seed']),
                                          torch_threads=int(p['torch_threads'])), PlantParams())
        self.version_offset = int(p['version_offset'])
        self.states: dict[int, np.ndarray] = {}
        self.commands: dict[int, np.ndarray] = {}
        self.next_sample = 0
        self.counts = {'samples': 0, 'rejected': 0, 'updates': 0}
        self.faults = FaultLog(self.get_logger())
        self.gap_timeout_s = float(p['gap_timeout_s'])
        self.incomplete: tuple[int, float] | None = None  # (sample, since when, monotonic s)
        self.pub = {'fast': self.create_publisher(Float32MultiArray, topics.WEIGHTS_FAST, LATCHED),
                    'slow': self.create_publisher(Float32MultiArray, topics.WEIGHTS_SLOW, LATCHED)}
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.LEARNER_DIAGNOSTICS, STREAM)
        for ws in self.core.initial_weight_sets():
            self._publish_weights(ws)
        self.get_logger().info(f'{method.name}: {method.network.n_params} weights, schedules '
                               f'{[(s.sets, s.every_steps) for s in method.schedules]}; '
                               'initial weights published')
        self.need_subscribers = int(p['wait_output_subscribers'])
        self.subscribed = False
        self.startup_timer = self.create_timer(
            0.01, self._subscribe_inputs, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _subscribe_inputs(self) -> None:
        """Take states and commands once every output topic has its subscribers."""
        if self.subscribed or any(pub.get_subscription_count() < self.need_subscribers
                                  for pub in (*self.pub.values(), self.pub_diag)):
            return
        self.startup_timer.cancel()
        self.subscribed = True
        # raw: the serialized messages, decoded without rclpy's message objects (conversions)
        self.create_subscription(JointState, topics.APPLIED_CMD, self._on_command, BUFFERED,
                                 raw=True)
        self.create_subscription(Odometry, topics.STATE, self._on_state, BUFFERED, raw=True)
        self.create_timer(0.05, self._consume, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info('ready: taking states and commands')

    def _step_of(self, stamp_ns: int) -> int | None:
        step, rem = divmod(stamp_ns, self.period_ns)
        return int(step) if rem == 0 and step >= 0 else None

    def _on_state(self, data: bytes) -> None:
        self._take('state', conv.wire_to_state, data, self.states)

    def _on_command(self, data: bytes) -> None:
        self._take('command', conv.wire_to_command, data, self.commands)

    def _take(self, kind: str, parse, msg, store: dict[int, np.ndarray]) -> None:
        """Parse a state or command, check its stamp, keep the first one per step, consume."""
        try:
            value, stamp = parse(msg)
        except ValueError as exc:
            self._reject(f'{kind}: {exc}')
            return
        step = self._step_of(stamp)
        if step is None:
            self._reject(f'{kind} stamp {stamp} ns off the control grid')
            return
        if step < self.next_sample:
            self._reject(f'{kind} of step {step}: its sample is done (next is {self.next_sample})')
            return
        store.setdefault(step, value)
        self._consume()

    def _reject(self, reason: str) -> None:
        self.counts['rejected'] += 1
        self.faults.report(f'ignoring {reason}')

    def _consume(self) -> None:
        """Insert every complete sample in order and run the updates due after each."""
        while True:
            k = self.next_sample
            if k not in self.states or k not in self.commands or k + 1 not in self.states:
                # A gap (a lost message): skip ahead once a later sample is complete and this one
                # has stayed incomplete for gap_timeout_s.
                later = [s for s in self.states if s > k and s + 1 in self.states and s in self.commands]
                if not later:
                    return
                now = time.monotonic()
                if self.incomplete is None or self.incomplete[0] != k:
                    self.incomplete = (k, now)
                if now - self.incomplete[1] < self.gap_timeout_s:
                    return
                self.faults.report(f'sample {k} incomplete for {self.gap_timeout_s} s; resuming at '
                                   f'{min(later)}')
                self._skip_to(min(later))
                continue
            x, u, x_next = self.states.pop(k), self.commands.pop(k), self.states[k + 1]
            self.next_sample = k + 1
            try:
                i = self.core.add_transition(x, u, x_next, k * self.dt_s)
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
                    self.pub_diag.publish(conv.diagnostics_msg(
                        't2s_learner', values, (k + 1) * self.period_ns))

    def _skip_to(self, k: int) -> None:
        """Continue at sample ``k``; forget what is older."""
        self.next_sample = k
        for pending in (self.states, self.commands):
            for old in [s for s in pending if s < k]:
                del pending[old]

    def _publish_weights(self, ws: WeightSet) -> None:
        if self.version_offset:
            ws = dataclasses.replace(ws, version=ws.version + self.version_offset)
        self.pub[ws.set_name].publish(conv.weights_to_msg(ws))


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_learner learner_node``."""
    return run_node(LearnerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
