"""The plant as a parameter of the simulator side: plant messages, the simulator protocol, the
simulator node for quad3d (lockstep and realtime) and a recorded quad3d log through analyze.py.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from fault_support import Watch
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from t2s_common.core import topics
from t2s_common.plants import get_plant, rotations
from t2s_common.plants.planar_model import StateIdx, as_transmitted
from t2s_common.plants.quad3d import hover_state
from t2s_common.plants.quad3d_model import QUAT
from t2s_common.ros import conversions as conv
from t2s_common.ros import viz
from t2s_common.ros.managed import msg_to_episode
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_sim.protocol import SimulatorProtocol, StepOutcome, simulator_class
from t2s_sim.sim_base import SimConfig
from t2s_sim.sim_node import PARAMS, resolve_params
from t2s_tools.bag import msgdefs
from t2s_tools.bag.reader import read_messages
from t2s_tools.bag.writer import BagWriter
from t2s_tools.stack.cli import parse_args
from t2s_tools.stack.episode_params import node_params
from t2s_tools.stack.processes import ros_args

PLANAR = get_plant('planar')
QUAD = get_plant('quad3d')
PERIOD_NS = 20_000_000


# ------------------------------------------------------------------------------ plant messages
def test_quad3d_hover_state_round_trips_through_odometry():
    x = hover_state((0.3, -0.2, 1.0))
    x[7:10] = (0.1, -0.2, 0.3)
    x[10:13] = (0.01, 0.02, -0.03)
    pos, quat, lin, ang = QUAD.to_odometry(x)
    assert list(pos) == [0.3, -0.2, 1.0] and list(quat) == [0.0, 0.0, 0.0, 1.0]
    assert list(lin) == [0.1, -0.2, 0.3] and list(ang) == [0.01, 0.02, -0.03]
    msg = conv.state_to_msg(x, 40_000_000, plant=QUAD)
    assert (msg.pose.pose.orientation.w, msg.twist.twist.angular.z) == (1.0, -0.03)
    back, stamp = conv.msg_to_state(msg, QUAD)
    assert stamp == 40_000_000 and np.array_equal(back, x)


def test_quad3d_pure_yaw_maps_to_a_z_quaternion_and_back():
    yaw = 0.7
    x = hover_state()
    x[QUAT] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    _, quat, _, _ = QUAD.to_odometry(x)
    assert list(quat) == [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]   # x, y, z, w
    back = QUAD.from_odometry(*QUAD.to_odometry(x))
    np.testing.assert_allclose(back, x, rtol=0, atol=1e-15)
    assert rotations.attitude_error(back[QUAT], rotations.IDENTITY_WXYZ) == pytest.approx(yaw)
    # -q is the same attitude: it comes back with w >= 0
    neg = QUAD.from_odometry(np.zeros(3), -np.asarray(quat), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(neg[QUAT], x[QUAT], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match='zero'):
        QUAD.from_odometry(np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3))


def _old_planar_msg(x: np.ndarray, stamp_ns: int) -> Odometry:
    """The planar state message field by field as docs/interfaces.md states it."""
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = topics.WORLD_FRAME, topics.BODY_FRAME
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.pose.pose.position.x = float(x[StateIdx.X])
    msg.pose.pose.position.z = float(x[StateIdx.Z])
    msg.pose.pose.orientation.y = math.sin(0.5 * float(x[StateIdx.PHI]))
    msg.pose.pose.orientation.w = math.cos(0.5 * float(x[StateIdx.PHI]))
    msg.twist.twist.linear.x = float(x[StateIdx.VX])
    msg.twist.twist.linear.z = float(x[StateIdx.VZ])
    msg.twist.twist.angular.y = float(x[StateIdx.VPHI])
    return msg


def test_planar_state_message_is_bit_identical_to_the_documented_layout():
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.uniform(-2, 2, 6)
        msg = conv.state_to_msg(x, 60_000_000)
        assert serialize_message(msg) == serialize_message(_old_planar_msg(x, 60_000_000))
        assert msg == conv.state_to_msg(x, 60_000_000, plant=PLANAR)
        back, _ = conv.msg_to_state(msg)
        assert np.array_equal(back, as_transmitted(x))   # pitch through the quaternion only


def test_commands_carry_the_plants_names_and_sizes():
    u = QUAD.u_hover
    msg = conv.command_to_msg(u, 20_000_000, plant=QUAD)
    assert list(msg.name) == ['T1', 'T2', 'T3', 'T4'] == list(QUAD.command_names)
    back, stamp = conv.msg_to_command(msg, QUAD)
    assert np.array_equal(back, u) and stamp == 20_000_000
    with pytest.raises(ValueError, match='expected 4'):
        conv.msg_to_command(conv.command_to_msg(PLANAR.u_hover, 0), QUAD)
    with pytest.raises(ValueError, match='names'):
        conv.msg_to_command(JointState(name=['a', 'b', 'c', 'd'], effort=list(u)), QUAD)
    assert list(conv.command_to_msg(PLANAR.u_hover, 0).name) == ['T1', 'T2']


def test_the_wind_wrench_message_round_trips():
    w = np.array([0.01, -0.02, 0.003, 1e-5, -2e-5, 3e-6])
    msg = conv.disturbance_vector_to_msg(QUAD.disturbance_topic, w, 60_000_000)
    assert isinstance(msg, WrenchStamped) and msg.header.frame_id == topics.WORLD_FRAME
    back, stamp = conv.msg_to_wrench(msg)
    assert np.array_equal(back, w) and stamp == 60_000_000
    planar = conv.disturbance_vector_to_msg(PLANAR.disturbance_topic, [0.3, 0.2, 0.027], 0)
    assert (planar.vector.x, planar.vector.y, planar.vector.z) == (0.3, 0.2, 0.027)
    pos, _ = conv.msg_to_position(conv.position_to_msg(hover_state((0.5, 0.25, 1.0)), 0, plant=QUAD),
                                  QUAD)
    assert list(pos) == [0.5, 0.25, 1.0]


@pytest.mark.parametrize('name', ['planar', 'quad3d'])
def test_both_simulators_satisfy_the_protocol(name):
    plant = get_plant(name)
    cls = simulator_class(plant)
    task = plant.tasks[0]
    p = resolve_params({**defaults(PARAMS), 'plant': name, 'task': task,
                        'disturbance': plant.disturbances[0]}, plant)
    rng = np.random.default_rng(5)
    x0 = plant.sample_initial_state(rng, task)
    cfg = SimConfig(physics_rate_hz=p['physics_rate_hz'], duration_s=0.1)
    with cls.from_node_params(p, cfg, rng) as sim:
        assert isinstance(sim, SimulatorProtocol)
        first = sim.reset(x0)
        assert first.shape == (plant.nx,)
        res = sim.step(sim.u_hover)
        assert isinstance(res, StepOutcome)
        assert res.applied_u.shape == (plant.nu,) and res.state.shape == (plant.nx,)
        assert np.array_equal(res.state, sim.state()) and np.array_equal(res.measured,
                                                                        sim.measured_state())
        expected = {'planar': (0, 3, 250.0), 'quad3d': (1, 6, 500.0)}[name]
        assert (sim.measurement_delay_steps, res.disturbance.size, cfg.physics_rate_hz) == expected


# ------------------------------------------------------------------------------ the node
class QuadStub:
    """An in-test node that answers every state of the simulator with the hover thrusts (and a
    position reference), collecting what the simulator publishes."""

    def __init__(self, node, plant=QUAD, late_step: int | None = None, n_steps: int = 50) -> None:
        self.node, self.plant, self.late_step, self.n_steps = node, plant, late_step, n_steps
        self.states: dict[int, np.ndarray] = {}
        self.truth: dict[int, np.ndarray] = {}
        self.wrench: dict[int, np.ndarray] = {}
        self.applied: dict[int, np.ndarray] = {}
        self.status: dict = {}
        self.episode: dict = {}
        self.answered: set[int] = set()
        self.held_back = None
        self.pub_cmd = node.create_publisher(JointState, topics.CMD, STREAM)
        self.pub_ref = node.create_publisher(PointStamped, topics.REFERENCE, STREAM)
        node.create_subscription(Odometry, topics.GROUND_TRUTH, self._on_truth, BUFFERED)
        node.create_subscription(WrenchStamped, topics.DISTURBANCE_WRENCH, self._on_wrench, BUFFERED)
        node.create_subscription(JointState, topics.APPLIED_CMD, self._on_applied, BUFFERED)
        node.create_subscription(Clock, topics.CLOCK, lambda _: None, BUFFERED)
        node.create_subscription(DiagnosticArray, topics.SIM_STATUS, self._on_status, LATCHED)
        node.create_subscription(String, topics.EPISODE, self._on_episode, LATCHED)
        self.gate = None

    def open_gate(self) -> None:
        """The state subscription: the simulator starts once it has matched it."""
        self.gate = self.node.create_subscription(Odometry, topics.STATE, self._on_state, BUFFERED)

    def _on_state(self, msg) -> None:
        x, stamp = conv.msg_to_state(msg, self.plant)
        k = stamp // PERIOD_NS
        self.states.setdefault(k, x)
        if k in self.answered or k >= self.n_steps:   # (the final state is not answered)
            return
        self.answered.add(k)
        ref = self.plant.reference('hover').state(k * 0.02)
        self.pub_ref.publish(conv.position_to_msg(ref, stamp, plant=self.plant))
        if self.held_back is not None:   # the late command of the step before: now too late
            self.pub_cmd.publish(self.held_back)
            self.held_back = None
        cmd = conv.command_to_msg(self.plant.u_hover, stamp, plant=self.plant)
        if k == self.late_step:
            late = self.plant.u_hover + 0.01
            self.held_back = conv.command_to_msg(late, stamp, plant=self.plant)
            return
        self.pub_cmd.publish(cmd)

    def _on_truth(self, msg) -> None:
        x, stamp = conv.msg_to_state(msg, self.plant)
        self.truth.setdefault(stamp // PERIOD_NS, x)

    def _on_wrench(self, msg) -> None:
        w, stamp = conv.msg_to_wrench(msg)
        self.wrench[stamp // PERIOD_NS] = w

    def _on_applied(self, msg) -> None:
        u, stamp = conv.msg_to_command(msg, self.plant)
        self.applied[stamp // PERIOD_NS] = u

    def _on_status(self, msg) -> None:
        self.status = conv.diagnostics_to_dict(msg)

    def _on_episode(self, msg) -> None:
        self.episode = msg_to_episode(msg)


#: The stub flies the vehicle open loop: it tumbles within the second, which the tests here (the
#: messages, not the flight) let it do without a crash ending the episode.
QUAD_SIM = {'plant': 'quad3d', 'task': 'hover', 'disturbance': 'combined',
            'measurement_noise': False, 'duration_s': 1.0, 'seed': 7, 'max_tilt_deg': 180.0,
            'ground': False}


@pytest.mark.nodes
def test_quad3d_lockstep_publishes_delayed_state_ground_truth_and_wrench_and_is_recorded(harness,
                                                                                       tmp_path):
    h = harness
    stub = QuadStub(h.node)
    log = tmp_path / 'quad3d.mcap'
    h.stack.start('recorder', 'record.py', ['-o', str(log), '--use-sim-time'])
    h.start('sim', 'sim_node.py', {**QUAD_SIM, 'mode': 'lockstep', 'wait_subscribers': 2,
                                   'wait_applied_subscribers': 2, 'wait_output_subscribers': 2})
    h.wait_for(lambda: stub.episode, 120.0, 'the episode announcement')
    assert stub.episode['plant'] == 'quad3d' and stub.episode['measurement_delay_steps'] == 1
    h.wait_matched(stub.pub_ref)   # the recorder takes the references from the first one
    h.wait_matched(stub.pub_cmd, count=2)
    stub.open_gate()
    h.wait_for(lambda: stub.status.get('done') == 'true', 120.0, 'the end of the episode')
    h.wait_for(lambda: len(stub.truth) == 51 and len(stub.states) == 51 and len(stub.wrench) == 50,
               20.0, 'every message')
    assert stub.status['reason'] == 'duration_reached' and stub.status['deadline_misses'] == '0'
    assert sorted(stub.states) == list(range(51))
    # the sensor's one-step delay, noise off: state k is the true state of step k - 1
    assert np.array_equal(stub.states[0], stub.truth[0])
    for k in range(1, 51):
        assert np.array_equal(stub.states[k], stub.truth[k - 1]), k
    assert not np.array_equal(stub.truth[10], stub.truth[9])
    # the wind acts (combined scenario): a force every step, mostly along +x (mean 0.75 m/s)
    forces = np.array([stub.wrench[k][:3] for k in range(50)])
    # rotor drag -c omega (v - w) with v ~ 0 pushes along the wind
    assert np.all(np.linalg.norm(forces, axis=1) > 0) and np.mean(forces[:, 0]) > 0
    assert all(np.array_equal(stub.applied[k], QUAD.u_hover) for k in range(50))

    h.stack.stop_child(h.child('recorder'), 60.0)
    out = subprocess.run([sys.executable, 'scripts/analyze.py', str(log), '--json',
                          '--plot', str(tmp_path / 'quad3d.png')],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    truth = np.array([stub.truth[k] for k in range(50)])
    err = np.linalg.norm(truth[:, :3] - np.array([0.0, 0.0, 1.0]), axis=1)
    att = rotations.attitude_error(truth[:, QUAT], rotations.IDENTITY_WXYZ)
    assert summary['plant'] == 'quad3d' and summary['state_topic'] == topics.GROUND_TRUTH
    assert summary['n_steps'] == 50
    assert summary['mean_error'] == pytest.approx(float(np.mean(err)), rel=1e-12)
    assert summary['mean_attitude_error_rad'] == pytest.approx(float(np.mean(att)), rel=1e-12)
    assert (tmp_path / 'quad3d.png').stat().st_size > 20_000
    # an independent reader decodes every message of the log, the wrench and ground truth too
    counts: dict[str, int] = {}
    with AnyReader([log]) as reader:
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == topics.DISTURBANCE_WRENCH and counts[conn.topic] == 1:
                assert conn.msgtype == 'geometry_msgs/msg/WrenchStamped'
                assert msg.wrench.force.x == stub.wrench[0][0]
    assert counts[topics.DISTURBANCE_WRENCH] == 50 and counts[topics.GROUND_TRUTH] >= 51


@pytest.mark.wallclock
@pytest.mark.nodes
def test_quad3d_realtime_discards_a_late_command_and_counts_the_miss(harness):
    h = harness
    late_step = 20
    stub = QuadStub(h.node, late_step=late_step)
    h.start('sim', 'sim_node.py', {**QUAD_SIM, 'mode': 'realtime', 'wait_subscribers': 1,
                                   'wait_output_subscribers': 1, 'duration_s': 1.0,
                                   'hold_steps': 5})
    h.wait_for(lambda: stub.episode, 120.0, 'the episode announcement')
    stub.open_gate()
    h.wait_for(lambda: stub.status.get('done') == 'true', 60.0, 'the end of the episode')
    h.wait_for(lambda: len(stub.applied) == 50 and len(stub.truth) == 51 and len(stub.states) == 51,
               20.0, 'every message')
    assert stub.status['mode'] == 'realtime'
    # the held-back command for step 20 went out after state 21 came: never applied
    late = QUAD.u_hover + 0.01
    assert not any(np.array_equal(u, late) for u in stub.applied.values())
    np.testing.assert_array_equal(stub.applied[late_step], QUAD.u_hover)   # the previous, held
    assert int(stub.status['deadline_misses']) >= 1 and int(stub.status['late_discarded']) >= 1
    assert int(stub.status['deadline_misses']) == int(stub.status['late'])
    assert len(stub.wrench) == 50
    # realtime too: the state topic lags the truth by one step
    for k in range(1, 51):
        assert np.array_equal(stub.states[k], stub.truth[k - 1]), k


# ------------------------------------------------------------------------------ tools
def test_run_stack_takes_the_plant_and_its_defaults():
    args = parse_args(['--plant', 'quad3d', '--seed', '3'])
    assert (args.plant, args.task, args.disturbance) == ('quad3d', 'hover', 'none')
    sim = node_params(args)['sim']
    assert (sim['plant'], sim['task'], sim['disturbance']) == ('quad3d', 'hover', 'none')
    assert math.isnan(sim['physics_rate_hz'])   # the plant's own (500 Hz)
    planar = parse_args([])
    assert (planar.plant, planar.task, planar.disturbance) == ('planar', 'stabilization', 'periodic')
    with pytest.raises(SystemExit):
        parse_args(['--plant', 'quad3d', '--task', 'stabilization'])
    with pytest.raises(SystemExit):
        parse_args(['--disturbance', 'mwi'])   # a wind scenario is not a planar disturbance


def test_quad3d_vehicle_markers_have_four_rotors_and_the_wind_arrow_follows_the_force():
    x = hover_state((0.5, -0.5, 1.0))
    yaw = math.pi / 2
    x[QUAT] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    shape = QUAD.vehicle_shape(scale=2.0, arrow_m_per_n=1.0)
    pos, quat, _, _ = QUAD.to_odometry(x)
    thrusts = np.array([0.05, 0.06, 0.07, 0.08])
    msg = viz.vehicle_markers(pos, quat, shape, thrusts, 20_000_000)
    assert len(msg.markers) == 9   # body, 4 rotors, 4 thrust arrows
    d = 2.0 * QUAD.params.moment_arm_m
    rotor1 = msg.markers[1].pose.position
    # rotor 1 sits front-right (+d, -d) in the body; yawed by 90 degrees that is (+d, +d) in the world
    np.testing.assert_allclose([rotor1.x, rotor1.y, rotor1.z], [0.5 + d, -0.5 + d, 1.0], atol=1e-15)
    arrow4 = msg.markers[8].points
    assert arrow4[1].z - arrow4[0].z == pytest.approx(0.08)   # up, 1 m per N
    accel = QUAD.disturbance_acceleration(np.array([0.0027, 0.0, 0.0, 1e-5, 0.0, 0.0]))
    np.testing.assert_allclose(accel, [0.1, 0.0, 0.0])        # F / m, m = 27 g
    wind = viz.wind_marker(pos, accel, 0, m_per_mps2=1.0)
    assert wind.points[1].x - wind.points[0].x == pytest.approx(0.1)
    np.testing.assert_array_equal(PLANAR.disturbance_acceleration([0.3, 0.2, 0.027]), [0.3, 0, 0])
    path = viz.state_path_msg(np.array([x, hover_state()]), 0, PERIOD_NS, QUAD)
    assert path.poses[0].pose.orientation.z == pytest.approx(math.sin(yaw / 2))
    assert conv.time_to_ns(path.poses[1].header.stamp) == PERIOD_NS


@pytest.mark.nodes
def test_the_markers_node_draws_the_quad3d_vehicle_and_its_wind(harness):
    h = harness
    stub = QuadStub(h.node, n_steps=25)
    vehicles: list = []
    winds: list = []
    h.node.create_subscription(MarkerArray, topics.VEHICLE_MARKERS, vehicles.append, BUFFERED)
    h.node.create_subscription(Marker, topics.WIND_MARKER, winds.append, BUFFERED)
    errors: list = []
    h.node.create_subscription(Vector3Stamped, topics.TRACKING_ERROR, errors.append, BUFFERED)

    h.stack.start('viz', 'viz_node.py', ros_args({'plant': 'quad3d', 'wait_output_subscribers': 1}))
    h.start('sim', 'sim_node.py', {**QUAD_SIM, 'mode': 'lockstep', 'duration_s': 0.5,
                                   'wait_subscribers': 1, 'wait_applied_subscribers': 2,
                                   'wait_output_subscribers': 1, 'wait_truth_subscribers': 2})
    h.wait_for(lambda: stub.episode, 120.0, 'the episode announcement')
    h.wait_matched(stub.pub_ref)   # the viewer takes the references from the first one
    stub.open_gate()
    h.wait_for(lambda: len(vehicles) == 25 and len(winds) == 25, 60.0,
               lambda: f'25 vehicle and wind markers ({len(vehicles)}, {len(winds)})')
    last = vehicles[-1]
    assert len(last.markers) == 9 and last.markers[0].type == Marker.CUBE
    truth = stub.truth[24]   # the vehicle of step 24 is drawn at the true state of step 24
    body = last.markers[0].pose.position
    assert (body.x, body.y, body.z) == tuple(float(v) for v in truth[:3])
    w = stub.wrench[24]
    arrow = winds[-1].points
    np.testing.assert_allclose([arrow[1].x - arrow[0].x, arrow[1].y - arrow[0].y],
                               0.3 * w[:2] / QUAD.params.mass_kg, rtol=1e-12)
    h.wait_for(lambda: len(errors) == 25, 20.0, lambda: f'25 tracking errors ({len(errors)})')
    e = errors[-1].vector   # p - p_ref of the true state
    assert (e.x, e.y, e.z) == (float(truth[0]), float(truth[1]), float(truth[2]) - 1.0)


@pytest.mark.nodes
def test_the_controller_and_the_learner_never_read_the_ground_truth(harness):
    """A t2s episode with the real controller and learner: both read the state topic, neither
    subscribes to the true state (only metrics, recorder and viewer do)."""
    h = harness
    watch = Watch.on(h.node)
    h.start('controller', 'controller_node.py', {'method': 't2s', 'mode': 'lockstep'})
    h.start('learner', 'learner_node.py', {'method': 't2s'})
    # the watch hears both from step 0 on: the simulator starts once it has matched them
    subs = {s.topic_name: s for s in h.node.subscriptions}
    h.wait_matched(subs[topics.MPC_DIAGNOSTICS], timeout_s=120.0)
    h.wait_matched(subs[topics.LEARNER_DIAGNOSTICS], timeout_s=120.0)
    h.start('sim', 'sim_node.py', {'mode': 'lockstep', 'duration_s': 2.0, 'wait_subscribers': 2,
                                   'wait_applied_subscribers': 1})
    h.wait_for(lambda: watch.mpc_step() >= 20 and watch.learner, 180.0, 'step 20 and an update')

    def readers(topic: str) -> set[str]:
        return {info.node_name for info in h.node.get_subscriptions_info_by_topic(topic)}

    # the graph as this node has discovered it: every node's endpoints are in once it sees both
    # readers of the state and the simulator's publisher of the truth
    h.wait_for(lambda: {'controller_node', 'learner_node'} <= readers(topics.STATE)
               and h.node.count_publishers(topics.GROUND_TRUTH) == 1, 60.0,
               'the state readers and the publisher of the truth in the graph')
    assert readers(topics.GROUND_TRUTH) == set()
    h.wait_for(lambda: watch.done, 120.0, 'the end of the episode')


@pytest.mark.wallclock
@pytest.mark.nodes
def test_lockstep_applies_the_failsafe_at_the_timeout_and_discards_the_late_command(harness):
    h = harness
    late_step = 10
    stub = QuadStub(h.node, late_step=late_step, n_steps=30)
    h.start('sim', 'sim_node.py', {**QUAD_SIM, 'mode': 'lockstep', 'duration_s': 0.6,
                                   'command_timeout_s': 0.3, 'wait_subscribers': 1,
                                   'wait_output_subscribers': 1})
    h.wait_for(lambda: stub.episode, 120.0, 'the episode announcement')
    stub.open_gate()
    h.wait_for(lambda: stub.status.get('done') == 'true' and len(stub.applied) == 30, 60.0,
               'the end of the episode')
    status = stub.status
    assert (status['timeouts'], status['deadline_misses'], status['late_discarded']) == ('1', '1', '1')
    np.testing.assert_array_equal(stub.applied[late_step], QUAD.u_hover)   # the failsafe
    assert not any(np.array_equal(u, QUAD.u_hover + 0.01) for u in stub.applied.values())


def test_the_bag_writer_stores_the_wrench_schema_so_independent_readers_decode_it(tmp_path):
    text = msgdefs.schema_text('geometry_msgs/msg/WrenchStamped')
    nested = [ln[5:] for ln in text.splitlines() if ln.startswith('MSG: ')]
    assert nested == ['geometry_msgs/Wrench', 'geometry_msgs/Vector3', 'std_msgs/Header',
                      'builtin_interfaces/Time']
    w = np.array([0.01, -0.02, 0.003, 1e-5, -2e-5, 3e-6])
    path = tmp_path / 'wrench.mcap'
    writer = BagWriter(path)
    for k in range(3):
        msg = conv.wrench_to_msg(w * (k + 1), k * PERIOD_NS)
        writer.write(topics.DISTURBANCE_WRENCH, 'geometry_msgs/msg/WrenchStamped',
                     serialize_message(msg), k * PERIOD_NS + 1)
    writer.close()
    decoded = read_messages(path)[topics.DISTURBANCE_WRENCH]
    assert [lm.msg.wrench.torque.y for lm in decoded] == [w[4] * (k + 1) for k in range(3)]
    with AnyReader([path]) as reader:
        got = [reader.deserialize(raw, c.msgtype).wrench.force.x for c, _, raw in reader.messages()]
    assert got == [w[0] * (k + 1) for k in range(3)]
