"""ROS-free tests of the MCAP tools: schema texts, writing, independent reading, recovery, episodes.

Messages are serialized with ``rclpy.serialization.serialize_message`` (no ``rclpy.init``), the
files are read back with ``mcap_ros2`` and with the independent ``rosbags`` package.
"""
from __future__ import annotations

import array
import functools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import PointStamped, Vector3Stamped  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2._dynamic import serialize_dynamic  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import get_types_from_msg  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray, MultiArrayDimension  # noqa: E402

from t2s_common.core import topics as T  # noqa: E402
from t2s_tools.bag import msgdefs  # noqa: E402
from t2s_tools.bag.analysis import summarize  # noqa: E402
from t2s_tools.bag.reader import episode_from_log, iter_log_messages, read_messages  # noqa: E402
from t2s_tools.bag.writer import (  # noqa: E402
    BagWriter,
    parse_qos_profiles,
    qos_profile_dict,
    qos_profiles_yaml,
    recover,
)
from t2s_tools.figures.experiment import episode_series  # noqa: E402
from t2s_tools.figures.run import plot_run  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SEP = '=' * 80
DT_NS = 20_000_000


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def stamp(k: int) -> Time:
    ns = k * DT_NS
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


@functools.cache
def _encoder(type_name: str):
    return serialize_dynamic(type_name, msgdefs.schema_text(type_name))[type_name]


class _ByteFieldsAsInts:
    """An rclpy message seen as mcap_ros2's encoder wants it: ``byte`` fields as ints, arrays as
    lists."""

    def __init__(self, msg) -> None:
        self._msg = msg

    def __getattr__(self, name: str):
        value = getattr(self._msg, name)
        if isinstance(value, bytes) and len(value) == 1:
            return value[0]
        if hasattr(value, 'get_fields_and_field_types'):
            return _ByteFieldsAsInts(value)
        if isinstance(value, (np.ndarray, array.array)):
            return value.tolist()
        if isinstance(value, list):
            return [_ByteFieldsAsInts(v) if hasattr(v, 'get_fields_and_field_types') else v
                    for v in value]
        return value


def cdr(msg) -> bytes:
    """Exact CDR bytes (mcap_ros2's encoder; serialize_message() may append slack)."""
    return _encoder(type_name_of(msg))(_ByteFieldsAsInts(msg))


def type_name_of(msg) -> str:
    mod = type(msg).__module__.split('.')
    return f'{mod[0]}/msg/{type(msg).__name__}'


def assert_same(orig, other, path: str = 'msg') -> None:
    """Field-by-field equality of an rclpy message and a decoded one (mcap_ros2 or rosbags)."""
    if hasattr(orig, 'get_fields_and_field_types'):
        for name in orig.get_fields_and_field_types():
            assert_same(getattr(orig, name), getattr(other, name), f'{path}.{name}')
    elif isinstance(orig, (bytes, bytearray)) and len(orig) == 1:  # a ROS 'byte'
        got = other if isinstance(other, (bytes, bytearray)) else bytes([int(other)])
        assert bytes(got) == bytes(orig), path
    elif isinstance(orig, (list, tuple, array.array, np.ndarray)):
        other = list(other.tolist() if hasattr(other, 'tolist') else other)
        orig = list(orig.tolist() if hasattr(orig, 'tolist') else orig)
        assert len(orig) == len(other), path
        for i, (a, b) in enumerate(zip(orig, other)):
            assert_same(a, b, f'{path}[{i}]')
    elif isinstance(orig, float):
        assert float(other) == orig, f'{path}: {other!r} != {orig!r}'
    else:
        assert other == orig, f'{path}: {other!r} != {orig!r}'


