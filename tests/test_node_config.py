"""Node parameter tables vs. config/<node>.yaml, parameter validation, and the message conversions.

No ROS runtime: only the parameter tables (importing the node modules) and the message classes.
"""
from __future__ import annotations

import array
import importlib
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray

from t2s_common.core import topics
from t2s_common.core.methods import load_method
from t2s_common.core.weights import WeightSet
from t2s_common.plants.planar_model import NX, StateIdx, as_transmitted
from t2s_common.ros import conversions as conv
from t2s_common.ros.managed import EPISODE_KEYS, episode_to_msg, follows, msg_to_episode
from t2s_common.ros.params import ParameterError, defaults, validate
from t2s_controller.controller_node_params import PARAMS as CONTROLLER_PARAMS
from t2s_controller.controller_node_params import episode_params
from t2s_sim.sim_node import PARAMS as SIM_PARAMS

SRC = Path(__file__).resolve().parents[1] / 'ros2_ws' / 'src'
#: node name -> (package, module holding PARAMS)
NODES = {
    'sim_node': ('t2s_sim', 't2s_sim.sim_node'),
    'controller_node': ('t2s_controller', 't2s_controller.controller_node_params'),
    'learner_node': ('t2s_learner', 't2s_learner.learner_node'),
    'estimator_node': ('t2s_controller', 't2s_controller.estimator_node'),
}


def params_of(node: str):
    return importlib.import_module(NODES[node][1]).PARAMS


def yaml_path(node: str) -> Path:
    return SRC / NODES[node][0] / 'config' / f'{node}.yaml'


def yaml_params(node: str) -> dict:
    doc = yaml.safe_load(yaml_path(node).read_text())
    assert list(doc) == [node], f'{yaml_path(node)} must hold exactly "{node}: ros__parameters:"'
    assert list(doc[node]) == ['ros__parameters']
    return doc[node]['ros__parameters']


