"""Serialized per-step messages (t2s_common.ros.wire, conversions.*_to_wire / wire_to_*): the very
bytes rclpy writes, and the same verdicts as the message conversions on anything else."""
import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from t2s_common.ros import conversions as conv
from t2s_common.ros.cdr import cdr_layout, without_padding
from t2s_common.ros.wire import FixedWire, encode_diagnostics


def padding_positions(msg) -> set[int]:
    return cdr_layout(msg)[1]

RNG = np.random.default_rng(7)
STAMPS = [0, 20_000_000, 3_020_000_000, 2**31 * 1_000_000_000 - 20_000_000]


def same(wire: bytes, msg) -> bool:
    """``wire`` is rclpy's serialization of ``msg`` byte for byte, except in the alignment padding
    (uninitialised in rclpy's) and what rclpy's buffer may have beyond the message's CDR size, and
    rclpy reads ``msg`` back from it."""
    size, pads = cdr_layout(msg)
    return (len(wire) == size
            and without_padding(wire, pads) == without_padding(serialize_message(msg)[:size], pads)
            and deserialize_message(wire, type(msg)) == msg)


@pytest.mark.parametrize('stamp_ns', STAMPS)
def test_every_encoder_writes_rclpys_bytes(stamp_ns):
    for _ in range(20):
        x = RNG.normal(size=6) * 3
        u = RNG.uniform(-1, 10, size=2)
        a, b, c = RNG.normal(size=3)
        assert same(conv.state_to_wire(x, stamp_ns), conv.state_to_msg(x, stamp_ns))
        assert same(conv.command_to_wire(u, stamp_ns), conv.command_to_msg(u, stamp_ns))
        assert same(conv.point_to_wire(a, b, stamp_ns), conv.point_msg(a, b, stamp_ns))
        assert same(conv.disturbance_to_wire(a, b, c, stamp_ns),
                    conv.disturbance_msg(a, b, c, stamp_ns))
    assert same(conv.clock_to_wire(stamp_ns), conv.clock_msg(stamp_ns))


def test_the_padding_is_where_cdr_aligns():
    # PointStamped: header (stamp 8 bytes, frame_id 'world': 4 + 6 -> data offset 18), then the
    # doubles aligned to 8: padding at data offsets 18..23, i.e. bytes 22..27
    assert padding_positions(conv.point_msg(0.0, 0.0, 0)) == set(range(22, 28))
    # DiagnosticArray: the level byte at data offset 16 (after stamp, '' frame id, count), then
    # the name string aligned to 4: padding at data 17..19
    # DiagnosticArray: stamp, '' frame id (data 8..13), 3 bytes to the status count (16..20),
    # the level byte (20), 3 bytes to the name 'n' (24..30), 2 to the message '' (32..37), 3 to
    # the hardware id 't2s' (40..48), then the values count
    assert padding_positions(conv.diagnostics_msg('n', {}, 0)) == {
        4 + i for i in (13, 14, 15, 21, 22, 23, 30, 31, 37, 38, 39)}


@pytest.mark.parametrize('values, level, message', [
    ({}, 0, ''),
    ({'step': 5, 'resolved': False, 'solve_ms': 0.123456789, 'qp_status': 'SUCCESS'}, 0, ''),
    ({'a': '', 'bb': 'x' * 3, 'ccc': 'é ü', 'dddd': 1.5e-300}, 2, 'MPC failed: Ω'),
    ({f'k{i}': 'v' * i for i in range(17)}, 1, 'a' * 7),
])
def test_diagnostics_are_rclpys_bytes_for_any_string_lengths(values, level, message):
    for stamp in STAMPS:
        wire = conv.diagnostics_to_wire('t2s_controller', values, stamp, level=level, message=message)
        assert same(wire, conv.diagnostics_msg('t2s_controller', values, stamp, level=level,
                                               message=message))
        back = deserialize_message(wire, DiagnosticArray)
        assert conv.diagnostics_to_dict(back) == {k: conv._fmt(v) for k, v in values.items()}


def test_decoding_is_the_inverse_and_matches_the_message_conversion():
    for stamp in STAMPS:
        x = RNG.normal(size=6)
        got, got_stamp = conv.wire_to_state(conv.state_to_wire(x, stamp))
        want, want_stamp = conv.msg_to_state(conv.state_to_msg(x, stamp))
        assert got_stamp == want_stamp == stamp and np.array_equal(got, want)
        u = RNG.uniform(0, 10, size=2)
        got_u, got_stamp = conv.wire_to_command(conv.command_to_wire(u, stamp))
        assert np.array_equal(got_u, u) and got_stamp == stamp


