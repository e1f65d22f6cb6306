"""Simulator node: steps the vehicle of ``plant`` at the control rate, one episode per lifecycle cycle.

Its topics, the episode announcement, the status counters and the deadline rule by which it takes
commands are docs/interfaces.md; modes and faults docs/running.md. The node converts messages and
keeps the timers; the simulator (:mod:`t2s_sim.protocol`), the tick clock
(:mod:`t2s_sim.tick_clock`) and the deadline rule (:mod:`t2s_sim.deadline`) are ROS-free.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from t2s_common.core import topics
from t2s_common.plants import PLANTS, get_plant
from t2s_common.plants.planar_disturbance import PROTOCOLS
from t2s_common.ros import conversions as conv
from t2s_common.ros import gc_control
from t2s_common.ros.faultlog import FaultLog
from t2s_common.ros.managed import AUTOSTART, ManagedNode, episode_to_msg
from t2s_common.ros.node_main import run_node
from t2s_common.ros.params import (
    ParameterError,
    ParamSpec,
    nan_or,
    non_negative,
    one_of,
    positive,
    thrust_bounds,
)
from t2s_common.ros.qos import LATCHED, STREAM
from t2s_common.ros.scheduling import SCHEDULING_PARAMS
from t2s_common.ros.trace import EventTrace
from t2s_sim.deadline import DeadlineLedger
from t2s_sim.protocol import simulator_class
from t2s_sim.sim_base import SimConfig
from t2s_sim.tick_clock import Tick, TickClock, period_jitter_us

NAN = float('nan')
#: Realtime: a tick more than this behind its due time (s) is a stall of the simulator itself.
STALL_S = 0.002

_PLANTS = {name: get_plant(name) for name in PLANTS}
#: Every plant's tasks and disturbances (a value is checked against the chosen plant's at configure).
_TASKS = tuple(dict.fromkeys(t for pl in _PLANTS.values() for t in pl.tasks))
_DISTURBANCES = tuple(dict.fromkeys(d for pl in _PLANTS.values() for d in pl.disturbances))


def _choices(kind: str) -> str:
    return '; '.join(f'{name}: {", ".join(getattr(pl, kind))}' for name, pl in _PLANTS.items())


PARAMS = (
    ParamSpec('plant', 'planar', 'the vehicle: ' + ', '.join(PLANTS), one_of(*PLANTS)),
    ParamSpec('mode', 'lockstep', 'lockstep (simulator is the clock) or realtime (wall-clock paced)',
              one_of('lockstep', 'realtime')),
    ParamSpec('duration_s', 20.0, 'episode length in seconds of sim time', positive),
    ParamSpec('physics_rate_hz', NAN, 'PyBullet step rate (an integer multiple of the control '
              'rate); NaN = the plant\'s (planar 250, quad3d 500)', nan_or(positive)),
    ParamSpec('control_rate_hz', 50.0, 'rate of states and commands', positive),
    ParamSpec('seed', 42, 'episode seed: initial state, disturbance and every effect\'s noise',
              non_negative),
    ParamSpec('task', 'stabilization', 'reference the controller tracks, per plant: '
              + _choices('tasks'), one_of(*_TASKS)),
    ParamSpec('disturbance', 'periodic', 'disturbance kind (quad3d: the wind scenario), per plant: '
              + _choices('disturbances'), one_of(*_DISTURBANCES)),
    ParamSpec('protocol', 'scaled', 'disturbance magnitudes: scaled (x100, default) or paper',
              one_of(*PROTOCOLS)),
    ParamSpec('amplitude', NAN, 'disturbance amplitude A (m/s^2); NaN = protocol default',
              nan_or(non_negative)),
    ParamSpec('period_s', NAN, 'disturbance period T (s); NaN = protocol default', nan_or(positive)),
    ParamSpec('slope', NAN, 'linear slope kappa (m/s^3); NaN = protocol default', nan_or(lambda v: None)),
    ParamSpec('noise_std', NAN, 'disturbance noise sigma (m/s^2); NaN = protocol default',
              nan_or(non_negative)),
    ParamSpec('wait_subscribers', 1, 'state subscribers to wait for before step 0', non_negative),
    ParamSpec('wait_applied_subscribers', 0, 'applied-command subscribers to wait for before step '
              '0, all of them (the monitor, learner, estimator, recorder, markers node)',
              non_negative),
    ParamSpec('wait_output_subscribers', 0, '/clock, disturbance and ground-truth subscribers '
              '(recorder) to wait for before step 0 (the least of each)', non_negative),
    ParamSpec('wait_truth_subscribers', 0, 'ground-truth subscribers to wait for before step 0, '
              'all of them (the monitor, recorder, markers node); at least '
              'wait_output_subscribers', non_negative),
    ParamSpec('wait_disturbance_subscribers', 0, 'disturbance subscribers to wait for before step '
              '0, all of them (the recorder, a measuring oracle, the markers node); at least '
              'wait_output_subscribers', non_negative),
    ParamSpec('startup_timeout_s', 60.0, 'give up waiting for subscribers after this long (wall s)',
              positive),
    ParamSpec('command_timeout_s', 2.0, 'lockstep: wall time to wait for a command before failsafe',
              positive),
    ParamSpec('resend_period_s', 0.2, 'lockstep: re-publish the waiting state this often (wall s)',
              positive),
    ParamSpec('max_timeouts', 5, 'lockstep: consecutive timeouts that end the episode', positive),
    ParamSpec('hold_steps', 5, 'realtime: steps to hold the last command before failsafe', positive),
    ParamSpec('rephase_after_s', 0.005, 'realtime: a state published with more than this (wall s) '
              'of its period lost (a stall) restarts the control period from its publication, so '
              'the controller still gets a full period for it; 0 = phase-locked ticks (after a '
              'stall the next tick comes early, on the old phase)', non_negative),
    ParamSpec('stall_grace_s', 0.005, 'realtime: when the simulator itself was stalled (its tick '
              'more than 2 ms late) and the command is missing, wait this long (wall s) for it '
              'before stepping without it: the controller lost its window in the same stall; '
              '0 = step at once', non_negative),
    ParamSpec('thrust_min_n', NAN, 'lower bound of each rotor\'s thrust (N), the plant\'s actuator '
              'limit (commands are clipped to it); NaN = the plant\'s (planar 0.0563, quad3d 0.0281)',
              nan_or(non_negative)),
    ParamSpec('thrust_max_n', NAN, 'upper bound of each rotor\'s thrust (N), the plant\'s actuator '
              'limit; NaN = the plant\'s (planar 0.2967, quad3d 0.1488)', nan_or(positive)),
    # quad3d: the protocol's effects (t2s_sim.quad3d_effects.make_effects_config)
    ParamSpec('rotor_drag', True, 'quad3d: drag of each rotor in the local relative airflow', None),
    ParamSpec('motor_lag', True, 'quad3d: first-order motor response (25 ms)', None),
    ParamSpec('motor_gain_error', True, 'quad3d: per-rotor thrust gain error, drawn per episode',
              None),
    ParamSpec('thrust_noise', True, 'quad3d: correlated thrust noise', None),
    ParamSpec('measurement_delay_steps', 1, 'quad3d: control steps by which /t2s/state lags the '
              'true state (0 = none; planar: always 0)', non_negative),
    ParamSpec('measurement_noise', True, 'quad3d: correlated noise on the measured state', None),
    # quad3d: the world (t2s_sim.quad3d_sim.WorldConfig)
    ParamSpec('ground', True, 'quad3d: a ground plane at z = 0', None),
    ParamSpec('touchdown_speed_mps', 1.0, 'quad3d: a ground contact faster than this ends the '
              'episode as ground_impact (m/s)', positive),
    ParamSpec('max_tilt_deg', 90.0, 'quad3d: a tilt of the body z axis past this ends the episode '
              'as flipped (deg)', positive),
    ParamSpec('geofence_m', 10.0, 'quad3d: leaving |x|, |y| <= this or z <= this ends the episode '
              'as geofence (m)', positive),
    *SCHEDULING_PARAMS,
    AUTOSTART,
)


def resolve_params(p: dict, plant) -> dict:
    """The node parameters ``p`` with the plant's defaults filled in (``physics_rate_hz``,
    ``thrust_min_n``, ``thrust_max_n`` NaN) and checked against the plant: its tasks, its
    disturbances, consistent thrust bounds. Raises :class:`ParameterError` naming the parameter.
    """
    if p['task'] not in plant.tasks:
        raise ParameterError(f"parameter 'task' = {p['task']!r} is not a task of plant "
                             f"{plant.name!r}: {', '.join(plant.tasks)}")
    if p['disturbance'] not in plant.disturbances:
        raise ParameterError(f"parameter 'disturbance' = {p['disturbance']!r} is not a disturbance "
                             f"of plant {plant.name!r}: {', '.join(plant.disturbances)}")
    out = dict(p)
    if np.isnan(p['physics_rate_hz']):
        out['physics_rate_hz'] = float(simulator_class(plant).DEFAULT_PHYSICS_RATE_HZ)
    out['thrust_min_n'], out['thrust_max_n'] = thrust_bounds(p, float(plant.u_min[0]),
                                                             float(plant.u_max[0]))
    return out


class SimNode(ManagedNode):
    """Thin adapter around the plant's simulator (:mod:`t2s_sim.protocol`); one episode per
    lifecycle cycle.

    configure: the PyBullet world, the initial state and the disturbance of the episode, its
    publishers, and the announcement of the episode on ``/t2s/episode``; activate: take commands,
    wait for the state subscribers, step 0; deactivate: stop; cleanup: free the world.
    """

    def __init__(self) -> None:
        super().__init__('sim_node', PARAMS)
        self.sim = None
        self.trace = None
        self.sub_cmd = None
        self.timers_: list = []

    def configure(self, p: dict) -> None:
        self.plant = get_plant(p['plant'])
        sim_p = resolve_params(p, self.plant)
        sim_cls = simulator_class(self.plant)
        self.rng = np.random.default_rng(int(p['seed']))
        x0 = self.plant.sample_initial_state(self.rng, p['task'])
        self.sim_cfg = SimConfig(physics_rate_hz=sim_p['physics_rate_hz'],
                                 control_rate_hz=p['control_rate_hz'], duration_s=p['duration_s'])
        self.sim = sim_cls.from_node_params(sim_p, self.sim_cfg, self.rng)
        self.sim.reset(x0)
        self.period_ns = int(round(1e9 / p['control_rate_hz']))
        self.n_steps = int(round(p['duration_s'] * p['control_rate_hz']))
        self.ledger = DeadlineLedger(np.clip(self.sim.u_hover, self.sim.u_min, self.sim.u_max),
                                     self.period_ns, p['hold_steps'], p['mode'] == 'realtime')
        self.counts = self.ledger.counts
        self.tick_timer = None
        # realtime: a tick after a stall of the simulator waiting for its command (stall_grace_s)
        self.grace_timer = None
        self.grace_tick: Tick | None = None
        self.tick_clock = TickClock(self.period_ns, int(round(p['rephase_after_s'] * 1e9)))
        # realtime: wall time (monotonic ns) of every tick; the period jitter in the final status
        self.tick_ns = np.zeros(self.n_steps + 1 if p['mode'] == 'realtime' else 0, dtype=np.int64)
        self.n_ticks = 0
        self.pending_u: np.ndarray | None = None  # lockstep: the command answering the current state
        self.started = False
        self.done = False
        self.reason = ''
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.t_wait_start = 0.0
        self.t_last_publish = 0.0
        self.faults = FaultLog(self.get_logger())
        self.trace = EventTrace('sim')   # T2S_TRACE_DIR: ticks, states out, commands in

        self.pub_clock = self.create_publisher(ClockMsg, topics.CLOCK, STREAM)
        self.pub_state = self.create_publisher(Odometry, topics.STATE, STREAM)
        self.pub_truth = self.create_publisher(Odometry, topics.GROUND_TRUTH, STREAM)
        dist_topic = self.plant.disturbance_topic
        self.pub_dist = self.create_publisher(conv.DISTURBANCE_TYPES[dist_topic], dist_topic, STREAM)
        self.pub_applied = self.create_publisher(JointState, topics.APPLIED_CMD, STREAM)
        self.pub_status = self.create_publisher(DiagnosticArray, topics.SIM_STATUS, LATCHED)
        self.pub_episode = self.create_publisher(String, topics.EPISODE, LATCHED)
        # one message per per-step publisher, refilled every step (conversions)
        x = self.sim.state()
        pl = self.plant
        self.msgs = {'clock': conv.clock_to_msg(0), 'state': conv.state_to_msg(x, 0, plant=pl),
                     'truth': conv.state_to_msg(x, 0, plant=pl),
                     'applied': conv.command_to_msg(np.zeros(pl.nu), 0, plant=pl),
                     'dist': conv.disturbance_vector_to_msg(
                         dist_topic, np.zeros(conv.DISTURBANCE_SIZES[dist_topic]), 0)}
        self.msg_episode = episode_to_msg(
            {**p, 'measurement_delay_steps': int(self.sim.measurement_delay_steps),
             **self.sim.oracle_announcement})
        self.pub_episode.publish(self.msg_episode)
        self.get_logger().info(
            f'{p["mode"]} episode: {p["plant"]}, seed {p["seed"]}, {p["task"]}, {p["disturbance"]} '
            f'({p["protocol"]}), {self.n_steps} steps, physics {sim_p["physics_rate_hz"]:g} Hz, '
            f'measurement delay {self.sim.measurement_delay_steps} step(s), '
            f'x0 {np.round(x0, 4).tolist()}')
        self._publish_status()

    def activate(self) -> None:
        self.sub_cmd = self.create_subscription(JointState, topics.CMD, self._on_command, STREAM)
        self.t_startup = time.monotonic()
        self.startup_timer = self._timer(0.02, self._wait_for_subscribers)

    def deactivate(self) -> None:
        for timer in self.timers_:
            self.destroy_timer(timer)
        self.timers_ = []
        self.tick_timer = self.grace_timer = None
        if self.sub_cmd is not None:
            self.destroy_subscription(self.sub_cmd)
            self.sub_cmd = None
        if self.sim is not None and not self.done:
            self._finish('deactivated')

    def cleanup(self) -> None:
        """Release the PyBullet client and the publishers; write the event trace (if
        ``T2S_TRACE_DIR``).
        """
        if self.sim is not None:
            self.sim.close()
            self.sim = None
        if self.trace is not None:
            self.trace.write()
            self.trace = None
        for pub in list(self.publishers):
            if pub.topic_name.startswith(topics.NAMESPACE) or pub.topic_name == topics.CLOCK:
                self.destroy_publisher(pub)

    def _timer(self, period_s: float, callback):
        timer = self.create_timer(period_s, callback, clock=self.wall)
        self.timers_.append(timer)
        return timer

    # ----------------------------------------------------------------------------------- start
    def _outputs(self) -> dict[str, tuple[Any, int]]:
        """Each per-step output: (publisher, subscribers step 0 waits for)."""
        p = self.p
        floor = p['wait_output_subscribers']
        return {'state': (self.pub_state, p['wait_subscribers']),
                'applied': (self.pub_applied, p['wait_applied_subscribers']),
                'clock': (self.pub_clock, floor),
                'truth': (self.pub_truth, max(floor, p['wait_truth_subscribers'])),
                'disturbance': (self.pub_dist, max(floor, p['wait_disturbance_subscribers']))}

    def _unwaited_subscribers(self) -> dict[str, str]:
        """Outputs with more matched subscribers than step 0 waited for: ``name -> 'have/waited'``.
        Such a subscriber may have matched after the first steps and missed them (a reliable
        volatile writer keeps a sample only for the readers matched when it was published).
        """
        out = {}
        for name, (pub, need) in self._outputs().items():
            have = pub.get_subscription_count()
            if have > need:
                out[name] = f'{have}/{need}'
        return out

    def _wait_for_subscribers(self) -> None:
        have = self.pub_state.get_subscription_count()
        if all(pub.get_subscription_count() >= need for pub, need in self._outputs().values()):
            self.startup_timer.cancel()
            self.started = True
            self.get_logger().info(f'{have} state subscriber(s) matched; starting the episode')
            self._publish_step()
            if self.p['mode'] == 'lockstep':
                self._timer(0.01, self._lockstep_watchdog)
            else:
                self.tick_timer = self._timer(1.0 / self.p['control_rate_hz'], self._realtime_tick)
                if self.p['stall_grace_s'] > 0:
                    self.grace_timer = self._timer(self.p['stall_grace_s'], self._grace_expired)
                    self.grace_timer.cancel()
        elif time.monotonic() - self.t_startup > self.p['startup_timeout_s']:
            self.startup_timer.cancel()
            self._finish(f'startup_timeout: {have} of {self.p["wait_subscribers"]} state '
                         f'subscribers after {self.p["startup_timeout_s"]} s')

    # ------------------------------------------------------------------------------ commands
    def _on_command(self, msg: JointState) -> None:
        try:
            u, stamp_ns = conv.msg_to_command(msg, self.plant)
        except ValueError as exc:
            self._reject(str(exc))
            return
        step = self.ledger.stamp_step(stamp_ns)
        if step is None:
            self._reject(f'stamp {stamp_ns} ns is not on the {self.period_ns} ns control grid')
            return
        self.trace.mark('cmd_in', step)
        if not self.started or self.done:
            return
        if step < self.sim.step_index:   # its step was taken: not applied
            if self.ledger.discard_late(step):
                self.trace.mark('late_discarded', step)
        elif self.p['mode'] == 'lockstep':
            if step == self.sim.step_index and self.pending_u is None:
                self.pending_u = u
                self._lockstep_advance()
        elif step == self.sim.step_index:
            # the newest command for the newest answered state wins (the controller re-solves a
            # state when weights arrive after it)
            ended = self.ledger.hold(u, step)
            if ended:
                self.get_logger().info(f'commands resumed at step {step} after {ended} steps without one')
            if self.grace_tick is not None and step == self.sim.step_index:
                self._end_grace()   # the command the stalled tick waits for

    def _reject(self, reason: str) -> None:
        self.counts['rejected'] += 1
        self.faults.report(f'rejected command ({reason}); keeping the last valid command')

    # ------------------------------------------------------------------------------ stepping
    def _apply(self, u: np.ndarray) -> None:
        result = self.sim.step(u)
        if result.clipped:
            self.counts['clipped'] += 1
            self.faults.report(
                f'command {np.round(u, 4).tolist()} N out of [{self.sim.u_min[0]}, '
                f'{self.sim.u_max[0]}] N: clipped to {np.round(result.applied_u, 4).tolist()}')
        stamp = result.step * self.period_ns
        m = self.msgs
        self.pub_applied.publish(conv.command_to_msg(result.applied_u, stamp, m['applied']))
        self.pub_dist.publish(conv.disturbance_vector_to_msg(
            self.plant.disturbance_topic, result.disturbance, stamp, m['dist']))
        if self.sim.crash is not None:
            self.done = True
            self.reason = self.sim.crash
        elif self.sim.step_index >= self.n_steps:
            self.done = True
            self.reason = 'duration_reached'
        self._publish_step()
        if self.done:
            self._finish(self.reason)
        elif self.sim.step_index % 50 == 0:
            self._publish_status()

    def _publish_step(self) -> None:
        stamp = self.sim.step_index * self.period_ns
        self.pub_clock.publish(conv.clock_to_msg(stamp, self.msgs['clock']))
        pl, m = self.plant, self.msgs
        self.pub_state.publish(conv.state_to_msg(self.sim.measured_state(), stamp, m['state'], pl))
        self.pub_truth.publish(conv.state_to_msg(self.sim.state(), stamp, m['truth'], pl))
        self.t_wait_start = self.t_last_publish = time.monotonic()
        self.trace.mark('state_out', self.sim.step_index)
        if self.tick_clock.published(time.monotonic_ns()) and self.tick_timer is not None:
            self.tick_timer.reset()   # a stall: this state still gets a full period
            self.counts['rephased'] += 1

    def _lockstep_advance(self) -> None:
        u, self.pending_u = self.pending_u, None
        self.ledger.answered()
        self._apply(u)

    def _lockstep_watchdog(self) -> None:
        if self.done:
            return
        now = time.monotonic()
        if now - self.t_wait_start > self.p['command_timeout_s']:
            in_a_row = self.ledger.timeout(self.sim.step_index)
            self.get_logger().error(
                f'no command for step {self.sim.step_index} within {self.p["command_timeout_s"]} s: '
                f'applying the failsafe (hover thrust) [{in_a_row} in a row]')
            if in_a_row >= self.p['max_timeouts']:
                self.done = True
                self.reason = 'controller_timeout'
                self._finish(self.reason)
                return
            self._publish_status(message=f'no command for step {self.sim.step_index}: failsafe')
            self._apply(self.ledger.failsafe_u)
        elif now - self.t_last_publish > self.p['resend_period_s']:
            stamp = self.sim.step_index * self.period_ns
            self.pub_state.publish(conv.state_to_msg(self.sim.measured_state(), stamp,
                                                     self.msgs['state'], self.plant))
            self.t_last_publish = now

    def _realtime_tick(self) -> None:
        if self.done or self.grace_tick is not None:  # (a stalled tick still waits: not a new one)
            return
        now_ns = time.monotonic_ns()
        tick = self.tick_clock.tick(now_ns)
        if tick.early:   # the old phase of a timer that was just reset
            self.counts['early_ticks'] += 1
            return
        if self.n_ticks < self.tick_ns.size:
            self.tick_ns[self.n_ticks] = now_ns
            self.n_ticks += 1
        self.trace.mark('tick', self.sim.step_index)
        if (self.ledger.command_for_step != self.sim.step_index and self.grace_timer is not None
                and tick.behind_ns > STALL_S * 1e9):
            # The simulator itself was stalled, so the controller most likely was too: give it
            # stall_grace_s to answer (the command ends the wait, _on_command) before stepping.
            self.grace_tick = tick
            self.counts['stall_waits'] += 1
            self.trace.mark('stall_wait', self.sim.step_index)
            self.grace_timer.reset()
            return
        self._realtime_step(tick)

    def _grace_expired(self) -> None:
        if self.grace_tick is not None:
            self._end_grace()

    def _end_grace(self) -> None:
        """The tick that waited after a stall steps: with its command, or (expired) without."""
        tick, self.grace_tick = self.grace_tick, None
        self.grace_timer.cancel()
        if not self.done:
            self._realtime_step(tick)

    def _realtime_step(self, tick: Tick) -> None:
        """Step with the newest command, counting a late one; the failsafe after hold_steps."""
        if self.ledger.command_for_step != self.sim.step_index:
            self.ledger.miss(self.sim.step_index, self.tick_clock.stalled(tick, int(STALL_S * 1e9)))
            self.trace.mark('late', self.sim.step_index)
        u, failsafe_starts = self.ledger.realtime_command()
        if failsafe_starts:
            self.get_logger().error(
                f'no new command for {self.p["hold_steps"]} steps (held the last one): applying '
                f'the failsafe (hover thrust) from step {self.sim.step_index}')
            self._publish_status(message='no command: failsafe')
        self._apply(u)

    # ------------------------------------------------------------------------------- status
    def _final_figures(self) -> dict[str, float]:
        """The final status's extra figures: the period jitter (realtime) and this process's
        garbage-collection pauses over the episode (``gc_control.GcPauses.summary``).
        """
        pauses = gc_control.process_pauses()
        return {**period_jitter_us(self.tick_ns[:self.n_ticks], self.period_ns),
                **(pauses.summary() if pauses is not None else {})}

    def _publish_status(self, message: str = '') -> None:
        values = {'step': self.sim.step_index, 'mode': self.p['mode'], 'done': self.done,
                  'reason': self.reason, **self.counts,
                  **(self._final_figures() if self.done else {})}
        stamp = self.sim.step_index * self.period_ns
        self.pub_status.publish(conv.diagnostics_to_msg('t2s_sim', values, stamp, message=message))
        # Again with the status: a node that joined late and missed the latched sample (a
        # restarted controller) still learns the episode; a repeat changes nothing for the others.
        self.pub_episode.publish(self.msg_episode)

    def _finish(self, reason: str) -> None:
        self.done = True
        self.reason = reason
        if self.started:
            unwaited = self._unwaited_subscribers()
            self.counts['unwaited_subscribers'] = len(unwaited)
            if unwaited:
                self.get_logger().warning(
                    f'outputs with more subscribers at the end than step 0 waited for '
                    f'(have/waited): {unwaited}; a subscriber that matched late may have missed '
                    'the first steps (wait_*_subscribers)')
        self._publish_status(message=f'episode ended: {reason}')
        level = self.get_logger().info if reason == 'duration_reached' else self.get_logger().error
        level(f'episode ended after {self.sim.step_index} steps: {reason}; counts {self.counts}')


def main(args: list[str] | None = None) -> int:
    """Entry point of ``ros2 run t2s_sim sim_node``."""
    return run_node(SimNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
