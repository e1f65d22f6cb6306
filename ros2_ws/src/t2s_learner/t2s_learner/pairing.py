"""Pairing of received states and applied commands into transitions, aligned for the measurement delay.

The learner sees only what the controller sees: the states on the state topic (delayed by
``delay_steps`` = d control steps and noisy on the 3D plant) and the commands the simulator applied.
The state message stamped with control step k carries the truth of step k - d, so the transition
between the messages of steps k and k + 1 was driven by the command applied at step k - d, and it
happened at time t_{k-d} = (k - d) dt. :class:`TransitionPairer` forms these transitions:

    sample k = (m_k, u_{k-d}, m_{k+1}),   time (k - d) dt,   due on control step k

Sample k is complete once the state message of step k + 1 has arrived: the same moment as without
delay, so the update schedule and the controller's lockstep wait (updates after samples 0..k-1
before step k) are unchanged. Samples 0..d-1 cannot exist (no command was applied before step 0;
their messages carry the initial state); the first sample is d.

With ``state_source='estimate'`` the states are the estimator node's instead (``/t2s/estimate``):
the estimate stamped with step k is the state of step k itself (the filter has removed the delay
by predicting over the commands applied since the measurement, with its own acceleration
disturbances), so the pairing has no delay to undo (:func:`pairing_delay`):

    sample k = (e_k, u_k, e_{k+1}),   time k dt,   due on control step k

the command u_k being the one applied over the step from e_k to e_{k+1}.

A sample whose state or command is lost is skipped once a later sample is complete and this one
has stayed incomplete for ``gap_timeout_s``; waiting first keeps a stray message stamped ahead from
making the pairer skip the samples still coming. ROS-free: the learner node feeds it the decoded
messages and the monotonic time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Where the learner's states come from (the learner node's ``state_source``): the sensor's
#: delayed measurements (``/t2s/state``) or the estimator node's current estimates (``/t2s/estimate``).
STATE_SOURCES: tuple[str, str] = ('sensor', 'estimate')


def pairing_delay(state_source: str, measurement_delay_steps: int) -> int:
    """The delay d of :class:`TransitionPairer` for states from ``state_source``: the sensor's
    ``measurement_delay_steps`` for 'sensor', 0 for 'estimate' (an estimate is of its own step).
    """
    if state_source not in STATE_SOURCES:
        raise ValueError(f'state_source must be one of {STATE_SOURCES}, got {state_source!r}')
    return int(measurement_delay_steps) if state_source == 'sensor' else 0


@dataclass(frozen=True)
class Transition:
    """One training transition as the controller saw it."""

    step: int
    """Sample index k on the control timeline: the step of the first state message (the update
    schedule runs on it)."""
    x: np.ndarray
    """State message of step k (the truth of step k - d as measured; an estimate: of step k),
    shape (nx,)."""
    u: np.ndarray
    """Command applied at step k - d, shape (nu,)."""
    x_next: np.ndarray
    """State message of step k + 1, shape (nx,)."""
    t_s: float
    """Time of the transition, (k - d) dt (s)."""


@dataclass(frozen=True)
class Gap:
    """Sample ``missing`` never completed; pairing resumes at sample ``resume``."""

    missing: int
    resume: int


class TransitionPairer:
    """States and commands by control step in, :class:`Transition` s in order out.

    Args:
        delay_steps: d, the control steps by which the state messages lag the truth (>= 0).
        dt_s: the control period (s).
        gap_timeout_s: how long an incomplete sample is waited for once a later one is complete.
    """

    def __init__(self, delay_steps: int = 0, dt_s: float = 0.02, gap_timeout_s: float = 0.5) -> None:
        if isinstance(delay_steps, bool) or int(delay_steps) != delay_steps or delay_steps < 0:
            raise ValueError(f'delay_steps must be an integer >= 0, got {delay_steps!r}')
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f'dt_s must be > 0, got {dt_s!r}')
        if not (math.isfinite(gap_timeout_s) and gap_timeout_s > 0.0):
            raise ValueError(f'gap_timeout_s must be > 0, got {gap_timeout_s!r}')
        self.delay_steps = int(delay_steps)
        self.dt_s = float(dt_s)
        self.gap_timeout_s = float(gap_timeout_s)
        self.states: dict[int, np.ndarray] = {}
        """State messages waiting, by the step of their stamp."""
        self.commands: dict[int, np.ndarray] = {}
        """Applied commands waiting, by the step they were applied at."""
        self.next_sample = self.delay_steps
        """The sample to complete next."""
        self._incomplete: tuple[int, float] | None = None  # (sample, since when, s)

    @property
    def first_sample(self) -> int:
        """The first sample that can exist: d."""
        return self.delay_steps

    def add_state(self, step: int, x: np.ndarray) -> str | None:
        """Keep the state message of ``step`` (the first one per step). Returns why it was refused
        (its samples are done), else None. Messages of the steps before the first sample carry no
        transition and are dropped without complaint.
        """
        if step < self.next_sample:
            if step < self.first_sample:
                return None
            return f'state of step {step}: its sample is done (next is {self.next_sample})'
        self.states.setdefault(step, x)
        return None

    def add_command(self, step: int, u: np.ndarray) -> str | None:
        """Keep the command applied at ``step`` (the first one per step); returns why it was
        refused (its sample, ``step + d``, is done), else None.
        """
        if step + self.delay_steps < self.next_sample:
            return f'command of step {step}: its sample is done (next is {self.next_sample})'
        self.commands.setdefault(step, u)
        return None

    def _complete(self, k: int) -> bool:
        return k in self.states and k + 1 in self.states and k - self.delay_steps in self.commands

    def pop(self, now_s: float) -> Transition | Gap | None:
        """The next complete transition, a :class:`Gap` when an incomplete sample is given up
        (``now_s``: a monotonic clock, s), or None (nothing to do yet).
        """
        k = self.next_sample
        if not self._complete(k):
            later = [s for s in self.states if s > k and self._complete(s)]
            if not later:
                return None
            if self._incomplete is None or self._incomplete[0] != k:
                self._incomplete = (k, now_s)
            if now_s - self._incomplete[1] < self.gap_timeout_s:
                return None
            self.skip_to(min(later))
            return Gap(k, min(later))
        d = self.delay_steps
        x, u, x_next = self.states.pop(k), self.commands.pop(k - d), self.states[k + 1]
        self.next_sample = k + 1
        return Transition(k, x, u, x_next, (k - d) * self.dt_s)

    def skip_to(self, k: int) -> None:
        """Continue at sample ``k``; forget what is older."""
        self.next_sample = k
        for old in [s for s in self.states if s < k]:
            del self.states[old]
        for old in [s for s in self.commands if s + self.delay_steps < k]:
            del self.commands[old]
