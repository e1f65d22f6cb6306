"""Message <-> array conversions, one place per message type (docs/interfaces.md).

The per-step messages also have a serialized form (``*_to_wire`` / ``wire_to_*``, bytes for
``Publisher.publish`` and raw subscriptions; :mod:`t2s_common.ros.wire`): the same bytes rclpy
would write, without building the message objects. ``wire_to_*`` of bytes in any other layout
falls back to rclpy's deserialization and the message conversion, so they accept and refuse
exactly what ``msg_to_*`` does.
"""
from __future__ import annotations

import array
import functools
import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from t2s_common.core import topics
from t2s_common.core.model import NU, NX, InputIdx, StateIdx, pitch_to_quaternion, quaternion_to_pitch
from t2s_common.core.residual import WeightSet
from t2s_common.ros.wire import FixedWire, encode_diagnostics

COMMAND_NAMES = ('T1', 'T2')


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


def clock_msg(stamp_ns: int) -> Clock:
    """/clock message at ``stamp_ns``."""
    return Clock(clock=ns_to_time(stamp_ns))


def state_to_msg(x: np.ndarray, stamp_ns: int) -> Odometry:
    """State (6,) -> nav_msgs/Odometry (pitch as a rotation about +y)."""
    msg = Odometry()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = topics.WORLD_FRAME
    msg.child_frame_id = topics.BODY_FRAME
    msg.pose.pose.position.x = float(x[StateIdx.X])
    msg.pose.pose.position.z = float(x[StateIdx.Z])
    _, msg.pose.pose.orientation.y, _, msg.pose.pose.orientation.w = pitch_to_quaternion(
        x[StateIdx.PHI])
    msg.twist.twist.linear.x = float(x[StateIdx.VX])
    msg.twist.twist.linear.z = float(x[StateIdx.VZ])
    msg.twist.twist.angular.y = float(x[StateIdx.VPHI])
    return msg


def msg_to_state(msg: Odometry) -> tuple[np.ndarray, int]:
    """nav_msgs/Odometry -> (state (6,), stamp_ns). Raises ValueError on a malformed message."""
    if msg.header.frame_id != topics.WORLD_FRAME:
        raise ValueError(f'state frame_id {msg.header.frame_id!r} is not {topics.WORLD_FRAME!r}')
    q = msg.pose.pose.orientation
    p, v, w = msg.pose.pose.position, msg.twist.twist.linear, msg.twist.twist.angular
    return _state(p.x, p.z, q.x, q.y, q.z, q.w, v.x, v.z, w.y), time_to_ns(msg.header.stamp)


def _state(px: float, pz: float, qx: float, qy: float, qz: float, qw: float, vx: float, vz: float,
           wy: float) -> np.ndarray:
    x = np.empty(NX)
    x[StateIdx.X] = px
    x[StateIdx.Z] = pz
    x[StateIdx.PHI] = quaternion_to_pitch(qy, qw)
    x[StateIdx.VX] = vx
    x[StateIdx.VZ] = vz
    x[StateIdx.VPHI] = wy
    if not np.all(np.isfinite(x)) or not math.isfinite(qx + qy + qz + qw):
        raise ValueError('state contains NaN or Inf')
    return x


def command_to_msg(u: np.ndarray, stamp_ns: int) -> JointState:
    """Thrust command (2,) -> sensor_msgs/JointState (effort = [T1, T2], N)."""
    msg = JointState()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.name = list(COMMAND_NAMES)
    msg.effort = [float(u[InputIdx.T1]), float(u[InputIdx.T2])]
    return msg


def msg_to_command(msg: JointState) -> tuple[np.ndarray, int]:
    """sensor_msgs/JointState -> (u (2,), stamp_ns). Raises ValueError if wrong-sized or non-finite."""
    effort = np.asarray(msg.effort, dtype=float)
    if effort.shape != (NU,):
        raise ValueError(f'command has {effort.size} efforts, expected {NU}')
    if msg.name and list(msg.name) != list(COMMAND_NAMES):
        raise ValueError(f'command names {list(msg.name)} are not {list(COMMAND_NAMES)}')
    return _finite_command(effort), time_to_ns(msg.header.stamp)


def _finite_command(effort: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(effort)):
        raise ValueError('command contains NaN or Inf')
    return effort


def point_msg(x: float, z: float, stamp_ns: int) -> PointStamped:
    """Position reference (x, 0, z) at ``stamp_ns``."""
    msg = PointStamped()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = topics.WORLD_FRAME
    msg.point.x = float(x)
    msg.point.z = float(z)
    return msg


def disturbance_msg(a_w: float, a_w_det: float, mass_kg: float, stamp_ns: int) -> Vector3Stamped:
    """Applied disturbance of the step starting at ``stamp_ns`` (x total, y deterministic, z mass)."""
    msg = Vector3Stamped()
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = topics.WORLD_FRAME
    msg.vector.x = float(a_w)
    msg.vector.y = float(a_w_det)
    msg.vector.z = float(mass_kg)
    return msg


