"""The real estimator node: it follows the announced 3D episode, publishes on /t2s/estimate what
the ROS-free core estimates from the same messages (the covariance in the message too), waits for
the applied command a state needs, re-publishes a re-sent state's estimate and rejects bad input
with a log line, without losing its filter.

The test plays the simulator: per step, the applied command of the step before, then the state
message (the truth one step late, as the 3D sensor reports it).
"""
from __future__ import annotations

import numpy as np
import pytest
from fault_support import Harness
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from t2s_common.core import topics
from t2s_common.plants import discretize, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros.managed import episode_to_msg
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_controller.estimator import Estimator, estimator_config_for
from t2s_sim.sim_node import PARAMS as SIM_PARAMS

pytestmark = pytest.mark.nodes

QUAD = get_plant('quad3d')
PERIOD_NS = 20_000_000
EPISODE = {**defaults(SIM_PARAMS), 'plant': 'quad3d', 'task': 'hover', 'disturbance': 'none',
           'measurement_delay_steps': 1, 'seed': 42, 'control_rate_hz': 50.0,
           'mode': 'lockstep', 'duration_s': 2.0}


def test_the_estimator_node_publishes_the_cores_estimate_and_refuses_bad_input(tmp_path):
    h = Harness(tmp_path / 'logs')
    try:
        node = h.node
        pub_episode = node.create_publisher(String, topics.EPISODE, LATCHED)
        pub_episode.publish(episode_to_msg(EPISODE))
        pub_state = node.create_publisher(Odometry, topics.STATE, BUFFERED)
        pub_applied = node.create_publisher(JointState, topics.APPLIED_CMD, BUFFERED)
        got: list[Odometry] = []
        sub = node.create_subscription(Odometry, topics.ESTIMATE, got.append, STREAM)
        h.start('estimator', 'estimator_node.py', {'wait_output_subscribers': 1})
        h.wait_matched(sub, timeout_s=120.0)
        h.wait_matched(pub_state, timeout_s=120.0)
        h.wait_matched(pub_applied, timeout_s=120.0)

        core = Estimator(QUAD, estimator_config_for(QUAD, 0.02))
        step_fn = discretize(QUAD, 0.02)
        x = QUAD.reference('hover').state(0.0)
        x[0] += 0.03
        xs, n = [x], 20
        u_prev = QUAD.u_hover
        for k in range(n):
            u = QUAD.u_hover * (1.0 + 0.01 * np.sin(0.3 * k + np.arange(4)))
            msg = conv.state_to_msg(xs[max(k - 1, 0)], k * PERIOD_NS, plant=QUAD)
            if k == 5:      # the state first, its command after: the node waits for it
                pub_state.publish(msg)
                h.spin_once(0.2)
                assert len(got) == k, 'an estimate without the command of the step before'
                pub_applied.publish(conv.command_to_msg(u_prev, (k - 1) * PERIOD_NS, plant=QUAD))
            else:
                if k:
                    pub_applied.publish(conv.command_to_msg(u_prev, (k - 1) * PERIOD_NS,
                                                            plant=QUAD))
                pub_state.publish(msg)
            h.wait_for(lambda: len(got) == k + 1, 30.0, f'the estimate of step {k}')
            if k:
                core.add_command(k - 1, u_prev)
            want = core.step(conv.msg_to_state(msg, QUAD)[0], k)
            est, stamp = conv.msg_to_state(got[-1], QUAD)
            assert stamp == k * PERIOD_NS
            np.testing.assert_allclose(est, want.x, rtol=1e-9, atol=1e-12, err_msg=f'step {k}')
            cov = np.array(got[-1].pose.covariance).reshape(6, 6)
            np.testing.assert_allclose(cov, want.covariance[:6, :6], rtol=1e-9, atol=1e-15)
            xs.append(np.asarray(step_fn(xs[k], u, np.zeros(6), np.zeros(6))).ravel())
            u_prev = u

        # a re-sent state: its estimate again, the filter unchanged
        pub_state.publish(msg)
        h.wait_for(lambda: len(got) == n + 1, 30.0, 'the estimate of the re-sent state')
        assert conv.time_to_ns(got[-1].header.stamp) == (n - 1) * PERIOD_NS
        np.testing.assert_array_equal(conv.msg_to_state(got[-1], QUAD)[0],
                                      conv.msg_to_state(got[-2], QUAD)[0])
        # bad input: logged and refused, nothing published
        bad = conv.state_to_msg(xs[n - 1], n * PERIOD_NS + 7, plant=QUAD)   # off the grid
        pub_state.publish(bad)
        nan = conv.command_to_msg(u_prev, (n - 1) * PERIOD_NS, plant=QUAD)
        nan.effort = [float('nan')] * 4
        pub_applied.publish(nan)
        h.wait_for(lambda: 'ignoring an applied command' in h.log('estimator'), 30.0,
                   'the log line of the bad command')
        log = h.log('estimator')
        assert 'ignoring a measurement: stamped off the control grid' in log
        assert len(got) == n + 1
        # the next good state is estimated as the core does
        pub_applied.publish(conv.command_to_msg(u_prev, (n - 1) * PERIOD_NS, plant=QUAD))
        msg = conv.state_to_msg(xs[n - 1], n * PERIOD_NS, plant=QUAD)
        pub_state.publish(msg)
        h.wait_for(lambda: len(got) == n + 2, 30.0, 'the estimate after the bad input')
        core.add_command(n - 1, u_prev)
        want = core.step(conv.msg_to_state(msg, QUAD)[0], n)
        np.testing.assert_allclose(conv.msg_to_state(got[-1], QUAD)[0], want.x, rtol=1e-9,
                                   atol=1e-12)
        names = h.subscriptions_of('estimator_node', {topics.STATE, topics.APPLIED_CMD})
        assert topics.GROUND_TRUTH not in names
    finally:
        h.close()
