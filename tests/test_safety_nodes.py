"""A careless or hostile node on the stack's domain cannot make the controller crash the vehicle.

A realtime t2s episode runs through the real nodes (``run_stack.py`` on a private domain). An
in-test node on the same domain publishes, through the real weights topics with valid headers:
the latest real fast set scaled up x30, four times, each with a version far ahead and with one a
few versions ahead, both sets of a network trained on shuffled targets, and a flood of updates. The
controller's gate rejects them (counted on its diagnostics); the episode completes inside the
envelope, its mean error stays within 10 % of the nominal controller's on the same seed, and the
genuine learner's updates keep being used.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fault_support import FAVOURED_ARGS

pytestmark = [pytest.mark.nodes, pytest.mark.wallclock]

REPO = Path(__file__).resolve().parents[1]
SEED = 42
#: Position error the vehicle must stay within once the initial transient is over (m, after 5 s).
ENVELOPE_M = 0.25
#: The attacks' versions start here: far ahead of anything the genuine learner publishes.
FAR_AHEAD = 1_000_000


def run_stack(method: str, domain: int, out: Path, extra: list[str] | None = None,
              wait=None) -> tuple[dict, Path]:
    """One realtime episode, the simulator and the controller favoured over normal processes
    (``FAVOURED_ARGS``: the attacked run must not see the failsafe); ``wait(proc)`` runs while it
    does. Returns (summary, log)."""
    log = out / f'{method}.mcap'
    env = dict(os.environ, AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))
    proc = subprocess.Popen(
        [sys.executable, str(REPO / 'scripts/run_stack.py'), '--method', method, '--task',
         'stabilization', '--disturbance', 'periodic', '--seed', str(SEED), '--mode', 'realtime',
         '--domain-id', str(domain), '--json', '--record', str(log), '--log-dir',
         str(out / f'{method}-nodes'), *FAVOURED_ARGS, *(extra or [])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        if wait is not None:
            wait(proc)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    summary = json.loads([ln for ln in stdout.splitlines() if ln.startswith('{')][-1])
    return summary, log


class Attacker:
    """An rclpy node on the stack's domain: sees the genuine weights, publishes forged ones."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node('careless_node', context=self.context)
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.genuine: dict[str, object] = {}
        self.pubs: dict = {}
        self.sent = 0
        self.status: dict = {}

    def start(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float32MultiArray

        from t2s_common.core import topics
        from t2s_common.ros import conversions as conv
        from t2s_common.ros.qos import LATCHED

        def on_weights(msg, set_name):
            ws = conv.msg_to_weights(msg)
            if ws.version < FAR_AHEAD:          # the genuine learner's (not our own)
                self.genuine[set_name] = ws

        def on_status(msg):
            self.status = conv.diagnostics_to_dict(msg)

        # Only the sim status at first: a subscriber of the stack's other outputs would count in
        # the start-up handshake in the recorder's place.
        self.node.create_subscription(DiagnosticArray, topics.SIM_STATUS, on_status, LATCHED)
        self._weights = [(Float32MultiArray, topics.WEIGHTS_FAST, 'fast', on_weights),
                         (Float32MultiArray, topics.WEIGHTS_SLOW, 'slow', on_weights)]

    def join_weights(self) -> None:
        from t2s_common.ros.qos import LATCHED

        for typ, topic, set_name, cb in self._weights:
            self.node.create_subscription(typ, topic, lambda m, s=set_name, f=cb: f(m, s), LATCHED)
            self.pubs[set_name] = self.node.create_publisher(typ, topic, LATCHED)

    def spin_until(self, cond, timeout_s: float, proc) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            self.executor.spin_once(timeout_sec=0.02)
            assert proc.poll() is None, 'run_stack.py ended early'
            assert time.monotonic() < end, 'timed out'

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def publish(self, ws) -> None:
        from t2s_common.ros import conversions as conv

        self.pubs[ws.set_name].publish(conv.weights_to_msg(ws))
        self.sent += 1

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture(scope='module')
def shuffled_sets():
    """Both sets of a network trained on shuffled targets (another flight's transitions)."""
    from safety_support import fly, shuffled_target_weights

    return shuffled_target_weights(fly(steps=150, seed=SEED + 1), version=FAR_AHEAD + 500)


def test_forged_updates_are_rejected_and_the_flight_stays_safe(tmp_path, shuffled_sets,
                                                               monkeypatch):
    from reference_support import reference_episode
    from safety_support import forged

    from t2s_common.ros.qos import PROFILES_ENV, profile_path
    from t2s_tools.bag.reader import episode_from_log
    from t2s_tools.stack.processes import private_domain

    # the attacker joins like a node of the stack would (same host, same domain)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv(PROFILES_ENV, profile_path())

    # The nominal controller on the same episode, in the ROS-free loop (the nodes' lockstep
    # episode to the bit; a realtime one differs from it only by the timing of its commands).
    nominal = reference_episode('nominal', SEED)
    with private_domain() as domain:
        attacker = Attacker(domain)
        attacks: list[str] = []
        try:
            def attack(proc):
                attacker.start()
                attacker.spin_until(lambda: attacker.status.get('step', '0') not in ('0', ''),
                                    120.0, proc)
                attacker.join_weights()
                attacker.spin_until(lambda: 'fast' in attacker.genuine and
                                    attacker.genuine['fast'].version >= 5, 60.0, proc)
                version = FAR_AHEAD
                for _ in range(4):                       # the latest real fast set, x30
                    # Just after a genuine update and a few versions ahead of it (within the
                    # allowed jump): still the newest set when it arrives, so the gate judges
                    # it on its numbers (one version ahead raced the genuine next update).
                    seen = attacker.genuine['fast'].version
                    attacker.spin_until(lambda: attacker.genuine['fast'].version > seen, 10.0,
                                        proc)
                    real = attacker.genuine['fast']
                    attacker.publish(forged(real, real.data * 30.0, real.version + 3))
                    attacker.spin_for(0.02)
                    attacker.publish(forged(real, real.data * 30.0, version))
                    attacks.append(f'x30 fast v{real.version + 3} and v{version}')
                    version += 1000
                    attacker.spin_for(1.5)
                for ws in shuffled_sets:                 # trained on shuffled targets
                    attacker.publish(ws)
                    attacks.append(f'shuffled {ws.set_name}')
                    attacker.spin_for(0.3)
                rng = np.random.default_rng(0)
                for k in range(200):                     # a flood
                    real = attacker.genuine['fast']
                    attacker.publish(forged(real, real.data * rng.uniform(5.0, 50.0),
                                            version + k))
                    attacker.spin_for(0.002)
                attacks.append('flood of 200')
                attacker.spin_for(1.0)
            attacked, attacked_log = run_stack('t2s', domain, tmp_path, wait=attack)
        finally:
            attacker.close()

    assert attacked['steps'] == len(nominal.commands) == 1000
    # a realtime run says what its recorder missed: nothing of a topic with one writer, and that
    # it cannot tell for the weights topics, which had two
    assert attacked['recorder_lost'] == 0, attacked['recorder_lost_topics']
    assert '/t2s/learner/weights/fast' in attacked['recorder_loss_unknown']
    assert attacked['reason'] == 'duration_reached', attacked
    episode = episode_from_log(attacked_log)
    after = episode.stamps_s >= 5.0
    assert float(np.nanmax(episode.errors[after])) < ENVELOPE_M, 'left the envelope'
    assert attacked['sim_failsafe'] == 0
    assert attacked['mean_error'] <= 1.1 * nominal.mean_error, (attacked, nominal.mean_error)

    mpc = episode.mpc
    rejections = mpc['gate_refusals']
    fast_version = mpc['fast_version']
    # Four x30 sets, two shuffled ones and (the subscription keeps the latest only) part of the
    # flood: every one that reached the controller was rejected, none was ever in use.
    assert rejections[-1] >= 4 + 2 + 1, (attacks, rejections[-1])
    assert np.nanmax(fast_version) < FAR_AHEAD and np.nanmax(mpc['slow_version']) < FAR_AHEAD
    # the genuine learner's updates went on being used after the attacks
    last_attack = int(np.argmax(rejections >= rejections[-1]))
    assert fast_version[-1] > fast_version[last_attack] + 5, (fast_version[last_attack],
                                                              fast_version[-1])
    controller_log = (tmp_path / 't2s-nodes' / 'controller.log').read_text()
    assert 'safety gate: its version jumps' in controller_log       # the versions far ahead
    assert ('safety gate: it predicts' in controller_log             # judged on its numbers
            or 'safety gate: its residual' in controller_log)
    print(f'attacks: {attacks}; rejected {int(rejections[-1])}; mean error {attacked["mean_error"]:.4f}'
          f' (nominal {nominal.mean_error:.4f}); fallbacks {int(mpc["fallbacks"][-1])}')
