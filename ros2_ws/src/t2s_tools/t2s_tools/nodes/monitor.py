"""Episode monitor: an rclpy node that watches a running stack and summarises the episode.

It collects the true state (``/t2s/sim/ground_truth``; the state topic when no ground truth came)
and reference of every control step (paired by stamp), the controller's and learner's diagnostics
and the simulator's status, and says when the episode is over. The metrics are those of
:mod:`t2s_tools.bag.metrics` on the paired arrays - the functions ``analyze.py`` applies to the
recorded log. :attr:`EpisodeMonitor.plant` and :attr:`EpisodeMonitor.task` say what flies
(planar and no task until set; the runner sets them per episode).

The per-step topics are taken as serialized bytes and decoded only when read (``states``,
``refs``, ``mpc``, ``learner``, ``summary()``): decoding an ``Odometry`` or a ``DiagnosticArray``
costs rclpy 50-80 us, and in lockstep every microsecond a watcher spends per step is taken from the
nodes' two cores.
"""
from __future__ import annotations

import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from t2s_common.core import topics
from t2s_common.plants import get_plant
from t2s_common.ros import conversions as conv
from t2s_common.ros.qos import BUFFERED, LATCHED
from t2s_tools.bag import metrics


class _Lazy:
    """Serialized messages of one topic with their receive times (monotonic s), decoded on read."""

    def __init__(self, msg_type) -> None:
        self.msg_type = msg_type
        self.pending: list[tuple[float, bytes]] = []

    def take(self, data: bytes) -> None:
        self.pending.append((time.monotonic(), data))

    def drain(self):
        """``(receive wall s, message)`` of everything received since the last drain."""
        pending, self.pending = self.pending, []
        return [(wall, deserialize_message(data, self.msg_type)) for wall, data in pending]


