"""The live Foxglove bridge against a real Foxglove WebSocket client, on live episodes.

The client is the official ``@foxglove/ws-protocol`` library under node (tests/foxglove_client,
pinned in its package-lock.json and installed there by ``npm ci`` on first use); it decodes every
message with the schema the bridge advertises (``@foxglove/rosmsg2-serialization``). Skipped, with
the reason, where node/npm or the npm registry are not available.

* lockstep (t2s): >= 200 decoded messages of the state, the predicted path and the vehicle
  markers; the episode's mean error with the bridge and the markers node running equals the one
  without them (the reference loop's), bit for bit; the log (recorded in sim time) decodes the
  new topics with rosbags and spans the episode's 10 s of sim time; analyze.py reads it.
* realtime (simulator and controller pinned under SCHED_FIFO, as realtime runs are made for their
  deadlines): the same decoded counts, and no deadline miss.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from t2s_common.core import topics
from t2s_tools.experiments.tables import REALTIME_NODE_PARAMS

pytestmark = pytest.mark.nodes

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / 'scripts'
CLIENT_DIR = Path(__file__).resolve().parent / 'foxglove_client'
WATCHED = {topics.STATE: 'nav_msgs/msg/Odometry', topics.PREDICTED_PATH: 'nav_msgs/msg/Path',
           topics.VEHICLE_MARKERS: 'visualization_msgs/msg/MarkerArray'}
NEW_TOPICS = (topics.PREDICTED_PATH, topics.REFERENCE_PATH, topics.VEHICLE_MARKERS,
              topics.WIND_MARKER, topics.TRACKING_ERROR)
MIN_DECODED = 200
#: Sim time of the lockstep episodes (s): 500 steps, every message of a watched topic forwarded.
LOCKSTEP_S = 10
LAYOUT = REPO / 'docs' / 'foxglove' / 't2s.json'


def layout_diagnostic_keys() -> dict[str, set[str]]:
    """``{topic: {key}}`` of the diagnostics values the shipped layout plots."""
    keys: dict[str, set[str]] = {}
    for config in json.loads(LAYOUT.read_text())['configById'].values():
        for series in config.get('paths', []):
            m = re.match(r'([^.]+)\..*\{key=="([^"]+)"\}', series['value'])
            if m:
                keys.setdefault(m.group(1), set()).add(m.group(2))
    return keys


@pytest.fixture(scope='module')
def client_dir() -> Path:
    """The node client with its pinned packages installed (``npm ci`` the first time)."""
    if shutil.which('node') is None or shutil.which('npm') is None:
        pytest.skip('node and npm are not installed (Debian: apt-get install nodejs npm)')
    if not (CLIENT_DIR / 'node_modules' / '@foxglove' / 'ws-protocol').is_dir():
        proc = subprocess.run(['npm', 'ci', '--no-audit', '--no-fund'], cwd=CLIENT_DIR,
                              capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            pytest.skip(f'npm ci of the Foxglove test client failed (no npm registry?):\n'
                        f'{proc.stderr[-2000:]}')
    return CLIENT_DIR


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f'run_stack.py exited ({proc.returncode}) before the bridge '
                                 f'listened:\n{proc.stdout.read()}\n{proc.stderr.read()}')
        with socket.socket() as s:
            if s.connect_ex(('127.0.0.1', port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f'nothing listens on 127.0.0.1:{port} after {timeout_s} s')


def last_json(text: str) -> dict:
    lines = [line for line in text.splitlines() if line.startswith('{')]
    assert lines, f'no JSON line in:\n{text[-3000:]}'
    return json.loads(lines[-1])


def live_episode(client: Path, args: list[str], tmp_path: Path, timeout_s: float = 600.0,
                 env: dict[str, str] | None = None) -> tuple[dict, dict]:
    """``run_stack.py ARGS --live PORT`` with the Foxglove client subscribed; returns the run's
    summary and the client's."""
    port = free_port()
    stack = subprocess.Popen([sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--json',
                              '--live', str(port), '--log-dir', str(tmp_path / 'nodes')],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             stdin=subprocess.DEVNULL, env=env)
    viewer = None
    try:
        # The viewer starts with the stack and connects as soon as the bridge listens (it retries),
        # so it has subscribed to the channels when they are advertised, before the episode
        # starts; started only after the port opened, node's own start-up under load raced the
        # episode.
        viewer = subprocess.Popen(['node', str(client / 'client.mjs'), '--url',
                                   f'ws://127.0.0.1:{port}', '--count', str(MIN_DECODED),
                                   '--timeout', str(timeout_s), *WATCHED],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for_port(port, stack)
        out, err = stack.communicate(timeout=timeout_s)
        assert stack.returncode == 0, err[-3000:]
        if viewer.poll() is None:       # the bridge stopped with the stack: the client ends too
            viewer.wait(timeout=30)
        text = viewer.stdout.read()
        view = last_json(text)
        assert 'topics' in view, text[-3000:] + viewer.stderr.read()[-3000:]
        print('viewer:', {t: {k: v[k] for k in ('decoded', 'resubscribed', 'subscribedAt',
                                               'firstAt')} for t, v in view['topics'].items()},
              view.get('statuses'))
        return last_json(out), view
    finally:
        for proc in (viewer, stack):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


def check_view(view: dict) -> None:
    assert view['subprotocol'] == 'foxglove.sdk.v1'
    for topic, schema in WATCHED.items():
        got = view['topics'][topic]
        assert (got['encoding'], got['schemaEncoding'], got['schemaName']) == ('cdr', 'ros2msg',
                                                                                 schema), got
        assert got['decoded'] >= MIN_DECODED and got['failed'] == 0, (topic, got['errors'])
    state = view['topics'][topics.STATE]['last']
    assert state['header']['frame_id'] == topics.WORLD_FRAME
    assert math.isfinite(state['pose']['pose']['position']['z'])
    path = view['topics'][topics.PREDICTED_PATH]['last']
    assert path['header']['frame_id'] == topics.WORLD_FRAME and len(path['poses']) == 21
    markers = view['topics'][topics.VEHICLE_MARKERS]['last']['markers']
    assert [m['type'] for m in markers] == [1, 3, 3, 0, 0]   # cube, 2 cylinders, 2 arrows
    assert all(len(m['points']) == 2 for m in markers[3:])


def test_lockstep_live_view_changes_nothing(client_dir, tmp_path):
    from reference_support import reference_episode

    base = ['--method', 't2s', '--seed', '42', '--duration', str(LOCKSTEP_S)]
    n_steps = LOCKSTEP_S * 50
    log = tmp_path / 'live.mcap'
    summary, view = live_episode(client_dir, [*base, '--record', str(log)], tmp_path)
    check_view(view)
    assert view['serverTime']['count'] > 0      # the viewer's clock is the sim time
    # The episode without the bridge and the markers node: the stack's lockstep episode is the
    # ROS-free reference loop's, bit for bit (test_lifecycle.py, test_stack_integration.py).
    ref = reference_episode('t2s', 42, LOCKSTEP_S)
    assert summary['steps'] == n_steps and summary['sim_unwaited_subscribers'] == 0
    assert summary['mean_error'] == ref.mean_error
    assert (summary['fast_updates'], summary['slow_updates']) == (ref.updates['fast'],
                                                                  ref.updates['slow'])

    # the log: new topics decode with rosbags, log times are sim time (the whole episode)
    from rosbags.highlevel import AnyReader
    counts = dict.fromkeys(NEW_TOPICS, 0)
    errors = []
    published_keys: dict[str, set[str]] = {}
    with AnyReader([log]) as reader:
        diag = [c for c in reader.connections
                if c.topic in (topics.MPC_DIAGNOSTICS, topics.LEARNER_DIAGNOSTICS)]
        for conn, _, raw in reader.messages(connections=diag):
            msg = reader.deserialize(raw, conn.msgtype)
            published_keys.setdefault(conn.topic, set()).update(
                kv.key for kv in msg.status[0].values)
        conns = [c for c in reader.connections if c.topic in NEW_TOPICS]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] += 1
            if conn.topic == topics.VEHICLE_MARKERS:
                assert len(msg.markers) == 5
            elif conn.topic == topics.TRACKING_ERROR:
                errors.append(math.hypot(msg.vector.x, msg.vector.y, msg.vector.z))
        clock = [c for c in reader.connections if c.topic == topics.CLOCK]
        times = [t for _, t, _ in reader.messages(connections=clock)]
    assert counts == dict.fromkeys(NEW_TOPICS, n_steps), counts
    assert min(times) == 0 and max(times) == LOCKSTEP_S * 1_000_000_000
    # the layout plots keys the nodes publish
    for topic, keys in layout_diagnostic_keys().items():
        assert keys <= published_keys[topic], (topic, keys - published_keys[topic])
    # the plotted position error is the one the mean error averages
    assert sum(errors) / len(errors) == pytest.approx(summary['mean_error'], rel=1e-12)
    # analyze.py takes what it needs and ignores the rest
    proc = subprocess.run([sys.executable, str(SCRIPTS / 'analyze.py'), str(log), '--json'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert last_json(proc.stdout)['mean_error'] == summary['mean_error']


#: How realtime episodes are run for their deadlines (scripts/bench_realtime.py, pinned-fifo): the
#: simulator and controller on CPU 0 under SCHED_FIFO with locked memory; the bridge and the markers
#: node run at normal priority and cannot delay them.
PINNED_FIFO = REALTIME_NODE_PARAMS


@pytest.mark.wallclock
def test_realtime_live_view_misses_nothing(client_dir, tmp_path):
    sched = [a for item in PINNED_FIFO for a in ('--node-param', item)]
    trace = tmp_path / 'trace'      # a miss is reported with what both nodes did around it
    env = {**os.environ, 'T2S_TRACE_DIR': str(trace)}
    summary, view = live_episode(client_dir, ['--method', 'nominal', '--mode', 'realtime',
                                              '--duration', '10', '--no-record', *sched], tmp_path,
                                 env=env)
    check_view(view)
    assert summary['steps'] == 500 and summary['reason'] == 'duration_reached'
    assert summary['sim_unwaited_subscribers'] == 0   # the bridge and markers node saw step 0
    if summary['sim_late'] or summary['sim_timeouts']:
        proc = subprocess.run([sys.executable, str(SCRIPTS / 'trace_misses.py'), str(trace),
                               '--json'], capture_output=True, text=True, timeout=120)
        account = (f"{summary['sim_late']} late step(s), {summary['sim_timeouts']} timeout(s); "
                   f"sim counts {({k: v for k, v in summary.items() if k.startswith('sim_')})}\n"
                   f'{proc.stdout[-6000:]}{proc.stderr[-2000:]}')
        pytest.fail(account)