def _odometry(frame='world', covariance=0.0, nan=False) -> bytes:
    msg = conv.state_to_msg(np.zeros(6), 40_000_000)
    msg.header.frame_id = frame
    msg.pose.covariance[0] = covariance
    if nan:
        msg.twist.twist.linear.x = math.nan
    return serialize_message(msg)


def test_other_layouts_fall_back_to_rclpy_and_keep_the_verdicts():
    # a foreign but valid state (a non-zero covariance): accepted through the slow path
    x, stamp = conv.wire_to_state(_odometry(covariance=0.5))
    assert stamp == 40_000_000 and np.array_equal(x, np.zeros(6))
    with pytest.raises(ValueError, match='frame_id'):
        conv.wire_to_state(_odometry(frame='map'))
    with pytest.raises(ValueError, match='NaN'):
        conv.wire_to_state(_odometry(nan=True))
    with pytest.raises(ValueError, match='undecodable Odometry'):
        conv.wire_to_state(b'\x00\x01\x00\x00garbage')
    three = JointState(name=['T1', 'T2', 'T3'], effort=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='3 efforts'):
        conv.wire_to_command(serialize_message(three))
    unnamed = JointState(effort=[1.0, 2.0])          # no names: accepted, as by msg_to_command
    assert np.array_equal(conv.wire_to_command(serialize_message(unnamed))[0], [1.0, 2.0])
    with pytest.raises(ValueError, match='NaN'):
        conv.wire_to_command(conv.command_to_wire(np.array([1.0, math.inf]), 0))
    with pytest.raises(ValueError, match='names'):
        conv.wire_to_command(serialize_message(JointState(name=['a', 'b'], effort=[1.0, 2.0])))


def test_fixed_wire_refuses_fields_that_are_not_fixed_size_numbers():
    with pytest.raises(ValueError, match='cannot hold'):
        FixedWire(Odometry(), [('header.frame_id', 'i')])         # a string
    with pytest.raises(ValueError, match='not one 4-byte number'):
        FixedWire(Odometry(), [('pose.pose.position.x', 'i')])   # a double is not an int32
    with pytest.raises(ValueError, match='cannot hold'):
        FixedWire(JointState(), [('effort[0]', 'd')])             # no such element
    wire = FixedWire(conv.state_to_msg(np.zeros(6), 0), [('pose.pose.position.x', 'd')])
    assert wire.decode(serialize_message(conv.state_to_msg(np.ones(6), 0))) is None  # other values


def test_encode_diagnostics_with_a_frame_id_and_hardware_id():
    msg = conv.diagnostics_msg('n', {'k': 'v'}, 5, level=1, message='m')
    msg.header.frame_id = 'abc'
    assert same(encode_diagnostics('n', {'k': 'v'}, 0, 5, 1, 'm', 't2s', 'abc'), msg)


def test_decoding_ignores_the_padding_of_the_sender():
    msg = conv.point_msg(1.0, 2.0, 0)
    wire = bytearray(conv.state_to_wire(np.arange(6.0), 40_000_000))
    for i in padding_positions(conv.state_to_msg(np.arange(6.0), 40_000_000)):
        wire[i] = 0xAB                               # what another serializer left there
    assert conv._state_wire().decode(bytes(wire)) is not None    # the fast path still
    assert np.array_equal(conv.wire_to_state(bytes(wire))[0], np.arange(6.0))
    assert msg.point.x == 1.0


def test_the_stack_messages_have_their_exact_cdr_size():
    # data: stamp 8 + '' 5 -> 13, pad to 16, names 4 + 'T1' 7 + pad 1 + 'T2' 7 -> 35, pad to 36,
    # position and velocity counts -> 44, effort count -> 48 (8-aligned), two doubles -> 64; + 4
    assert len(conv.command_to_wire(np.zeros(2), 0)) == 68
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    for wire, name in ((conv.command_to_wire(np.array([1.0, 2.0]), 20_000_000), 'sensor_msgs/msg/JointState'),
                       (conv.state_to_wire(np.arange(6.0), 0), 'nav_msgs/msg/Odometry'),
                       (conv.point_to_wire(1.0, 2.0, 0), 'geometry_msgs/msg/PointStamped'),
                       (conv.disturbance_to_wire(1.0, 2.0, 3.0, 0), 'geometry_msgs/msg/Vector3Stamped'),
                       (conv.clock_to_wire(5), 'rosgraph_msgs/msg/Clock'),
                       (conv.diagnostics_to_wire('n', {'a': 1}, 0), 'diagnostic_msgs/msg/DiagnosticArray')):
        store.deserialize_cdr(wire, name)   # rosbags checks the size exactly
