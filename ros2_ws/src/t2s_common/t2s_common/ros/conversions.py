"""Message <-> array conversions: one function per message type and direction (``*_to_msg``,
``msg_to_*``; layouts in docs/interfaces.md). ``msg_to_*`` raise ValueError on a malformed message.

The per-step ``*_to_msg`` take an optional ``msg`` to fill instead of building a new message: rclpy
serializes a message when it is published, so a node keeps one per publisher and refills it
(building a fresh Odometry costs several times filling one).
"""
from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from t2s_common.core import topics
from t2s_common.core.weights import WeightSet
from t2s_common.plants import as_plant


def split_ns(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec) as a builtin_interfaces/Time holds them."""
    return int(stamp_ns // 1_000_000_000), int(stamp_ns % 1_000_000_000)


def join_ns(sec: int, nanosec: int) -> int:
    """(sec, nanosec) -> integer nanoseconds."""
    return int(sec) * 1_000_000_000 + int(nanosec)


def ns_to_time(stamp_ns: int) -> Time:
    """Integer nanoseconds -> builtin_interfaces/Time."""
    sec, nanosec = split_ns(stamp_ns)
    return Time(sec=sec, nanosec=nanosec)


def time_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return join_ns(stamp.sec, stamp.nanosec)


def _set_stamp(stamp: Time, stamp_ns: int) -> None:
    stamp.sec, stamp.nanosec = split_ns(stamp_ns)


def clock_to_msg(stamp_ns: int, msg: Clock | None = None) -> Clock:
    """/clock message at ``stamp_ns`` (``msg``: see the module docstring)."""
    msg = Clock() if msg is None else msg
    _set_stamp(msg.clock, stamp_ns)
    return msg


def _default_plant():
    """The default plant (:func:`~t2s_common.plants.as_plant` of None): what the conversions speak
    when no plant is given.
    """
    global _DEFAULT_PLANT
    if _DEFAULT_PLANT is None:
        _DEFAULT_PLANT = as_plant(None)
    return _DEFAULT_PLANT


_DEFAULT_PLANT = None


def state_to_msg(x: np.ndarray, stamp_ns: int, msg: Odometry | None = None,
                 plant=None) -> Odometry:
    """State (nx,) -> nav_msgs/Odometry through ``plant.to_odometry`` (default: the planar plant,
    pitch as a rotation about +y). Frame ``world``, child ``base_link``.
    """
    plant = plant or _default_plant()
    if msg is None:
        msg = Odometry()
        msg.header.frame_id = topics.WORLD_FRAME
        msg.child_frame_id = topics.BODY_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
    pos, quat, lin, ang = plant.to_odometry(x)
    pose, twist = msg.pose.pose, msg.twist.twist
    pose.position.x, pose.position.y, pose.position.z = float(pos[0]), float(pos[1]), float(pos[2])
    o = pose.orientation
    o.x, o.y, o.z, o.w = float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])
    twist.linear.x, twist.linear.y, twist.linear.z = float(lin[0]), float(lin[1]), float(lin[2])
    twist.angular.x, twist.angular.y, twist.angular.z = float(ang[0]), float(ang[1]), float(ang[2])
    return msg


def set_odometry_covariance(msg: Odometry, cov: np.ndarray, plant) -> Odometry:
    """Fill the pose and twist covariances (row-major 6x6 each) of ``msg`` from the error-state
    covariance ``cov`` (ne, ne) through ``plant.error_odometry_idx`` (slots the plant does not
    move in: 0).
    """
    idx = np.asarray(plant.error_odometry_idx, dtype=int)
    full = np.zeros((12, 12))
    ok = idx >= 0
    full[np.ix_(ok, ok)] = np.asarray(cov, dtype=float)[np.ix_(idx[ok], idx[ok])]
    msg.pose.covariance = full[:6, :6].ravel().tolist()
    msg.twist.covariance = full[6:, 6:].ravel().tolist()
    return msg


def msg_to_state(msg: Odometry, plant=None) -> tuple[np.ndarray, int]:
    """nav_msgs/Odometry -> (state (nx,), stamp_ns) through ``plant.from_odometry`` (default: the
    planar plant). Raises ValueError on a malformed message (frame, NaN/Inf, zero quaternion).
    """
    plant = plant or _default_plant()
    if msg.header.frame_id != topics.WORLD_FRAME:
        raise ValueError(f'state frame_id {msg.header.frame_id!r} is not {topics.WORLD_FRAME!r}')
    pose, twist = msg.pose.pose, msg.twist.twist
    p, q, v, w = pose.position, pose.orientation, twist.linear, twist.angular
    quat = (q.x, q.y, q.z, q.w)
    if not math.isfinite(q.x + q.y + q.z + q.w):
        raise ValueError('state contains NaN or Inf')
    x = plant.from_odometry((p.x, p.y, p.z), quat, (v.x, v.y, v.z), (w.x, w.y, w.z))
    if not np.all(np.isfinite(x)):
        raise ValueError('state contains NaN or Inf')
    return x, time_to_ns(msg.header.stamp)


def command_to_msg(u: np.ndarray, stamp_ns: int, msg: JointState | None = None,
                   plant=None) -> JointState:
    """Thrust command (nu,) -> sensor_msgs/JointState (``name`` = ``plant.command_names``,
    ``effort`` = the thrusts in N; default: the planar plant, ``[T1, T2]``).
    """
    if msg is None:
        msg = JointState()
        msg.name = list((plant or _default_plant()).command_names)
    _set_stamp(msg.header.stamp, stamp_ns)
    msg.effort = [float(v) for v in u]
    return msg


def msg_to_command(msg: JointState, plant=None) -> tuple[np.ndarray, int]:
    """sensor_msgs/JointState -> (u (nu,), stamp_ns). Raises ValueError if wrong-sized, wrongly
    named (names other than ``plant.command_names``; none is accepted) or non-finite.
    """
    plant = plant or _default_plant()
    effort = np.asarray(msg.effort, dtype=float)
    if effort.shape != (plant.nu,):
        raise ValueError(f'command has {effort.size} efforts, expected {plant.nu}')
    if msg.name and list(msg.name) != list(plant.command_names):
        raise ValueError(f'command names {list(msg.name)} are not {list(plant.command_names)}')
    return _finite_command(effort), time_to_ns(msg.header.stamp)


def _finite_command(effort: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(effort)):
        raise ValueError('command contains NaN or Inf')
    return effort


def point_to_msg(x: float, z: float, stamp_ns: int,
                 msg: PointStamped | None = None) -> PointStamped:
    """Position reference (x, 0, z) at ``stamp_ns``."""
    if msg is None:
        msg = PointStamped()
        msg.header.frame_id = topics.WORLD_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
    msg.point.x = float(x)
    msg.point.z = float(z)
    return msg


def position_to_msg(x: np.ndarray, stamp_ns: int, msg: PointStamped | None = None,
                    plant=None) -> PointStamped:
    """The position of a (reference) state (nx,) as a PointStamped, through ``plant.to_odometry``
    (default: the planar plant, ``(x, 0, z)``: the message :func:`point_to_msg` builds).
    """
    pos = (plant or _default_plant()).to_odometry(x)[0]
    if msg is None:
        msg = PointStamped()
        msg.header.frame_id = topics.WORLD_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
    msg.point.x, msg.point.y, msg.point.z = float(pos[0]), float(pos[1]), float(pos[2])
    return msg


def msg_to_position(msg: PointStamped, plant=None) -> tuple[np.ndarray, int]:
    """PointStamped -> (position entries of the plant's state, in ``plant.position_idx`` order,
    stamp_ns) (default: the planar plant, ``(x, z)``).
    """
    plant = plant or _default_plant()
    x = plant.from_odometry((msg.point.x, msg.point.y, msg.point.z), (0.0, 0.0, 0.0, 1.0),
                            (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    return x[list(plant.position_idx)], time_to_ns(msg.header.stamp)


def wrench_to_msg(wrench: np.ndarray, stamp_ns: int,
                  msg: WrenchStamped | None = None) -> WrenchStamped:
    """Wind wrench ``[F (3, world frame, N), tau (3, body frame, N m)]`` of the step starting at
    ``stamp_ns`` -> geometry_msgs/WrenchStamped (frame ``world``; the torque is about the body axes).
    """
    if msg is None:
        msg = WrenchStamped()
        msg.header.frame_id = topics.WORLD_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
    w = [float(v) for v in wrench]
    if len(w) != 6:
        raise ValueError(f'a wrench has 6 entries, got {len(w)}')
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = w
    return msg


def msg_to_wrench(msg: WrenchStamped) -> tuple[np.ndarray, int]:
    """geometry_msgs/WrenchStamped -> (``[F (3), tau (3)]``, stamp_ns); ValueError if not finite."""
    f, t = msg.wrench.force, msg.wrench.torque
    w = np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=float)
    if not np.all(np.isfinite(w)):
        raise ValueError('wrench contains NaN or Inf')
    return w, time_to_ns(msg.header.stamp)


def disturbance_vector_to_msg(topic: str, values: np.ndarray, stamp_ns: int, msg=None):
    """The disturbance of one step on the topic a plant names (``plant.disturbance_topic``):
    ``topics.DISTURBANCE`` takes ``[a_w, a_w deterministic, mass]`` (Vector3Stamped),
    ``topics.DISTURBANCE_WRENCH`` ``[F (3), tau (3)]`` (WrenchStamped); ``msg``: as above.
    """
    if topic == topics.DISTURBANCE:
        return disturbance_to_msg(values[0], values[1], values[2], stamp_ns, msg)
    if topic == topics.DISTURBANCE_WRENCH:
        return wrench_to_msg(values, stamp_ns, msg)
    raise ValueError(f'no disturbance message on topic {topic!r}')


def msg_to_disturbance_vector(topic: str, msg) -> tuple[np.ndarray, int]:
    """Inverse of :func:`disturbance_vector_to_msg`: (the vector, stamp_ns)."""
    if topic == topics.DISTURBANCE:
        v = msg.vector
        return np.array([v.x, v.y, v.z], dtype=float), time_to_ns(msg.header.stamp)
    if topic in (topics.DISTURBANCE_WRENCH, topics.DISTURBANCE_ESTIMATE):
        return msg_to_wrench(msg)
    raise ValueError(f'no disturbance message on topic {topic!r}')


#: The message type of each disturbance topic (a topic keeps one type; the estimator's estimate
#: as the simulator's wind wrench).
DISTURBANCE_TYPES = {topics.DISTURBANCE: Vector3Stamped, topics.DISTURBANCE_WRENCH: WrenchStamped,
                     topics.DISTURBANCE_ESTIMATE: WrenchStamped}
#: Length of the disturbance vector each disturbance topic carries.
DISTURBANCE_SIZES = {topics.DISTURBANCE: 3, topics.DISTURBANCE_WRENCH: 6,
                     topics.DISTURBANCE_ESTIMATE: 6}


def disturbance_to_msg(a_w: float, a_w_det: float, mass_kg: float, stamp_ns: int,
                       msg: Vector3Stamped | None = None) -> Vector3Stamped:
    """Applied disturbance of the step starting at ``stamp_ns`` (x total, y deterministic, z mass)."""
    if msg is None:
        msg = Vector3Stamped()
        msg.header.frame_id = topics.WORLD_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
    msg.vector.x = float(a_w)
    msg.vector.y = float(a_w_det)
    msg.vector.z = float(mass_kg)
    return msg


def diagnostics_to_msg(name: str, values: dict, stamp_ns: int, level: int = 0,
                       message: str = '', msg: DiagnosticArray | None = None) -> DiagnosticArray:
    """One-status DiagnosticArray with ``values`` as key/value strings (``msg`` is refilled only
    if it has the same name and keys, else a new message is built).
    """
    status = msg.status[0] if msg is not None and msg.status else None
    keys = [str(k) for k in values]
    if status is None or status.name != name or [kv.key for kv in status.values] != keys:
        status = DiagnosticStatus(name=name, hardware_id='t2s')
        status.values = [KeyValue(key=k) for k in keys]
        msg = DiagnosticArray(status=[status])
    status.level = bytes([level])
    status.message = message
    for kv, v in zip(status.values, values.values()):
        kv.value = _fmt(v)
    _set_stamp(msg.header.stamp, stamp_ns)
    return msg


def diagnostics_to_dict(msg: DiagnosticArray) -> dict[str, str]:
    """Key/values of the first status of a DiagnosticArray."""
    if not msg.status:
        return {}
    return {kv.key: kv.value for kv in msg.status[0].values}


def _fmt(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    return str(v)


def weights_to_msg(ws: WeightSet) -> Float32MultiArray:
    """Weight set -> Float32MultiArray (layout: docs/interfaces.md, :meth:`WeightSet.layout_dims`)."""
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in ws.layout_dims()]
    msg.layout.data_offset = 0
    msg.data = array.array('f', np.ascontiguousarray(ws.data, dtype=np.float32).tobytes())
    return msg


def msg_to_weights(msg: Float32MultiArray) -> WeightSet:
    """Float32MultiArray -> WeightSet. Raises ValueError if the layout is malformed."""
    if msg.layout.data_offset != 0:
        raise ValueError(f'weight message data_offset {msg.layout.data_offset} is not 0')
    data = np.frombuffer(bytes(msg.data), dtype=np.float32) if isinstance(msg.data, array.array) \
        else np.asarray(msg.data, dtype=np.float32)
    return WeightSet.from_layout([(d.label, d.size, d.stride) for d in msg.layout.dim], data)
