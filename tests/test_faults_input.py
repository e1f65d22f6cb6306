"""Bad input to the real nodes: states, commands, weight updates, start-up parameters, fuzz.

Each test spawns the real node processes on a private ROS domain; the test process stands in for the
node on the other side of the topic (the simulator for the controller, the controller for the
simulator, the learner for the controller), injects the bad messages and checks the documented
behaviour: a log line with the reason, the counter in the diagnostics/status, no solve or step on
the bad input, and that the node goes on. Expected commands come from the same controller core the
node runs (:func:`controller_from_params`), so "did not solve on it" is checked bit for bit: a
solve on a bad state would have moved the warm start.
"""
from __future__ import annotations

import array
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from fault_support import PERIOD_NS, Harness, Watch
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from t2s_common.core import topics
from t2s_common.core.methods import load_method, required_versions
from t2s_common.core.weights import WeightSet
from t2s_common.plants.planar_model import PlantParams, as_transmitted
from t2s_common.ros import conversions as conv
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.managed import episode_to_msg
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_controller.controller_node_params import PARAMS as CONTROLLER_PARAMS
from t2s_controller.controller_node_params import episode_params
from t2s_controller.factory import controller_from_params
from t2s_controller.state_gate import StateGate, StateVerdict
from t2s_sim.sim_node import PARAMS as SIM_PARAMS
from t2s_tools.bag.reader import iter_log_messages, topic_infos
from t2s_tools.stack.processes import SCRIPTS, private_domain, ros_args, ros_env

PLANT = PlantParams()
HOVER = PLANT.hover_thrust_n
#: The episode the fake simulator announces (the simulator's defaults, 2 s).
EPISODE = {**defaults(SIM_PARAMS), 'duration_s': 2.0}



def state_msg(x, step: float, frame: str = topics.WORLD_FRAME) -> Odometry:
    msg = conv.state_to_msg(np.asarray(x, dtype=float), int(round(step * PERIOD_NS)))
    msg.header.frame_id = frame
    return msg


