"""A recorded 20 s t2s run through the real nodes: the log is a standard rosbag2 MCAP file that an
independent reader decodes whole, analyze.py recomputes the run's ē exactly, every state and command
of the lockstep episode is in it, and a fresh controller reproduces the recorded commands."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.nodes

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable

pytestmark = pytest.mark.nodes


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp('rec')
    log = out / 'run.mcap'
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    proc = subprocess.run([PY, str(REPO / 'scripts/run_stack.py'), '--method', 't2s', '--task',
                           'stabilization', '--disturbance', 'periodic', '--seed', '42', '--json',
                           '--record', str(log), '--log-dir', str(out / 'nodes')],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    summary = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith('{')][-1])
    return log, summary


def test_summary_counts(recorded):
    _, summary = recorded
    assert summary['steps'] == 1000
    assert summary['fast_updates'] == 200 and summary['slow_updates'] == 40
    assert summary['mean_error'] == summary['monitor_mean_error']


def test_rosbags_reads_every_message(recorded):
    from rosbags.highlevel import AnyReader

    log, _ = recorded
    counts: dict[str, int] = {}
    stamps: dict[str, set[int]] = {}
    with AnyReader([log]) as reader:
        assert reader.connections
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            assert msg is not None
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            stamp = msg.clock if conn.topic == '/clock' else getattr(msg, 'header', None)
            stamp = getattr(stamp, 'stamp', stamp)
            if stamp is not None:
                stamps.setdefault(conn.topic, set()).add(stamp.sec * 10**9 + stamp.nanosec)
    grid = {k * 20_000_000 for k in range(1001)}
    # Every step exactly once by stamp; on a loaded machine the simulator may re-send a waiting
    # state (resend_period_s) and the controller answer it again from its cache: extra copies only.
    assert stamps['/t2s/state'] == grid                 # states 0..1000 (the last after the final step)
    assert stamps['/clock'] == grid
    for topic in ('/t2s/cmd', '/t2s/reference'):
        assert stamps[topic] == grid - {20_000_000_000}, topic
        assert 1000 <= counts[topic] <= 1000 + counts['/t2s/state'] - 1001, topic  # at most one per copy
    assert counts['/t2s/sim/applied_cmd'] == 1000       # applied once per step, never re-sent
    assert counts['/t2s/learner/weights/fast'] == 201  # version 0 + 200 updates (t_f = 5)
    assert counts['/t2s/learner/weights/slow'] == 41


def test_analyze_reproduces_mean_error(recorded):
    log, summary = recorded
    proc = subprocess.run([PY, str(REPO / 'scripts/analyze.py'), str(log), '--json'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith('{')][-1])
    assert result['mean_error'] == summary['mean_error']
    assert result['n_steps'] == 1000


def test_fresh_controller_reproduces_commands(recorded):
    log, _ = recorded
    proc = subprocess.run([PY, str(REPO / 'scripts/replay.py'), '--reproduce', str(log), '--json'],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith('{')][-1])
    assert result['steps'] == 1000 and result['ok']
    assert result['max_abs_diff_n'] == 0.0
    assert result['weight_sets_applied'] == 242      # 2 initial + 200 fast + 40 slow
