"""Viewer markers node: draws the vehicle and the wind from the stack's own topics.

Subscribes to the true state (``/t2s/sim/ground_truth``: what the vehicle did, not what the
controller measured), the command as the simulator applied it (``/t2s/sim/applied_cmd``), the
disturbance on the plant's topic (planar ``/t2s/disturbance``, quad3d ``/t2s/disturbance_wrench``)
and the position reference (``/t2s/reference``);
the parameter ``plant`` says which vehicle it draws (its rotors, poses and wind from the plant
object). Publishes

* ``/t2s/viz/vehicle`` (``visualization_msgs/MarkerArray``) for every applied command: the body and
  rotors at the pose of the state that command answered, one thrust arrow per rotor scaled by the
  applied thrust (:func:`t2s_common.ros.viz.vehicle_markers`), stamped like the command;
* ``/t2s/viz/wind`` (``visualization_msgs/Marker``) for every disturbance sample: an arrow from the
  vehicle along the disturbance acceleration (planar a_w; quad3d the wind force over the mass,
  :func:`t2s_common.ros.viz.wind_marker`);
* ``/t2s/viz/tracking_error`` (``geometry_msgs/Vector3Stamped``) for every position reference
  (``/t2s/reference``): the position error ``p - p_ref`` of the state of the same stamp, world
  frame (its norm averaged over the episode is the mean error ē).

It only listens to the loop (it never publishes on a topic the stack reads), so it cannot slow a
lockstep episode down other than by the CPU it uses. Each input is drawn at the true state of its
stamp; one that arrives before that state (they come from different publishers) waits for it, and
one whose state never comes is drawn at the newest state before its stamp once a later state is
there. Malformed inputs are logged and skipped.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
from geometry_msgs.msg import PointStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from t2s_common.core import topics
from t2s_common.plants import PLANTS, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros import viz
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import ParamSpec, declare, non_negative, one_of, positive, read
from t2s_common.ros.qos import BUFFERED, STREAM

PARAMS = (
    ParamSpec('plant', 'planar', 'plant whose vehicle is drawn: ' + ', '.join(PLANTS),
              one_of(*PLANTS)),
    ParamSpec('vehicle_scale', 3.0, 'drawing scale of the body and rotors (1 = true size)',
              positive),
    ParamSpec('arrow_m_per_n', 0.5, 'length of a thrust arrow per newton of thrust (m/N)',
              positive),
    ParamSpec('wind_m_per_mps2', 0.3, 'length of the wind arrow per m/s^2 of disturbance '
              'acceleration (m)', positive),
    ParamSpec('nice', 10, 'niceness the process runs at (0..19, raised to it at start; the stack\'s '
              'nodes get the CPU first where they compete for a core)',
              lambda v: None if isinstance(v, int) and 0 <= v <= 19 else 'must be 0..19'),
    ParamSpec('wait_output_subscribers', 0, 'take inputs only once each marker topic has this many '
              'subscribers (the recorder: start-up handshake)', non_negative),
)

#: True states kept to find the one an input is stamped with (lockstep delivers them in bursts).
STATES_KEPT = 64
#: Inputs kept waiting for the true state of their stamp (older ones are dropped, logged).
PENDING_KEPT = 256


class VizNode(Node):
    """State + applied command + disturbance -> vehicle and wind markers."""

    def __init__(self, parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__('viz_node', parameter_overrides=parameter_overrides)
        declare(self, PARAMS)
        p = read(self, PARAMS)
        if os.nice(0) < p['nice']:
            os.nice(p['nice'] - os.nice(0))
        self.plant = get_plant(p['plant'])
        self.shape = self.plant.vehicle_shape(p['vehicle_scale'], p['arrow_m_per_n'])
        self.wind_scale = p['wind_m_per_mps2']
        self.vehicle_msg: MarkerArray | None = None   # reused (viz.vehicle_markers fills it)
        self.truth: OrderedDict[int, np.ndarray] = OrderedDict()   # stamp_ns -> true state (nx,)
        # inputs waiting for the true state of their stamp: (stamp_ns, draw(state)), in arrival order
        self.pending: list[tuple[int, Callable[[np.ndarray], None]]] = []
        self.faults = FaultLog(self.get_logger())
        self.counts = {'vehicle': 0, 'wind': 0, 'error': 0, 'rejected': 0, 'dropped': 0}
        self.pub_vehicle = self.create_publisher(MarkerArray, topics.VEHICLE_MARKERS, STREAM)
        self.pub_wind = self.create_publisher(Marker, topics.WIND_MARKER, STREAM)
        self.pub_error = self.create_publisher(Vector3Stamped, topics.TRACKING_ERROR, STREAM)
        # Subscribe to the inputs only once the outputs are matched: a simulator that waits for
        # this node's ground-truth subscription then starts an episode the recorder sees drawn
        # from step 0.
        self.need = p['wait_output_subscribers']
        self.startup_timer = self.create_timer(
            0.01, self._subscribe_inputs, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._subscribe_inputs()

    def _subscribe_inputs(self) -> None:
        outputs = (self.pub_vehicle, self.pub_wind, self.pub_error)
        if self.startup_timer.is_canceled() or any(
                pub.get_subscription_count() < self.need for pub in outputs):
            return
        self.startup_timer.cancel()
        self.create_subscription(Odometry, topics.GROUND_TRUTH, self._on_truth, BUFFERED)
        self.create_subscription(JointState, topics.APPLIED_CMD, self._on_applied, BUFFERED)
        dist = self.plant.disturbance_topic
        self.create_subscription(conv.DISTURBANCE_TYPES[dist], dist, self._on_disturbance,
                                 BUFFERED)
        self.create_subscription(PointStamped, topics.REFERENCE, self._on_reference, BUFFERED)
        self.get_logger().info('ready: taking true states, applied commands, disturbances, '
                               'references')

    def _on_truth(self, msg: Odometry) -> None:
        try:
            x, stamp_ns = conv.msg_to_state(msg, self.plant)
        except ValueError as exc:
            self._reject(f'true state: {exc}')
            return
        self.truth[stamp_ns] = x
        while len(self.truth) > STATES_KEPT:
            self.truth.popitem(last=False)
        if self.pending:
            due = [(s, d) for s, d in self.pending if s <= stamp_ns]
            self.pending = [(s, d) for s, d in self.pending if s > stamp_ns]
            for s, draw in due:
                draw(self._state_at(s))

    def _state_at(self, stamp_ns: int) -> np.ndarray:
        """The true state stamped ``stamp_ns``, else the newest one before it (one exists)."""
        x = self.truth.get(stamp_ns)
        if x is None:
            older = [s for s in self.truth if s <= stamp_ns]
            x = self.truth[max(older)] if older else next(iter(self.truth.values()))
        return x

    def _when_drawn(self, stamp_ns: int, draw: Callable[[np.ndarray], None]) -> None:
        """Draw now if the true state of ``stamp_ns`` (or a later one) is here, else later."""
        if self.truth and (stamp_ns in self.truth or next(reversed(self.truth)) > stamp_ns):
            draw(self._state_at(stamp_ns))
            return
        self.pending.append((stamp_ns, draw))
        if len(self.pending) > PENDING_KEPT:
            del self.pending[0]
            self.counts['dropped'] += 1
            self.faults.report(f'more than {PENDING_KEPT} inputs wait for their true state; '
                               'dropping the oldest (is the simulator publishing ground truth?)')

    def _pose(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, quat, _, _ = self.plant.to_odometry(x)
        return np.asarray(pos, dtype=float), np.asarray(quat, dtype=float)

    def _on_applied(self, msg: JointState) -> None:
        try:
            u, stamp_ns = conv.msg_to_command(msg, self.plant)
        except ValueError as exc:
            self._reject(f'applied command: {exc}')
            return
        self._when_drawn(stamp_ns, lambda x: self._draw_vehicle(x, u, stamp_ns))

    def _draw_vehicle(self, x: np.ndarray, u: np.ndarray, stamp_ns: int) -> None:
        pos, quat = self._pose(x)
        self.vehicle_msg = viz.vehicle_markers(pos, quat, self.shape, u, stamp_ns, self.vehicle_msg)
        self.pub_vehicle.publish(self.vehicle_msg)
        self.counts['vehicle'] += 1

    def _on_disturbance(self, msg) -> None:
        try:
            values, stamp_ns = conv.msg_to_disturbance_vector(self.plant.disturbance_topic, msg)
        except ValueError as exc:
            self._reject(f'disturbance: {exc}')
            return
        self._when_drawn(stamp_ns, lambda x: self._draw_wind(x, values, stamp_ns))

    def _draw_wind(self, x: np.ndarray, values: np.ndarray, stamp_ns: int) -> None:
        pos, _ = self._pose(x)
        accel = self.plant.disturbance_acceleration(values)
        self.pub_wind.publish(viz.wind_marker(pos, accel, stamp_ns, self.wind_scale))
        self.counts['wind'] += 1

    def _on_reference(self, msg: PointStamped) -> None:
        stamp_ns = conv.time_to_ns(msg.header.stamp)
        ref = np.array([msg.point.x, msg.point.y, msg.point.z])
        self._when_drawn(stamp_ns, lambda x: self._draw_error(x, ref, stamp_ns))

    def _draw_error(self, x: np.ndarray, ref: np.ndarray, stamp_ns: int) -> None:
        pos, _ = self._pose(x)
        err = pos - ref
        self.pub_error.publish(viz.error_msg(err, stamp_ns))
        self.counts['error'] += 1

    def _reject(self, reason: str) -> None:
        self.counts['rejected'] += 1
        self.faults.report(f'ignoring {reason}')

    def close(self) -> None:
        """End of the run: say what was drawn."""
        self.get_logger().info(f'markers published: {self.counts}')


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_tools viz_node``."""
    return run_node(VizNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