def same_value(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


# ------------------------------------------------------------------------------ YAML == table
@pytest.mark.parametrize('node', list(NODES))
def test_yaml_lists_exactly_the_declared_parameters(node):
    # scripts/update_node_configs.py rewrites the YAMLs from the tables.
    table = defaults(params_of(node))
    assert sorted(yaml_params(node)) == sorted(table)


@pytest.mark.parametrize('node', list(NODES))
def test_yaml_values_equal_the_declared_defaults(node):
    table = defaults(params_of(node))
    values = yaml_params(node)
    unknown = sorted(set(values) - set(table))
    assert not unknown, f'{yaml_path(node)} sets undeclared parameters {unknown}'
    for name, value in values.items():
        default = table[name]
        # A params file must carry the declared type too (ROS refuses 1 for a double parameter).
        assert type(value) is type(default), (name, value, default)
        assert same_value(value, default), (name, value, default)


@pytest.mark.parametrize('node', list(NODES))
def test_yaml_comments_are_the_descriptions(node):
    """Each YAML entry is preceded by a comment line that is its declared description."""
    descriptions = {s.name: s.description for s in params_of(node)}
    lines = yaml_path(node).read_text().splitlines()
    seen = 0
    for prev, line in zip(lines, lines[1:]):
        m = re.match(r'^\s{4}(\w+):', line)
        if not m or m.group(1) not in descriptions:
            continue
        seen += 1
        assert prev.strip() == f'# {descriptions[m.group(1)]}', (node, m.group(1))
    assert seen == len(yaml_params(node))


@pytest.mark.parametrize('node', list(NODES))
def test_every_parameter_has_a_description_and_a_valid_default(node):
    specs = params_of(node)
    names = [s.name for s in specs]
    assert len(names) == len(set(names)), 'duplicate parameter names'
    for spec in specs:
        assert isinstance(spec.description, str) and spec.description.strip(), spec.name
    validate(specs, defaults(specs))  # the defaults pass their own checks


# Out-of-range values, one per checked parameter (every check that can reject something).
BAD_VALUES = {
    'sim_node': {
        'mode': 'paused', 'duration_s': 0.0, 'physics_rate_hz': -250.0, 'control_rate_hz': 0.0,
        'seed': -1, 'task': 'loop', 'disturbance': 'wind', 'protocol': 'huge', 'amplitude': -0.3,
        'period_s': 0.0, 'noise_std': -1e-3, 'wait_subscribers': -1,
        'wait_applied_subscribers': -1, 'wait_output_subscribers': -1,
        'wait_truth_subscribers': -1, 'wait_disturbance_subscribers': -1,
        'startup_timeout_s': 0.0, 'command_timeout_s': -2.0,
        'resend_period_s': 0.0, 'max_timeouts': 0, 'hold_steps': 0, 'slope': None,
        'thrust_min_n': -0.1, 'thrust_max_n': 0.0, 'cpu_mask': -1, 'realtime_priority': 100, 'nice': 20,
        'lock_memory': None, 'gc_freeze': None, 'rephase_after_s': -0.005, 'stall_grace_s': -0.01,
        'autostart': None,
    },
    'controller_node': {
        'method': 'bogus', 'task': 'loop', 'mode': 'async', 'duration_s': -20.0,
        'control_rate_hz': 0.0, 'horizon_steps': 0, 'horizon_s': -1.0, 'qp_solver': 'gurobi',
        'init_iterations': 0, 'weight_timeout_s': 0.0, 'wait_output_subscribers': -1,
        'disturbance': 'wind', 'protocol': 'x',
        'amplitude': -1.0, 'period_s': -2.0, 'slope': None,
        'resync_after_s': 0.0, 'resolve_within_periods': 0.0, 'thrust_min_n': -0.1,
        'thrust_max_n': 0.0, 'cpu_mask': -4,
        'realtime_priority': -1, 'nice': -21, 'lock_memory': None, 'gc_freeze': None,
        'autostart': None, 'publish_paths': None,
        # safety gate and nominal fallback (t2s_controller.safety)
        'safety_gate': 'yes', 'gate_max_linear_mps2': 0.0, 'gate_max_angular_radps2': -1.0,
        'gate_margin_mps2': -0.1, 'gate_margin_ratio': -0.5, 'gate_window': 0,
        'gate_min_samples': 0, 'gate_max_version_jump': 0, 'fallback_qp_failures': 0,
        'fallback_error_growth_m': 0.0, 'fallback_enabled': 'no',
        # the plant and the MPC weights
        'plant': 'hexacopter', 'measurement_delay_steps': -2, 'q_diag': '1,x', 'r_diag': '-1,1',
        'state_source': 'gps',
    },
    'estimator_node': {
        'plant': 'hexacopter', 'control_rate_hz': -50.0, 'delay_steps': -2,
        'measurement_std': '0.1,x', 'measurement_time_constant_s': -0.1, 'process_std': '-1',
        'disturbance_std': 'a', 'initial_std': '1,,2', 'initial_disturbance_std': '-0.5',
        'wait_output_subscribers': -1, 'publish_disturbance': None,
        'wait_disturbance_subscribers': -1, 'cpu_mask': -2, 'realtime_priority': 1000,
        'nice': 99, 'lock_memory': None, 'gc_freeze': None, 'autostart': None,
    },
    'learner_node': {
        'method': 'nominal', 'seed': -42, 'control_rate_hz': -50.0, 'buffer_capacity': 0,
        'torch_threads': 0, 'wait_output_subscribers': -1, 'version_offset': -1,
        'gap_timeout_s': 0.0, 'cpu_mask': -2, 'realtime_priority': 1000, 'nice': -100,
        'lock_memory': None, 'gc_freeze': None, 'autostart': None, 'state_source': 'gps',
        'jacobian_penalty': -0.1, 'input_jacobian_penalty': -1e-3,
    },
}
#: Parameters whose check accepts every number (listed with None above): documented, not forgotten.
UNCHECKED = {'slope', 'lock_memory', 'gc_freeze', 'autostart', 'publish_paths', 'publish_disturbance'}
# the simulator's plant parameters: the quad3d effect switches are booleans
UNCHECKED |= {'rotor_drag', 'motor_lag', 'motor_gain_error', 'thrust_noise', 'measurement_noise',
              'ground'}
BAD_VALUES['sim_node'].update({
    'plant': 'hexacopter', 'measurement_delay_steps': -1, 'rotor_drag': None, 'motor_lag': None,
    'motor_gain_error': None, 'thrust_noise': None, 'measurement_noise': None, 'ground': None,
    'touchdown_speed_mps': 0.0, 'max_tilt_deg': -90.0, 'geofence_m': 0.0})
# the learner's plant parameters ('' and -1 follow the episode)
BAD_VALUES['learner_node'].update({'plant': 'hexacopter', 'measurement_delay_steps': -2})


@pytest.mark.parametrize('node', list(NODES))
def test_bad_values_cover_every_checked_parameter(node):
    specs = params_of(node)
    assert set(BAD_VALUES[node]) == {s.name for s in specs}
    for spec in specs:
        if BAD_VALUES[node][spec.name] is None:
            assert spec.name in UNCHECKED


@pytest.mark.parametrize('node, name', [(n, p) for n, table in BAD_VALUES.items()
                                        for p, v in table.items() if v is not None])
def test_validate_rejects_an_out_of_range_value_naming_it(node, name):
    specs = params_of(node)
    values = {**defaults(specs), name: BAD_VALUES[node][name]}
    with pytest.raises(ParameterError, match=re.escape(f"parameter '{name}'")) as err:
        validate(specs, values)
    assert repr(BAD_VALUES[node][name]) in str(err.value)


def test_nan_means_protocol_default_where_allowed():
    specs = params_of('sim_node')
    validate(specs, {**defaults(specs), 'amplitude': float('nan'), 'period_s': float('nan')})


# ------------------------------------------------------------------------------ state
def test_stamp_conversions():
    t = conv.ns_to_time(1_234_567_890_123)
    assert (t.sec, t.nanosec) == (1234, 567_890_123)
    assert conv.time_to_ns(t) == 1_234_567_890_123
    assert conv.time_to_ns(conv.ns_to_time(0)) == 0
    assert conv.time_to_ns(conv.clock_to_msg(20_000_000).clock) == 20_000_000


def test_state_round_trip_through_odometry():
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.uniform(-3.0, 3.0, NX)
        stamp = int(rng.integers(0, 10**12))
        msg = conv.state_to_msg(x, stamp)
        assert msg.header.frame_id == topics.WORLD_FRAME == 'world'
        assert msg.child_frame_id == topics.BODY_FRAME == 'base_link'
        assert conv.time_to_ns(msg.header.stamp) == stamp
        assert msg.pose.pose.position.x == x[StateIdx.X]
        assert msg.pose.pose.position.y == 0.0
        assert msg.pose.pose.position.z == x[StateIdx.Z]
        assert msg.twist.twist.linear.x == x[StateIdx.VX]
        assert msg.twist.twist.linear.z == x[StateIdx.VZ]
        assert msg.twist.twist.angular.y == x[StateIdx.VPHI]
        back, back_stamp = conv.msg_to_state(deserialize_message(serialize_message(msg), Odometry))
        assert back_stamp == stamp
        np.testing.assert_allclose(back, x, rtol=0, atol=1e-12)
        # Exactly what the ROS-free loop assumes a receiver sees.
        np.testing.assert_array_equal(back, as_transmitted(x))


@pytest.mark.parametrize('phi', [0.3, -0.3, 1.2, -2.5])
def test_pitch_is_a_right_hand_rotation_about_plus_y(phi):
    q = conv.state_to_msg(np.array([0, 0, 1, 0, phi, 0], dtype=float), 0).pose.pose.orientation
    assert (q.x, q.z) == (0.0, 0.0)
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    assert np.sign(q.y) == np.sign(phi) and q.w > 0
    # Rotate the body z axis by q: it tilts toward +x for phi > 0 (ddx = sin(phi) T / m).
    x, y, z, w = q.x, q.y, q.z, q.w
    body_z = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(body_z, [math.sin(phi), 0.0, math.cos(phi)], atol=1e-12)


def test_state_rejects_nan_and_wrong_frame():
    x = np.array([0.1, 0.2, 1.0, 0.0, 0.1, 0.0])
    for idx in StateIdx:
        bad = x.copy()
        bad[idx] = np.nan
        with pytest.raises(ValueError, match='NaN'):
            conv.msg_to_state(conv.state_to_msg(bad, 0))
    msg = conv.state_to_msg(x, 0)
    msg.pose.pose.orientation.x = float('inf')
    with pytest.raises(ValueError):
        conv.msg_to_state(msg)
    msg = conv.state_to_msg(x, 0)
    msg.header.frame_id = 'map'
    with pytest.raises(ValueError, match='frame'):
        conv.msg_to_state(msg)


# ------------------------------------------------------------------------------ command
def test_command_round_trip_through_joint_state():
    u = np.array([0.0712345678901, 0.2967])
    msg = conv.command_to_msg(u, 40_000_000)
    assert list(msg.name) == ['T1', 'T2']
    assert list(msg.effort) == [u[0], u[1]]
    assert conv.time_to_ns(msg.header.stamp) == 40_000_000
    back, stamp = conv.msg_to_command(deserialize_message(serialize_message(msg), JointState))
    np.testing.assert_array_equal(back, u)
    assert stamp == 40_000_000
    unnamed = JointState(effort=[0.1, 0.2])                   # names are optional
    np.testing.assert_array_equal(conv.msg_to_command(unnamed)[0], [0.1, 0.2])


@pytest.mark.parametrize('effort, names, match', [
    ([0.1], ['T1', 'T2'], 'efforts'),
    ([0.1, 0.1, 0.1], ['T1', 'T2', 'T3'], 'efforts'),
    ([], [], 'efforts'),
    ([0.1, float('nan')], ['T1', 'T2'], 'NaN'),
    ([float('inf'), 0.1], ['T1', 'T2'], 'NaN'),
    ([0.1, 0.2], ['T2', 'T1'], 'names'),
])
def test_command_rejects_wrong_size_nan_and_wrong_names(effort, names, match):
    with pytest.raises(ValueError, match=match):
        conv.msg_to_command(JointState(name=names, effort=effort))


# ------------------------------------------------------------------------------ weights
@pytest.fixture(scope='module')
def spec():
    return load_method('t2s').network


@pytest.mark.parametrize('set_name', ['fast', 'slow'])
def test_weights_round_trip_through_float32_multiarray(spec, set_name):
    theta = np.random.default_rng(1).normal(0, 1, spec.n_params).astype(np.float32)
    ws = WeightSet.from_params(spec, set_name, theta, version=7, step=69, method='t2s')
    msg = conv.weights_to_msg(ws)
    header = msg.layout.dim[0]
    assert header.label == (f't2s_weights;set={set_name};version=7;step=69;method=t2s;'
                            f'arch={spec.arch_hash()}')
    assert header.size == header.stride == ws.data.size == len(msg.data)
    offset = 0
    for dim, (name, shape) in zip(msg.layout.dim[1:], spec.set_layout(set_name)):
        assert dim.label == f"{name}:{'x'.join(map(str, shape))}"
        assert (dim.size, dim.stride) == (math.prod(shape), offset)
        offset += dim.size
    assert len(msg.layout.dim) == 1 + len(spec.set_layout(set_name))
    for received in (msg, deserialize_message(serialize_message(msg), Float32MultiArray)):
        back = conv.msg_to_weights(received)
        assert (back.set_name, back.version, back.step, back.method, back.arch) == \
            (set_name, 7, 69, 't2s', spec.arch_hash())
        assert back.tensors == ws.tensors
        assert back.data.dtype == np.float32
        np.testing.assert_array_equal(back.data, theta[spec.set_slices()[set_name]])


def _weights_msg(spec) -> Float32MultiArray:
    theta = np.zeros(spec.n_params, dtype=np.float32)
    return conv.weights_to_msg(WeightSet.from_params(spec, 'fast', theta, 1, 0, 't2s'))


def test_weights_reject_a_malformed_layout(spec):
    msg = _weights_msg(spec)
    msg.layout.data_offset = 3
    with pytest.raises(ValueError, match='data_offset'):
        conv.msg_to_weights(msg)
    msg = _weights_msg(spec)
    msg.data = array.array('f', list(msg.data)[:-1])          # one float short
    with pytest.raises(ValueError):
        conv.msg_to_weights(msg)
    msg = _weights_msg(spec)
    msg.layout.dim[0].label = 'weights;set=fast'
    with pytest.raises(ValueError, match='header'):
        conv.msg_to_weights(msg)
    msg = _weights_msg(spec)
    msg.layout.dim[2].stride += 1                             # tensor offset inconsistent
    with pytest.raises(ValueError, match='inconsistent'):
        conv.msg_to_weights(msg)
    msg = _weights_msg(spec)
    msg.layout.dim = []
    with pytest.raises(ValueError):
        conv.msg_to_weights(msg)


# ------------------------------------------------------------------------------ others
def test_diagnostics_round_trip():
    values = {'step': 12, 'solve_ms': 1.25, 'done': True, 'ok': False, 'reason': 'duration_reached',
              'qp_status': ''}
    msg = conv.diagnostics_to_msg('t2s_sim', values, 240_000_000, level=2, message='episode ended')
    msg = deserialize_message(serialize_message(msg), DiagnosticArray)
    assert len(msg.status) == 1
    status = msg.status[0]
    assert (status.name, status.message, status.level) == ('t2s_sim', 'episode ended', bytes([2]))
    assert conv.time_to_ns(msg.header.stamp) == 240_000_000
    assert conv.diagnostics_to_dict(msg) == {'step': '12', 'solve_ms': '1.25', 'done': 'true',
                                             'ok': 'false', 'reason': 'duration_reached',
                                             'qp_status': ''}
    assert float(conv.diagnostics_to_dict(conv.diagnostics_to_msg('x', {'v': 0.1 + 0.2}, 0))['v']) \
        == 0.1 + 0.2                                          # floats survive exactly
    assert conv.diagnostics_to_dict(DiagnosticArray()) == {}


def test_reference_and_disturbance_messages():
    p = conv.point_to_msg(0.5, 1.25, 60_000_000)
    assert (p.point.x, p.point.y, p.point.z) == (0.5, 0.0, 1.25)
    assert p.header.frame_id == 'world' and conv.time_to_ns(p.header.stamp) == 60_000_000
    d = conv.disturbance_to_msg(0.31, 0.3, 0.027, 80_000_000)
    assert (d.vector.x, d.vector.y, d.vector.z) == (0.31, 0.3, 0.027)
    assert conv.time_to_ns(d.header.stamp) == 80_000_000
    assert isinstance(conv.ns_to_time(5), Time)


# ------------------------------------------------------------------------------ the episode
def test_the_episode_announcement_round_trips_and_is_followed_unless_overridden():
    sim = {**defaults(SIM_PARAMS), 'duration_s': 60.0, 'task': 'circle', 'seed': 7,
           'disturbance': 'linear', 'slope': 0.5}
    episode = msg_to_episode(episode_to_msg(sim))
    assert set(episode) == set(EPISODE_KEYS)
    assert episode['duration_s'] == 60.0 and episode['seed'] == 7 and math.isnan(episode['amplitude'])
    ctrl = defaults(CONTROLLER_PARAMS)
    followed = episode_params(ctrl, episode)
    assert (followed['duration_s'], followed['task'], followed['mode'], followed['disturbance'],
            followed['slope'], followed['control_rate_hz']) == (60.0, 'circle', 'lockstep',
                                                                'linear', 0.5, 50.0)
    overridden = episode_params({**ctrl, 'task': 'figure8', 'disturbance': 'periodic'}, episode)
    assert overridden['task'] == 'figure8' and overridden['duration_s'] == 60.0
    assert overridden['disturbance'] == 'periodic' and math.isnan(overridden['slope'])
    assert follows('') and follows(-1) and follows(float('nan')) and not follows(0)
    with pytest.raises(ValueError, match='without'):
        msg_to_episode(type(episode_to_msg(sim))(data='{"seed": 1}'))


def test_a_refilled_message_equals_a_new_one():
    x, y = np.arange(6.0) * 0.1, np.arange(6.0)[::-1] * 0.2
    for build in (lambda v, t, m=None: conv.state_to_msg(v, t, m),
                  lambda v, t, m=None: conv.command_to_msg(v[:2], t, m),
                  lambda v, t, m=None: conv.point_to_msg(v[0], v[1], t, m),
                  lambda v, t, m=None: conv.disturbance_to_msg(v[0], v[1], v[2], t, m),
                  lambda v, t, m=None: conv.clock_to_msg(t, m),
                  lambda v, t, m=None: conv.diagnostics_to_msg('n', {'a': v[0], 'b': 'x'}, t,
                                                               msg=m)):
        reused = build(x, 20_000_000)
        assert build(y, 1_020_000_000, reused) is reused
        assert reused == build(y, 1_020_000_000)
    diag = conv.diagnostics_to_msg('n', {'a': 1}, 0)
    other = conv.diagnostics_to_msg('n', {'a': 1, 'b': 2}, 0, msg=diag)   # other keys: a new one
    assert other is not diag and conv.diagnostics_to_dict(other) == {'a': '1', 'b': '2'}
