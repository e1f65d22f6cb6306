"""When the realtime simulator's next tick is due (ROS-free; used by ``sim_node``)."""
from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: Steps whose duration (tick -> the next state's publication) :meth:`TickClock.stalled` takes the
#: simulator's usual step time from.
STEP_TIMES_KEPT = 256


@dataclass(frozen=True)
class Tick:
    """What :meth:`TickClock.tick` makes of one timer callback.

    Attributes:
        early: the tick came before its due time (by more than a quarter period): a stale
            wake-up of a timer that was just reset; the caller takes no step.
        behind_ns: how far after its due time the tick came (ns; negative if early).
        window_ns: time since the state this tick's step answers was published (ns; 0 before
            the first publish): the time the controller had.
    """

    early: bool
    behind_ns: int
    window_ns: int


@dataclass
class TickClock:
    """The due times of the realtime simulator's ticks.

    A periodic timer keeps its phase: after a stall it fires once, late, then on the old phase,
    so the state published by the late tick gets only the rest of a period before the next tick
    steps with (or without) its command. ``TickClock`` follows that phase, except that a state
    published with less than ``period_ns - rephase_ns`` left before the next due time restarts
    the period from its publication (:meth:`published` says so; the caller resets its timer).
    A timer's stale wake-up on the old phase is then :attr:`Tick.early` and skipped.

    Attributes:
        period_ns: the control period (ns).
        rephase_ns: how much of a period a state may lose before the period restarts (ns);
            0 = never (phase-locked ticks).
        next_due_ns: when the next tick is due (monotonic ns; 0 before the first tick).
        published_ns: when the last state was published (monotonic ns; 0 before).
        tick_ns: when the last tick that was a step came (monotonic ns; 0 before).
        step_ns: the latest steps' durations, tick -> the next state's publication (ns).
    """

    period_ns: int
    rephase_ns: int = 0
    next_due_ns: int = 0
    published_ns: int = 0
    tick_ns: int = 0
    step_ns: deque = field(default_factory=lambda: deque(maxlen=STEP_TIMES_KEPT))

    def tick(self, now_ns: int) -> Tick:
        """A timer callback at ``now_ns``: early (skip it) or a step, and how late it is."""
        window = now_ns - self.published_ns if self.published_ns else 0
        if not self.next_due_ns:
            self.next_due_ns = now_ns + self.period_ns
            self.tick_ns = now_ns
            return Tick(False, 0, window)
        behind = now_ns - self.next_due_ns
        if behind < -(self.period_ns // 4):
            return Tick(True, behind, window)
        self.tick_ns = now_ns
        # the phase is kept; periods that passed without a tick are skipped
        self.next_due_ns += self.period_ns
        if self.next_due_ns <= now_ns:
            self.next_due_ns += ((now_ns - self.next_due_ns) // self.period_ns + 1) * self.period_ns
        return Tick(False, behind, window)

    def published(self, now_ns: int) -> bool:
        """The state of the next step was published at ``now_ns``; returns whether that restarts
        the period (the caller must reset its timer to fire one period from now).
        """
        self.published_ns = now_ns
        if self.tick_ns:
            self.step_ns.append(now_ns - self.tick_ns)
        if (self.rephase_ns > 0 and self.next_due_ns
                and self.next_due_ns - now_ns < self.period_ns - self.rephase_ns):
            self.next_due_ns = now_ns + self.period_ns
            return True
        return False

    def stalled(self, tick: Tick, stall_ns: int) -> bool:
        """Whether the simulator itself was stalled before ``tick``: the tick more than
        ``stall_ns`` behind, or its window (the state's publication -> the tick) shorter by more
        than ``stall_ns`` than a period minus the simulator's usual step time (the median of the
        latest :data:`STEP_TIMES_KEPT`; a 3D step takes about 2 ms, a planar one a fraction).
        """
        usual_ns = statistics.median(self.step_ns) if self.step_ns else 0
        return (tick.behind_ns > stall_ns
                or tick.window_ns < self.period_ns - usual_ns - stall_ns)


def period_jitter_us(tick_ns: np.ndarray, period_ns: int) -> dict[str, float]:
    """The deviation of the intervals between the ticks ``tick_ns`` (monotonic ns, in order) from
    the control period ``period_ns``, us: ``{'period_jitter_p99_us', 'period_jitter_max_us'}``
    (empty before two ticks).
    """
    if len(tick_ns) < 2:
        return {}
    dev = np.abs(np.diff(tick_ns) - period_ns) * 1e-3
    return {'period_jitter_p99_us': round(float(np.percentile(dev, 99)), 1),
            'period_jitter_max_us': round(float(dev.max()), 1)}
