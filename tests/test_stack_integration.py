"""Integration: the real node processes on a private ROS domain (localhost-only discovery).

Every test stops what it starts (``Stack.stop`` in ``finally``; subprocesses with timeouts) and
waits for conditions with deadlines, never for fixed times.
"""
from __future__ import annotations

import importlib
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from reference_support import reference_episode

from t2s_common.core import topics
from t2s_common.core.config import config_dir
from t2s_common.core.methods import load_method, required_versions
from t2s_common.plants.planar_reference import tracking_error
from t2s_common.ros.qos import STREAM
from t2s_tools.nodes.monitor import EpisodeMonitor
from t2s_tools.stack.cli import parse_args
from t2s_tools.stack.episode_params import node_params
from t2s_tools.stack.processes import SCRIPTS, Stack, private_domain, ros_args, ros_env
from t2s_tools.stack.runner import run

pytestmark = pytest.mark.nodes

SEED = 42
T2S_DURATION_S = 3.0
T2S_STEPS = 150


def run_stack_in_process(argv: list[str]) -> dict:
    """``run_stack.run(parse_args(argv))``, restoring the environment variables it sets."""
    with pytest.MonkeyPatch.context() as mp:
        for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
            mp.delenv(name, raising=False)  # run() sets them for its own rclpy context
        return run(parse_args(argv))


def params_file(package: str, node: str) -> Path:
    return config_dir(package, importlib.import_module(package).__file__) / f'{node}.yaml'


def wait_until(condition, timeout_s: float, spin, what, stack: Stack | None = None) -> None:
    """Spin until ``condition()`` holds; fail after ``timeout_s`` or when a node process dies.

    ``what`` (a string, or a callable giving one at failure time) says what was awaited.
    """
    deadline = time.monotonic() + timeout_s
    while not condition():
        spin()
        if stack is not None and stack.dead():
            dead = stack.dead()
            pytest.fail(f'while waiting for {_text(what)}: node(s) exited: ' + '; '.join(
                f'{c.name} ({c.proc.returncode}):\n{stack.tail(c.name)}' for c in dead))
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {_text(what)}')


def _text(what) -> str:
    return what() if callable(what) else str(what)


# ------------------------------------------------------------------------------ gated episode
@dataclass
class Episode:
    """What the test's monitor saw of one episode, and how the nodes exited."""

    monitor: object
    summary: dict
    exit_codes: dict[str, int]


def _subscription(node, topic: str):
    return next(s for s in node.subscriptions if s.topic_name == topic)


def run_nominal_over_ros(log_dir: Path, duration_s: float, seed: int = SEED,
                         timeout_s: float = 120.0) -> Episode:
    """One lockstep episode of the sim and controller nodes, watched by an EpisodeMonitor here.

    The start is gated so that the monitor sees every message. The simulator starts once its
    state publisher has matched enough subscriptions (the writer's view), which does not mean that
    the monitor's reader has matched the simulator's writer yet; volatile messages sent before it
    has are lost. So: start the controller, wait until the monitor's readers have matched its
    publishers, start the simulator, wait until the monitor's state reader has matched it, and only
    then create one extra state subscription (the gate) that the simulator waits for.
    """
    n_steps = int(round(duration_s * 50.0))
    with private_domain() as domain, pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_DOMAIN_ID', str(domain))
        mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        stack = Stack(domain, log_dir)
        rclpy.init(domain_id=domain)
        monitor = EpisodeMonitor('test_monitor')
        executor = SingleThreadedExecutor()
        executor.add_node(monitor)
        spin = lambda: executor.spin_once(timeout_sec=0.02)  # noqa: E731
        try:
            stack.start('controller', 'controller_node.py', ros_args(
                {'method': 'nominal', 'task': 'stabilization', 'mode': 'lockstep',
                 'duration_s': duration_s,
                 # its writers must see the monitor too (a reader's match is one-sided)
                 'wait_output_subscribers': 1}, params_file('t2s_controller', 'controller_node')))
            upstream = [topics.REFERENCE, topics.MPC_DIAGNOSTICS]
            subs = {t: _subscription(monitor, t) for t in upstream + [topics.STATE]}
            wait_until(lambda: all(subs[t].get_publisher_count() >= 1 for t in upstream), 120.0,
                       spin, 'the monitor to match the controller', stack)
            stack.start('sim', 'sim_node.py', ros_args(
                {'mode': 'lockstep', 'duration_s': duration_s, 'seed': seed,
                 'disturbance': 'periodic', 'protocol': 'scaled',
                 'wait_subscribers': 3,  # controller, monitor, gate
                 'wait_truth_subscribers': 1},  # the monitor: paired() takes the ground truth
                params_file('t2s_sim', 'sim_node')))
            wait_until(lambda: subs[topics.STATE].get_publisher_count() >= 1, 120.0, spin,
                       'the monitor to match the simulator', stack)
            monitor.create_subscription(Odometry, topics.STATE, lambda _: None, STREAM)  # gate
            wait_until(lambda: monitor.done, timeout_s, spin, 'the end of the episode', stack)
            wait_until(lambda: len(monitor.refs) >= n_steps and len(monitor.mpc) >= n_steps
                       and len(monitor.states) > n_steps and len(monitor.true_states) > n_steps,
                       10.0, spin,
                       lambda: f'the last messages ({len(monitor.refs)} refs, {len(monitor.mpc)} '
                       f'diagnostics, {len(monitor.states)} states, {len(monitor.true_states)} '
                       'true states)', stack)
        finally:
            exit_codes = stack.stop()
            summary = monitor.summary()
            monitor.destroy_node()
            rclpy.try_shutdown()
    return Episode(monitor, summary, exit_codes)


