"""Viewer messages and helpers without a running node: vehicle geometry, paths, markers, the live
bridge's rate caps, sim-time log times and a sim-time recording session.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from t2s_common.core import topics
from t2s_common.core.vehicle_shape import VehicleShape, rotate, thrust_arrows
from t2s_common.plants.planar import PlanarPlant, planar_shape
from t2s_common.plants.planar_model import PlantParams, StateIdx, planar_pose, planar_poses
from t2s_common.ros import conversions as conv
from t2s_common.ros import viz
from t2s_tools.bag.reader import iter_log_messages
from t2s_tools.bag.recording import RecorderSettings, RecordSession
from t2s_tools.bag.sim_time import METADATA_NAME, SimClock, clock_ns
from t2s_tools.live.throttle import ALL_TOPICS, Throttle, parse_max_rates

PLANT = PlantParams()
PLANAR = PlanarPlant(params=PLANT)


def state(x=0.0, z=1.0, phi=0.0) -> np.ndarray:
    s = np.zeros(6)
    s[StateIdx.X], s[StateIdx.Z], s[StateIdx.PHI] = x, z, phi
    return s


# ------------------------------------------------------------------------------ geometry
def test_planar_pose_is_the_state_message_pose():
    x = state(0.3, 1.2, 0.4)
    pos, quat = planar_pose(x)
    msg = conv.state_to_msg(x, 0)
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    np.testing.assert_allclose(pos, [p.x, p.y, p.z])
    np.testing.assert_allclose(quat, [o.x, o.y, o.z, o.w])
    many_pos, many_quat = planar_poses(np.stack([x, state()]))
    np.testing.assert_allclose(many_pos[0], pos)
    np.testing.assert_allclose(many_quat[0], quat)
    with pytest.raises(ValueError):
        planar_poses(np.zeros((3, 4)))


def test_thrust_arrows_follow_the_model():
    """Arrows point along body +z: tilted by +phi they lean to +x (ddx = sin(phi) T / m), and the
    rotor of T2 sits at negative body x (ddphi = (T2 - T1) d / Iyy is positive about +y)."""
    shape = planar_shape(PLANT, arrow_m_per_n=0.5)
    phi = 0.3
    pos, quat = planar_pose(state(0.0, 1.0, phi))
    arrows = thrust_arrows(pos, quat, shape, np.array([0.1, 0.2]))
    direction = arrows[:, 1] - arrows[:, 0]
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), [0.05, 0.1])
    np.testing.assert_allclose(direction[1] / 0.1, [math.sin(phi), 0.0, math.cos(phi)], atol=1e-12)
    d = PLANT.moment_arm_m
    r2 = arrows[1, 0] - pos     # rotor of T2: body (-d, 0, 0)
    # an upward force at r2 gives the torque r2 x F about +y
    torque = np.cross(r2, direction[1])
    assert torque[1] > 0
    np.testing.assert_allclose(np.linalg.norm(r2), d)
    # negative or non-finite thrusts draw nothing, a wrong count is refused
    flat = thrust_arrows(pos, quat, shape, np.array([-1.0, math.nan]))
    np.testing.assert_allclose(flat[:, 0], flat[:, 1])
    with pytest.raises(ValueError):
        thrust_arrows(pos, quat, shape, np.ones(4))


def test_four_rotor_shape_fits():
    """A 3D plant: four rotors and a full attitude use the same functions."""
    arm = 0.05
    shape = VehicleShape(rotor_positions_m=((arm, 0, 0), (0, arm, 0), (-arm, 0, 0), (0, -arm, 0)))
    yaw90 = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(rotate(yaw90, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    arrows = thrust_arrows(np.zeros(3), yaw90, shape, np.full(4, 0.1))
    np.testing.assert_allclose(arrows[0, 0], [0, arm, 0], atol=1e-12)
    np.testing.assert_allclose(arrows[:, 1, 2], 0.1 * shape.arrow_m_per_n)
    msg = viz.vehicle_markers(np.zeros(3), yaw90, shape, np.full(4, 0.1), 0)
    assert len(msg.markers) == 1 + 4 + 4
    with pytest.raises(ValueError):
        VehicleShape(rotor_positions_m=())


# ------------------------------------------------------------------------------ messages
def test_path_poses_are_stamped_along_the_horizon():
    xs = np.stack([state(0.1 * k, 1.0 + 0.01 * k, 0.02 * k) for k in range(21)])
    msg = viz.state_path_msg(xs, 3_000_000_000, 50_000_000, PLANAR)
    back = deserialize_message(serialize_message(msg), type(msg))
    assert back.header.frame_id == topics.WORLD_FRAME and len(back.poses) == 21
    assert conv.time_to_ns(back.header.stamp) == 3_000_000_000
    assert [conv.time_to_ns(p.header.stamp) for p in back.poses] == [
        3_000_000_000 + k * 50_000_000 for k in range(21)]
    last = back.poses[-1].pose
    assert (last.position.x, last.position.y, last.position.z) == pytest.approx((2.0, 0.0, 1.2))
    assert 2 * math.atan2(last.orientation.y, last.orientation.w) == pytest.approx(0.4)
    with pytest.raises(ValueError):
        viz.path_msg(np.zeros((3, 2)), np.zeros((3, 4)), 0, 1)


def test_filled_in_place_equals_fresh():
    """A path or marker array refilled in place equals a fresh one (field by field)."""
    xs = np.stack([state(0.1 * k, 1.0, 0.01 * k) for k in range(21)])
    reused = viz.state_path_msg(xs[::-1].copy(), 0, 1, PLANAR)
    again = viz.state_path_msg(xs, 40_000_000, 50_000_000, PLANAR, out=reused)
    assert again is reused
    assert again == viz.state_path_msg(xs, 40_000_000, 50_000_000, PLANAR)
    assert again != viz.state_path_msg(xs, 40_000_000, 60_000_000, PLANAR)
    shape = planar_shape(PLANT)
    pos, quat = planar_pose(state(0.2, 1.1, 0.2))
    old = viz.vehicle_markers(np.zeros(3), np.array([0, 0, 0, 1.0]), shape, np.zeros(2), 0)
    filled = viz.vehicle_markers(pos, quat, shape, np.array([0.1, 0.2]), 5, out=old)
    assert filled is old
    assert filled == viz.vehicle_markers(pos, quat, shape, np.array([0.1, 0.2]), 5)
    assert filled != viz.vehicle_markers(pos, quat, shape, np.array([0.1, 0.3]), 5)


def test_vehicle_markers_scale_with_the_command():
    shape = planar_shape(PLANT, scale=3.0)
    pos, quat = planar_pose(state(0.2, 1.5, -0.1))
    msg = viz.vehicle_markers(pos, quat, shape, np.array([0.1, 0.3]), 7_000_000)
    back = deserialize_message(serialize_message(msg), MarkerArray)
    kinds = [m.type for m in back.markers]
    assert kinds == [Marker.CUBE, Marker.CYLINDER, Marker.CYLINDER, Marker.ARROW, Marker.ARROW]
    assert [m.id for m in back.markers] == list(range(5))
    assert {m.header.frame_id for m in back.markers} == {topics.WORLD_FRAME}
    assert {conv.time_to_ns(m.header.stamp) for m in back.markers} == {7_000_000}
    lengths = [math.dist((a.points[0].x, a.points[0].y, a.points[0].z),
                         (a.points[1].x, a.points[1].y, a.points[1].z)) for a in back.markers[3:]]
    assert lengths == pytest.approx([0.1 * shape.arrow_m_per_n, 0.3 * shape.arrow_m_per_n])
    body = back.markers[0].pose.position
    assert (body.x, body.z) == pytest.approx((0.2, 1.5))


def test_wind_marker_points_along_the_disturbance():
    m = viz.wind_marker(np.array([0.5, 0.0, 1.0]), np.array([-2.0, 0.0, 0.0]), 0, m_per_mps2=0.1)
    assert m.type == Marker.ARROW and m.ns == viz.WIND_NS
    assert (m.points[1].x - m.points[0].x, m.points[1].z - m.points[0].z) == pytest.approx((-0.2, 0))
    bad = viz.wind_marker(np.zeros(3), np.array([math.inf, 0, 0]), 0)
    assert bad.points[0] == bad.points[1]


# ------------------------------------------------------------------------------ bridge caps
def test_parse_max_rates():
    assert parse_max_rates(['/t2s/state=30', '60', '/t2s/cmd=0']) == {
        '/t2s/state': 30.0, ALL_TOPICS: 60.0, '/t2s/cmd': 0.0}
    for bad in ('/t2s/state=fast', 't2s/state=3', '-1', 'nan', '/a=inf'):
        with pytest.raises(ValueError):
            parse_max_rates([bad])


def test_throttle_keeps_at_most_the_rate():
    th = Throttle({'/a': 10.0, ALL_TOPICS: 0.0})
    kept = [t for t in range(0, 1_000_000_000, 10_000_000) if th.allow('/a', t)]  # 100 Hz in
    assert len(kept) == 10 and all(b - a >= 100_000_000 for a, b in zip(kept, kept[1:]))
    assert th.forwarded['/a'] == 10 and th.dropped['/a'] == 90
    assert all(th.allow('/b', t) for t in range(0, 100, 1))  # 0: no cap
    assert Throttle({ALL_TOPICS: 20.0}).period_ns('/x') == 50_000_000


# ------------------------------------------------------------------------------ sim time
def _clock_bytes(stamp_ns: int) -> bytes:
    return serialize_message(conv.clock_to_msg(stamp_ns))


def test_clock_bytes_decode():
    for stamp in (0, 20_000_000, 12_345_678_901):
        assert clock_ns(_clock_bytes(stamp)) == stamp
        assert clock_ns(serialize_message(conv.clock_to_msg(stamp))) == stamp
    with pytest.raises(ValueError):
        clock_ns(b'\x00\x01\x00\x00')


def test_sim_clock_log_times():
    c = SimClock()
    assert c.log_time('/t2s/mpc/config', b'', 100) == 0          # before any /clock: 0
    assert c.log_time(topics.CLOCK, _clock_bytes(40_000_000), 200) == 40_000_000
    assert c.log_time(topics.STATE, b'', 300) == 40_000_000
    assert c.log_time(topics.CLOCK, b'\x00', 400) == 40_000_000    # malformed: time stays
    assert c.log_time(topics.CLOCK, _clock_bytes(20_000_000), 500) == 40_000_000  # no going back
    md = c.metadata()
    assert md['log_time'] == 'sim' and md['malformed_clock_messages'] == '1'
    assert (md['wall_first_receive_ns'], md['wall_last_receive_ns']) == ('100', '500')


@pytest.mark.parametrize('sim', [True, False])
def test_session_log_times(tmp_path, sim):
    """With use_sim_time the log time is /clock at receipt and the metadata says so; without, the
    wall receive time as before."""
    out = tmp_path / 'sim.mcap'
    session = RecordSession(RecorderSettings(output=str(out), use_sim_time=sim))
    offers = [{'reliability': 'reliable', 'durability': 'volatile'}]
    session.add_topic(topics.CLOCK, 'rosgraph_msgs/msg/Clock', offers)
    session.add_topic(topics.STATE, 'nav_msgs/msg/Odometry', offers)
    wall = 1_700_000_000_000_000_000
    for k in range(5):
        stamp = k * 20_000_000
        session.on_message(topics.CLOCK, _clock_bytes(stamp), wall + k * 2_000_000, wall)
        session.on_message(topics.STATE, serialize_message(conv.state_to_msg(state(), stamp)),
                           wall + k * 2_000_000 + 1000, wall + k)
    session.close()
    got = [(m.topic, m.log_time_ns, m.publish_time_ns) for m in iter_log_messages(out)]
    states = [m for m in got if m[0] == topics.STATE]
    if sim:
        assert [m[1] for m in states] == [k * 20_000_000 for k in range(5)]
    else:
        assert [m[1] for m in states] == [wall + k * 2_000_000 + 1000 for k in range(5)]
    assert [m[2] for m in states] == [wall + k for k in range(5)]  # publish time stays the wall's
    from mcap.reader import make_reader
    with open(out, 'rb') as fh:
        records = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert (METADATA_NAME in records) == sim
    if sim:
        assert records[METADATA_NAME]['clock_messages'] == '5'
