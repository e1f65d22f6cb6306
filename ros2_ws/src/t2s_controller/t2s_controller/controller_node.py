"""Controller node: answers every state with one real-time-iteration MPC step.

A thin adapter around :class:`t2s_controller.controller.Controller`. Per state k (``/t2s/state``,
or ``/t2s/estimate``) it publishes the command stamped with state k's stamp, the position reference
of step k and the solve's diagnostics. The episode is the simulator's announcement unless a
parameter overrides it (:mod:`t2s_controller.controller_node_params`). The start-up handshake, the
weight updates, the lockstep wait and what the node does with invalid input: docs/interfaces.md
("Controller").
"""
from __future__ import annotations

import json
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, String

from t2s_common.core import topics
from t2s_common.core.methods import load_method, required_versions
from t2s_common.plants import Plant, get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros import viz
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.managed import ManagedNode, follows, msg_to_episode
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import ParameterError, validate
from t2s_common.ros.qos import LATCHED, STREAM
from t2s_common.ros.trace import EventTrace
from t2s_controller.controller import GATE_REFUSAL
from t2s_controller.controller_node_params import FOLLOWED, PARAMS, WAIT_FOR, episode_params
from t2s_controller.factory import controller_from_params
from t2s_controller.state_gate import StateGate
from t2s_controller.weight_inbox import WeightInbox


