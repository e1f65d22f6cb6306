"""The simulator node's deadline rule, free of ROS: which command each step takes, and the counts.

Under the rule (docs/interfaces.md, "Deadline rule") step k is taken at its deadline with the
command that answered state k. Without one, realtime holds the newest command (the failsafe after
``hold_steps`` steps without one) and lockstep applies the failsafe; a command for a step already
taken is not applied. The node hands :class:`DeadlineLedger` what it receives and asks it for each
step's command; its timers, the wall clock and the log lines stay in the node.
"""
from __future__ import annotations

import numpy as np


class DeadlineLedger:
    """The commands and the deadline misses of one episode, and the counters of its status.

    Args:
        failsafe_u: the command of a step without one past the hold (the hover command), (nu,).
        period_ns: the control period; command stamps are multiples of it.
        hold_steps: realtime: steps without a command that hold the newest one.
        realtime: the mode is realtime (its extra counters), else lockstep.
    """

    def __init__(self, failsafe_u: np.ndarray, period_ns: int, hold_steps: int, realtime: bool) -> None:
        self.failsafe_u = failsafe_u
        self.period_ns = period_ns
        self.hold_steps = hold_steps
        self.last_u = failsafe_u.copy()
        """Realtime: the newest command, held until the failsafe."""
        self.counts = {'clipped': 0, 'rejected': 0, 'timeouts': 0, 'late': 0, 'failsafe': 0,
                       'deadline_misses': 0, 'late_discarded': 0, 'unwaited_subscribers': 0}
        """The status counters (docs/interfaces.md, ``/t2s/sim/status``)."""
        if realtime:
            self.counts.update(late_while_stalled=0, rephased=0, early_ticks=0, stall_waits=0)
        self.consecutive_timeouts = 0
        """Lockstep: timeouts in a row."""
        self.steps_without_command = 0
        """Realtime: steps taken in a row without their command."""
        self.missed_steps: set[int] = set()
        """Steps taken without their command."""
        self.command_for_step: int | None = None
        """Realtime: the step the newest command answers."""

    def stamp_step(self, stamp_ns: int) -> int | None:
        """The step a command stamped ``stamp_ns`` answers; None off the control grid."""
        step, rem = divmod(stamp_ns, self.period_ns)
        return int(step) if rem == 0 and step >= 0 else None

    def discard_late(self, step: int) -> bool:
        """A command for ``step``, already taken, is not applied; counted in ``late_discarded``
        (returns True) if the step was taken without its command, else a repeated answer.
        """
        if step in self.missed_steps:
            self.counts['late_discarded'] += 1
            return True
        return False

    def hold(self, u: np.ndarray, step: int) -> int:
        """Realtime: ``u`` answers the current step ``step`` and is held from now on; returns the
        steps without a command it ends if they had brought the failsafe, else 0.
        """
        ended = self.steps_without_command if self.steps_without_command > self.hold_steps else 0
        self.last_u = u
        self.command_for_step = step
        self.steps_without_command = 0
        return ended

    def miss(self, step: int, stalled: bool) -> None:
        """Realtime: ``step`` is taken without its command; ``stalled``: the simulator itself was
        stalled before it.
        """
        self.counts['late'] += 1
        self.counts['deadline_misses'] += 1
        self.missed_steps.add(step)
        if stalled:
            self.counts['late_while_stalled'] += 1
        self.steps_without_command += 1

    def realtime_command(self) -> tuple[np.ndarray, bool]:
        """Realtime: the command of the step about to be taken, the held one or (after
        ``hold_steps`` steps without a command) the failsafe, and whether the failsafe starts now.
        """
        if self.steps_without_command > self.hold_steps:
            self.counts['failsafe'] += 1
            return self.failsafe_u, self.steps_without_command == self.hold_steps + 1
        return self.last_u, False

    def timeout(self, step: int) -> int:
        """Lockstep: no command for ``step`` within the timeout, the failsafe; returns the timeouts
        in a row.
        """
        self.counts['timeouts'] += 1
        self.counts['deadline_misses'] += 1
        self.missed_steps.add(step)
        self.counts['failsafe'] += 1
        self.consecutive_timeouts += 1
        return self.consecutive_timeouts

    def answered(self) -> None:
        """Lockstep: a step is taken with its command; the timeouts in a row end."""
        self.consecutive_timeouts = 0