def synthetic_messages(n_steps: int, rng: np.random.Generator) -> list[tuple[str, object, int]]:
    """``(topic, message, log_time_ns)`` for a short fake episode of every documented type."""
    out = []
    t0 = 1_700_000_000_000_000_000
    weights = Float32MultiArray()
    weights.layout.dim = [
        MultiArrayDimension(label='t2s_weights;set=fast;version=0;step=-1;method=t2s;arch=ab12',
                            size=6, stride=6),
        MultiArrayDimension(label='l0.weight:2x2', size=4, stride=0),
        MultiArrayDimension(label='l0.bias:2', size=2, stride=4)]
    weights.data = [0.5, -1.25, 2.0, 0.0, 1.0, -0.75]
    out.append((T.WEIGHTS_FAST, weights, t0))
    status = DiagnosticArray()
    status.header.stamp = stamp(0)
    status.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name='t2s_sim', values=[
        KeyValue(key='step', value='0'), KeyValue(key='done', value='false')])]
    out.append((T.SIM_STATUS, status, t0 + 1))
    for k in range(n_steps):
        t = t0 + (k + 1) * DT_NS
        out.append((T.CLOCK, Clock(clock=stamp(k)), t))
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id = stamp(k), 'world'
        odom.child_frame_id = 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.z = rng.normal(size=2).tolist()
        phi = float(rng.uniform(-0.5, 0.5))
        odom.pose.pose.orientation.y = math.sin(phi / 2)
        odom.pose.pose.orientation.w = math.cos(phi / 2)
        odom.twist.twist.linear.x, odom.twist.twist.linear.z, odom.twist.twist.angular.y = \
            rng.normal(size=3).tolist()
        odom.pose.covariance = rng.normal(size=36).tolist()
        out.append((T.STATE, odom, t + 1000))
        ref = PointStamped()
        ref.header.stamp = stamp(k)
        ref.point.x, ref.point.z = rng.normal(size=2).tolist()
        out.append((T.REFERENCE, ref, t + 2000))
        cmd = JointState(name=['T1', 'T2'], effort=rng.uniform(0.05, 0.3, size=2).tolist())
        cmd.header.stamp = stamp(k)
        out.append((T.CMD, cmd, t + 3000))
        dist = Vector3Stamped()
        dist.header.stamp = stamp(k)
        dist.vector.x, dist.vector.y, dist.vector.z = float(rng.normal()), 0.25, 0.027
        out.append((T.DISTURBANCE, dist, t + 4000))
        diag = DiagnosticArray()
        diag.header.stamp = stamp(k)
        diag.status = [DiagnosticStatus(name='t2s_mpc', values=[
            KeyValue(key='step', value=str(k)), KeyValue(key='solve_ms', value=f'{2 + k % 7}.5'),
            KeyValue(key='status', value='ok')])]
        out.append((T.MPC_DIAGNOSTICS, diag, t + 5000))
    return out


def write_bag(path: Path, messages, **kw) -> BagWriter:
    writer = BagWriter(path, **kw)
    for topic, msg, t in messages:
        writer.write(topic, type_name_of(msg), cdr(msg), t, t - 500)
    writer.close()
    return writer


# ------------------------------------------------------------------------------------------------
# schema texts
# ------------------------------------------------------------------------------------------------
def test_odometry_schema_has_nested_definitions_in_rosbag2_format():
    text = msgdefs.schema_text('nav_msgs/msg/Odometry')
    root = msgdefs.msg_text('nav_msgs/msg/Odometry')
    assert text.startswith(root)
    nested = ['geometry_msgs/PoseWithCovariance', 'geometry_msgs/Pose', 'geometry_msgs/Point',
              'geometry_msgs/Quaternion', 'geometry_msgs/TwistWithCovariance',
              'geometry_msgs/Twist', 'geometry_msgs/Vector3', 'std_msgs/Header',
              'builtin_interfaces/Time']
    headers = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
    assert headers == nested  # each once, depth first, siblings sorted like rosbag2
    for name in nested:
        block = f'\n{SEP}\nMSG: {name}\n{msgdefs.msg_text(name)}'
        assert block in text
    assert text.count(SEP) == len(nested)
    assert all(len(line) == 80 for line in text.splitlines() if line.startswith('='))
    parts = msgdefs.split_schema(text)
    assert parts['<root>'] == root and set(parts) == {'<root>', *nested}
    # declaration order on request
    first_use = msgdefs.schema_text('nav_msgs/Odometry', order='first_use')
    assert [ln[5:] for ln in first_use.splitlines() if ln.startswith('MSG: ')][:2] == \
        ['std_msgs/Header', 'builtin_interfaces/Time']
    # both independent parsers accept it
    from mcap_ros2._dynamic import generate_dynamic
    assert 'nav_msgs/msg/Odometry' in generate_dynamic('nav_msgs/msg/Odometry', text)
    assert 'nav_msgs/msg/Odometry' in get_types_from_msg(text, 'nav_msgs/msg/Odometry')


