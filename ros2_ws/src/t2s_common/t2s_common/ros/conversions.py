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
from geometry_msgs.msg import PointStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from t2s_common.core import topics
from t2s_common.core.model import NU, NX, InputIdx, StateIdx, pitch_to_quaternion, quaternion_to_pitch
from t2s_common.core.residual import WeightSet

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


def _set_stamp(stamp: Time, stamp_ns: int) -> None:
    stamp.sec, stamp.nanosec = split_ns(stamp_ns)


def clock_to_msg(stamp_ns: int, msg: Clock | None = None) -> Clock:
    """/clock message at ``stamp_ns`` (``msg``: see the module docstring)."""
    msg = Clock() if msg is None else msg
    _set_stamp(msg.clock, stamp_ns)
    return msg


def state_to_msg(x: np.ndarray, stamp_ns: int, msg: Odometry | None = None) -> Odometry:
    """State (6,) -> nav_msgs/Odometry (pitch as a rotation about +y)."""
    if msg is None:
        msg = Odometry()
        msg.header.frame_id = topics.WORLD_FRAME
        msg.child_frame_id = topics.BODY_FRAME
    _set_stamp(msg.header.stamp, stamp_ns)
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


def command_to_msg(u: np.ndarray, stamp_ns: int, msg: JointState | None = None) -> JointState:
    """Thrust command (2,) -> sensor_msgs/JointState (effort = [T1, T2], N)."""
    if msg is None:
        msg = JointState()
        msg.name = list(COMMAND_NAMES)
    _set_stamp(msg.header.stamp, stamp_ns)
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
