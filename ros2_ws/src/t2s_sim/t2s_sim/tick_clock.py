"""When the realtime simulator's next tick is due (ROS-free; used by ``sim_node``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TickClock:
    """The due times of a periodic tick that restarts its period after a stalled tick.

    A periodic timer keeps its phase: after a stall it fires once, late, and then on the old
    phase, so the state that late tick publishes gets only the rest of a period before the next
    tick takes a step with (or without) its command. ``TickClock`` follows that phase, except
    that a tick ``rephase_ns`` or more behind restarts the period from itself (the caller resets
    its timer then).

    Attributes:
        period_ns: the control period (ns).
        rephase_ns: lateness (ns) from which a tick restarts the period; 0 = never.
        next_due_ns: when the next tick is due (monotonic ns; 0 before the first tick).
    """

    period_ns: int
    rephase_ns: int = 0
    next_due_ns: int = 0

    def tick(self, now_ns: int) -> tuple[int, bool]:
        """A tick taken at ``now_ns``: returns (how far behind its due time it is in ns, whether it
        restarts the period - the caller must then reset its timer to fire one period from now)."""
        if not self.next_due_ns:
            self.next_due_ns = now_ns + self.period_ns
            return 0, False
        behind_ns = now_ns - self.next_due_ns
        if self.rephase_ns > 0 and behind_ns >= self.rephase_ns:
            self.next_due_ns = now_ns + self.period_ns
            return behind_ns, True
        # the timer keeps its phase and skips the periods it missed
        self.next_due_ns += self.period_ns
        if self.next_due_ns <= now_ns:
            self.next_due_ns += ((now_ns - self.next_due_ns) // self.period_ns + 1) * self.period_ns
        return behind_ns, False