def test_dependency_parsing_handles_arrays_bounds_defaults_constants_comments(tmp_path):
    share = tmp_path / 'share' / 'my_msgs' / 'msg'
    share.mkdir(parents=True)
    (share / 'Foo.msg').write_text(
        '# A comment mentioning geometry_msgs/Point that is not a field\n'
        'uint8 MODE_A=1  # constant\n'
        'string NAME="a # not a comment"\n'
        '\n'
        '  builtin_interfaces/Duration timeout   # indented field\n'
        'int32[<=5] bounded\n'
        'float64[3] fixed [1.0, 2.0, 3.0]\n'
        'string<=8 short_name "abc"\n'
        'wstring wide\n'
        'Bar[] bars\n'
        'my_msgs/msg/Bar[<=2] more_bars\n'
        'builtin_interfaces/Time stamp\n')
    (share / 'Bar.msg').write_text('builtin_interfaces/Time t\nint8 x 3\n')
    prefixes = [tmp_path, sys.prefix]
    deps = msgdefs.dependencies((share / 'Foo.msg').read_text(), 'my_msgs')
    assert deps == ['builtin_interfaces/Duration', 'my_msgs/Bar', 'builtin_interfaces/Time']
    text = msgdefs.schema_text('my_msgs/msg/Foo', prefixes=prefixes)
    headers = [ln[5:] for ln in text.splitlines() if ln.startswith('MSG: ')]
    assert headers == ['builtin_interfaces/Duration', 'builtin_interfaces/Time', 'my_msgs/Bar']
    with pytest.raises(msgdefs.MsgDefinitionNotFound):
        msgdefs.schema_text('my_msgs/msg/Missing', prefixes=prefixes)


def test_qos_yaml_roundtrip_and_rosbag2_spelling():
    profiles = [qos_profile_dict(depth=1, durability='transient_local'),
                qos_profile_dict(history='unknown', depth=0)]
    text = qos_profiles_yaml(profiles)
    assert text.startswith('- history: keep_last\n  depth: 1\n  reliability: reliable\n'
                           '  durability: transient_local\n  deadline:\n    sec: 9223372036\n'
                           '    nsec: 854775807\n')
    assert parse_qos_profiles(text) == profiles
    assert qos_profiles_yaml([]) == '[]' and parse_qos_profiles('[]') == []
    legacy = '- history: 1\n  depth: 5\n  reliability: 2\n  durability: 1\n  liveliness: 1\n'
    assert parse_qos_profiles(legacy)[0]['reliability'] == 'best_effort'


def test_synthetic_cdr_is_exact_and_reads_back_as_the_message():
    from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Empty, String
    msgs = [Empty(), String(data='abcd'), JointState(name=['T1', 'T2'], effort=[0.1, 0.2]),
            JointState(position=[1.0]), ParameterDescriptor(floating_point_range=[
                FloatingPointRange(from_value=-1.0, to_value=1.0)])]
    msgs += [m for _, m, _ in synthetic_messages(2, np.random.default_rng(0))]
    store = get_typestore(Stores.ROS2_HUMBLE)
    for msg in msgs:
        exact = cdr(msg)
        assert len(serialize_message(msg)) - 8 <= len(exact) <= len(serialize_message(msg))
        assert deserialize_message(exact, type(msg)) == msg
        store.deserialize_cdr(exact, type_name_of(msg))  # strict: raises on a size mismatch
    assert len(cdr(JointState(name=['T1', 'T2'], effort=[0.1, 0.2]))) == 68


