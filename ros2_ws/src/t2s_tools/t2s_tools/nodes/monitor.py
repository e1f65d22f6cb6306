"""Episode monitor: an rclpy node that watches a running stack and summarises the episode.

It collects the state and reference of every control step (paired by stamp), the controller's and
learner's diagnostics and the simulator's status, and says when the episode is over. The error
metric is :func:`t2s_common.core.reference.mean_error` on the paired arrays - the same function
``analyze.py`` applies to the recorded log.
"""
from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node

from t2s_common.core import topics
from t2s_common.core.reference import mean_error
from t2s_common.ros import conversions as conv
from t2s_common.ros.qos import BUFFERED, LATCHED


class EpisodeMonitor(Node):
    """Collects what an episode summary needs; ``done`` once the simulator reports the end."""

    def __init__(self, name: str = 't2s_monitor') -> None:
        super().__init__(name)
        self.reset()
        self.create_subscription(Odometry, topics.STATE, self._on_state, BUFFERED)
        self.create_subscription(PointStamped, topics.REFERENCE, self._on_ref, BUFFERED)
        self.create_subscription(DiagnosticArray, topics.MPC_DIAGNOSTICS,
                                 lambda m: self.mpc.append(conv.diagnostics_to_dict(m)), BUFFERED)
        self.create_subscription(DiagnosticArray, topics.LEARNER_DIAGNOSTICS,
                                 lambda m: self.learner.append(conv.diagnostics_to_dict(m)), BUFFERED)
        self.create_subscription(DiagnosticArray, topics.SIM_STATUS, self._on_status, LATCHED)

    def reset(self) -> None:
        """Forget the last episode (the runner calls it before the next one)."""
        self.states: dict[int, np.ndarray] = {}
        self.refs: dict[int, np.ndarray] = {}
        self.mpc: list[dict[str, str]] = []
        self.learner: list[dict[str, str]] = []
        self.status: dict[str, str] = {}
        self.first_state_wall: float | None = None
        self.done_wall: float | None = None

    def _on_state(self, msg: Odometry) -> None:
        try:
            x, stamp = conv.msg_to_state(msg)
        except ValueError:
            return
        if self.first_state_wall is None:
            self.first_state_wall = time.monotonic()
        self.states.setdefault(stamp, x)

    def _on_ref(self, msg: PointStamped) -> None:
        self.refs[conv.time_to_ns(msg.header.stamp)] = np.array([msg.point.x, msg.point.z])

    def _on_status(self, msg: DiagnosticArray) -> None:
        self.status = conv.diagnostics_to_dict(msg)
        if self.status.get('done') == 'true' and self.done_wall is None:
            self.done_wall = time.monotonic()

    @property
    def done(self) -> bool:
        """Whether the simulator reported the end of the episode."""
        return self.done_wall is not None

    def paired(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps (n,), states (n, 6), position refs (n, 2)) of the steps that have both."""
        stamps = np.array(sorted(set(self.states) & set(self.refs)), dtype=np.int64)
        if stamps.size == 0:
            return stamps, np.zeros((0, 6)), np.zeros((0, 2))
        return (stamps, np.array([self.states[s] for s in stamps]),
                np.array([self.refs[s] for s in stamps]))

    def summary(self) -> dict:
        """Episode figures: steps, mean error, solve times, updates applied and their cost."""
        _, states, refs = self.paired()
        solve = np.array([float(d['solve_ms']) for d in self.mpc if 'solve_ms' in d])
        out = {
            'steps': int(states.shape[0]),
            'mean_error': float(mean_error(states, refs)) if states.shape[0] else float('nan'),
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
        for key in ('clipped', 'rejected', 'timeouts', 'late', 'failsafe', 'late_while_stalled',
                    'rephased', 'early_ticks', 'stall_waits'):
            if key in self.status:
                out[f'sim_{key}'] = int(self.status[key])
        for key in ('period_jitter_p99_us', 'period_jitter_max_us',   # realtime, final status only
                    'gc_full_collections', 'gc_max_ms', 'gc_long_pauses'):
            if key in self.status:
                out[f'sim_{key}'] = float(self.status[key])
        return out