# ------------------------------------------------------------------------------ (a) nominal
def test_sim_and_controller_lockstep_episode_converges(tmp_path):
    duration_s, n_steps = 2.0, 100
    episode = run_nominal_over_ros(tmp_path / 'logs', duration_s)
    monitor = episode.monitor
    assert episode.exit_codes == {'controller': 0, 'sim': 0}
    assert monitor.status['reason'] == 'duration_reached'
    assert monitor.status['step'] == str(n_steps)
    assert int(monitor.status['timeouts']) == 0 and int(monitor.status['rejected']) == 0
    stamps, states, refs = monitor.paired()
    np.testing.assert_array_equal(stamps, np.arange(n_steps) * 20_000_000)  # all 100 steps
    assert len(monitor.mpc) == n_steps
    assert all(d['status'] == '0' for d in monitor.mpc)
    np.testing.assert_allclose(refs, np.tile([0.0, 1.0], (n_steps, 1)))
    err = tracking_error(states, refs)
    assert err[-10:].mean() < 0.5 * err[:10].mean()               # converging
    assert err[-1] < err[0]
    # ... and it is the reference loop's episode.
    assert abs(episode.summary['mean_error'] - reference_episode('nominal', SEED, duration_s).mean_error) \
        <= 1e-6


# ------------------------------------------------------------------------------ (b), (c) t2s
@pytest.fixture(scope='module')
def t2s_runs(tmp_path_factory):
    """The three-node t2s lockstep episode, run twice through run_stack.run (JSON summaries)."""
    runs = []
    for i in range(2):
        log_dir = tmp_path_factory.mktemp(f't2s_run{i}')
        runs.append(run_stack_in_process([
            '--method', 't2s', '--task', 'stabilization', '--disturbance', 'periodic',
            '--protocol', 'scaled', '--seed', str(SEED), '--duration', str(T2S_DURATION_S),
            '--mode', 'lockstep', '--no-record', '--log-dir', str(log_dir), '--timeout', '180']))
    return runs


def test_three_node_t2s_run_matches_the_reference_loop(t2s_runs):
    summary = t2s_runs[0]
    reference = reference_episode('t2s', SEED, T2S_DURATION_S)
    assert summary['exit_codes'] == {'controller': 0, 'learner': 0, 'sim': 0}
    assert summary['reason'] == 'duration_reached'
    assert summary['steps'] == T2S_STEPS
    for key in ('rejected_weights', 'weight_timeouts', 'safe_commands', 'rejected_states',
                'sim_timeouts', 'sim_rejected'):
        assert summary[key] == 0, key
    # Bit-identical in practice; the bound asked of a lockstep replay is 1e-6.
    assert abs(summary['mean_error'] - reference.mean_error) <= 1e-6
    # Updates applied while answering steps 0..149 (Algorithm 1): the versions due at step 149.
    due = required_versions(load_method('t2s'), T2S_STEPS - 1)
    assert due == {'fast': 30, 'slow': 6}            # t_f = 5, t_s = 25
    assert (summary['fast_updates'], summary['slow_updates']) == (due['fast'], due['slow'])
    assert reference.updates == due
    assert summary['fast_update_ms_median'] > 0 and summary['slow_update_ms_median'] > 0