class EpisodeMonitor(Node):
    """Collects what an episode summary needs; ``done`` once the simulator reports the end."""

    def __init__(self, name: str = 't2s_monitor') -> None:
        super().__init__(name)
        self._raw = {'state': _Lazy(Odometry), 'truth': _Lazy(Odometry), 'ref': _Lazy(PointStamped),
                     'mpc': _Lazy(DiagnosticArray), 'learner': _Lazy(DiagnosticArray),
                     'applied': _Lazy(JointState)}
        self.plant = get_plant('planar')
        """The plant of the episode (its messages and metrics)."""
        self.task: str | None = None
        """The task of the episode (for the attitude error; None: not computed)."""
        self.reset()
        for key, topic in (('state', topics.STATE), ('truth', topics.GROUND_TRUTH),
                           ('ref', topics.REFERENCE), ('applied', topics.APPLIED_CMD),
                           ('mpc', topics.MPC_DIAGNOSTICS), ('learner', topics.LEARNER_DIAGNOSTICS)):
            self.create_subscription(self._raw[key].msg_type, topic, self._taker(key), BUFFERED,
                                     raw=True)
        self.create_subscription(DiagnosticArray, topics.SIM_STATUS, self._on_status, LATCHED)

    def _taker(self, key: str):
        lazy = self._raw[key]
        if key != 'state':
            return lazy.take

        def take_state(data: bytes) -> None:
            if self.first_state_wall is None:
                self.first_state_wall = time.monotonic()
            self._n_states += 1
            lazy.take(data)
        return take_state

    def reset(self) -> None:
        """Forget the last episode (the runner calls it before the next one)."""
        for lazy in self._raw.values():
            lazy.pending = []
        self._states: dict[int, np.ndarray] = {}
        self._truth: dict[int, np.ndarray] = {}
        self._refs: dict[int, np.ndarray] = {}
        self._applied: dict[int, np.ndarray] = {}
        self._mpc: list[dict[str, str]] = []
        self._learner: list[dict[str, str]] = []
        self.state_wall: dict[int, float] = {}
        """Receive time (monotonic s) of the first copy of every state, by stamp (ns)."""
        self.status: dict[str, str] = {}
        self._n_states = 0
        self._n_status = 0
        self.first_state_wall: float | None = None
        self.done_wall: float | None = None

    @property
    def states(self) -> dict[int, np.ndarray]:
        """State (nx,) on the state topic of every step seen, by stamp (ns); a re-sent state keeps
        its first copy.
        """
        for wall, msg in self._raw['state'].drain():
            try:
                x, stamp = conv.msg_to_state(msg, self.plant)
            except ValueError:
                continue
            if stamp not in self._states:
                self._states[stamp] = x
                self.state_wall[stamp] = wall
        return self._states

    @property
    def true_states(self) -> dict[int, np.ndarray]:
        """The true state (nx,) of every step, by stamp (ns): the ground truth, or :attr:`states`
        when no ground truth came.
        """
        for _, msg in self._raw['truth'].drain():
            try:
                x, stamp = conv.msg_to_state(msg, self.plant)
            except ValueError:
                continue
            self._truth.setdefault(stamp, x)
        return self._truth if self._truth else self.states

    @property
    def refs(self) -> dict[int, np.ndarray]:
        """Position reference (planar (x, z); the plant's position entries) of every answered
        step, by stamp (ns).
        """
        for _, msg in self._raw['ref'].drain():
            pos, stamp = conv.msg_to_position(msg, self.plant)
            self._refs[stamp] = pos
        return self._refs

    @property
    def applied(self) -> dict[int, np.ndarray]:
        """The command (nu,) the simulator applied over every step seen, by stamp (ns)."""
        for _, msg in self._raw['applied'].drain():
            try:
                u, stamp = conv.msg_to_command(msg, self.plant)
            except ValueError:
                continue
            self._applied.setdefault(stamp, u)
        return self._applied

    @property
    def mpc(self) -> list[dict[str, str]]:
        """The controller's diagnostics, in arrival order."""
        self._mpc += [conv.diagnostics_to_dict(m) for _, m in self._raw['mpc'].drain()]
        return self._mpc

    @property
    def learner(self) -> list[dict[str, str]]:
        """The learner's diagnostics, in arrival order."""
        self._learner += [conv.diagnostics_to_dict(m) for _, m in self._raw['learner'].drain()]
        return self._learner

    @property
    def received(self) -> tuple[int, int]:
        """(state messages, status messages) received since :meth:`reset`: progress."""
        return self._n_states, self._n_status

    def _on_status(self, msg: DiagnosticArray) -> None:
        self._n_status += 1
        self.status = conv.diagnostics_to_dict(msg)
        if self.status.get('done') == 'true' and self.done_wall is None:
            self.done_wall = time.monotonic()

    @property
    def done(self) -> bool:
        """Whether the simulator reported the end of the episode."""
        return self.done_wall is not None

    def paired(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps (n,), true states (n, nx), position refs (n, k)) of the steps that have both."""
        self.states   # (drained: their receive times)
        truth = self.true_states
        stamps = np.array(sorted(set(truth) & set(self.refs)), dtype=np.int64)
        if stamps.size == 0:
            return stamps, np.zeros((0, self.plant.nx)), np.zeros((0, len(self.plant.position_idx)))
        return (stamps, np.array([truth[s] for s in stamps]),
                np.array([self.refs[s] for s in stamps]))

    def _thrust_rate_rms(self) -> float | None:
        applied = self.applied
        rate = metrics.thrust_rate_rms(np.array([applied[s] for s in sorted(applied)]),
                                       self.plant.u_hover) if applied else math.nan
        return None if math.isnan(rate) else rate

    def summary(self) -> dict:
        """Episode figures: steps, mean error, solve times, updates applied and their cost."""
        stamps, states, refs = self.paired()
        mpc = self.mpc
        solve = np.array([float(d['solve_ms']) for d in mpc if 'solve_ms' in d])
        out = {
            'steps': int(states.shape[0]),
            'mean_error': metrics.mean_error(self.plant, states, refs),
            'mean_attitude_error_rad': metrics.mean_attitude_error(
                self.plant, self.task, stamps * 1e-9, states),
            'thrust_rate_rms': self._thrust_rate_rms(),
            'reason': self.status.get('reason', ''),
            'solve_ms_median': float(np.median(solve)) if solve.size else None,
            'solve_ms_p99': float(np.percentile(solve, 99)) if solve.size else None,
        }
        applied = {'fast': 0, 'slow': 0}
        for d in self.mpc:
            for item in filter(None, d.get('applied', '').split(',')):
                name, _, version = item.partition(':')
                if name in applied and int(version) > 0:
                    applied[name] += 1
        out['fast_updates'] = applied['fast']
        out['slow_updates'] = applied['slow']
        for name in ('fast', 'slow'):
            ms = [float(d['compute_ms']) for d in self.learner
                  if d.get('set') == name and 'compute_ms' in d]
            out[f'{name}_update_ms_median'] = float(np.median(ms)) if ms else None
        if self.mpc:
            last = self.mpc[-1]
            for key in ('rejected_states', 'rejected_weights', 'safe_commands', 'weight_timeouts'):
                if key in last:
                    out[key] = int(last[key])
        out.update(metrics.safety_counts(self.mpc[-1] if self.mpc else {}))
        for key in ('clipped', 'rejected', 'timeouts', 'late', 'failsafe', 'late_while_stalled',
                    'rephased', 'early_ticks', 'stall_waits', 'deadline_misses', 'late_discarded',
                    'unwaited_subscribers'):
            if key in self.status:
                out[f'sim_{key}'] = int(self.status[key])
        for key in ('period_jitter_p99_us', 'period_jitter_max_us',   # realtime, final status only
                    'gc_full_collections', 'gc_max_ms', 'gc_long_pauses'):
            if key in self.status:
                out[f'sim_{key}'] = float(self.status[key])
        return out
