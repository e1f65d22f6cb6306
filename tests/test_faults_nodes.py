"""Dying nodes, interrupted runs and neighbouring stacks, with the real node processes.

* learner killed mid-episode -> the controller flies on its last good weights and reports that the
  updates stopped; a restarted learner (``version_offset``) is followed again;
* controller killed -> lockstep: the simulator times out into its failsafe, reports it, and a
  restarted controller (transient-local weights) takes over; realtime: the simulator holds the last
  command, then applies the failsafe, reports it, and a restarted controller takes over (a stall
  of it longer than the hold fails safe again, reported and counted, until it answers);
* ``run_stack.py`` interrupted (SIGINT to it alone, twice) -> every child stops, the log is finished;
* two stacks on one machine at once -> each flies its own episode (the ROS-free reference loop's
  mean error, bit for bit).

Recorder SIGINT/SIGTERM/SIGKILL are tests/test_recorder.py's
(``test_sigint_gives_complete_file_with_exact_counts``,
``test_sigterm_finishes_and_sigkill_loses_at_most_the_last_second``).
"""
from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fault_support import FAVOURED, PERIOD_NS, Harness, Watch
from geometry_msgs.msg import PointStamped
from mcap.reader import make_reader
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState

from t2s_common.core import topics
from t2s_common.core.methods import load_method
from t2s_common.plants.planar_disturbance import make_disturbance_config
from t2s_common.plants.planar_model import PlantParams
from t2s_common.ros import conversions as conv
from t2s_common.ros.qos import BUFFERED, STREAM
from t2s_tools.bag.reader import iter_log_messages
from t2s_tools.experiments.reference_loop import run_episode
from t2s_tools.stack.processes import SCRIPTS

pytestmark = pytest.mark.nodes

HOVER = PlantParams().hover_thrust_n



def lockstep_stack(h: Harness, duration_s: float, sim: dict | None = None,
                   controller: dict | None = None) -> Watch:
    """sim + t2s controller + learner in lockstep, watched by the test node (which the sim waits
    for: its state subscription is the gate, created once the watch has matched the others)."""
    watch = Watch.on(h.node)
    h.start('controller', 'controller_node.py', {'method': 't2s', 'mode': 'lockstep',
                                                 'duration_s': duration_s, **(controller or {})})
    h.start('learner', 'learner_node.py', {'method': 't2s'})
    subs = {s.topic_name: s for s in h.node.subscriptions}
    h.wait_matched(subs[topics.MPC_DIAGNOSTICS], timeout_s=120.0)
    h.wait_matched(subs[topics.LEARNER_DIAGNOSTICS], timeout_s=120.0)
    h.start('sim', 'sim_node.py', {'mode': 'lockstep', 'duration_s': duration_s,
                                   'wait_subscribers': 3, 'wait_applied_subscribers': 1,
                                   **(sim or {})})
    h.wait_matched(subs[topics.SIM_STATUS], timeout_s=120.0)
    gate = h.node.create_subscription(Odometry, topics.STATE, lambda _: None, BUFFERED)
    h.wait_matched(gate)
    return watch


# ------------------------------------------------------------------------------ learner dies
def test_learner_killed_controller_flies_on_and_a_restarted_learner_is_followed(harness):
    h = harness
    watch = lockstep_stack(h, duration_s=300.0, controller={'weight_timeout_s': 0.5})
    h.wait_for(lambda: watch.mpc_step() >= 60, 120.0, 'step 60')
    h.kill('learner')
    h.wait_for(lambda: watch.mpc and watch.mpc[-1]['updates_stopped'] == 'true', 20.0,
               'the controller to report that the updates stopped')
    stopped_at = len(watch.mpc)
    versions = (watch.mpc[-1]['fast_version'], watch.mpc[-1]['slow_version'])
    assert int(watch.mpc[-1]['weight_timeouts']) == 1
    assert 'updates stopped (the learner may have died); flying on the last good weights' \
        in h.log('controller')
    h.wait_for(lambda: len(watch.mpc) > stopped_at + 100, 20.0, '100 more steps without a learner')
    flown = watch.mpc[stopped_at:]
    assert {(d['fast_version'], d['slow_version']) for d in flown} == {versions}  # last good ones
    assert all(d['status'] == '0' for d in flown)
    assert int(flown[-1]['weight_timeouts']) == 1            # reported once, no more waiting
    assert int(flown[-1]['weights_age_steps']) > 100

    # A restarted learner starts above the versions in use; the controller follows it again. It
    # joins a stack that ran on without waiting and may lag at first (on a loaded machine its
    # first updates came more than weight_timeout_s late, and the controller flew on again each
    # time until the next one came): in the end its updates are in use and awaited.
    h.start('learner2', 'learner_node.py', {'method': 't2s', 'version_offset': 1000})
    h.wait_for(lambda: int(watch.mpc[-1]['fast_version']) > 1000
               and int(watch.mpc[-1]['slow_version']) > 1000
               and watch.mpc[-1]['updates_stopped'] == 'false', 60.0,
               'updates of the restarted learner in use and awaited')
    assert 'weight updates resumed' in h.log('controller')
    assert watch.count('timeouts') == 0 and watch.status.get('done') == 'false'