class ControllerNode(ManagedNode):
    """Thin adapter around :class:`t2s_controller.controller.Controller`; one episode per
    lifecycle cycle.

    configure: the parameters and the publishers; the MPC is built (from the compile cache) as
    soon as the episode is known too (the simulator's announcement, followed unless a parameter
    overrides it). activate: take weights, and states once ready; deactivate: stop taking them;
    cleanup: free the MPC and the publishers.
    """

    episode_state = ('core', 'built_for', 'episode')

    def __init__(self) -> None:
        super().__init__('controller_node', PARAMS)
        self.core = None
        self.trace = None
        self.episode: dict | None = None
        self.built_for: dict | None = None   # the parameters the core was built with
        self.sub_state = None
        self.sub_disturbance = None
        self.create_subscription(String, topics.EPISODE, self._on_episode, LATCHED)

    def configure(self, p: dict) -> None:
        method = load_method(p['method'])
        self.learns = method.network is not None
        if method.estimated_disturbance:
            if p['state_source'] != 'estimate':
                raise ParameterError(f"method {method.name} flies on the estimator: parameter "
                                     f"'state_source' must be 'estimate', got {p['state_source']!r}")
            if not follows(p['plant']):   # else checked when the episode's plant is known
                try:
                    get_plant(p['plant']).estimated_disturbance(
                        np.zeros(len(get_plant(p['plant']).residual_idx)))
                except ValueError as exc:
                    raise ParameterError(str(exc)) from None
        lo, hi = p['thrust_min_n'], p['thrust_max_n']
        if not (follows(lo) or follows(hi) or lo < hi):
            raise ParameterError(f'parameter \'thrust_min_n\' = {lo!r} must be below parameter '
                                 f'\'thrust_max_n\' = {hi!r}')
        self.pending: tuple[np.ndarray, int, int] | None = None  # (x, stamp_ns, step)
        self.pending_since = 0.0
        self.last_cmd: JointState | None = None
        self.answered: tuple[int, int] | None = None  # (stamp_ns, step) of the last solve
        self.answered_since = 0.0  # when that state arrived (monotonic s)
        self.faults = FaultLog(self.get_logger())
        self.trace = EventTrace('controller')   # T2S_TRACE_DIR: states in, solves, commands out
        self.counts = {'rejected_states': 0, 'rejected_weights': 0, 'superseded_weights': 0,
                       'safe_commands': 0, 'weight_timeouts': 0, 'resyncs': 0, 'solves': 0,
                       'resolves': 0}
        self.last_weight_arrival = None
        self.early_weights: dict[str, Float32MultiArray] = {}
        self.inbox: WeightInbox[Float32MultiArray] = WeightInbox()   # realtime: one check a period
        self.pub_cmd = self.create_publisher(JointState, topics.CMD, STREAM)
        self.pub_ref = self.create_publisher(PointStamped, topics.REFERENCE, STREAM)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.MPC_DIAGNOSTICS, STREAM)
        self.pub_config = self.create_publisher(String, topics.MPC_CONFIG, LATCHED)
        self.wrench: np.ndarray | None = None   # newest held wrench (quad3d oracle, dob)
        self.wrench_stamp_ns = -1
        # Viewer topics (t2s_common.ros.viz): the plan of every solve and its reference.
        self.pub_paths = ((self.create_publisher(Path, topics.PREDICTED_PATH, STREAM),
                           self.create_publisher(Path, topics.REFERENCE_PATH, STREAM))
                          if p['publish_paths'] else None)
        self.path_msgs = [None, None]   # reused messages (viz.path_msg: filled in place)
        # one message per per-step publisher, refilled every solve (conversions)
        self.msg_cmd: JointState | None = None   # made for the plant's rotors when built
        self.msg_ref = conv.point_to_msg(0.0, 0.0, 0)
        self.msg_diag: DiagnosticArray | None = None
        if self.episode is not None and any(follows(p[k]) for k in FOLLOWED):
            validate(PARAMS, episode_params(p, self.episode))   # an announcement before configure
        if self.episode is not None or not any(follows(p[k]) for k in WAIT_FOR):
            self._build()
        else:
            self.get_logger().info(f'waiting for the episode on {topics.EPISODE}')

    def _on_episode(self, msg: String) -> None:
        try:
            episode = msg_to_episode(msg)
            if self.configured:
                validate(PARAMS, episode_params(self.p, episode))
        except (ValueError, TypeError) as exc:
            self.get_logger().error(f'ignoring the episode announcement: {exc}')
            return
        self.episode = episode
        if self.configured and episode_params(self.p, episode) != self.built_for:
            self._build()

    def _build(self) -> None:
        """Build the core for the parameters with the episode's values (the MPC: compile cache)."""
        q = episode_params(self.p, self.episode or {})
        if self.core is not None:
            self.get_logger().info('a new episode was announced: rebuilding the MPC')
        t0 = time.perf_counter()
        try:
            core = controller_from_params(q)
        except ValueError as exc:   # e.g. a task or weights the plant does not have
            self.core = None
            self.built_for = q
            self.get_logger().error(f'cannot build the controller for this episode: {exc}')
            return
        self.core = core
        self.built_for = q
        plant = core.plant
        self.plant = plant
        self.msg_cmd = conv.command_to_msg(np.zeros(plant.nu), 0, plant=plant)
        self._disturbance_subscription()
        method, mpc_cfg = self.core.method, self.core.mpc.config
        self.get_logger().info(f'{method.name} MPC of the {plant.name} plant built in '
                               f'{time.perf_counter() - t0:.2f} s '
                               f'(N={mpc_cfg.horizon_steps}, t_p={mpc_cfg.horizon_s} s, '
                               f'{self.core.mpc.n_params} runtime weights, QP {mpc_cfg.qp_solver}, '
                               f'measurement delay {self.core.measurement_delay_steps} steps '
                               f'compensated); {q["mode"]} episode, {q["task"]}, '
                               f'{q["duration_s"]:g} s')
        self.period_ns = int(round(1e9 / q['control_rate_hz']))
        self.n_steps = int(round(q['duration_s'] * q['control_rate_hz']))
        self.lockstep = q['mode'] == 'lockstep'
        self.gate = StateGate(self.period_ns, self.n_steps, self.lockstep, q['resync_after_s'])
        self.pub_config.publish(String(data=json.dumps(
            {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in q.items()})))
        early, self.early_weights = self.early_weights, {}
        for set_name, msg in early.items():
            self._on_weights(msg, set_name)

    def _disturbance_subscription(self) -> None:
        """The oracle of a plant without a disturbance schedule (quad3d) takes the measured
        disturbance from the plant's disturbance topic (the wind wrench); ``dob`` the estimator's
        disturbance estimate (``/t2s/estimate/disturbance_wrench``); every other controller
        takes none (and no controller ever takes the ground truth).
        """
        topic = (self.plant.disturbance_topic if self.core.oracle_measured else
                 topics.DISTURBANCE_ESTIMATE if self.core.holds_estimate else None)
        if self.sub_disturbance is not None and self.sub_disturbance.topic_name != topic:
            self.destroy_subscription(self.sub_disturbance)
            self.sub_disturbance = None
        if topic is not None and self.sub_disturbance is None:
            self.sub_disturbance = self.create_subscription(
                conv.DISTURBANCE_TYPES[topic], topic, self._on_disturbance, STREAM)
        self.disturbance_topic = topic
        self.wrench, self.wrench_stamp_ns = None, -1

    def _on_disturbance(self, msg) -> None:
        try:
            w, stamp_ns = conv.msg_to_disturbance_vector(self.disturbance_topic, msg)
            if w.shape != (self.plant.n_stage_params,) or not np.all(np.isfinite(w)):
                raise ValueError(f'{w.size} values, expected {self.plant.n_stage_params} finite')
        except ValueError as exc:
            self.faults.report(f'ignoring a disturbance message: {exc}')
            return
        if stamp_ns >= self.wrench_stamp_ns:
            self.wrench, self.wrench_stamp_ns = w, stamp_ns
            self._try_solve()

    def activate(self) -> None:
        if self.learns:
            for set_name, topic in (('fast', topics.WEIGHTS_FAST), ('slow', topics.WEIGHTS_SLOW)):
                self.inputs.append(self.create_subscription(
                    Float32MultiArray, topic, lambda msg, s=set_name: self._on_weights(msg, s),
                    LATCHED))
            self.get_logger().info('waiting for the initial weights before taking states')
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.inputs.append(self.create_timer(0.005, self._try_solve, clock=wall))
        # Subscribe to states last: a matched state subscription means the solver is built and
        # (learned methods) the initial weights have arrived.
        self.startup_timer = self.create_timer(0.01, self._subscribe_states, clock=wall)
        self.inputs.append(self.startup_timer)

    def deactivate(self) -> None:
        super().deactivate()
        self.sub_state = self.pending = None

    def cleanup(self) -> None:
        """Write the event trace (if ``T2S_TRACE_DIR``), free the MPC and the publishers, drop the
        disturbance subscription.
        """
        if self.trace is not None:
            self.trace.write()
            self.trace = None
        super().cleanup()
        if self.sub_disturbance is not None:
            self.destroy_subscription(self.sub_disturbance)
            self.sub_disturbance = None

    def _subscribe_states(self) -> None:
        """Take states once the outputs are matched, the MPC is built and (learned methods) the
        initial weights are in.
        """
        if self.sub_state is not None or self.core is None or not self.active:
            return
        need = self.p['wait_output_subscribers']
        if any(pub.get_subscription_count() < need
               for pub in (self.pub_cmd, self.pub_ref, self.pub_diag)):
            return
        if not self.core.ready(0):
            return
        self.startup_timer.cancel()
        if not self.lockstep:   # the first state must be answered within its period
            t0 = time.perf_counter()
            primed = self.core.prime()
            self.get_logger().info(f'realtime: MPC primed at the reference\'s first state in '
                                   f'{(time.perf_counter() - t0) * 1e3:.1f} ms (status '
                                   f'{primed.status})')
        topic = topics.ESTIMATE if self.p['state_source'] == 'estimate' else topics.STATE
        self.sub_state = self.create_subscription(Odometry, topic, self._on_state, STREAM)
        self.inputs.append(self.sub_state)
        self.get_logger().info('ready: taking states')

    # ------------------------------------------------------------------------------ inputs
    def _on_state(self, msg: Odometry) -> None:
        if self.core is None:
            return
        try:
            x, stamp_ns = conv.msg_to_state(msg, self.plant)
        except ValueError as exc:
            self._reject_state(str(exc))
            return
        now = time.monotonic()
        self.trace.mark('state_in', stamp_ns // self.period_ns)
        verdict = self.gate.admit(x, stamp_ns, now)
        if verdict.action == 'resend':
            self.pub_cmd.publish(self.last_cmd)  # the simulator re-sent a state we answered
        elif verdict.action == 'reject':
            self._reject_state(verdict.reason)
        elif verdict.action == 'solve':
            if verdict.resync:
                self.counts['resyncs'] += 1
                self.core.reset()
                self.get_logger().warning(f'step {verdict.step}: {verdict.reason}; cold start')
            self.pending = (x, stamp_ns, verdict.step)
            self.pending_since = now
            self._try_solve()

    def _reject_state(self, reason: str) -> None:
        self.counts['rejected_states'] += 1
        self.faults.report(f'ignoring state: {reason}')

    def _on_weights(self, msg: Float32MultiArray, set_name: str) -> None:
        if self.core is None:   # the episode is not known yet: offered once the MPC is built
            self.early_weights[set_name] = msg
            return
        if not self.lockstep:   # realtime: at most one check of each set per control period
            msg = self.inbox.arrive(set_name, msg, -1 if self.answered is None else self.answered[1])
            self.counts['superseded_weights'] = self.inbox.superseded
            if msg is None:
                return
        self._take_weights(msg, set_name)

    def _take_due_weights(self, step: int) -> None:
        """Realtime, once the command of ``step`` is out: check the weights that waited for it."""
        for set_name, msg in self.inbox.due(step):
            self._take_weights(msg, set_name)

    def _take_weights(self, msg: Float32MultiArray, set_name: str) -> None:
        """Offer one weight message to the core (validation, versions, the safety gate)."""
        was_stopped = self.core.updates_stopped
        try:
            ws = conv.msg_to_weights(msg)
            reason = (self.core.offer(ws) if ws.set_name == set_name else
                      f'a {ws.set_name} set on the {set_name} weights topic')
        except (ValueError, KeyError, TypeError) as exc:
            reason = f'malformed weight message: {exc}'
        if reason is not None:
            self.counts['rejected_weights'] += 1
            self.faults.report(f'rejected weight update: {reason}; keeping the last good weights')
            if reason.startswith(GATE_REFUSAL):
                self._try_solve()   # a state waiting for this update goes on without it
            return
        self.trace.mark(f'{ws.set_name}_in', ws.step)
        if was_stopped:
            self.get_logger().info(f'weight updates resumed: {ws.set_name} version {ws.version} '
                                   f'(trained through step {ws.step})')
        self.last_weight_arrival = time.monotonic()
        self._subscribe_states()
        self._try_solve()
        if (not self.lockstep and self.pending is None and self.answered is not None
                and time.monotonic() - self.answered_since
                <= self.p['resolve_within_periods'] * self.period_ns * 1e-9):
            # Realtime: the state this update was trained through has been answered already;
            # re-solve it with the new weights now rather than at the next state, one period later
            # (while the new command can still reach the simulator before that step is taken).
            out = self.core.resolve()
            if out is not None:
                self.counts['resolves'] += 1
                self._publish_result(*out, *self.answered, time.time_ns(), resolved=True)

    # ------------------------------------------------------------------------------- solve
    def _try_solve(self) -> None:
        if self.pending is None:
            return
        x, stamp_ns, step = self.pending
        if self.lockstep and self.core.must_wait(step):
            waited = time.monotonic() - self.pending_since
            if waited < self.p['weight_timeout_s']:
                return
            self.counts['weight_timeouts'] += 1
            self.core.stop_waiting()
            due = required_versions(self.core.method, step)
            self.get_logger().error(
                f'step {step}: the weight updates due (versions {due}) did not arrive within '
                f'{self.p["weight_timeout_s"]} s: updates stopped (the learner may have died); flying '
                f'on the last good weights {self.core.versions}, not waiting again until an update '
                'arrives')
        held = self.core.held_disturbance_step(step)
        if self.lockstep and held is not None and held >= 0 \
                and self.wrench_stamp_ns < held * self.period_ns:
            # Lockstep: the wrench a solve holds (the oracle's of the step before, the estimate's
            # of this step) comes with the state; wait for it.
            if time.monotonic() - self.pending_since < self.p['weight_timeout_s']:
                return
            self.faults.report(f'step {step}: no disturbance wrench of step {held} within '
                               f'{self.p["weight_timeout_s"]} s; the {self.core.method.name} '
                               'holds the newest one')
        self.pending = None
        result, applied = self.core.solve(x, stamp_ns * 1e-9, self.wrench)
        solved_wall_ns = time.time_ns()  # bench_update.py: publish -> applied latency
        self._log_safety_events(step)
        self.counts['solves'] += 1
        self.answered, self.answered_since = (stamp_ns, step), self.pending_since
        self._publish_result(result, applied, stamp_ns, step, solved_wall_ns)
        if self.inbox:
            self._take_due_weights(step)

    def _log_safety_events(self, step: int) -> None:
        """Log the core's fallback switches (t2s_controller.safety)."""
        for event in self.core.safety_events:
            self.get_logger().error(f'step {step}: {event}')
        self.core.safety_events.clear()

    def _publish_result(self, result, applied, stamp_ns: int, step: int, solved_wall_ns: int,
                        resolved: bool = False) -> None:
        """Publish the command, reference (not again for a re-solve) and diagnostics of one solve
        of ``step``; ``resolved``: a re-solve with newly arrived weights (realtime).
        """
        if result.status != 0:
            self.counts['safe_commands'] += 1
            self.faults.report(f'step {step}: MPC failed (status {result.status}, '
                               f'{result.qp_status}); publishing the safe command, the next step '
                               'starts cold', level='error')
        cmd = conv.command_to_msg(result.u, stamp_ns, self.msg_cmd)
        self.trace.mark('resolved' if resolved else 'solved', step)
        self.pub_cmd.publish(cmd)
        self.trace.mark('cmd_out', step)
        self.hand_over()   # the simulator's receive thread first, then the rest of the step
        self.last_cmd = cmd
        self.gate.answered(time.monotonic())
        if not resolved:
            ref = self.core.reference.state(stamp_ns * 1e-9)
            pos = _poses(self.plant, ref[None, :])[0][0]
            msg_ref = conv.point_to_msg(pos[0], pos[2], stamp_ns, self.msg_ref)
            msg_ref.point.y = float(pos[1])
            self.pub_ref.publish(msg_ref)
        values = {'step': step, 'resolved': resolved, 'solve_ms': result.solve_ms,
                  'status': result.status,
                  'qp_status': result.qp_status, **{f'{k}_version': v for k, v in
                                                   self.core.versions.items()},
                  'weights_age_steps': self.core.weights_age_steps(step),
                  'updates_stopped': self.core.updates_stopped,
                  'applied': ','.join(f'{a.set_name}:{a.version}' for a in applied), **self.counts,
                  **self.core.safety_status(),
                  **({'apply_wall_ns': solved_wall_ns} if applied else {})}
        self.msg_diag = conv.diagnostics_to_msg('t2s_controller', values, stamp_ns,
                                                level=0 if result.status == 0 else 2,
                                                msg=self.msg_diag)
        self.pub_diag.publish(self.msg_diag)
        if self.pub_paths is not None:
            self._publish_paths(result, stamp_ns, resolved)

    def _publish_paths(self, result, stamp_ns: int, resolved: bool) -> None:
        """Predicted trajectory of a successful solve and (not again for a re-solve) the reference
        over its horizon, pose k stamped t + k dt (after the command: off the critical path).
        """
        # A Path costs rclpy ~0.3 ms to fill and serialize: built only for a subscriber (a viewer,
        # the recorder), as visualization topics are.
        want = [pub.get_subscription_count() > 0 for pub in self.pub_paths]
        mpc_cfg = self.core.mpc.config
        dt_ns = int(round(mpc_cfg.dt_s * 1e9))
        if want[0] and result.status == 0 and np.all(np.isfinite(result.x_pred)):
            self.path_msgs[0] = viz.path_msg(*_poses(self.plant, result.x_pred), stamp_ns, dt_ns,
                                             self.path_msgs[0])
            self.pub_paths[0].publish(self.path_msgs[0])
        if want[1] and not resolved:
            refs = self.core.reference.horizon(stamp_ns * 1e-9, mpc_cfg.dt_s,
                                               mpc_cfg.horizon_steps + 1)
            self.path_msgs[1] = viz.path_msg(*_poses(self.plant, refs), stamp_ns, dt_ns,
                                             self.path_msgs[1])
            self.pub_paths[1].publish(self.path_msgs[1])


def _poses(plant: Plant, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and orientations [x, y, z, w] (n, 4) of the states (n, nx) of ``plant``
    (:meth:`~t2s_common.plants.Plant.to_odometry`).
    """
    poses = [plant.to_odometry(x)[:2] for x in states]
    return (np.array([np.asarray(p, dtype=float) for p, _ in poses]),
            np.array([np.asarray(q, dtype=float) for _, q in poses]))


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_controller controller_node``."""
    return run_node(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