def test_the_same_t2s_run_twice_gives_the_same_error(t2s_runs):
    first, second = t2s_runs
    assert second['steps'] == first['steps'] == T2S_STEPS
    assert second['mean_error'] == first['mean_error']
    assert (second['fast_updates'], second['slow_updates']) == \
        (first['fast_updates'], first['slow_updates'])


# ------------------------------------------------------------------------------ (d) bad arguments
@pytest.mark.parametrize('args, name', [
    (['--horizon-s', '-1'], 'horizon_s'),
    (['--duration', '0'], 'duration_s'),
    (['--physics-rate', '-250'], 'physics_rate_hz'),
])
def test_run_stack_refuses_an_invalid_argument_and_spawns_nothing(tmp_path, args, name):
    log_dir = tmp_path / 'logs'
    proc = subprocess.run([sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--json',
                           '--log-dir', str(log_dir)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert name in proc.stderr
    assert 'invalid argument' in proc.stderr
    assert proc.stdout.strip() == ''                             # no summary: no episode ran
    assert not log_dir.exists()                                  # no node was started


@pytest.mark.parametrize('script, param, value', [
    ('controller_node.py', 'method', 'bogus'),
    ('sim_node.py', 'duration_s', '-1.0'),
    ('learner_node.py', 'method', 'nominal'),
    ('sim_node.py', 'duration_s', '2'),  # an integer for a double: wrong type
])
def test_a_node_with_a_bad_parameter_exits_with_status_2_naming_it(script, param, value):
    with private_domain() as domain:
        proc = subprocess.run([sys.executable, str(SCRIPTS / script), '--ros-args',
                               '-p', f'{param}:={value}'],
                              capture_output=True, text=True, timeout=120, env=ros_env(domain),
                              stdin=subprocess.DEVNULL)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 2, output
    fatal = [line for line in output.splitlines() if 'refusing to start' in line]
    assert fatal and f"parameter '{param}'" in fatal[0], output


# ------------------------------------------------------------------------------ composition
def test_composed_run_is_the_same_episode_in_one_process(t2s_runs, tmp_path):
    """run_stack --composed: the simulator, controller and learner nodes in one process give the
    separate processes' episode exactly (ē, update counts), and the log records all of it."""
    from t2s_tools.bag.reader import episode_from_log

    log = tmp_path / 'composed.mcap'
    summary = run_stack_in_process([
        '--method', 't2s', '--task', 'stabilization', '--disturbance', 'periodic',
        '--protocol', 'scaled', '--seed', str(SEED), '--duration', str(T2S_DURATION_S),
        '--composed', '--record', str(log), '--log-dir', str(tmp_path / 'logs'),
        '--timeout', '180'])
    assert summary['exit_codes'] == {'recorder': 0, 'composed': 0}
    assert summary['reason'] == 'duration_reached' and summary['steps'] == T2S_STEPS
    assert summary['mean_error'] == t2s_runs[0]['mean_error']
    assert (summary['fast_updates'], summary['slow_updates']) == \
        (t2s_runs[0]['fast_updates'], t2s_runs[0]['slow_updates'])
    episode = episode_from_log(log)
    assert episode.n_steps == T2S_STEPS and episode.mean_error == summary['mean_error']
    node_log = (tmp_path / 'logs' / 'composed.log').read_text()
    for node in ('sim_node', 'controller_node', 'learner_node'):
        assert f'[{node}]' in node_log


def test_composed_refuses_unknown_nodes():
    from t2s_tools.nodes.composed import split_nodes_flag

    assert split_nodes_flag(['x.py', '--nodes', 'sim,controller', '--ros-args', '-p', 'a:=1']) == (
        ['x.py', '--ros-args', '-p', 'a:=1'], ['controller', 'sim'])
    with pytest.raises(ValueError):
        split_nodes_flag(['x.py', '--nodes', 'sim,planner'])


def test_node_param_reaches_the_node_and_a_typo_is_refused(tmp_path):
    args = parse_args(['--method', 't2s', '--node-param', 'learner.cpu_mask=2',
                       '--node-param', 'sim.realtime_priority=0'])
    params = node_params(args)
    assert params['learner']['cpu_mask'] == 2 and params['sim']['realtime_priority'] == 0
    proc = subprocess.run([sys.executable, str(SCRIPTS / 'run_stack.py'), '--node-param',
                           'sim.cpu_maks=1', '--log-dir', str(tmp_path / 'logs')],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and 'sim has no parameter cpu_maks' in proc.stderr
    assert not (tmp_path / 'logs').exists()
    with pytest.raises(SystemExit):
        parse_args(['--node-param', 'planner.x=1'])
