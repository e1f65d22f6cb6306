"""The real learner node on the 3D plant: it follows the episode's plant and measurement delay,
pairs the delayed states with the applied commands, learns, and never reads the ground truth.

The test plays the simulator: it announces a quad3d episode with a one-step measurement delay and
publishes the states (the truth one step late) and the applied commands of a rollout of the
nominal model plus a constant extra acceleration, under collective commands that change every step.
With ``state_source:=estimate`` it plays the estimator node instead: the state of each step on
``/t2s/estimate``, which the learner pairs with the command of the same step.
"""
from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from fault_support import Harness
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from t2s_common.core import topics
from t2s_common.core.methods import load_method
from t2s_common.core.network import network_input
from t2s_common.core.network_casadi import casadi_residual
from t2s_common.core.weights import insert_weight_set
from t2s_common.plants import discretize, get_plant
from t2s_common.plants.quad3d import hover_state
from t2s_common.ros import conversions as conv
from t2s_common.ros.managed import episode_to_msg
from t2s_common.ros.params import defaults
from t2s_common.ros.qos import BUFFERED, LATCHED, STREAM
from t2s_sim.sim_node import PARAMS as SIM_PARAMS

pytestmark = pytest.mark.nodes

QUAD = get_plant('quad3d')
RATE_HZ = 50.0
PERIOD_NS = int(1e9 / RATE_HZ)
DT = 1.0 / RATE_HZ
DELAY = 1
EXTRA = np.array([0.3, -0.2, 0.5, 0.0, 0.0, 1.0])
EPISODE = {**defaults(SIM_PARAMS), 'plant': 'quad3d', 'task': 'circle', 'disturbance': 'combined',
           'measurement_delay_steps': DELAY, 'seed': 42, 'control_rate_hz': RATE_HZ}


def rollout(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    truth = discretize(QUAD, DT)
    xs, us = [hover_state()], []
    for _ in range(n):
        us.append(np.full(4, QUAD.u_hover[0] * rng.uniform(0.8, 1.2)))
        xs.append(np.asarray(truth(xs[-1], us[-1], QUAD.nominal_stage_params(), EXTRA)).ravel())
    return np.array(xs), np.array(us)


@pytest.mark.parametrize('source', ['sensor', 'estimate'])
def test_quad3d_learner_node_follows_the_episode_aligns_for_the_delay_and_learns(tmp_path, source):
    # the sensor's states lag the truth by the delay; an estimate is of its own step
    lag, state_topic = (DELAY, topics.STATE) if source == 'sensor' else (0, topics.ESTIMATE)
    h = Harness(tmp_path / 'logs')
    try:
        node = h.node
        pub_episode = node.create_publisher(String, topics.EPISODE, LATCHED)
        pub_episode.publish(episode_to_msg(EPISODE))
        pub_state = node.create_publisher(Odometry, state_topic, BUFFERED)
        pub_cmd = node.create_publisher(JointState, topics.APPLIED_CMD, BUFFERED)
        weights: list = []
        diags: list[dict] = []
        subs = [node.create_subscription(Float32MultiArray, topic,
                                         lambda m: weights.append(conv.msg_to_weights(m)), LATCHED)
                for topic in (topics.WEIGHTS_FAST, topics.WEIGHTS_SLOW)]
        subs.append(node.create_subscription(DiagnosticArray, topics.LEARNER_DIAGNOSTICS,
                                             lambda m: diags.append(conv.diagnostics_to_dict(m)),
                                             STREAM))
        h.start('learner', 'learner_node.py', {'method': 't2s', 'wait_output_subscribers': 1,
                                               'state_source': source})
        for sub in subs:
            h.wait_matched(sub, timeout_s=120.0)
        h.wait_for(lambda: len(weights) >= 2, 60.0, 'the initial weights')
        spec = load_method('t2s', plant='quad3d').network
        assert {(w.set_name, w.version, w.step, w.arch) for w in weights} == {
            ('fast', 0, lag - 1, spec.arch_hash()), ('slow', 0, lag - 1, spec.arch_hash())}
        h.wait_matched(pub_state, timeout_s=60.0)
        h.wait_matched(pub_cmd, timeout_s=60.0)

        n = 60
        xs, us = rollout(n)
        for k in range(n + 1):
            # The state message of step k carries the truth of step k - d (an estimate: of step
            # k); the command applied at step k follows it, as the simulator publishes them.
            pub_state.publish(conv.state_to_msg(xs[max(k - lag, 0)], k * PERIOD_NS, plant=QUAD))
            if k < n:
                pub_cmd.publish(conv.command_to_msg(us[k], k * PERIOD_NS, plant=QUAD))
            h.spin_once(0.005)
        # Samples d..n-1 (samples before d cannot exist with the delay); fast updates after the
        # even ones.
        h.wait_for(lambda: any(w.set_name == 'fast' and w.step == n - 2 for w in weights)
                   and any(d['set'] == 'fast' and d['step'] == str(n - 2) for d in diags), 60.0,
                   'the fast update after the last even sample and its diagnostics')
        last = diags[-1]
        assert last['step'] == str(n - 2)
        assert int(last['samples']) == n - 1 - lag and int(last['rejected']) == 0  # d..n-2
        fast = [d for d in diags if d['set'] == 'fast']
        assert [int(d['step']) for d in fast] == list(range(2 * lag, n - 1, 2))
        assert float(fast[-1]['loss']) < 0.1 * float(fast[0]['loss_before'])

        # The published network predicts the extra acceleration of the aligned transitions.
        theta = np.zeros(spec.n_params)
        for ws in sorted(weights, key=lambda w: w.version):
            insert_weight_set(theta, ws, spec)
        x, u, t = xs[n - 5], us[n - 5], (n - 5) * DT
        psi = network_input(x, u, t, spec)[spec.n_xu:]
        r = np.asarray(casadi_residual(spec)(x, u, psi, theta)).ravel()
        assert np.linalg.norm(r - EXTRA) < 0.3 * np.linalg.norm(EXTRA)

        # What the learner reads: the states and the applied commands, never the ground truth.
        names = h.subscriptions_of('learner_node', {state_topic, topics.APPLIED_CMD, topics.EPISODE})
        other = topics.ESTIMATE if source == 'sensor' else topics.STATE
        assert topics.GROUND_TRUTH not in names and other not in names
        assert f'plant quad3d, measurement delay 1 steps, samples of the ' \
               f'{"sensor" if source == "sensor" else "estimates"}' in h.log('learner')
    finally:
        h.close()
