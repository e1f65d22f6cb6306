"""Recorder, recovery and replay against live publishers on a private ROS domain.

The stack's nodes are stood in for by an in-test node publishing the documented message types at
50 Hz (plus transient-local weights and sim status published before the recorder starts). The
recorder and the player run as subprocesses of ``scripts/`` on the same private domain; every
process started here is stopped here.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
from t2s_tools.stack.processes import private_domain  # noqa: E402

#: A domain reserved for this test process (its lock is released when the process exits), so a
#: node test running in another pytest worker never shares it.
_DOMAIN = private_domain()
DOMAIN_ID = _DOMAIN.__enter__()
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)

import pytest  # noqa: E402
import rclpy  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402
from rosbags.highlevel import AnyReader  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float32MultiArray, MultiArrayDimension  # noqa: E402

from t2s_common.core import topics as T  # noqa: E402
from t2s_tools.bag.reader import iter_log_messages, topic_infos  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
TYPES = {T.CLOCK: Clock, T.STATE: Odometry, T.CMD: JointState, T.MPC_DIAGNOSTICS: DiagnosticArray,
         T.WEIGHTS_FAST: Float32MultiArray, T.SIM_STATUS: DiagnosticArray}
LATCHED_TOPICS = (T.WEIGHTS_FAST, T.SIM_STATUS)
EXCLUDE = '/rosout|/parameter_events'
DT_S = 0.02


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------
def wait_until(cond, timeout_s: float, what: str, node: Node | None = None) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        if node is not None:
            rclpy.spin_once(node, timeout_sec=0.02)
        else:
            time.sleep(0.02)
    raise AssertionError(f'timed out after {timeout_s} s waiting for {what}')


class Processes:
    """Subprocesses of scripts/ on the private domain; all killed at the end."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, script: str, *args: str) -> subprocess.Popen:
        env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), PYTHONUNBUFFERED='1')
        log = self.workdir / f'{script}.{len(self.procs)}.out'
        with open(log, 'w') as out:
            proc = subprocess.Popen([sys.executable, str(REPO / 'scripts' / script), *args],
                                    stdout=out, stderr=subprocess.STDOUT, env=env, cwd=self.workdir)
        proc.log_path = log  # type: ignore[attr-defined]
        self.procs.append((proc, log))
        return proc

    @staticmethod
    def output(proc: subprocess.Popen) -> str:
        return Path(proc.log_path).read_text()  # type: ignore[attr-defined]

    @staticmethod
    def json_line(proc: subprocess.Popen) -> dict:
        lines = [ln for ln in Processes.output(proc).splitlines() if ln.startswith('{')]
        assert lines, Processes.output(proc)
        return json.loads(lines[-1])

    def stop_all(self) -> None:
        for proc, _ in self.procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