def diagnostics_msg(name: str, values: dict, stamp_ns: int, level: int = 0,
                    message: str = '') -> DiagnosticArray:
    """One-status DiagnosticArray with ``values`` as key/value strings."""
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id='t2s')
    status.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = ns_to_time(stamp_ns)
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


# ------------------------------------------------------------------------------ serialized forms
_STAMP = (('header.stamp.sec', 'i'), ('header.stamp.nanosec', 'I'))


@functools.cache
def _state_wire() -> FixedWire:
    return FixedWire(state_to_msg(np.zeros(NX), 0), _STAMP + (
        ('pose.pose.position.x', 'd'), ('pose.pose.position.z', 'd'),
        ('pose.pose.orientation.y', 'd'), ('pose.pose.orientation.w', 'd'),
        ('twist.twist.linear.x', 'd'), ('twist.twist.linear.z', 'd'),
        ('twist.twist.angular.y', 'd')))


@functools.cache
def _command_wire() -> FixedWire:
    return FixedWire(command_to_msg(np.zeros(NU), 0), _STAMP + (('effort[0]', 'd'),
                                                                ('effort[1]', 'd')))


@functools.cache
def _point_wire() -> FixedWire:
    return FixedWire(point_msg(0.0, 0.0, 0), _STAMP + (('point.x', 'd'), ('point.z', 'd')))


@functools.cache
def _disturbance_wire() -> FixedWire:
    return FixedWire(disturbance_msg(0.0, 0.0, 0.0, 0), _STAMP + (
        ('vector.x', 'd'), ('vector.y', 'd'), ('vector.z', 'd')))


@functools.cache
def _clock_wire() -> FixedWire:
    return FixedWire(clock_msg(0), (('clock.sec', 'i'), ('clock.nanosec', 'I')))


def state_to_wire(x: np.ndarray, stamp_ns: int) -> bytes:
    """:func:`state_to_msg`, serialized."""
    _, qy, _, qw = pitch_to_quaternion(x[StateIdx.PHI])
    return _state_wire().encode(*split_ns(stamp_ns), float(x[StateIdx.X]), float(x[StateIdx.Z]),
                                float(qy), float(qw), float(x[StateIdx.VX]),
                                float(x[StateIdx.VZ]), float(x[StateIdx.VPHI]))


def wire_to_state(data: bytes) -> tuple[np.ndarray, int]:
    """:func:`msg_to_state` of a serialized Odometry (raises ValueError as it does)."""
    fields = _state_wire().decode(data)
    if fields is None:
        return msg_to_state(_deserialize(data, Odometry))
    sec, nsec, px, pz, qy, qw, vx, vz, wy = fields
    return _state(px, pz, 0.0, qy, 0.0, qw, vx, vz, wy), join_ns(sec, nsec)


def command_to_wire(u: np.ndarray, stamp_ns: int) -> bytes:
    """:func:`command_to_msg`, serialized."""
    return _command_wire().encode(*split_ns(stamp_ns), float(u[InputIdx.T1]),
                                  float(u[InputIdx.T2]))


def wire_to_command(data: bytes) -> tuple[np.ndarray, int]:
    """:func:`msg_to_command` of a serialized JointState (raises ValueError as it does)."""
    fields = _command_wire().decode(data)
    if fields is None:
        return msg_to_command(_deserialize(data, JointState))
    sec, nsec, t1, t2 = fields
    effort = np.empty(NU)
    effort[InputIdx.T1], effort[InputIdx.T2] = t1, t2
    return _finite_command(effort), join_ns(sec, nsec)


def point_to_wire(x: float, z: float, stamp_ns: int) -> bytes:
    """:func:`point_msg`, serialized."""
    return _point_wire().encode(*split_ns(stamp_ns), float(x), float(z))


def disturbance_to_wire(a_w: float, a_w_det: float, mass_kg: float, stamp_ns: int) -> bytes:
    """:func:`disturbance_msg`, serialized."""
    return _disturbance_wire().encode(*split_ns(stamp_ns), float(a_w), float(a_w_det),
                                      float(mass_kg))


def clock_to_wire(stamp_ns: int) -> bytes:
    """:func:`clock_msg`, serialized."""
    return _clock_wire().encode(*split_ns(stamp_ns))


def diagnostics_to_wire(name: str, values: dict, stamp_ns: int, level: int = 0,
                        message: str = '') -> bytes:
    """:func:`diagnostics_msg`, serialized."""
    return encode_diagnostics(name, {str(k): _fmt(v) for k, v in values.items()},
                              *split_ns(stamp_ns), level=level, message=message,
                              hardware_id='t2s')


def _deserialize(data: bytes, msg_type):
    """rclpy's deserialization; bytes it cannot read are a ValueError like any malformed message."""
    try:
        return deserialize_message(data, msg_type)
    except Exception as exc:  # rclpy raises a bare RuntimeError / _rclpy.RCLError
        raise ValueError(f'undecodable {msg_type.__name__} ({len(data)} bytes): {exc}') from exc
