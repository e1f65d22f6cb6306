"""The real controller node on the 3D plant: it follows the episode's plant and measurement delay,
answers each delayed state with the command the ROS-free controller core computes (to rounding), the oracle
holds the measured wind wrench, and it never reads the ground truth.

The test plays the simulator in lockstep: it announces a quad3d episode with a one-step delay and,
per step, publishes the wrench of the step before and the state message (the truth one step late),
waits for the command and steps the nominal model pushed by a constant wrench with it.
"""
from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from fault_support import Harness
from geometry_msgs.msg import PointStamped, WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from t2s_common.core import topics
from t2s_common.plants import discretize, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros.managed import episode_to_msg
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_controller.controller_node_params import PARAMS, episode_params
from t2s_controller.factory import controller_from_params
from t2s_sim.sim_node import PARAMS as SIM_PARAMS

pytestmark = pytest.mark.nodes

QUAD = get_plant('quad3d')
RATE_HZ = 50.0
PERIOD_NS = int(1e9 / RATE_HZ)
DT = 1.0 / RATE_HZ
DELAY = 1
WRENCH = np.array([0.01, -0.005, 0.0, 0.0, 0.0, 1e-5])   # 0.37 m/s^2 along x
EPISODE = {**defaults(SIM_PARAMS), 'plant': 'quad3d', 'task': 'circle', 'disturbance': 'combined',
           'measurement_delay_steps': DELAY, 'seed': 42, 'control_rate_hz': RATE_HZ,
           'mode': 'lockstep', 'duration_s': 2.0, 'motor_gains': [1.03, 0.98, 1.0, 0.96]}
NODE = {'method': 'oracle', 'wait_output_subscribers': 1}


def test_quad3d_oracle_controller_node_follows_the_episode_and_matches_the_core(tmp_path):
    h = Harness(tmp_path / 'logs')
    try:
        node = h.node
        pub_episode = node.create_publisher(String, topics.EPISODE, LATCHED)
        pub_episode.publish(episode_to_msg(EPISODE))
        pub_state = node.create_publisher(Odometry, topics.STATE, BUFFERED)
        pub_wrench = node.create_publisher(WrenchStamped, topics.DISTURBANCE_WRENCH, BUFFERED)
        cmds: dict[int, JointState] = {}
        subs = [node.create_subscription(JointState, topics.CMD,
                                         lambda m: cmds.setdefault(conv.time_to_ns(m.header.stamp),
                                                                   m), STREAM)]
        subs += [node.create_subscription(msg_type, topic, lambda m: None, STREAM)
                 for msg_type, topic in ((PointStamped, topics.REFERENCE),
                                         (DiagnosticArray, topics.MPC_DIAGNOSTICS))]
        h.start('controller', 'controller_node.py', NODE)
        for sub in subs:
            h.wait_matched(sub, timeout_s=180.0)
        h.wait_matched(pub_state, timeout_s=180.0)

        # The same core, ROS-free, on the same messages.
        core = controller_from_params(episode_params({**defaults(PARAMS), **NODE}, EPISODE))
        assert core.plant.name == 'quad3d' and core.measurement_delay_steps == DELAY
        truth = discretize(QUAD, DT)
        x = QUAD.reference('circle').state(0.0)
        x[0] += 0.05
        xs = [x]
        n = 25
        for k in range(n):
            received = xs[max(k - DELAY, 0)]
            msg = conv.state_to_msg(received, k * PERIOD_NS, plant=QUAD)
            wrench = None
            if k > 0:   # the wrench of the step before, stamped with its start
                pub_wrench.publish(conv.wrench_to_msg(WRENCH, (k - 1) * PERIOD_NS))
                wrench = WRENCH
            pub_state.publish(msg)
            h.wait_for(lambda: k * PERIOD_NS in cmds, 30.0, f'the command of step {k}')
            u_node, _ = conv.msg_to_command(cmds[k * PERIOD_NS], QUAD)
            want, _ = core.solve(conv.msg_to_state(msg, QUAD)[0], k * DT, wrench)
            # to rounding (numpy's BLAS may split the QP's products differently per process)
            np.testing.assert_allclose(u_node, want.u, rtol=1e-9, atol=1e-12, err_msg=f'step {k}')
            xs.append(np.asarray(truth(xs[k], u_node, WRENCH, np.zeros(6))).ravel())
        assert list(cmds[0].name) == list(QUAD.command_names)
        err = QUAD.tracking_error(np.array(xs[-5:]), QUAD.reference('circle').states(
            DT * np.arange(n - 4, n + 1)))
        assert np.all(err < 0.1)

        # What the controller reads: states, the episode, the wrench; never the ground truth.
        names = h.subscriptions_of('controller_node',
                                   {topics.STATE, topics.EPISODE, topics.DISTURBANCE_WRENCH})
        assert topics.GROUND_TRUTH not in names
        log = h.log('controller')
        assert 'oracle MPC of the quad3d plant' in log
        assert 'measurement delay 1 steps compensated' in log
    finally:
        h.close()


def _run_stack_in_process(argv: list[str]) -> dict:
    """``run_stack.run(parse_args(argv))``, restoring the environment variables it sets."""
    from t2s_tools.stack.cli import parse_args
    from t2s_tools.stack.runner import run
    with pytest.MonkeyPatch.context() as mp:
        for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
            mp.delenv(name, raising=False)  # run() sets them for its own rclpy context
        return run(parse_args(argv))


@pytest.mark.parametrize('method,estimator', [('nominal', 'ekf'), ('oracle', 'ekf'),
                                              ('dob', 'ekf'), ('nominal', 'none')])
def test_a_quad3d_lockstep_stack_episode_is_the_reference_loops(tmp_path, method, estimator):
    """The sim, estimator and controller nodes fly the reference loop's quad3d episode bit for bit
    (the same mean error), the oracle with the wrench the nodes exchange, dob with the estimator's
    disturbance wrench; without the estimator node the controller compensates the sensor's delay
    itself, in both."""
    from t2s_common.core.methods import load_method
    from t2s_controller.estimator import estimator_config_for
    from t2s_tools.experiments.reference_loop import run_episode

    duration_s = 3.0
    summary = _run_stack_in_process([
        '--plant', 'quad3d', '--method', method, '--task', 'circle', '--disturbance', 'combined',
        '--seed', '42', '--duration', str(duration_s), '--mode', 'lockstep', '--no-record',
        '--estimator', estimator, '--log-dir', str(tmp_path / 'logs'), '--timeout', '180'])
    assert summary['reason'] == 'duration_reached' and summary['steps'] == 150
    assert summary['safe_commands'] == 0 and summary['rejected_states'] == 0
    assert ('estimator' in summary['exit_codes']) == (estimator == 'ekf')
    loop = run_episode(load_method(method, plant=QUAD), 'circle', 'combined', 42,
                       duration_s=duration_s, plant=QUAD,
                       estimator=estimator_config_for(QUAD, 0.02) if estimator == 'ekf' else None)
    assert summary['mean_error'] == pytest.approx(loop.mean_error, rel=1e-9, abs=1e-12)
    assert summary['mean_attitude_error_rad'] == pytest.approx(loop.mean_attitude_error_rad,
                                                               rel=1e-9, abs=1e-12)