# ------------------------------------------------------------------------------------------------
# writing and reading back
# ------------------------------------------------------------------------------------------------
def test_bag_roundtrip_with_mcap_ros2_and_rosbags(tmp_path):
    rng = np.random.default_rng(4)
    messages = synthetic_messages(60, rng)
    path = tmp_path / 'run.mcap'
    writer = BagWriter(path, chunk_size=8 * 1024)
    writer.add_topic(T.STATE, 'nav_msgs/msg/Odometry', offered_qos=[qos_profile_dict()],
                     type_hash='RIHS01_' + '0' * 64)
    datas = [cdr(msg) for _, msg, _ in messages]  # once: padding bytes may differ per call
    for (topic, msg, t), data in zip(messages, datas):
        writer.write(topic, type_name_of(msg), data, t, t - 500)
    counts = writer.close()
    expected_counts: dict[str, int] = {}
    for topic, _, _ in messages:
        expected_counts[topic] = expected_counts.get(topic, 0) + 1
    assert counts == expected_counts
    assert writer.chunks_written > 3

    # rosbag2 layout, seen through the plain mcap reader
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(messages)
        assert summary.statistics.chunk_count == writer.chunks_written
        assert {s.name for s in summary.schemas.values()} == {
            type_name_of(m) for _, m, _ in messages}
        assert all(s.encoding == 'ros2msg' for s in summary.schemas.values())
        schema_odom = next(s for s in summary.schemas.values() if s.name == 'nav_msgs/msg/Odometry')
        assert schema_odom.data.decode() == msgdefs.schema_text('nav_msgs/msg/Odometry')
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            assert 'offered_qos_profiles' in ch.metadata
        state_ch = next(c for c in summary.channels.values() if c.topic == T.STATE)
        assert parse_qos_profiles(state_ch.metadata['offered_qos_profiles']) == [qos_profile_dict()]
        assert state_ch.metadata['topic_type_hash'] == 'RIHS01_' + '0' * 64
        metas = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
        assert len(metas) == 1
        bag_yaml = yaml.safe_load(metas[0].metadata['serialized_metadata'])
        info = bag_yaml['rosbag2_bagfile_information']
        assert info['ros_distro'] == 'jazzy' and info['version'] == 9
        assert info['message_count'] == len(messages)
        assert {t['topic_metadata']['name']: t['message_count']
                for t in info['topics_with_message_count']} == expected_counts
        decoded = [(c.topic, d, m.log_time, m.publish_time)
                   for _, c, m, d in reader.iter_decoded_messages(log_time_order=True)]
    assert len(decoded) == len(messages)
    for (topic, orig, t), (topic2, dec, log_ns, pub_ns) in zip(messages, decoded):
        assert (topic2, log_ns, pub_ns) == (topic, t, t - 500)
        assert_same(orig, dec)

    # the independent reader, on the bare .mcap file
    with AnyReader([path]) as anyreader:
        assert {c.topic: c.msgcount for c in anyreader.connections} == expected_counts
        assert {c.topic: c.msgtype for c in anyreader.connections} == {
            topic: type_name_of(m) for topic, m, _ in messages}
        got = [(c.topic, ts, anyreader.deserialize(raw, c.msgtype))
               for c, ts, raw in anyreader.messages()]
        state_conn = next(c for c in anyreader.connections if c.topic == T.STATE)
        assert state_conn.ext.offered_qos_profiles[0].depth == 10
    assert len(got) == len(messages)
    for (topic, orig, t), (topic2, ts, dec) in zip(messages, got):
        assert (topic2, ts) == (topic, t)
        assert_same(orig, dec)

    # raw bytes come back unchanged
    raw = list(iter_log_messages(path))
    assert [r.data for r in raw] == datas


