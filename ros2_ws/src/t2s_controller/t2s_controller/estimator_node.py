"""Estimator node: the state the controller flies on, from the sensor and the applied commands.

Subscribes to the sensor (``/t2s/state``, nav_msgs/Odometry) and to the commands the simulator
applied (``/t2s/sim/applied_cmd``); publishes the estimate of the current state on
``/t2s/estimate`` (nav_msgs/Odometry with its pose and twist covariance), stamped with the control
step of the measurement it was made from. With ``publish_disturbance`` it also publishes the
filter's acceleration disturbances as the wrench that causes them
(:meth:`~t2s_common.plants.Plant.estimated_disturbance`: geometry_msgs/WrenchStamped, force N in
the world frame, torque N m about the body axes, as the simulator's wind wrench) on
``/t2s/estimate/disturbance_wrench``, stamped as the estimate: the input of the ``dob``
controller. The filter is :class:`t2s_controller.estimator.Estimator`
(an error-state EKF with the sensor's delay and correlated noise, docs/quad3d.md); the sensor
model is this node's configuration (parameters below, '' / -1 / NaN: the plant's defaults), never
read from the simulator.

A measurement of step k needs the commands applied over the steps before it; the simulator
publishes the applied command of step k - 1 just before state k, so a state that arrives first
waits for it (``waits``). A state of the step already estimated (the lockstep simulator re-sends
it while it waits for a command) re-publishes that estimate; an older or off-grid stamp is
rejected with a log line (``rejected``); a stamp that goes back to an earlier step than the last
(a restarted episode) restarts the filter from it (``restarts``). The wrench of a step goes out
just before its estimate, and with it again when the estimate is re-published.

Lifecycle as the other nodes: configure (parameters; the filter once the episode is announced),
activate (take inputs), deactivate, cleanup.
"""
from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from t2s_common.core import topics
from t2s_common.plants import PLANTS, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.managed import AUTOSTART, ManagedNode, follows, msg_to_episode
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import ParamSpec, non_negative, number_list, one_of
from t2s_common.ros.qos import LATCHED, STREAM
from t2s_common.ros.scheduling import SCHEDULING_PARAMS
from t2s_controller.estimator import Estimator, config_from_params

NAN = float('nan')


PARAMS = (
    ParamSpec('plant', '', 'vehicle: ' + ', '.join(PLANTS) + '; empty = the episode\'s',
              lambda v: None if follows(v) else one_of(*PLANTS)(v)),
    ParamSpec('control_rate_hz', NAN, 'rate of the measurements; NaN = the episode\'s',
              lambda v: None if follows(v) or v > 0 else 'must be > 0'),
    ParamSpec('delay_steps', -1, 'control steps by which the sensor lags the truth; -1 = the '
              'plant\'s sensor model', lambda v: None if isinstance(v, int) and v >= -1
              else 'must be an integer >= -1'),
    ParamSpec('measurement_std', '', 'sensor noise per error component, comma-separated; empty = '
              'the plant\'s', number_list),
    ParamSpec('measurement_time_constant_s', NAN, 'correlation time of the sensor noise (s); NaN '
              '= the plant\'s', lambda v: None if follows(v) or v >= 0 else 'must be >= 0'),
    ParamSpec('process_std', '', 'process noise density per error component (per sqrt(s)); empty '
              '= the plant\'s', number_list),
    ParamSpec('disturbance_std', '', 'random-walk density of the acceleration disturbances; empty '
              '= the plant\'s', number_list),
    ParamSpec('initial_std', '', 'initial uncertainty per error component; empty = the plant\'s',
              number_list),
    ParamSpec('initial_disturbance_std', '', 'initial uncertainty of the disturbances; empty = the '
              'plant\'s', number_list),
    ParamSpec('wait_output_subscribers', 0, 'take measurements only once the estimate topic has '
              'this many subscribers (lockstep start-up handshake)', non_negative),
    ParamSpec('publish_disturbance', False, 'also publish the disturbance estimate as a wrench '
              '(force N world frame, torque N m body frame) on ' + topics.DISTURBANCE_ESTIMATE
              + ', stamped as the estimate (the dob controller\'s input)', None),
    ParamSpec('wait_disturbance_subscribers', 0, 'with publish_disturbance: take measurements '
              'only once the wrench topic has this many subscribers too (lockstep start-up '
              'handshake)', non_negative),
    *SCHEDULING_PARAMS,
    AUTOSTART,
)


