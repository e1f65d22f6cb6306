"""Which received states the controller solves on (ROS-free).

:class:`StateGate` checks each state against the control grid, the stamp order, duplicates and the
episode's end, with the resynchronisation that lets the controller recover from a spurious stamp
or a restarted simulator; its :class:`StateVerdict` says what to do with the state.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StateVerdict:
    """What to do with one received state (:meth:`StateGate.admit`)."""

    action: str
    """``solve`` it, ``resend`` the command already computed for this stamp, ``ignore`` it quietly
    (re-sent while its solve waits, or the episode's final state) or ``reject`` it."""
    step: int = -1
    """Control step of the stamp (``solve``)."""
    reason: str = ''
    """Why it is rejected (``reject``), or that a ``solve`` resynchronised the time base."""
    resync: bool = False
    """``solve`` after a resynchronisation: the time base moved, start the MPC cold."""


class StateGate:
    """Which received states to solve on: control grid, stamp order, duplicates, episode end.

    A state is solved on if its stamp is on the control grid, newer than the latest admitted state
    and, in lockstep, at most one step ahead of it (the simulator publishes its states one step at a
    time). While the latest state waits for its weights (lockstep, bounded by the weight timeout)
    no other is admitted. The same stamp again is a re-send: identical -> the cached command is
    re-sent, different -> rejected as a duplicate. A state at the episode's end is ignored, beyond
    it rejected.

    Recovery: if states keep being rejected for their order (older, a duplicate, too far ahead) and
    none has been admitted or answered for ``resync_after_s``, the next such state is admitted and the time base
    follows it (``resync``) - a spurious stamp or a restarted simulator costs one
    ``resync_after_s``, which must stay below the simulator's ``command_timeout_s``.

    Args:
        period_ns: control period (stamps are multiples of it).
        n_steps: steps of the episode (states 0..n_steps-1 are answered).
        lockstep: apply the one-step-at-a-time rule.
        resync_after_s: see above.
    """

    def __init__(self, period_ns: int, n_steps: int, lockstep: bool, resync_after_s: float) -> None:
        self.period_ns = int(period_ns)
        self.n_steps = int(n_steps)
        self.lockstep = lockstep
        self.resync_after_s = float(resync_after_s)
        self.latest_stamp = -1
        """Stamp of the newest admitted state (-1: none yet)."""
        self._latest_x: np.ndarray | None = None
        self._answered = False
        self._t_admitted = 0.0

    def admit(self, x: np.ndarray, stamp_ns: int, now_s: float) -> StateVerdict:
        """Verdict on state ``x`` (nx,) stamped ``stamp_ns``, received at ``now_s`` (monotonic s)."""
        step, rem = divmod(int(stamp_ns), self.period_ns)
        if stamp_ns < 0 or rem != 0:
            return StateVerdict('reject', reason=f'stamp {stamp_ns} ns is not on the '
                                f'{self.period_ns} ns control grid')
        same = stamp_ns == self.latest_stamp
        if same and np.array_equal(x, self._latest_x):
            return StateVerdict('resend' if self._answered else 'ignore', step)
        if step == self.n_steps and not same:
            return StateVerdict('ignore', step)  # the final state: nothing to answer
        if step > self.n_steps:
            return StateVerdict('reject', reason=f'step {step} is beyond the episode '
                                f'({self.n_steps} steps)')
        latest = self.latest_stamp // self.period_ns
        if self.latest_stamp >= 0 and not self._answered:
            # Bounded by the weight timeout; then it is answered and the rules below apply.
            return StateVerdict('reject', reason=f'step {step} arrived while step {latest} '
                                'waits for its weight updates')
        reason = ''
        if same:
            reason = f'stamp {stamp_ns} ns repeated with a different state (duplicate)'
        elif self.latest_stamp >= 0:
            if stamp_ns < self.latest_stamp:
                reason = f'stamp {stamp_ns} ns is older than the latest state ({self.latest_stamp} ns)'
            elif self.lockstep and step > latest + 1:
                reason = (f'step {step} jumps {step - latest} steps ahead of the latest state '
                          f'(step {latest}); lockstep states come one step at a time')
        resync = False
        if reason:
            if now_s - self._t_admitted < self.resync_after_s:
                return StateVerdict('reject', reason=reason)
            resync = True
            reason = (f'resynchronising: no state admitted for {now_s - self._t_admitted:.2f} s '
                      f'while states were rejected ({reason})')
        self.latest_stamp = int(stamp_ns)
        self._latest_x = np.array(x, dtype=float)
        self._answered = False
        self._t_admitted = now_s
        return StateVerdict('solve', int(step), reason, resync)

    def answered(self, now_s: float) -> None:
        """The latest admitted state has been answered (its command exists) at ``now_s``; the
        resynchronisation clock counts from here.
        """
        self._answered = True
        self._t_admitted = now_s