# ------------------------------------------------------------------------------ controller dies
def test_controller_killed_lockstep_sim_fails_safe_and_a_restarted_controller_takes_over(harness):
    h = harness
    duration_s, n_steps = 4.0, 200
    applied: dict[int, np.ndarray] = {}
    h.node.create_subscription(JointState, topics.APPLIED_CMD, lambda m: applied.setdefault(
        conv.time_to_ns(m.header.stamp) // PERIOD_NS, np.array(m.effort)), BUFFERED)
    watch = lockstep_stack(h, duration_s, sim={'command_timeout_s': 0.5, 'max_timeouts': 60,
                                               'wait_applied_subscribers': 2})
    h.wait_for(lambda: watch.mpc_step() >= 60, 120.0, 'step 60')
    h.kill('controller')
    h.wait_for(lambda: watch.count('timeouts') >= 2, 20.0, 'two timeouts in the sim status')
    status = watch.status
    assert status['done'] == 'false' and int(status['failsafe']) >= 2
    assert 'applying the failsafe (hover thrust)' in h.log('sim')
    h.wait_for(lambda: sum(1 for k, u in list(applied.items())
                           if k > 60 and np.array_equal(u, [HOVER, HOVER])) >= 2, 10.0,
               'two failsafe commands applied')             # (the status goes out just before)

    n_before = len(watch.mpc)
    # The rest of the episode takes well under a second: the new controller takes states only once
    # this node hears its diagnostics (and references), or they could all go out before discovery.
    h.node.create_subscription(PointStamped, topics.REFERENCE, lambda _: None, BUFFERED)
    h.start('controller2', 'controller_node.py', {'method': 't2s', 'mode': 'lockstep',
                                                  'duration_s': duration_s,
                                                  'wait_output_subscribers': 1})
    h.wait_for(lambda: watch.done, 120.0, 'the end of the episode')
    assert watch.status['reason'] == 'duration_reached'
    assert watch.status['step'] == str(n_steps)
    first = watch.mpc[n_before]
    # It got the latest (transient-local) weights, not the initial ones, and flew to the end.
    assert int(first['fast_version']) >= 6 and int(first['slow_version']) >= 3, first
    assert int(first['step']) > 60
    h.wait_for(lambda: watch.mpc_step() == n_steps - 1, 10.0, 'the last diagnostics')
    assert all(d['status'] == '0' for d in watch.mpc[n_before:])
    timeouts = int(watch.status['timeouts'])
    assert timeouts >= 2 and int(watch.status['failsafe']) == timeouts
    h.wait_for(lambda: len(applied) == n_steps, 10.0, 'every applied command')
    assert sorted(applied) == list(range(n_steps))


@pytest.mark.wallclock
def test_controller_killed_realtime_sim_holds_then_fails_safe_and_a_restart_takes_over(harness):
    h = harness
    # The restarted controller must first discover the simulator and take its latched episode
    # announcement; on a loaded machine that was seen to take more than 7 s, so the episode leaves
    # it 25 s after the restart.
    duration_s, hold = 30.0, 5
    applied: dict[int, np.ndarray] = {}
    commands: dict[int, np.ndarray] = {}
    h.node.create_subscription(JointState, topics.APPLIED_CMD, lambda m: applied.setdefault(
        conv.time_to_ns(m.header.stamp) // PERIOD_NS, np.array(m.effort)), BUFFERED)
    h.node.create_subscription(JointState, topics.CMD, lambda m: commands.setdefault(
        conv.time_to_ns(m.header.stamp) // PERIOD_NS, np.array(m.effort)), BUFFERED)
    watch = Watch.on(h.node)
    # The episode given in full: the controllers build at once instead of following the latched
    # announcement (following it is tested in test_lifecycle.py).
    params = {'method': 'nominal', 'mode': 'realtime', 'duration_s': duration_s,
              'task': 'stabilization', 'control_rate_hz': 50.0, 'disturbance': 'periodic',
              'protocol': 'scaled', **FAVOURED}
    h.start('controller', 'controller_node.py', params)
    for sub in h.node.subscriptions:
        if sub.topic_name in (topics.CMD, topics.MPC_DIAGNOSTICS):
            h.wait_matched(sub, 120.0)
    h.start('sim', 'sim_node.py', {'mode': 'realtime', 'duration_s': duration_s,
                                   'wait_subscribers': 1, 'wait_applied_subscribers': 1,
                                   'hold_steps': hold, **FAVOURED})
    h.wait_for(lambda: watch.mpc_step() >= 50, 60.0, 'step 50')
    h.kill('controller')
    h.wait_for(lambda: watch.count('failsafe') >= 1, 10.0, 'the failsafe in the sim status')
    h.wait_for_log('sim', 'held the last one): applying the failsafe (hover thrust) from step',
                   timeout_s=10.0)
    failsafe_from = int(re.search(r'applying the failsafe \(hover thrust\) from step (\d+)',
                                  h.log('sim')).group(1))
    # The steps this test has seen lag the simulator's on a busy machine: once the applied
    # commands of five steps under the failsafe are in, so is every command the dead node sent.
    h.wait_for(lambda: max(applied) > failsafe_from + 5, 10.0, 'steps under the failsafe')
    last = max(commands)
    held = [k for k in range(last + 1, last + hold + 4) if np.array_equal(applied[k], commands[last])]
    assert hold - 1 <= len(held) <= hold + 1, (len(held), hold)  # the hold (± one tick of jitter)
    first_failsafe = last + 1 + len(held)
    assert np.array_equal(applied[first_failsafe], [HOVER, HOVER])
    assert all(np.array_equal(applied[k], [HOVER, HOVER])
               for k in range(first_failsafe, max(applied) + 1))

    h.start('controller2', 'controller_node.py', params)
    h.wait_for_log('sim', 'commands resumed at step', timeout_s=60.0)
    # The new controller stalls for 25 periods (SIGSTOP) while the simulator runs: it holds, fails
    # safe and resumes again.
    h.wait_for(lambda: max(commands) > max(applied) - 5 and max(commands) > failsafe_from + 10,
               10.0, "the new controller's commands")
    pid = h.child('controller2').proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(0.5)
    finally:
        os.kill(pid, signal.SIGCONT)
    # The simulator restarts its period after every stall of the machine, so a loaded machine
    # stretches the episode's wall time (721 of 1,500 periods restarted in one run at load 8).
    h.wait_for_log('sim', 'episode ended after', timeout_s=2 * duration_s)
    h.wait_for(lambda: watch.done, 30.0, 'the end of the episode in the sim status')
    assert watch.status['reason'] == 'duration_reached'
    n_steps = int(duration_s * params['control_rate_hz'])
    # The new controller answers every state to the last one (a deaf or dead one would stop).
    h.wait_for(lambda: n_steps - 1 in commands, 10.0, "the new controller's last command")
    h.wait_for(lambda: len(applied) == n_steps, 10.0, 'every applied command')

    # The failsafe runs the simulator names, each ended by the step whose command resumed it: the
    # kill's, the stall's and any other stall of the new controller longer than the hold (a loaded
    # VM, 18 steps once). Each is reported, and the failsafe count is their length.
    sim_log = h.log('sim')
    starts = [int(m) for m in re.findall(r'applying the failsafe \(hover thrust\) from step (\d+)',
                                         sim_log)]
    ends = [int(m) for m in re.findall(r'commands resumed at step (\d+)', sim_log)]
    runs = list(zip(starts, ends + [n_steps] * (len(starts) - len(ends))))
    assert starts[0] == failsafe_from and len(starts) >= 2 and len(ends) >= len(starts) - 1, sim_log
    assert all(f < r <= f_next for (f, r), (f_next, _) in zip(runs, runs[1:] + [(n_steps, 0)])), runs
    assert int(watch.status['failsafe']) == sum(r - f for f, r in runs), (watch.status, runs)
    resumed = runs[0][1]

    def in_failsafe(k: int) -> bool:
        return any(f <= k < r for f, r in runs)

    for f, r in runs[1:]:   # a later run also starts after the hold of the new controller's command
        assert not np.array_equal(applied[f - 1], [HOVER, HOVER]), (f, runs)
        assert all(np.array_equal(applied[k], applied[f - hold]) for k in range(f - hold, f)), f
    # This node may match the new controller's command writer after the simulator did: from the
    # first of its commands seen here, it sees them all, and a hold later every applied command
    # is one of them or the failsafe.
    seen = min(j for j in commands if j >= resumed)
    assert seen < n_steps // 2, (seen, resumed)
    for k in range(seen + hold, n_steps):
        if in_failsafe(k):
            assert np.array_equal(applied[k], [HOVER, HOVER]), (k, runs)
        else:   # the new controller flies: its command of this step, or the last one it held
            assert any(np.array_equal(applied[k], commands[j]) for j in range(k, seen - 1, -1)
                       if j in commands), (k, runs)
    flown = sum(1 for k in range(resumed, n_steps) if not in_failsafe(k))
    assert flown > 0.5 * (n_steps - resumed), (flown, runs)   # most of the rest, not a moment


@pytest.mark.wallclock
def test_a_stall_of_the_machine_restarts_the_realtime_period(harness):
    """SIGSTOP of the simulator and the controller together stands for a stall of their CPU (the
    hypervisor not running it). Each stall starts ``stop_after_s`` after a state arrives here and
    lasts 4.4 periods, so the simulator's next tick is about 10 ms late: the state it publishes
    then has lost more than ``rephase_after_s`` (5 ms) of its period on the old phase, and the
    period restarts from it (``rephased``); the episode goes on; the stall shows in the period
    jitter. (Where a stall starts is set from the state's arrival, not left to chance: the
    controller's diagnostics, which come a few ms after the tick, put the end of a 4-period stall
    right at the 5 ms threshold, and CI once saw 1 rephased tick in 8.)"""
    h = harness
    duration_s, stall_s, stop_after_s, stalls = 8.0, 0.088, 0.002, 8
    watch = Watch.on(h.node)
    arrivals: list[float] = []
    h.node.create_subscription(Odometry, topics.STATE,
                               lambda _: arrivals.append(time.monotonic()), STREAM)
    h.start('controller', 'controller_node.py', {'method': 'nominal', 'mode': 'realtime',
                                                 'duration_s': duration_s})
    for sub in h.node.subscriptions:
        if sub.topic_name == topics.MPC_DIAGNOSTICS:
            h.wait_matched(sub, 120.0)
    h.start('sim', 'sim_node.py', {'mode': 'realtime', 'duration_s': duration_s,
                                   'wait_subscribers': 2})   # the controller and this node
    pids = [h.child('sim').proc.pid, h.child('controller').proc.pid]
    for k in range(stalls):
        h.wait_for(lambda: watch.mpc_step() >= 40 * (k + 1), 60.0, f'step {40 * (k + 1)}')
        seen = len(arrivals)
        h.wait_for(lambda: len(arrivals) > seen, 10.0, 'the next state')
        time.sleep(max(0.0, arrivals[-1] + stop_after_s - time.monotonic()))
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        time.sleep(stall_s)
        for pid in reversed(pids):
            os.kill(pid, signal.SIGCONT)
    h.wait_for(lambda: watch.done, 60.0, 'the end of the episode')
    assert watch.status['reason'] == 'duration_reached'
    assert int(watch.status['rephased']) >= stalls // 2, watch.status
    assert float(watch.status['period_jitter_max_us']) >= 0.5 * stall_s * 1e6, watch.status
    assert int(watch.status['late_while_stalled']) <= int(watch.status['late'])


def _wait_idle(pid: int, timeout_s: float = 0.5) -> None:
    """Until the main thread of ``pid`` (the executor's) sleeps: a simulator stopped between
    publishing a state and noting its publication time restarts its period when it runs again
    (``rephased``), a stall of the publication rather than of the wait for the command."""
    path = Path(f'/proc/{pid}/task/{pid}/stat')
    deadline = time.monotonic() + timeout_s
    while path.read_text().rsplit(')', 1)[1].split()[0] != 'S':
        if time.monotonic() > deadline:
            pytest.fail(f'the simulator did not go idle within {timeout_s} s of publishing')
        time.sleep(0.0002)  # polling /proc for a thread's state, with a deadline


#: The command the test node answers the states of its stalls with (hover elsewhere).
STALL_ANSWER = np.array([HOVER + 0.01, HOVER + 0.01])


def _stalled_sim_episode(h: Harness, grace_s: float, stall_steps: tuple[int, ...],
                         stall_s: float = 0.03, answer_after_s: float = 0.008
                         ) -> tuple[dict, dict[int, np.ndarray]]:
    """A realtime episode whose controller is the test node: it answers every state at once with
    hover thrust, except that for the states of ``stall_steps`` it first stops the simulator
    (SIGSTOP) for ``stall_s``, past that state's tick, as a stall of their shared CPU would, and
    answers ``answer_after_s`` after the simulator runs again, with :data:`STALL_ANSWER`.
    Returns the simulator's final status and the applied command of every step."""
    duration_s = 0.02 * (max(stall_steps) + 30)
    watch = Watch.on(h.node)
    pub = h.node.create_publisher(JointState, topics.CMD, STREAM)
    applied: dict[int, np.ndarray] = {}
    h.node.create_subscription(JointState, topics.APPLIED_CMD, lambda m: applied.setdefault(
        conv.time_to_ns(m.header.stamp) // PERIOD_NS, np.array(m.effort)), BUFFERED)
    answered: set[int] = set()

    def on_state(msg: Odometry) -> None:
        stamp = conv.time_to_ns(msg.header.stamp)
        step = stamp // PERIOD_NS
        if step in answered:
            return
        answered.add(step)
        u = np.array([HOVER, HOVER])
        if step in stall_steps:
            pid = h.child('sim').proc.pid
            _wait_idle(pid)   # the simulator has finished publishing (else it rephases instead)
            os.kill(pid, signal.SIGSTOP)
            time.sleep(stall_s)
            os.kill(pid, signal.SIGCONT)
            time.sleep(answer_after_s)
            u = STALL_ANSWER
        pub.publish(conv.command_to_msg(u, stamp))

    h.node.create_subscription(Odometry, topics.STATE, on_state, STREAM)
    h.start('sim', 'sim_node.py', {'mode': 'realtime', 'duration_s': duration_s,
                                   'wait_subscribers': 1, 'wait_applied_subscribers': 1,
                                   'stall_grace_s': grace_s})
    h.wait_matched(pub, 120.0)
    h.wait_for(lambda: watch.done, 60.0 + duration_s, 'the end of the episode')
    assert watch.status['reason'] == 'duration_reached'
    h.wait_for(lambda: max(stall_steps) in applied, 10.0, 'the applied commands')
    return watch.status, applied


@pytest.mark.wallclock
@pytest.mark.parametrize('grace_s', [0.0, 0.03])
def test_after_a_stall_of_the_simulator_it_waits_for_the_command_the_stall_delayed(harness, grace_s):
    """The stall hits between a state and its command, and covers the next tick: the controller
    lost its window with the simulator. With ``stall_grace_s`` the late tick waits for the command
    (``stall_waits``) and steps with it; with 0 it steps at once with the held command (``late``,
    while stalled)."""
    stalls = (40, 70, 100, 130)
    status, applied = _stalled_sim_episode(harness, grace_s, stalls)
    for k in stalls:
        if grace_s:
            assert np.array_equal(applied[k], STALL_ANSWER), (k, applied[k], status)
        else:
            assert np.array_equal(applied[k], [HOVER, HOVER]), (k, applied[k], status)  # held
    if grace_s:
        assert int(status['stall_waits']) >= len(stalls), status
    else:
        assert int(status['stall_waits']) == 0, status
        assert int(status['late_while_stalled']) >= len(stalls), status


# ------------------------------------------------------------------------------ run_stack Ctrl-C
def _children(pid: int) -> list[int]:
    out = []
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / 'stat').read_text()
            except OSError:
                continue
            if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return False
    return stat.rsplit(')', 1)[1].split()[0] != 'Z'


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        time.sleep(0.05)


def test_run_stack_on_ctrl_c_stops_every_child_and_finishes_the_log(tmp_path):
    log_dir = tmp_path / 'run'
    proc = subprocess.Popen([sys.executable, str(SCRIPTS / 'run_stack.py'), '--method', 't2s',
                             '--duration', '600', '--log-dir', str(log_dir), '--json'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    children: list[int] = []
    try:
        _wait(lambda: 'starting the episode' in _read(log_dir / 'sim.log') or proc.poll() is not None,
              120.0, 'the episode to start')
        assert proc.poll() is None, proc.communicate()
        children = _children(proc.pid)
        assert len(children) == 4, children                 # recorder, controller, learner, sim
        mcap = log_dir / 'run.mcap'
        _wait(lambda: mcap.exists() and mcap.stat().st_size > 1_000_000, 60.0,
              'a megabyte of recording')
        proc.send_signal(signal.SIGINT)                     # a terminal's Ctrl-C reaches only it
        _wait(lambda: not all(_alive(c) for c in children), 30.0, 'the first child to stop')
        proc.send_signal(signal.SIGINT)                     # impatient second Ctrl-C while stopping
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR2)                # the runner's stacks, to say where
            time.sleep(2.0)
            proc.kill()
            _, stderr = proc.communicate()
            pytest.fail(f'run_stack.py did not exit within 60 s of the second Ctrl-C; its '
                        f'stacks and log:\n{stderr[-8000:]}')
    finally:
        for pid in children + [proc.pid]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.wait()
    assert proc.returncode == 130, stderr
    assert 'interrupted; every node was stopped' in stderr and stdout.strip() == ''
    codes = ast.literal_eval(re.search(r'exit codes (\{.*?\})', stderr).group(1))
    assert codes == {'recorder': 0, 'controller': 0, 'learner': 0, 'sim': 0}, stderr  # clean exits
    _wait(lambda: not any(_alive(c) for c in children), 10.0, 'every child to be gone')
    for name in ('sim', 'controller', 'learner'):
        assert 'Traceback' not in _read(log_dir / f'{name}.log'), name
    assert 'recorded' in _read(log_dir / 'recorder.log')   # the recorder's closing report
    path = log_dir / 'run.mcap'
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None       # a finished file
    n_states = sum(1 for _ in iter_log_messages(path, topics.STATE))
    assert n_states == summary.statistics.channel_message_counts[
        next(c.id for c in summary.channels.values() if c.topic == topics.STATE)] > 50


def _read(path: Path) -> str:
    return path.read_text(errors='replace') if path.exists() else ''


# ------------------------------------------------------------------------------ two stacks
def test_two_stacks_at_once_do_not_cross_talk(tmp_path):
    runs = {'t2s': ('t2s', 42, 'periodic'), 'nominal': ('nominal', 7, 'linear')}
    duration_s = 2.0
    procs = {}
    try:
        for name, (method, seed, dist) in runs.items():
            procs[name] = subprocess.Popen(
                [sys.executable, str(SCRIPTS / 'run_stack.py'), '--method', method, '--seed',
                 str(seed), '--disturbance', dist, '--duration', str(duration_s), '--json',
                 '--log-dir', str(tmp_path / name)], stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        outputs = {name: p.communicate(timeout=240) for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)                # run_stack stops its children
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    summaries = {}
    for name, p in procs.items():
        assert p.returncode == 0, outputs[name][1][-3000:]
        summaries[name] = json.loads(outputs[name][0].strip().splitlines()[-1])
    assert summaries['t2s']['domain_id'] != summaries['nominal']['domain_id']
    for name, (method, seed, dist) in runs.items():
        s = summaries[name]
        assert s['reason'] == 'duration_reached' and s['steps'] == 100, s
        assert s.get('rejected_states', 0) == 0 and s['sim_timeouts'] == 0, s
        assert s['sim_rejected'] == 0, s
        ref = run_episode(load_method(method), 'stabilization', make_disturbance_config(dist, 'scaled'),
                          seed, duration_s=duration_s)
        assert abs(s['mean_error'] - ref.mean_error) <= 1e-9, (name, s['mean_error'], ref.mean_error)
    assert summaries['t2s']['fast_updates'] > 0 and summaries['nominal']['fast_updates'] == 0