class EstimatorNode(ManagedNode):
    """Thin adapter around :class:`t2s_controller.estimator.Estimator`."""

    def __init__(self) -> None:
        super().__init__('estimator_node', PARAMS)
        self.core: Estimator | None = None
        self.built_for: tuple[str, float] | None = None
        self.episode: dict | None = None
        self.create_subscription(String, topics.EPISODE, self._on_episode, LATCHED)

    def configure(self, p: dict) -> None:
        self.faults = FaultLog(self.get_logger())
        self.counts = {'estimates': 0, 'waits': 0, 'rejected': 0, 'restarts': 0, 'resent': 0}
        self.pub = self.create_publisher(Odometry, topics.ESTIMATE, STREAM)
        self.pub_wrench = (self.create_publisher(WrenchStamped, topics.DISTURBANCE_ESTIMATE, STREAM)
                           if p['publish_disturbance'] else None)
        self.msg = None
        self.msg_wrench: WrenchStamped | None = None
        self.pending: tuple[np.ndarray, int] | None = None
        self.last: tuple[int, Odometry] | None = None
        self.step_ms: list[float] = []
        if self.episode is not None or not (follows(p['plant']) or follows(p['control_rate_hz'])):
            self._build()
        else:
            self.get_logger().info(f'waiting for the episode on {topics.EPISODE}')

    def _on_episode(self, msg: String) -> None:
        try:
            self.episode = msg_to_episode(msg)
        except (ValueError, TypeError) as exc:
            self.get_logger().error(f'ignoring the episode announcement: {exc}')
            return
        if self.configured and (self.core is None or self._key() != self.built_for):
            self._build()

    def _key(self) -> tuple[str, float]:
        """(plant, control rate) of the parameters and the episode: what the filter is built for."""
        p, ep = self.p, self.episode or {}
        plant_name = ep.get('plant', 'planar') if follows(p['plant']) else p['plant']
        rate = ep.get('control_rate_hz', 50.0) if follows(p['control_rate_hz']) \
            else p['control_rate_hz']
        return plant_name, float(rate)

    def _build(self) -> None:
        """A new filter for the episode (a re-announcement of the same episode keeps it)."""
        plant_name, rate = self.built_for = self._key()
        p = self.p
        try:
            self.plant = get_plant(plant_name)
            self.period_ns = int(round(1e9 / rate))
            self.core = Estimator(self.plant, config_from_params(self.plant, 1.0 / rate, p))
            if self.pub_wrench is not None:   # ValueError for a plant without the wrench
                self.plant.estimated_disturbance(np.zeros(len(self.plant.residual_idx)))
        except ValueError as exc:
            self.core = None
            self.get_logger().error(f'cannot build the estimator for this episode: {exc}')
            return
        template = self.plant.reference(self.plant.tasks[0]).states(np.zeros(1))[0]
        self.msg = conv.state_to_msg(template, 0, plant=self.plant)
        self.pending, self.last, self.last_wrench = None, None, None
        c = self.core.config
        self.get_logger().info(f'estimator of the {plant_name} plant: delay {c.delay_steps} '
                               f'steps, noise correlation {c.measurement_time_constant_s} s, '
                               f'input lag {c.input_lag_s} s')

    def activate(self) -> None:
        self.inputs.append(self.create_subscription(JointState, topics.APPLIED_CMD,
                                                    self._on_applied, STREAM))
        self.startup_timer = self.create_timer(0.01, self._subscribe_states)
        self.inputs.append(self.startup_timer)

    def _subscribe_states(self) -> None:
        if self.core is None or any(s.topic_name == topics.STATE for s in self.subscriptions):
            return
        if self.pub.get_subscription_count() < self.p['wait_output_subscribers']:
            return
        if self.pub_wrench is not None and (self.pub_wrench.get_subscription_count()
                                            < self.p['wait_disturbance_subscribers']):
            return
        self.startup_timer.cancel()
        self.inputs.append(self.create_subscription(Odometry, topics.STATE, self._on_state,
                                                    STREAM))
        self.get_logger().info('ready: taking measurements')

    def deactivate(self) -> None:
        self.drop_inputs()
        if self.step_ms:
            ms = np.asarray(self.step_ms)
            self.get_logger().info(f'{self.counts}; step {np.median(ms):.3f} ms median, '
                                   f'{np.percentile(ms, 99):.3f} ms p99')

    def cleanup(self) -> None:
        if getattr(self, 'pub', None) is not None:
            self.destroy_publisher(self.pub)
            self.pub = None
        if getattr(self, 'pub_wrench', None) is not None:
            self.destroy_publisher(self.pub_wrench)
            self.pub_wrench = None
        self.core = self.built_for = None
        self.episode = None

    # ------------------------------------------------------------------------------ inputs
    def _on_applied(self, msg: JointState) -> None:
        if self.core is None:
            return
        u, step = self._parse(conv.msg_to_command, msg, 'an applied command')
        if step is not None:
            self.core.add_command(step, u)
            self._try_estimate()

    def _on_state(self, msg: Odometry) -> None:
        if self.core is None:
            return
        y, step = self._parse(conv.msg_to_state, msg, 'a measurement')
        if step is None:
            return
        if self.last is not None and step == self.last[0]:
            self.counts['resent'] += 1
            if self.last_wrench is not None:
                self.pub_wrench.publish(self.last_wrench)
            self.pub.publish(self.last[1])
            return
        if self.last is not None and step < self.last[0]:
            self.counts['restarts'] += 1
            self.get_logger().warning(f'measurement of step {step} after step {self.last[0]}: '
                                      f'restarting the filter')
            self.core.reset()
            self.last = self.last_wrench = None
        self.pending = (y, step)
        self._try_estimate()

    def _parse(self, convert, msg, what: str) -> tuple[np.ndarray | None, int | None]:
        """``(values, control step)`` of a message, or ``(None, None)`` for a malformed one or one
        stamped off the control grid (counted as rejected, logged).
        """
        try:
            values, stamp_ns = convert(msg, self.plant)
        except ValueError as exc:
            reason = str(exc)
        else:
            step, rem = divmod(stamp_ns, self.period_ns)
            if rem == 0 and step >= 0:
                return values, int(step)
            reason = f'stamped off the control grid ({stamp_ns} ns)'
        self.counts['rejected'] += 1
        self.faults.report(f'ignoring {what}: {reason}')
        return None, None

    def _try_estimate(self) -> None:
        if self.pending is None:
            return
        y, step = self.pending
        if not self.core.has_commands_before(step):
            self.counts['waits'] += 1
            return
        self.pending = None
        t0 = time.perf_counter()
        est = self.core.step(y, step)
        stamp_ns = step * self.period_ns
        if self.pub_wrench is not None:
            self.msg_wrench = self.last_wrench = conv.wrench_to_msg(
                self.plant.estimated_disturbance(est.disturbance), stamp_ns, self.msg_wrench)
            self.pub_wrench.publish(self.msg_wrench)
        msg = conv.state_to_msg(est.x, stamp_ns, self.msg, self.plant)
        conv.set_odometry_covariance(msg, est.covariance, self.plant)
        self.pub.publish(msg)
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        self.counts['estimates'] += 1
        self.last = (step, msg)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_controller estimator_node``."""
    return run_node(EstimatorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
