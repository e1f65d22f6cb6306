"""A recorder that falls far behind a fast lockstep episode still records every message.

A reader that is not scheduled for a while (a loaded machine) must still get every message: the
stream's writers keep a whole episode for it (t2s_common.ros.qos.STREAM); the recorder's own Fast
DDS profile gives its shared-memory port room for an episode and keeps the writers from declaring
it broken; the recorder keeps all it received until written and, asked to stop, writes its whole
backlog (t2s_tools.nodes.recorder_node). The recorder is stopped with SIGSTOP for longer than the whole
lockstep episode and resumed; the log must still hold every step's state, command, reference and
diagnostics, and the run's summary must report no loss (docs/safety.md).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fault_support import pid_of, wait_episode_started

REPO = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.nodes, pytest.mark.wallclock]


def test_a_paused_recorder_loses_nothing(tmp_path):
    log, log_dir = tmp_path / 'run.mcap', tmp_path / 'nodes'
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    proc = subprocess.Popen([sys.executable, str(REPO / 'scripts/run_stack.py'), '--method', 'nominal',
                             '--task', 'stabilization', '--disturbance', 'periodic', '--seed', '42',
                             '--json', '--record', str(log), '--log-dir', str(log_dir)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    paused = None
    try:
        pid = pid_of(f'record.py -o {log}', 60.0, proc.pid)
        wait_episode_started(log_dir, 60.0)
        os.kill(pid, signal.SIGSTOP)
        paused = pid
        time.sleep(3.0)                    # longer than the whole lockstep episode (~2 s)
        os.kill(pid, signal.SIGCONT)
        paused = None
        out, err = proc.communicate(timeout=240)
    finally:
        if paused is not None:
            os.kill(paused, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-2000:] + err[-2000:]
    summary = json.loads([ln for ln in out.splitlines() if ln.startswith('{')][-1])
    assert summary['steps'] == 1000

    assert summary['recorder_lost'] == 0, summary['recorder_lost_topics']

    from mcap_ros2.reader import read_ros2_messages

    # Under load the simulator re-sends a state whose command is late (and the controller answers
    # it again): count the steps covered, each at least once.
    stamps: dict[str, set[int]] = {}
    for m in read_ros2_messages(str(log)):
        msg = m.ros_msg
        t = msg.clock if m.channel.topic == '/clock' else getattr(msg, 'header', None)
        t = t.stamp if hasattr(t, 'stamp') else t
        if t is not None:
            stamps.setdefault(m.channel.topic, set()).add(t.sec * 1_000_000_000 + t.nanosec)
    grid = {k * 20_000_000 for k in range(1001)}
    assert stamps['/t2s/state'] == grid
    assert stamps['/clock'] == grid
    for topic in ('/t2s/cmd', '/t2s/reference', '/t2s/mpc/diagnostics'):
        assert stamps[topic] == grid - {1000 * 20_000_000}, topic