class FakeSim:
    """The test as the simulator of a real controller node: publishes states, collects answers."""

    def __init__(self, h: Harness) -> None:
        self.h = h
        self.pub = h.node.create_publisher(Odometry, topics.STATE, STREAM)
        self.pub_episode = h.node.create_publisher(String, topics.EPISODE, LATCHED)
        self.pub_episode.publish(episode_to_msg(EPISODE))   # as the simulator announces it
        self.cmds: list[tuple[int, np.ndarray]] = []
        self.diags: list[dict] = []
        self.subs = [
            h.node.create_subscription(JointState, topics.CMD, self._on_cmd, BUFFERED),
            h.node.create_subscription(DiagnosticArray, topics.MPC_DIAGNOSTICS,
                                       lambda m: self.diags.append(conv.diagnostics_to_dict(m)),
                                       BUFFERED),
            h.node.create_subscription(PointStamped, topics.REFERENCE, lambda m: None, BUFFERED)]

    def _on_cmd(self, msg: JointState) -> None:
        u, stamp = conv.msg_to_command(msg)
        self.cmds.append((stamp // PERIOD_NS, u))

    def wait_ready(self) -> None:
        """The controller matched our readers (it waits for them) and took its state subscription."""
        for sub in self.subs:
            self.h.wait_matched(sub)
        self.h.wait_matched(self.pub, timeout_s=120.0)

    def send(self, msg: Odometry) -> None:
        self.pub.publish(msg)

    def answer(self, msg: Odometry, what: str, solve: bool = True) -> tuple[int, np.ndarray]:
        """Publish a state, wait for the next command and (``solve``) its diagnostics."""
        n_cmd = len(self.cmds)
        self.send(msg)
        self.h.wait_for(lambda: len(self.cmds) > n_cmd, 20.0, what)
        if solve:
            step = str(conv.time_to_ns(msg.header.stamp) // PERIOD_NS)
            self.h.wait_for(lambda: self.diags and self.diags[-1]['step'] == step, 20.0,
                            f'the diagnostics of {what}')
        return self.cmds[-1]


def controller_params(**overrides) -> dict:
    return {'mode': 'lockstep', 'duration_s': 2.0, 'wait_output_subscribers': 1, **overrides}


def expected_core(**params):
    """The controller core the node builds from the same parameters and episode."""
    return controller_from_params(episode_params(
        {**defaults(CONTROLLER_PARAMS), **controller_params(**params)}, EPISODE))


# ------------------------------------------------------------------------------ the rules, ROS-free
def test_state_gate_rules():
    """StateGate: grid, order, duplicates, lockstep one step at a time, episode end, resync."""
    gate = StateGate(PERIOD_NS, n_steps=100, lockstep=True, resync_after_s=0.5)
    x = np.zeros(6)

    def verdict(x, step, now):
        return gate.admit(x, int(round(step * PERIOD_NS)), now)

    assert verdict(x, 5, 0.0) == StateVerdict('solve', 5)           # the first: any step
    assert verdict(x, 5, 0.1).action == 'ignore'                    # re-sent while it waits
    assert 'waits for its weight updates' in verdict(x, 6, 0.9).reason   # (no resync meanwhile)
    gate.answered(1.0)
    assert verdict(x, 5, 1.1).action == 'resend'
    for step, reason in ((5, 'duplicate'), (4, 'older than'), (7, 'jumps 2 steps'),
                         (5.5, 'control grid'), (-1, 'control grid'), (101, 'beyond the episode')):
        got = verdict(x + 1.0, step, 1.2)
        assert got.action == 'reject' and reason in got.reason, (step, got)
    assert verdict(x, 100, 1.2).action == 'ignore'                  # the final state
    assert verdict(x, 6, 1.2) == StateVerdict('solve', 6)
    gate.answered(1.3)
    assert verdict(x, 2, 1.7).action == 'reject'                    # older, 0.4 s after
    resync = verdict(x, 2, 1.9)                                     # older for 0.6 s: follow it
    assert resync.action == 'solve' and resync.resync and resync.step == 2
    assert 'resynchronising' in resync.reason
    realtime = StateGate(PERIOD_NS, 100, lockstep=False, resync_after_s=0.5)
    assert realtime.admit(x, 0, 0.0).action == 'solve'
    realtime.answered(0.0)
    assert realtime.admit(x, 7 * PERIOD_NS, 0.1).action == 'solve'  # a lost state is no fault


def test_fault_log_says_every_kind_once_then_throttles_each():
    lines = []

    class Logger:
        def warning(self, text):
            lines.append(text)
        error = info = warning

    now = [0.0]
    log = FaultLog(Logger(), period_s=1.0, clock=lambda: now[0])
    assert log.report('stamp 20 ns is older than 40 ns')
    assert not log.report('stamp 60 ns is older than 80 ns')        # the same kind
    assert log.report("frame_id 'map' is not 'world'")              # another kind: said at once
    assert not log.report("frame_id 'odom' is not 'world'")
    assert log.report('stamp 20 ns is older than 40 ns', level='error')  # another severity
    now[0] = 1.5
    assert log.report('stamp 100 ns is older than 120 ns')
    assert lines[-1].endswith('(1 more like it since the last report)')
    assert len(lines) == 4


def test_ready_by_data_after_a_missed_update_and_by_version_after_a_restart():
    """A learner that skipped an update (lost sample) still satisfies a step by the data its
    newest update was trained on; a restarted learner (version offset) by its versions; once the
    updates have stopped the controller waits for none until the next accepted one."""
    core = expected_core(method='t2s')
    spec = core.method.network
    theta = np.zeros(spec.n_params, dtype=np.float32)
    for s in ('fast', 'slow'):
        assert core.offer(WeightSet.from_params(spec, s, theta, 0, -1, 't2s')) is None
    assert core.ready(0) and not core.ready(1)
    for s in ('fast', 'slow'):
        assert core.offer(WeightSet.from_params(spec, s, theta, 1, 0, 't2s')) is None
    assert core.ready(6) is False                                   # needs the update after 5
    # The update after sample 5 was never run (sample 5 lost); the next one, trained through
    # sample 7, arrives with the learner's count: version 2.
    assert core.offer(WeightSet.from_params(spec, 'fast', theta, 2, 7, 't2s')) is None
    assert required_versions('t2s', 11) == {'fast': 3, 'slow': 1}
    assert core.ready(8) and not core.ready(11)
    assert core.offer(WeightSet.from_params(spec, 'fast', theta, 3, 10, 't2s')) is None
    assert core.ready(11)
    # updates stopped: no waiting until an update is accepted again
    assert core.must_wait(31)
    core.stop_waiting()
    assert not core.must_wait(31) and core.updates_stopped
    for s in ('fast', 'slow'):                                      # a restarted learner
        assert core.offer(WeightSet.from_params(spec, s, theta, 1000, -1, 't2s')) is None
    assert not core.updates_stopped and core.ready(31)              # by version


# ------------------------------------------------------------------------------ bad states
@pytest.mark.wallclock
@pytest.mark.nodes
def test_controller_does_not_solve_on_bad_states_and_recovers(harness):
    """NaN/Inf, wrong frame, off-grid, older, duplicated, jumping and out-of-episode stamps are
    rejected (logged, counted, nothing published, no solve); a re-sent state gets the cached
    command; finite states the MPC cannot solve (QP failure, overflowing linearisation) get the
    safe command with status != 0 and the next step retries cold; a persistent older time base is
    resynchronised on after ``resync_after_s``."""
    resync_s = 1.0
    harness.start('controller', 'controller_node.py',
                  {**controller_params(method='nominal'), 'resync_after_s': resync_s})
    sim = FakeSim(harness)
    core = expected_core(method='nominal')
    sim.wait_ready()

    def good(step: int, x) -> None:
        stamp, u = sim.answer(state_msg(x, step), f'the command of step {step}')
        assert stamp == step
        np.testing.assert_array_equal(u, core.solve(as_transmitted(np.asarray(x)), step * 0.02)[0].u)
        assert sim.diags[-1]['status'] == '0'

    xs = [np.array([0.3, 0.0, 0.8, 0.0, 0.05, 0.0]) + 0.01 * k for k in range(6)]
    good(0, xs[0])
    nan = xs[1].copy()
    nan[3] = math.nan
    inf_q = state_msg(xs[1], 1)
    inf_q.pose.pose.orientation.x = math.inf
    for msg in (state_msg(nan, 1), inf_q, state_msg(xs[1], 1, frame='map'), state_msg(xs[1], 1.5)):
        sim.send(msg)
    good(1, xs[1])                       # the NaN, Inf, wrong-frame and off-grid ones were skipped
    for msg in (state_msg(xs[0] + 0.5, 0),        # older than the latest
                state_msg(xs[1] + 0.5, 1),        # same stamp, another state: a duplicate
                state_msg(xs[5], 5),              # lockstep: jumps ahead
                state_msg(xs[5], 250)):           # beyond the 100-step episode
        sim.send(msg)
    stamp, u = sim.answer(state_msg(xs[1], 1), 'the cached command of a re-sent state',
                          solve=False)
    assert stamp == 1 and np.array_equal(u, sim.cmds[-2][1])
    good(2, xs[2])

    # Finite states the MPC cannot solve: a failed QP, then a linearisation that overflows.
    for step, x, status in ((3, [1e200, 0, 0, 0, 0, 0], '1'), (4, [1e308, 0, 1e308, 0, 0, 0], '2')):
        stamp, u = sim.answer(state_msg(x, step), f'the safe command of step {step}')
        assert stamp == step
        np.testing.assert_array_equal(u, [HOVER, HOVER])
        assert sim.diags[-1]['status'] == status
        assert core.solve(np.array(x, dtype=float), step * 0.02)[0].status == int(status)
    good(5, xs[5])                                 # the next step tries again (cold) and succeeds
    last = sim.diags[-1]
    assert (last['rejected_states'], last['safe_commands'], last['solves']) == ('8', '2', '6')
    log = harness.log('controller')
    for reason in ('state contains NaN or Inf', "frame_id 'map' is not 'world'",
                   'not on the 20000000 ns control grid', 'is older than the latest state',
                   'repeated with a different state (duplicate)', 'jumps 4 steps ahead',
                   'step 250 is beyond the episode', 'step 3: MPC failed (status 1',
                   'step 4: MPC failed (status 2, nonfinite_linearisation)'):
        assert reason in log, reason
    assert len(sim.cmds) == 7                      # nothing was published for a rejected state

    # A time base that went back for good (a restarted simulator re-sending its step 2): rejected
    # until resync_after_s has passed without an admitted state, then followed, cold.
    x_back = xs[2] - 0.02
    t_admitted = time.monotonic()
    n_cmd = len(sim.cmds)
    deadline = time.monotonic() + 10.0
    while len(sim.cmds) == n_cmd:                  # re-sent like the simulator does
        sim.send(state_msg(x_back, 2))
        resend_at = time.monotonic() + 0.1
        harness.wait_for(lambda: len(sim.cmds) > n_cmd or time.monotonic() > resend_at, 5.0,
                         'the re-send period')
        assert time.monotonic() < deadline, 'never resynchronised'
    assert time.monotonic() - t_admitted >= resync_s - 0.1   # (admitted a little before t_admitted)
    harness.wait_for(lambda: sim.diags[-1]['step'] == '2', 10.0, 'diagnostics of the resync')
    core.reset()
    assert sim.cmds[-1][0] == 2
    np.testing.assert_array_equal(sim.cmds[-1][1], core.solve(as_transmitted(x_back), 0.04)[0].u)
    assert sim.diags[-1]['resyncs'] == '1'
    assert 'resynchronising: no state admitted for' in harness.log('controller')


# ------------------------------------------------------------------------------ bad weights
def weights_msg(ws: WeightSet) -> Float32MultiArray:
    return conv.weights_to_msg(ws)


@pytest.mark.nodes
def test_controller_rejects_bad_weight_updates_and_keeps_the_last_good_ones(harness):
    """Wrong size, wrong layout, NaN, repeated and stale versions, another method, another network
    and a set on the other set's topic are rejected (logged with the reason, counted); the weights
    in use stay the last good ones (the next commands equal the core's with only the good
    updates)."""
    spec = load_method('t2s').network
    rng = np.random.default_rng(7)
    theta0 = rng.normal(0.0, 0.1, spec.n_params).astype(np.float32)
    theta1 = rng.normal(0.0, 0.1, spec.n_params).astype(np.float32)
    pubs = {s: harness.node.create_publisher(Float32MultiArray, t, LATCHED)
            for s, t in (('fast', topics.WEIGHTS_FAST), ('slow', topics.WEIGHTS_SLOW))}
    good = [WeightSet.from_params(spec, s, theta0, 0, -1, 't2s') for s in ('fast', 'slow')]
    for ws in good:
        pubs[ws.set_name].publish(weights_msg(ws))   # latched: the controller gets them on start
    harness.start('controller', 'controller_node.py', controller_params(method='t2s'))
    sim = FakeSim(harness)
    core = expected_core(method='t2s')
    for ws in good:
        assert core.offer(ws) is None
    sim.wait_ready()

    # Step 0 needs the initial weights, step 1 the updates after sample 0 of both sets (lockstep):
    # the controller waits for them, so the order is known.
    x = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])
    _, u = sim.answer(state_msg(x, 0), 'the command of step 0')
    np.testing.assert_array_equal(u, core.solve(as_transmitted(x), 0.0)[0].u)
    updates = [WeightSet.from_params(spec, s, theta1, 1, 0, 't2s') for s in ('fast', 'slow')]
    n_cmd = len(sim.cmds)
    sim.send(state_msg(x + 0.01, 1))
    for ws in updates:
        pubs[ws.set_name].publish(weights_msg(ws))
        assert core.offer(ws) is None
    harness.wait_for(lambda: len(sim.cmds) > n_cmd, 20.0, 'the command of step 1')
    np.testing.assert_array_equal(sim.cmds[-1][1], core.solve(as_transmitted(x + 0.01), 0.02)[0].u)

    def corrupt(ws: WeightSet, **changes) -> Float32MultiArray:
        msg = weights_msg(ws)
        if 'data' in changes:
            msg.data = array.array('f', changes['data'])
        if 'label' in changes:
            index, label = changes['label']
            msg.layout.dim[index].label = label
        return msg

    other = load_method('neural').network
    other_theta = np.zeros(other.n_params, dtype=np.float32)
    nan_data = theta1[spec.set_slices()['fast']].copy()
    nan_data[3] = np.nan
    inf_slow = theta1[spec.set_slices()['slow']].copy()
    inf_slow[-1] = np.inf
    fast2 = WeightSet.from_params(spec, 'fast', theta0, 2, 10, 't2s')
    tensor_label = weights_msg(fast2).layout.dim[1].label
    bad = [  # (topic set, message, the reason the controller logs)
        ('fast', corrupt(fast2, data=list(fast2.data[:-1])), 'malformed weight message'),
        ('fast', corrupt(fast2, label=(1, 'renamed' + tensor_label[tensor_label.index(':'):])),
         'fast weight set tensors'),
        ('fast', weights_msg(WeightSet.from_params(spec, 'fast', np.concatenate(
            [theta1[spec.set_slices()['slow']], nan_data]), 2, 10, 't2s')),
         'fast weight set has 1 non-finite values'),
        ('fast', weights_msg(WeightSet.from_params(spec, 'fast', theta0, 1, 10, 't2s')),
         'a repeated update'),
        ('fast', weights_msg(WeightSet.from_params(spec, 'fast', theta0, 0, 10, 't2s')),
         'a stale update'),
        ('fast', weights_msg(WeightSet.from_params(other, 'fast', other_theta, 2, 10, 'neural')),
         "weight set is for method 'neural', expected 't2s'"),
        ('fast', weights_msg(WeightSet.from_params(other, 'fast', other_theta, 2, 10, 't2s')),
         'does not match this network'),
        ('fast', weights_msg(WeightSet.from_params(spec, 'slow', theta0, 2, 10, 't2s')),
         'a slow set on the fast weights topic'),
        ('slow', weights_msg(WeightSet.from_params(spec, 'slow', np.concatenate(
            [inf_slow, theta1[spec.set_slices()['fast']]]), 2, 10, 't2s')),
         'slow weight set has 1 non-finite values'),
    ]
    for set_name, msg, reason in bad:
        pubs[set_name].publish(msg)
        harness.wait_for_log('controller', reason)    # taken before the next one replaces it
    log = harness.log('controller')
    assert log.count('keeping the last good weights') == len(bad)
    for step in (2, 3):
        _, u = sim.answer(state_msg(x + 0.01 * step, step), f'the command of step {step}')
        np.testing.assert_array_equal(
            u, core.solve(as_transmitted(x + 0.01 * step), step * 0.02)[0].u)
    last = sim.diags[-1]
    assert (last['fast_version'], last['slow_version']) == ('1', '1')
    assert last['rejected_weights'] == str(len(bad))
    assert last['weight_timeouts'] == '0' and last['updates_stopped'] == 'false'


@pytest.mark.wallclock
@pytest.mark.nodes
def test_realtime_controller_resolves_only_while_the_command_can_still_count(harness):
    """Realtime: an update that arrives soon after the state it follows re-solves that state (a
    second command and diagnostics with its stamp, ``resolved``); one that arrives more than
    ``resolve_within_periods`` periods after it does not (its command would come after the step
    is taken and only delay the next state), and the next state is solved with it."""
    within_periods = 50.0   # 1 s at the episode's 50 Hz
    within_s = within_periods * PERIOD_NS * 1e-9
    spec = load_method('t2s').network
    rng = np.random.default_rng(11)
    thetas = [rng.normal(0.0, 0.05, spec.n_params).astype(np.float32) for _ in range(3)]
    pubs = {s: harness.node.create_publisher(Float32MultiArray, t, LATCHED)
            for s, t in (('fast', topics.WEIGHTS_FAST), ('slow', topics.WEIGHTS_SLOW))}
    for s in ('fast', 'slow'):
        pubs[s].publish(weights_msg(WeightSet.from_params(spec, s, thetas[0], 0, -1, 't2s')))
    harness.start('controller', 'controller_node.py', controller_params(
        method='t2s', mode='realtime', resolve_within_periods=within_periods))
    sim = FakeSim(harness)
    sim.wait_ready()
    x = np.array([0.2, 0.0, 0.9, 0.0, 0.05, 0.0])

    def diags_of(step: int) -> list[dict]:
        return [d for d in sim.diags if d['step'] == str(step)]

    sim.answer(state_msg(x, 0), 'the command of step 0')
    pubs['fast'].publish(weights_msg(WeightSet.from_params(spec, 'fast', thetas[1], 1, 0, 't2s')))
    harness.wait_for(lambda: len(diags_of(0)) == 2, 20.0, 'the re-solve of step 0')
    assert diags_of(0)[1]['resolved'] == 'true' and diags_of(0)[1]['fast_version'] == '1'
    assert [step for step, _ in sim.cmds] == [0, 0]

    def spin_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            harness.spin_once()

    sim.answer(state_msg(x + 0.01, 1), 'the command of step 1')
    spin_for(within_s * 1.5)
    pubs['fast'].publish(weights_msg(WeightSet.from_params(spec, 'fast', thetas[2], 2, 1, 't2s')))
    spin_for(within_s * 3)   # a re-solve would have come by now
    assert len(diags_of(1)) == 1 and [step for step, _ in sim.cmds] == [0, 0, 1]
    sim.answer(state_msg(x + 0.02, 2), 'the command of step 2')
    last = diags_of(2)[-1]
    assert last['fast_version'] == '2' and last['resolved'] == 'false'
    assert last['resolves'] == '1' and last['rejected_weights'] == '0'


# ------------------------------------------------------------------------------ bad commands
@pytest.mark.nodes
def test_sim_rejects_or_clips_bad_commands_and_keeps_stepping(harness):
    """Non-finite, wrong-sized, wrongly named and off-grid commands are rejected (logged, counted
    ``rejected``), out-of-range ones clipped (``clipped``); with no valid command the step times out
    into the failsafe; the episode goes on to its end."""
    states: dict[int, np.ndarray] = {}
    applied: dict[int, np.ndarray] = {}
    node = harness.node
    node.create_subscription(Odometry, topics.STATE,
                             lambda m: states.setdefault(*reversed(_state(m))), BUFFERED)
    node.create_subscription(JointState, topics.APPLIED_CMD,
                             lambda m: applied.setdefault(*reversed(_cmd(m))), BUFFERED)
    watch = Watch.on(node)
    pub = node.create_publisher(JointState, topics.CMD, STREAM)
    harness.start('sim', 'sim_node.py', {
        'mode': 'lockstep', 'duration_s': 0.2, 'wait_subscribers': 1, 'wait_applied_subscribers': 1,
        'command_timeout_s': 0.5, 'max_timeouts': 3})
    harness.wait_matched(pub)
    for sub in node.subscriptions:
        if sub.topic_name in (topics.STATE, topics.APPLIED_CMD, topics.SIM_STATUS):
            harness.wait_matched(sub)

    def cmd(effort, step: float, names=('T1', 'T2')) -> JointState:
        msg = JointState(name=list(names), effort=[float(e) for e in effort])
        msg.header.stamp = conv.ns_to_time(int(round(step * PERIOD_NS)))
        return msg

    def wait_state(step: int) -> None:
        harness.wait_for(lambda: step in states, 20.0, f'state {step}')

    def applied_at(step: int) -> np.ndarray:
        harness.wait_for(lambda: step in applied, 20.0, f'the command applied at step {step}')
        return applied[step]

    wait_state(0)
    for msg in (cmd([0.1, math.nan], 0), cmd([math.inf, 0.1], 0), cmd([0.1, 0.1, 0.1], 0),
                cmd([0.1], 0), cmd([0.1, 0.1], 0, names=('T2', 'T1')), cmd([0.1, 0.1], 0.5)):
        pub.publish(msg)
    pub.publish(cmd([0.5, -0.1], 0))                            # out of range: clipped
    wait_state(1)
    np.testing.assert_array_equal(applied_at(0), [PLANT.thrust_max_n, PLANT.thrust_min_n])
    pub.publish(cmd([0.12, 0.14], 3))                            # not the step waited for
    pub.publish(cmd([0.12, 0.14], 1))
    wait_state(2)
    np.testing.assert_array_equal(applied_at(1), [0.12, 0.14])
    pub.publish(cmd([math.nan, math.nan], 2))                   # no valid command for step 2
    wait_state(3)                                               # ... the failsafe after 0.5 s
    np.testing.assert_array_equal(applied_at(2), [HOVER, HOVER])
    harness.wait_for(lambda: watch.count('timeouts') == 1, 5.0, 'the timeout in the status')
    for k in range(3, 10):
        pub.publish(cmd([HOVER + 0.001, HOVER - 0.001], k))
        harness.wait_for(lambda k=k: k + 1 in states, 20.0, f'state {k + 1}')
    harness.wait_for(lambda: watch.done, 20.0, 'the end of the episode')
    assert watch.status['reason'] == 'duration_reached' and watch.status['step'] == '10'
    assert (watch.count('rejected'), watch.count('clipped'), watch.count('timeouts'),
            watch.count('failsafe')) == (7, 1, 1, 1)
    log = harness.log('sim')
    # (one line per kind of fault: the 1-effort command is a second 'has N efforts' within 1 s)
    for reason in ('command contains NaN or Inf', 'command has 3 efforts, expected 2',
                   "command names ['T2', 'T1']",
                   'not on the 20000000 ns control grid', 'clipped to [0.2967, 0.0563]',
                   'no command for step 2 within 0.5 s: applying the failsafe'):
        assert reason in log, reason
    harness.wait_for(lambda: len(applied) == 10, 10.0, 'every applied command')
    assert sorted(applied) == list(range(10))


def _state(msg):
    x, stamp = conv.msg_to_state(msg)
    return x, stamp // PERIOD_NS


def _cmd(msg):
    u, stamp = conv.msg_to_command(msg)
    return u, stamp // PERIOD_NS


# ------------------------------------------------------------------------------ bad parameters
NODE_BAD_PARAMETERS = [
    ('controller_node.py', {'horizon_s': -1.0}, 'horizon_s'),
    ('controller_node.py', {'horizon_steps': -5}, 'horizon_steps'),
    ('controller_node.py', {'method': 'bogus'}, 'method'),
    ('controller_node.py', {'thrust_min_n': 0.3, 'thrust_max_n': 0.1}, 'thrust_min_n'),
    ('sim_node.py', {'disturbance': 'wind'}, 'disturbance'),
    ('sim_node.py', {'thrust_min_n': 0.3, 'thrust_max_n': 0.1}, 'thrust_min_n'),
    ('learner_node.py', {'method': 'bogus'}, 'method'),
]


@pytest.mark.nodes
def test_nodes_refuse_to_start_with_a_bad_parameter_naming_it(tmp_path):
    """Negative horizon, unknown method or disturbance, inverted thrust bounds: exit status 2 and a
    fatal line naming the parameter (the nodes start concurrently, each on the same private
    domain; none gets as far as creating a publisher)."""
    procs = []
    with private_domain() as domain:
        try:
            for i, (script, params, _) in enumerate(NODE_BAD_PARAMETERS):
                out = open(tmp_path / f'{i}.log', 'w')  # noqa: SIM115 - closed below
                procs.append((subprocess.Popen(
                    [sys.executable, str(SCRIPTS / script), *ros_args(params)], stdout=out,
                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=ros_env(domain)), out))
            for proc, _ in procs:
                proc.wait(timeout=120)
        finally:
            for proc, out in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                out.close()
    for i, ((script, params, name), (proc, _)) in enumerate(zip(NODE_BAD_PARAMETERS, procs)):
        output = (tmp_path / f'{i}.log').read_text()
        assert proc.returncode == 2, (script, params, output)
        fatal = [line for line in output.splitlines() if 'refusing to start' in line]
        assert len(fatal) == 1 and f"parameter '{name}'" in fatal[0], (script, params, output)
        assert 'Traceback' not in output, output
    thrust = (tmp_path / '3.log').read_text()
    assert "'thrust_min_n' = 0.3 must be below parameter 'thrust_max_n' = 0.1" in thrust


RUN_STACK_BAD_ARGUMENTS = [
    (['--horizon-s', '-1'], "invalid argument: parameter 'horizon_s' = -1.0 must be > 0"),
    (['--method', 'bogus'], "argument --method: invalid choice: 'bogus'"),
    (['--disturbance', 'wind'], "argument --disturbance: invalid choice: 'wind'"),
    (['--thrust-min', '0.3', '--thrust-max', '0.1'],
     "invalid argument: parameter 'thrust_min_n' = 0.3 must be below parameter 'thrust_max_n'"),
]


@pytest.mark.nodes
def test_run_stack_validates_like_the_nodes_before_spawning_anything(tmp_path):
    """The same four faults given to run_stack.py: exit status 2 naming the argument, no summary,
    no log directory (nothing was started)."""
    procs = []
    try:
        for i, (args, _) in enumerate(RUN_STACK_BAD_ARGUMENTS):
            procs.append(subprocess.Popen(
                [sys.executable, str(SCRIPTS / 'run_stack.py'), *args, '--json', '--log-dir',
                 str(tmp_path / f'logs{i}')], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                stdin=subprocess.DEVNULL, text=True))
        results = [proc.communicate(timeout=120) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for i, ((args, message), proc, (stdout, stderr)) in enumerate(
            zip(RUN_STACK_BAD_ARGUMENTS, procs, results)):
        assert proc.returncode == 2, (args, stderr)
        assert message in stderr, (args, stderr)
        assert stdout.strip() == '', args
        assert not (tmp_path / f'logs{i}').exists(), args


# ------------------------------------------------------------------------------ fuzz
class Fuzzer:
    """Randomly corrupted messages of each subscribed type, near the current step (seeded)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.spec = load_method('t2s').network
        self.other = load_method('neural').network

    # -- helpers
    def _stamp(self, step: int) -> int:
        """A corrupted or plausible stamp around ``step`` (ns)."""
        r = self.rng.random()
        if r < 0.3:
            return int(step + self.rng.integers(-3, 4)) * PERIOD_NS           # on the grid, near
        if r < 0.5:
            return step * PERIOD_NS + int(self.rng.integers(1, PERIOD_NS))     # off the grid
        if r < 0.6:
            return -int(self.rng.integers(1, 10**12))                          # negative
        if r < 0.7:
            return int(self.rng.integers(0, 2**31 - 1)) * 10**9                # anywhere
        return step * PERIOD_NS                                                # the current step

    def _bad_float(self) -> float:
        return float(self.rng.choice([math.nan, math.inf, -math.inf, 1e308, -1e200, 1e30,
                                      self.rng.normal(0.0, 5.0)]))

    def _text(self) -> str:
        alphabet = list("abcxyz_/;:=,.019 'T2world")
        return ''.join(self.rng.choice(alphabet, size=int(self.rng.integers(0, 24))))

    # -- messages
    def state(self, step: int) -> Odometry:
        x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]) + self.rng.normal(0.0, 0.3, 6)
        msg = conv.state_to_msg(x, 0)
        stamp = self._stamp(step)
        msg.header.stamp = conv.ns_to_time(stamp) if stamp >= 0 else conv.ns_to_time(0)
        if stamp < 0:
            msg.header.stamp.sec = -int(self.rng.integers(1, 2**31))
        for _ in range(int(self.rng.integers(1, 3))):
            kind = int(self.rng.integers(0, 4 if stamp != step * PERIOD_NS else 3))
            if kind == 0:
                field = self.rng.choice(['position.x', 'position.z', 'orientation.y',
                                         'orientation.w', 'orientation.x'])
                owner, attr = field.split('.')
                setattr(getattr(msg.pose.pose, owner), attr, self._bad_float())
            elif kind == 1:
                setattr(msg.twist.twist.linear, str(self.rng.choice(['x', 'z'])), self._bad_float())
            elif kind == 2:
                msg.header.frame_id = self._text()
            # kind 3: only the stamp is off (never the current step's: that would be a valid state)
        return msg

    def command(self, step: int) -> JointState:
        n = int(self.rng.choice([0, 1, 2, 2, 2, 3, 5]))
        # finite efforts are out of range (clipped if they are applied), else NaN/Inf/huge
        msg = JointState(effort=[self._bad_float() if self.rng.random() < 0.5 else
                                 float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.3, 2.0))
                                 for _ in range(n)])
        r = self.rng.random()
        msg.name = ['T1', 'T2'] if r < 0.5 else ([] if r < 0.7 else
                                                 [self._text() for _ in range(n)])
        stamp = self._stamp(step)
        msg.header.stamp = conv.ns_to_time(max(stamp, 0))
        return msg

    def weights(self, set_name: str) -> Float32MultiArray:
        spec = self.spec if self.rng.random() < 0.8 else self.other
        theta = self.rng.normal(0.0, 0.1, spec.n_params).astype(np.float32)
        ws = WeightSet.from_params(spec, set_name, theta, 0, -1, 't2s')  # version 0: never newer
        msg = conv.weights_to_msg(ws)
        kind = int(self.rng.integers(0, 8))
        if kind == 0:
            msg.data = array.array('f', list(ws.data[:int(self.rng.integers(0, ws.data.size))]))
        elif kind == 1:
            data = ws.data.copy()
            with np.errstate(over='ignore'):  # 1e308 as float32 is inf: that is the point
                data[self.rng.integers(0, data.size, 3)] = self._bad_float()
            msg.data = array.array('f', data.tobytes())
        elif kind == 2:
            msg.layout.dim[0].label = self._text()
        elif kind == 3:
            i = int(self.rng.integers(0, len(msg.layout.dim)))
            msg.layout.dim[i].label = self._text()
        elif kind == 4:
            i = int(self.rng.integers(0, len(msg.layout.dim)))
            msg.layout.dim[i].size = int(self.rng.integers(0, 2**31))
            msg.layout.dim[i].stride = int(self.rng.integers(0, 2**31))
        elif kind == 5:
            msg.layout.data_offset = int(self.rng.integers(1, 100))
        elif kind == 6:
            msg.layout.dim = []
        else:  # a newer version, but of the other set, another method, or with a NaN
            bad = str(self.rng.choice(['set', 'method', 'nan']))
            if bad == 'nan':
                theta[spec.set_slices()[set_name]][0] = math.nan
            name = ('slow' if set_name == 'fast' else 'fast') if bad == 'set' else set_name
            msg = conv.weights_to_msg(WeightSet.from_params(
                spec, name, theta, 10**9, 5, 'neural' if bad == 'method' else 't2s'))
        return msg


@pytest.mark.nodes
@pytest.mark.wallclock
def test_fuzz_every_subscribed_topic_during_a_lockstep_episode(harness, tmp_path):
    """Randomly corrupted states, commands, applied commands and weight sets on every topic a node
    subscribes to, all through a lockstep t2s episode with the recorder: no node dies, every node
    counts rejections, the episode reaches its end and the log is complete."""
    duration_s = 8.0
    n_steps = int(duration_s * 50)
    log = tmp_path / 'fuzz.mcap'
    node = harness.node
    watch = Watch.on(node)
    clock = {'step': 0}
    node.create_subscription(Clock, topics.CLOCK, lambda m: clock.__setitem__(
        'step', conv.time_to_ns(m.clock) // PERIOD_NS), BUFFERED)
    pubs = {topics.STATE: node.create_publisher(Odometry, topics.STATE, STREAM),
            topics.CMD: node.create_publisher(JointState, topics.CMD, STREAM),
            topics.APPLIED_CMD: node.create_publisher(JointState, topics.APPLIED_CMD, STREAM),
            topics.WEIGHTS_FAST: node.create_publisher(Float32MultiArray, topics.WEIGHTS_FAST,
                                                       LATCHED),
            topics.WEIGHTS_SLOW: node.create_publisher(Float32MultiArray, topics.WEIGHTS_SLOW,
                                                       LATCHED)}
    harness.stack.start('recorder', 'record.py', ['-o', str(log)])
    harness.start('controller', 'controller_node.py', controller_params(
        method='t2s', duration_s=duration_s))
    harness.start('learner', 'learner_node.py', {'method': 't2s', 'wait_output_subscribers': 1})
    harness.start('sim', 'sim_node.py', {
        'mode': 'lockstep', 'duration_s': duration_s, 'wait_subscribers': 3,
        'wait_applied_subscribers': 2, 'wait_output_subscribers': 1})
    harness.wait_for(lambda: clock['step'] > 0, 120.0, 'the start of the episode')

    fuzz = Fuzzer(np.random.default_rng(20240607))
    makers = {topics.STATE: fuzz.state, topics.CMD: fuzz.command,
              topics.APPLIED_CMD: fuzz.command,
              topics.WEIGHTS_FAST: lambda _: fuzz.weights('fast'),
              topics.WEIGHTS_SLOW: lambda _: fuzz.weights('slow')}
    names = list(makers)
    sent = {t: 0 for t in names}
    t_end = time.monotonic() + 60.0
    while not watch.done:
        for _ in range(2):
            topic = names[int(fuzz.rng.integers(0, len(names)))]
            pubs[topic].publish(makers[topic](clock['step']))
            sent[topic] += 1
        harness.spin_once(0.005)
        assert not harness.stack.dead(), [
            (c.name, c.proc.returncode, harness.stack.tail(c.name, 30)) for c in harness.stack.dead()]
        assert time.monotonic() < t_end, f'episode not finished: step {clock["step"]} of {n_steps}'
    harness.wait_for(lambda: watch.mpc and watch.mpc_step() >= n_steps - 1, 10.0,
                     'the last controller diagnostics')
    assert watch.status['reason'] == 'duration_reached'
    assert watch.status['step'] == str(n_steps)
    assert all(n > 20 for n in sent.values()), sent
    assert not harness.stack.dead()
    last = watch.mpc[-1]
    assert int(last['rejected_states']) > 0 and int(last['rejected_weights']) > 0
    assert watch.count('rejected') > 0
    assert watch.learner and int(watch.learner[-1]['rejected']) > 0
    codes = harness.stack.stop()
    assert codes == {'recorder': 0, 'controller': 0, 'learner': 0, 'sim': 0}, codes
    infos = topic_infos(log)
    assert infos[topics.STATE].message_count > n_steps
    assert sum(1 for _ in iter_log_messages(log, topics.SIM_STATUS)) >= 1