# ------------------------------------------------------------------------------------------------
# recovery
# ------------------------------------------------------------------------------------------------
def test_recover_truncated_file_keeps_all_complete_chunks(tmp_path):
    rng = np.random.default_rng(7)
    messages = synthetic_messages(120, rng)
    broken = tmp_path / 'live.mcap'
    writer = BagWriter(broken, chunk_size=4 * 1024)
    boundaries = [(broken.stat().st_size, 0)]  # (file size after a chunk, messages in the file)
    datas = [cdr(msg) for _, msg, _ in messages]
    for i, ((topic, msg, t), data) in enumerate(zip(messages, datas)):
        before = writer.chunks_written
        writer.write(topic, type_name_of(msg), data, t, t)
        if writer.chunks_written != before:
            boundaries.append((broken.stat().st_size, i + 1))
    assert len(boundaries) > 5
    live = broken.read_bytes()  # what a SIGKILL leaves: closed chunks, no summary
    assert len(live) == boundaries[-1][0]
    writer.close()

    cases = [(boundaries[-1][0], boundaries[-1][1])]           # cut exactly after a chunk
    pairs = list(zip(boundaries[1:], boundaries[2:]))
    for (size, n), (next_size, next_n) in pairs[::max(1, len(pairs) // 5)]:
        cases.append((size + (next_size - size) // 2, n))       # cut inside the next chunk
        cases.append((next_size - 1, next_n))                   # only its message index cut
    cases.append((boundaries[0][0] + 5, 0))                     # cut inside the first chunk
    for cut, n_expected in cases:
        part = tmp_path / f'cut_{cut}.mcap'
        part.write_bytes(live[:cut])
        out = tmp_path / f'fixed_{cut}.mcap'
        result = recover(part, out)
        assert result['truncated'] and result['messages'] == n_expected, (cut, result)
        got = list(iter_log_messages(out, log_time_order=False))
        assert [g.data for g in got] == datas[:n_expected]
        if n_expected:
            with AnyReader([out]) as anyreader:
                assert sum(1 for c, _, r in anyreader.messages()
                           if anyreader.deserialize(r, c.msgtype) is not None) == n_expected

    # a complete file passes through unchanged in content
    out = tmp_path / 'copy.mcap'
    result = recover(broken, out)
    assert result['complete'] and result['messages'] == len(messages)


def test_a_figure_series_outlives_its_log_while_its_episode_file_stands(tmp_path):
    key = 'scaled-circle-linear-t2s-s42'
    log = tmp_path / 'logs' / f'{key}.mcap'
    log.parent.mkdir()
    write_bag(log, synthetic_messages(30, np.random.default_rng(3)))
    res = tmp_path / 'episodes' / f'{key}.json'
    res.parent.mkdir()
    res.write_text(json.dumps({'key': key, 'source_hash': 'a' * 16, 'config_hash': 'b' * 16}))
    ep = episode_from_log(log)
    from_log = episode_series(tmp_path, key)
    assert from_log.positions.shape == (30, 2) and from_log.references.shape == (30, 2)
    assert np.array_equal(from_log.positions[:, 1], ep.states[ep.paired][:, 2])   # planar z
    assert from_log.mean_error == pytest.approx(ep.mean_error)
    log.unlink()   # the log stays on the machine that flew it; the kept series is drawn
    kept = episode_series(tmp_path, key)
    assert np.allclose(kept.positions, from_log.positions, atol=1e-6)
    assert np.array_equal(kept.stamps_s, from_log.stamps_s) and kept.mean_error == from_log.mean_error
    # the episode flown again elsewhere: the kept series is not that flight's
    res.write_text(json.dumps({'key': key, 'source_hash': 'c' * 16, 'config_hash': 'b' * 16}))
    assert episode_series(tmp_path, key) is None
    assert episode_series(tmp_path, 'scaled-circle-linear-t2s-s43') is None


@pytest.mark.nodes
def test_recover_script_reports_what_it_kept(tmp_path):
    messages = synthetic_messages(60, np.random.default_rng(5))
    live = tmp_path / 'live.mcap'
    writer = BagWriter(live, chunk_size=4 * 1024)
    kept = 0  # messages in the closed chunks
    for i, (topic, msg, t) in enumerate(messages):
        before = writer.chunks_written
        writer.write(topic, type_name_of(msg), cdr(msg), t, t)
        if writer.chunks_written != before:
            kept = i + 1
    part = tmp_path / 'cut.mcap'
    part.write_bytes(live.read_bytes())  # closed chunks only, no summary: what a SIGKILL leaves
    writer.close()
    assert kept > 0
    proc = subprocess.run([sys.executable, str(REPO / 'scripts' / 'mcap_recover.py'), str(part),
                           str(tmp_path / 'cli_out.mcap'), '--json'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f'"messages": {kept}' in proc.stdout


# ------------------------------------------------------------------------------------------------
# episodes and analysis
# ------------------------------------------------------------------------------------------------
def test_episode_from_log_mean_error_matches_direct_computation(tmp_path):
    rng = np.random.default_rng(11)
    n = 40
    messages = synthetic_messages(n, rng)
    # the state after the last step: no reference for it
    final = Odometry()
    final.header.stamp = stamp(n)
    final.pose.pose.position.x, final.pose.pose.position.z = 5.0, 5.0
    messages.append((T.STATE, final, messages[-1][2] + DT_NS))
    # references arriving out of order must still pair by stamp
    refs = [m for m in messages if m[0] == T.REFERENCE]
    others = [m for m in messages if m[0] != T.REFERENCE]
    swapped = [(topic, msg, refs[len(refs) - 1 - i][2]) for i, (topic, msg, _) in enumerate(refs)]
    path = tmp_path / 'episode.mcap'
    write_bag(path, sorted(others + swapped, key=lambda m: m[2]))

    ep = episode_from_log(path)
    states = [m for _, m, _ in messages if isinstance(m, Odometry)]
    ref_by_k = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: m for _, m, _ in refs}
    dx, dz = [], []
    for s in states[:n]:
        r = ref_by_k[s.header.stamp.sec * 10**9 + s.header.stamp.nanosec]
        dx.append(s.pose.pose.position.x - r.point.x)
        dz.append(s.pose.pose.position.z - r.point.z)
    errors = [math.sqrt(a * a + b * b) for a, b in zip(dx, dz)]
    assert ep.states.shape == (n + 1, 6) and ep.n_steps == n
    assert ep.mean_error == pytest.approx(sum(errors) / n, rel=1e-14, abs=0)
    # bit-identical to the metric of the live monitor (np.hypot, then np.mean in stamp order)
    assert ep.mean_error == float(np.mean(np.hypot(np.array(dx), np.array(dz))))
    assert math.isnan(ep.errors[-1])
    # field mapping
    s0 = states[0]
    assert ep.states[0, 0] == s0.pose.pose.position.x and ep.states[0, 3] == s0.twist.twist.linear.z
    phi0 = 2 * math.atan2(s0.pose.pose.orientation.y, s0.pose.pose.orientation.w)
    assert ep.states[0, 4] == phi0 and ep.states[0, 5] == s0.twist.twist.angular.y
    assert np.allclose(ep.stamps_s[:3], [0.0, 0.02, 0.04])
    cmds = [m for t, m, _ in messages if t == T.CMD]
    assert ep.commands.shape == (n, 2) and list(ep.commands[3]) == list(cmds[3].effort)
    assert ep.disturbance.shape == (n, 3) and ep.disturbance[0, 2] == 0.027
    assert list(ep.mpc['step']) == list(range(n))
    assert ep.mpc['solve_ms'][1] == 3.5 and ep.mpc['status'][0] == 'ok'
    assert ep.weight_counts == {'fast': 1, 'slow': 0}
    assert ep.topic_counts[T.STATE] == n + 1

    decoded = read_messages(path, [T.REFERENCE])
    assert len(decoded[T.REFERENCE]) == n

    # the summary of analyze.py reproduces the same ē, under run_stack.py's key
    summary = summarize(ep)
    assert summary['mean_error'] == ep.mean_error and summary['n_steps'] == n
    solve = [2 + k % 7 + 0.5 for k in range(n)]
    assert summary['solve_ms']['median'] == float(np.median(solve))
    assert summary['solve_ms']['p99'] == float(np.percentile(solve, 99))
    assert json.loads(json.dumps(summary)) == summary  # JSON-serialisable as it is
    assert plot_run(ep, tmp_path / 'plot.png').stat().st_size > 10_000
