"""A dead helper does not end a flight: a single ``run_stack.py`` episode flies on without it.

The learner (SIGKILL 3 s into a realtime t2s episode) and the recorder (SIGKILL in a lockstep
episode) are helpers: the controller flies on its last good weights, the monitor still counts every
step. The episode runs to its end, the JSON names the node and the step it died at, and the exit
status is :data:`t2s_tools.stack.runner.EXIT_DEGRADED`, neither success nor failure. (A batch
treats the same death as a failed episode: ``tests/test_lifecycle.py``.)

Every process spawned here runs on a private ROS domain and is stopped in ``finally``.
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
from fault_support import FAVOURED_ARGS, pid_of, wait_episode_started

from t2s_tools.stack.processes import SCRIPTS
from t2s_tools.stack.runner import EXIT_DEGRADED

pytestmark = pytest.mark.nodes


def _run_and_kill(tmp_path: Path, args: list[str], victim: str, after_s: float):
    log_dir = tmp_path / 'nodes'
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    proc = subprocess.Popen([sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--json',
                             '--log-dir', str(log_dir), '--record', str(tmp_path / 'run.mcap')],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            stdin=subprocess.DEVNULL)
    try:
        pid = pid_of(f'record.py -o {tmp_path / "run.mcap"}' if victim == 'record.py' else
                      f'{victim}.*autostart:=false', 60.0, proc.pid)
        wait_episode_started(log_dir, 120.0)
        time.sleep(after_s)
        os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    summary = json.loads([ln for ln in out.splitlines() if ln.startswith('{')][-1])
    return proc.returncode, summary, err


@pytest.mark.wallclock
def test_a_killed_learner_lets_a_realtime_episode_fly_to_its_end(tmp_path):
    # The simulator and the controller favoured over normal processes: a busy machine would
    # otherwise starve them into the failsafe this test asserts is never applied.
    rc, s, err = _run_and_kill(tmp_path, ['--method', 't2s', '--mode', 'realtime',
                                          '--duration', '10', *FAVOURED_ARGS], 'learner_node.py', 3.0)
    assert rc == EXIT_DEGRADED, err[-3000:]
    assert s['reason'] == 'duration_reached' and s['steps'] == s['episode_steps'] == 500, s
    assert s['steps_source'] == 'log' and s['end_signal'] == 'status'
    died = s['died']['learner']
    assert died['exit'] == -signal.SIGKILL and 100 <= died['step'] < 500, died
    assert s['exit_codes']['learner'] == -signal.SIGKILL and s['exit_codes']['controller'] == 0
    assert s['fast_updates'] > 0   # it learned before it died
    assert f'the learner died (exit -9) at step {died["step"]}' in err
    assert s['sim_failsafe'] == 0 and s['sim_timeouts'] == 0, s


def test_a_killed_recorder_leaves_the_monitors_count_and_says_so(tmp_path):
    rc, s, err = _run_and_kill(tmp_path, ['--method', 'nominal', '--duration', '20'],
                               'record.py', 0.3)
    assert rc == EXIT_DEGRADED, err[-3000:]
    assert s['reason'] == 'duration_reached' and s['steps'] == s['monitor_steps'] == 1000, s
    assert s['steps_source'] == 'monitor' and 'recorder died' in s['log_error']
    assert s['died']['recorder']['exit'] == -signal.SIGKILL


@pytest.mark.wallclock
def test_a_killed_controller_leaves_the_3d_vehicle_on_the_ground_with_a_crash_reason(tmp_path):
    """The world goes on without the controller: the simulator holds the last command, then the
    failsafe (hover thrust, which the rotors' gain errors turn into a tumble), until the vehicle
    crashes; the log ends there, above the ground, and the run fails."""
    from t2s_tools.bag.reader import episode_from_log

    rc, s, err = _run_and_kill(tmp_path, ['--plant', 'quad3d', '--task', 'hover', '--mode',
                                          'realtime', '--duration', '30'],
                               'controller_node.py', 3.0)
    assert rc == 1, err[-3000:]
    assert s['reason'] in ('ground_impact', 'flipped'), s
    died = s['died']['controller']
    assert died['exit'] == -signal.SIGKILL and 0 < died['step'] < 1500, (died, s)
    assert s['sim_failsafe'] > 0 and 'the vehicle flies on without it' in err
    ep = episode_from_log(tmp_path / 'run.mcap')
    assert ep.state_topic == '/t2s/sim/ground_truth'
    assert ep.states[:, 2].min() >= 0.0 and len(ep.states) >= s['steps']
