"""A recorder that falls far behind a fast lockstep episode still records every message.

A reliable KEEP_LAST writer drops its oldest unacknowledged sample once ``depth`` samples are
pending, so a reader that is not scheduled for a while (a loaded machine) used to lose data when
the stream's writers kept only 100 (a 20 s nominal episode runs at ~500 steps/s). The recorder is
stopped with SIGSTOP for longer than the whole episode and resumed; the log must still hold every
state, command and reference.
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

REPO = Path(__file__).resolve().parents[1]

# Opt-in stress test (T2S_STRESS_TESTS=1): it passed in 4 of 5 runs here. In the fifth, the writers
# waited the whole FLUSH_TIMEOUT_S and the resumed recorder never received the retransmissions
# (cause not found yet; possibly Fast DDS's shared-memory transport dropping to a stalled reader).
# It is not part of CI until that is understood.
pytestmark = pytest.mark.skipif(not os.environ.get('T2S_STRESS_TESTS'),
                                reason='opt-in stress test: set T2S_STRESS_TESTS=1')


def _recorder_pid(log: Path, deadline_s: float) -> int:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        out = subprocess.run(['pgrep', '-f', f'record.py -o {log}'], capture_output=True, text=True)
        pids = [int(p) for p in out.stdout.split()]
        if pids:
            return pids[0]
        time.sleep(0.05)
    raise AssertionError('the recorder did not start')


def _first_state(log_dir: Path, deadline_s: float) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        sim_log = log_dir / 'sim.log'
        if sim_log.exists() and 'starting the episode' in sim_log.read_text():
            return
        time.sleep(0.02)
    raise AssertionError('the episode did not start')


def test_a_paused_recorder_loses_nothing(tmp_path):
    log, log_dir = tmp_path / 'run.mcap', tmp_path / 'nodes'
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    proc = subprocess.Popen([sys.executable, str(REPO / 'scripts/run_stack.py'), '--method', 'nominal',
                             '--task', 'stabilization', '--disturbance', 'periodic', '--seed', '42',
                             '--json', '--record', str(log), '--log-dir', str(log_dir)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    paused = None
    try:
        pid = _recorder_pid(log, 60.0)
        _first_state(log_dir, 60.0)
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

    from mcap_ros2.reader import read_ros2_messages

    counts: dict[str, int] = {}
    for m in read_ros2_messages(str(log)):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    assert counts['/t2s/state'] == 1001
    assert counts['/t2s/cmd'] == 1000
    assert counts['/t2s/reference'] == 1000
    assert counts['/t2s/mpc/diagnostics'] == 1000
    assert counts['/clock'] == 1001