def stamp(k: int) -> Time:
    ns = round(k * DT_S * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class FakeStack:
    """Publishes the stack's topics like the sim/controller/learner would, and keeps them."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.pubs = {topic: node.create_publisher(
            typ, topic, LATCHED if topic in LATCHED_TOPICS else RELIABLE)
            for topic, typ in TYPES.items()}
        self.sent: dict[str, list] = {topic: [] for topic in TYPES}
        self.sent_wall: dict[str, list[float]] = {topic: [] for topic in TYPES}

    def publish(self, topic: str, msg) -> None:
        self.pubs[topic].publish(msg)
        self.sent[topic].append(msg)
        self.sent_wall[topic].append(time.time())

    def weights(self, version: int) -> None:
        msg = Float32MultiArray(data=[0.25 * version, -1.0, 2.0])
        msg.layout.dim = [MultiArrayDimension(
            label=f't2s_weights;set=fast;version={version};step={version - 1};method=t2s;arch=0',
            size=3, stride=3)]
        self.publish(T.WEIGHTS_FAST, msg)

    def status(self, k: int, done: bool = False) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = stamp(k)
        msg.status = [DiagnosticStatus(name='t2s_sim', values=[
            KeyValue(key='step', value=str(k)), KeyValue(key='done', value=str(done).lower())])]
        self.publish(T.SIM_STATUS, msg)

    def step(self, k: int) -> None:
        self.publish(T.CLOCK, Clock(clock=stamp(k)))
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id = stamp(k), 'world'
        odom.child_frame_id = 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.z = math.cos(0.1 * k), 1.0 + 0.01 * k
        odom.pose.pose.orientation.w = 1.0
        odom.twist.twist.linear.x = 0.5 * k
        self.publish(T.STATE, odom)
        cmd = JointState(name=['T1', 'T2'], effort=[0.13 + 1e-4 * k, 0.14])
        cmd.header.stamp = stamp(k)
        self.publish(T.CMD, cmd)
        diag = DiagnosticArray()
        diag.header.stamp = stamp(k)
        diag.status = [DiagnosticStatus(name='t2s_mpc', values=[
            KeyValue(key='step', value=str(k)), KeyValue(key='solve_ms', value='3.5')])]
        self.publish(T.MPC_DIAGNOSTICS, diag)

    def run_steps(self, k0: int, n: int, on_step=None) -> None:
        """n control steps at 50 Hz (paced on the monotonic clock)."""
        t0 = time.monotonic()
        for i in range(n):
            delay = t0 + i * DT_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.step(k0 + i)
            if on_step is not None:
                on_step(k0 + i)

    def wait_matched(self, n_subscribers: int, timeout_s: float = 20.0) -> None:
        wait_until(lambda: all(p.get_subscription_count() >= n_subscribers
                               for p in self.pubs.values()),
                   timeout_s, f'{n_subscribers} subscriber(s) on every topic')

    def wait_acked(self, timeout_s: float = 5.0) -> None:
        for topic, pub in self.pubs.items():
            assert pub.wait_for_all_acked(Duration(seconds=timeout_s)), f'{topic} not acked'

    def counts(self) -> dict[str, int]:
        return {topic: len(msgs) for topic, msgs in self.sent.items()}


def recorded_messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in iter_log_messages(path):
        out.setdefault(m.topic, []).append(m)
    return out


def assert_messages_equal(recorded: list, sent: list, topic: str) -> None:
    typ = TYPES[topic]
    assert len(recorded) == len(sent), topic
    for i, (rec, msg) in enumerate(zip(recorded, sent)):
        assert deserialize_message(rec.data, typ) == msg, f'{topic}[{i}]'


# ------------------------------------------------------------------------------------------------
# fixtures
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope='module')
def ros():
    rclpy.init(domain_id=DOMAIN_ID, signal_handler_options=SignalHandlerOptions.NO)
    yield
    rclpy.try_shutdown()


@pytest.fixture(scope='module')
def recorded(ros, tmp_path_factory):
    """A recording stopped with SIGINT, plus what was published."""
    work = tmp_path_factory.mktemp('sigint')
    procs = Processes(work)
    node = Node('fake_stack')
    try:
        stack = FakeStack(node)
        stack.weights(0)  # latched before the recorder exists
        stack.status(0)
        out = work / 'run.mcap'
        rec = procs.start('record.py', '-o', str(out), '--all', '--exclude', EXCLUDE, '--json')
        stack.wait_matched(1)
        stack.run_steps(0, 60, on_step=lambda k: k == 30 and stack.weights(1))
        stack.status(60, done=True)
        stack.wait_acked()
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=20)
    finally:
        procs.stop_all()
        node.destroy_node()  # its latched publishers must not reach the later tests
    return {'path': out, 'proc': rec, 'stack': stack, 'report': procs.json_line(rec)}


# ------------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------------
@pytest.mark.nodes   # starts a process
def test_sigint_gives_complete_file_with_exact_counts(recorded):
    stack, path = recorded['stack'], recorded['path']
    assert recorded['proc'].returncode == 0, Processes.output(recorded['proc'])
    expected = stack.counts()
    assert expected[T.WEIGHTS_FAST] == 2 and expected[T.STATE] == 60
    assert recorded['report']['messages'] == expected
    # the summary agrees, and every message is the one published
    assert {t: i.message_count for t, i in topic_infos(path).items()} == expected
    got = recorded_messages(path)
    for topic in TYPES:
        assert_messages_equal(got[topic], stack.sent[topic], topic)
    # send vs receive times: the latched weights were sent well before the recorder started
    first_weights = got[T.WEIGHTS_FAST][0]
    assert first_weights.log_time_ns - first_weights.publish_time_ns > 200_000_000
    for m in got[T.STATE]:
        assert 0 <= m.log_time_ns - m.publish_time_ns < 1_000_000_000
    # the recorded QoS is the publishers' offer
    infos = topic_infos(path)
    assert infos[T.WEIGHTS_FAST].offered_qos[0]['durability'] == 'transient_local'
    assert infos[T.STATE].offered_qos[0]['reliability'] == 'reliable'
    # the independent reader opens the bare file and decodes everything
    with AnyReader([path]) as reader:
        n = sum(1 for c, _, raw in reader.messages() if reader.deserialize(raw, c.msgtype))
        assert n == sum(expected.values())
        assert {c.topic: c.msgtype for c in reader.connections} == {
            t: f'{typ.__module__.split(".")[0]}/msg/{typ.__name__}' for t, typ in TYPES.items()}


@pytest.mark.nodes   # starts a process
def test_replay_into_listener_delivers_the_recorded_messages(recorded, tmp_path):
    path = recorded['path']
    expected = recorded_messages(path)
    procs = Processes(tmp_path)
    node = Node('replay_listener')
    received: dict[str, list[bytes]] = {topic: [] for topic in expected}
    try:
        for topic in expected:
            qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                             durability=(DurabilityPolicy.TRANSIENT_LOCAL
                                         if topic in LATCHED_TOPICS else DurabilityPolicy.VOLATILE))
            node.create_subscription(TYPES[topic], topic,
                                     lambda data, topic=topic: received[topic].append(data),
                                     qos, raw=True)
        player = procs.start('replay.py', str(path), '--rate', '3', '--wait-subscribers', '20',
                             '--json')
        total = sum(len(v) for v in expected.values())
        wait_until(lambda: sum(len(v) for v in received.values()) >= total and
                   player.poll() is not None, 40, 'replayed messages', node=node)
        assert player.returncode == 0, Processes.output(player)
        assert procs.json_line(player)['messages'] == {t: len(v) for t, v in expected.items()}
        for topic, msgs in expected.items():
            assert received[topic] == [m.data for m in msgs], topic
    finally:
        procs.stop_all()
        node.destroy_node()


@pytest.mark.wallclock
@pytest.mark.nodes   # starts a process
def test_sigterm_finishes_and_sigkill_loses_at_most_the_last_second(ros, tmp_path):
    # Last in the module: the killed recorder stays on the graph until its lease expires.
    procs = Processes(tmp_path)
    node = Node('fake_stack_kill')
    try:
        stack = FakeStack(node)
        stack.weights(0)
        stack.status(0)
        killed_out, termed_out = tmp_path / 'killed.mcap', tmp_path / 'termed.mcap'
        killed = procs.start('record.py', '-o', str(killed_out), '--all', '--exclude', EXCLUDE)
        termed = procs.start('record.py', '-o', str(termed_out), '--json', '--topics', *TYPES)
        stack.wait_matched(2)

        # phase 1: both record; SIGTERM finishes one of them cleanly
        stack.run_steps(0, 40)
        stack.wait_acked()
        termed.send_signal(signal.SIGTERM)
        termed.wait(timeout=20)
        assert termed.returncode == 0, Processes.output(termed)
        assert procs.json_line(termed)['messages'] == stack.counts()
        got = recorded_messages(termed_out)
        for topic in TYPES:
            assert_messages_equal(got.get(topic, []), stack.sent[topic], topic)

        # phase 2: SIGKILL the other one while data is flowing
        t_kill = [0.0]

        def maybe_kill(k: int) -> None:
            if k == 40 + 80:
                t_kill[0] = time.time()
                killed.kill()
        stack.run_steps(40, 95, on_step=maybe_kill)
        killed.wait(timeout=10)
        assert killed.returncode == -signal.SIGKILL

        fixed = tmp_path / 'fixed.mcap'
        rec = procs.start('mcap_recover.py', str(killed_out), str(fixed), '--json')
        rec.wait(timeout=30)
        assert rec.returncode == 0, Processes.output(rec)
        result = procs.json_line(rec)
        assert result['truncated']
        got = recorded_messages(fixed)
        for topic in TYPES:
            recovered, sent = got.get(topic, []), stack.sent[topic]
            assert_messages_equal(recovered, sent[:len(recovered)], topic)  # a prefix
            safe = sum(1 for t in stack.sent_wall[topic] if t < t_kill[0] - 1.0)
            assert len(recovered) >= safe, (topic, len(recovered), safe)
        assert len(got[T.STATE]) >= 40 + 80 - 50  # all but the last ~second of 50 Hz states
        with AnyReader([fixed]) as reader:
            assert all(reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages())
    finally:
        procs.stop_all()
        node.destroy_node()
