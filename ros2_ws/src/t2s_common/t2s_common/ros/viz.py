"""Messages a viewer draws (Foxglove, Lichtblick, RViz): paths of the MPC, vehicle and wind markers.

All in the world frame (``topics.WORLD_FRAME``), stamped with the control step they belong to:

* :func:`path_msg` - ``nav_msgs/Path``, one ``PoseStamped`` per horizon node ``k`` stamped
  ``t + k dt`` (the predicted trajectory ``x_pred`` of a solve, the reference over its horizon).
* :func:`vehicle_markers` - ``visualization_msgs/MarkerArray``: the body (cube), one cylinder per
  rotor and one arrow per rotor along the body +z axis, its length proportional to that rotor's
  thrust (:func:`t2s_common.core.vehicle_shape.thrust_arrows`). Marker ids are fixed, so each
  message replaces the last one.
* :func:`wind_marker` - ``visualization_msgs/Marker``: an arrow from the vehicle along the
  disturbance acceleration.
* :func:`error_msg` - ``geometry_msgs/Vector3Stamped``: the position error of one step.

The geometry is ROS-free (:mod:`t2s_common.core.vehicle_shape`); the plant gives the poses
(``plant.to_odometry``), the rotor layout (``plant.vehicle_shape``) and the wind acceleration
(``plant.disturbance_acceleration``), so the 3D plant's four rotors use the same functions
(:func:`state_path_msg` draws any plant's states as a path).
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, PoseStamped, Vector3Stamped
from nav_msgs.msg import Path
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from t2s_common.core import topics
from t2s_common.core.vehicle_shape import VehicleShape, rotate, thrust_arrows
from t2s_common.ros.conversions import ns_to_time, split_ns

#: Namespaces of the markers (``Marker.ns``).
VEHICLE_NS = 't2s_vehicle'
WIND_NS = 't2s_wind'
#: RGBA colours of the drawing.
BODY_RGBA = (0.15, 0.15, 0.18, 1.0)
ROTOR_RGBA = (0.25, 0.55, 0.95, 0.7)
THRUST_RGBA = (0.95, 0.45, 0.1, 1.0)
WIND_RGBA = (0.2, 0.75, 0.3, 1.0)


def _header(stamp_ns: int) -> Header:
    return Header(stamp=ns_to_time(stamp_ns), frame_id=topics.WORLD_FRAME)


def _stamp(header: Header, stamp_ns: int) -> None:
    header.stamp.sec, header.stamp.nanosec = split_ns(stamp_ns)


def _set_point(point, p) -> None:
    point.x, point.y, point.z = p


def _set_quaternion(orientation, q) -> None:
    orientation.x, orientation.y, orientation.z, orientation.w = q


def path_msg(positions: np.ndarray, quaternions: np.ndarray, stamp_ns: int,
             dt_ns: int, out: Path | None = None) -> Path:
    """Poses (n, 3) positions and (n, 4) quaternions -> ``nav_msgs/Path``.

    The path is stamped ``stamp_ns``; pose ``k`` is stamped ``stamp_ns + k dt_ns``. ``out``: a
    path of ``n`` poses returned by an earlier call, filled in place (building the message
    objects costs more than filling them; publishing serializes the message at once).
    """
    positions = np.asarray(positions, dtype=float)
    quaternions = np.asarray(quaternions, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 3 or quaternions.shape != (len(positions), 4):
        raise ValueError(f'path poses: positions (n, 3) and quaternions (n, 4), got '
                         f'{positions.shape} and {quaternions.shape}')
    msg = out
    if msg is None or len(msg.poses) != len(positions):
        msg = Path(header=_header(0))
        msg.poses = [PoseStamped(header=_header(0)) for _ in range(len(positions))]
    _stamp(msg.header, stamp_ns)
    for k, (ps, p, q) in enumerate(zip(msg.poses, positions.tolist(), quaternions.tolist())):
        _stamp(ps.header, stamp_ns + k * dt_ns)
        _set_point(ps.pose.position, p)
        _set_quaternion(ps.pose.orientation, q)
    return msg


def state_path_msg(states: np.ndarray, stamp_ns: int, dt_ns: int, plant,
                   out: Path | None = None) -> Path:
    """States (n, nx) of ``plant`` at ``stamp_ns + k dt_ns`` -> ``nav_msgs/Path``, each pose from
    ``plant.to_odometry`` (``out``: see :func:`path_msg`).
    """
    poses = [plant.to_odometry(x)[:2] for x in np.asarray(states, dtype=float)]
    positions = np.array([p for p, _ in poses]).reshape(-1, 3)
    quaternions = np.array([q for _, q in poses]).reshape(-1, 4)
    return path_msg(positions, quaternions, stamp_ns, dt_ns, out)


def _marker(kind: int, ns: str, marker_id: int, rgba, n_points: int = 0) -> Marker:
    m = Marker(header=_header(0), ns=ns, id=marker_id, type=kind, action=Marker.ADD)
    m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    m.lifetime = Duration()   # 0: until replaced
    m.pose.orientation.w = 1.0
    m.points = [Point() for _ in range(n_points)]
    return m


def _vehicle_template(shape: VehicleShape) -> MarkerArray:
    body = _marker(Marker.CUBE, VEHICLE_NS, 0, BODY_RGBA)
    body.scale.x, body.scale.y, body.scale.z = shape.body_size_m
    markers = [body]
    for i in range(shape.n_rotors):
        rotor = _marker(Marker.CYLINDER, VEHICLE_NS, 1 + i, ROTOR_RGBA)
        rotor.scale.x = rotor.scale.y = 2.0 * shape.rotor_radius_m
        rotor.scale.z = 0.1 * shape.rotor_radius_m
        markers.append(rotor)
    for i in range(shape.n_rotors):
        arrow = _marker(Marker.ARROW, VEHICLE_NS, 1 + shape.n_rotors + i, THRUST_RGBA, 2)
        # ARROW with points: scale.x shaft diameter, scale.y head diameter, scale.z head length
        arrow.scale.x = 0.25 * shape.rotor_radius_m
        arrow.scale.y = arrow.scale.z = 0.5 * shape.rotor_radius_m
        markers.append(arrow)
    return MarkerArray(markers=markers)


def vehicle_markers(position: np.ndarray, quaternion: np.ndarray, shape: VehicleShape,
                    thrusts_n: np.ndarray, stamp_ns: int,
                    out: MarkerArray | None = None) -> MarkerArray:
    """The vehicle at a pose with its rotors' thrusts: body, R rotor discs, R thrust arrows.

    Ids: 0 body, ``1..R`` rotors, ``R+1..2R`` thrust arrows (namespace :data:`VEHICLE_NS`).
    ``out``: an array returned by an earlier call for the same ``shape``, filled in place.
    """
    position = np.asarray(position, dtype=float)
    quaternion = np.asarray(quaternion, dtype=float)
    arrows = thrust_arrows(position, quaternion, shape, thrusts_n)
    msg = out if out is not None and len(out.markers) == 1 + 2 * shape.n_rotors else \
        _vehicle_template(shape)
    q = quaternion.tolist()
    centres = position + rotate(quaternion, np.array(shape.rotor_positions_m))
    body, rotors, thrusts = (msg.markers[0], msg.markers[1:1 + shape.n_rotors],
                             msg.markers[1 + shape.n_rotors:])
    for m in msg.markers:
        _stamp(m.header, stamp_ns)
    _set_point(body.pose.position, position.tolist())
    _set_quaternion(body.pose.orientation, q)
    for rotor, c in zip(rotors, centres.tolist()):
        _set_point(rotor.pose.position, c)
        _set_quaternion(rotor.pose.orientation, q)
    for arrow, (start, end) in zip(thrusts, arrows.tolist()):
        _set_point(arrow.points[0], start)
        _set_point(arrow.points[1], end)
    return msg


def wind_marker(position: np.ndarray, accel_mps2: np.ndarray, stamp_ns: int,
                m_per_mps2: float = 0.05, width_m: float = 0.01) -> Marker:
    """An arrow from ``position`` along the disturbance acceleration (3,), ``m_per_mps2`` m per
    m/s^2 (namespace :data:`WIND_NS`, id 0). A non-finite acceleration draws a zero-length arrow.
    """
    accel = np.asarray(accel_mps2, dtype=float)
    if not np.all(np.isfinite(accel)):
        accel = np.zeros(3)
    start = np.asarray(position, dtype=float)
    arrow = _marker(Marker.ARROW, WIND_NS, 0, WIND_RGBA, 2)
    _stamp(arrow.header, stamp_ns)
    _set_point(arrow.points[0], start.tolist())
    _set_point(arrow.points[1], (start + m_per_mps2 * accel).tolist())
    arrow.scale.x, arrow.scale.y, arrow.scale.z = width_m, 2.0 * width_m, 2.0 * width_m
    return arrow


def error_msg(error_m: np.ndarray, stamp_ns: int) -> Vector3Stamped:
    """Position error ``p - p_ref`` (3,) of the step at ``stamp_ns`` (world frame, m)."""
    msg = Vector3Stamped(header=_header(stamp_ns))
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in error_m)
    return msg


__all__ = [
    'VEHICLE_NS', 'WIND_NS', 'error_msg', 'path_msg', 'state_path_msg',
    'vehicle_markers', 'wind_marker',
]
