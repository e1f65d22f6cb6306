"""The realtime simulator's tick schedule (t2s_sim.tick_clock): phase kept, restarted after a stall."""
from t2s_sim.tick_clock import Tick, TickClock

P = 20_000_000
MS = 1_000_000


def test_on_time_ticks_keep_the_phase():
    c = TickClock(P, rephase_ns=5 * MS)
    assert c.tick(1_000) == Tick(False, 0, 0)
    for k in range(1, 5):
        assert not c.published(1_000 + (k - 1) * P + MS)          # 1 ms to step and publish
        tick = c.tick(1_000 + k * P + 300_000)                   # 0.3 ms of wake-up jitter
        assert tick == Tick(False, 300_000, P - MS + 300_000)
    assert c.next_due_ns == 1_000 + 5 * P


def test_a_state_published_after_a_stall_gets_a_full_period():
    c = TickClock(P, rephase_ns=5 * MS)
    c.tick(0)
    c.published(MS)
    tick = c.tick(P + 75 * MS)                       # a 75 ms stall before the tick
    assert tick.behind_ns == 75 * MS and not tick.early
    assert c.next_due_ns == 5 * P                    # the old phase: 5 ms away
    assert c.published(P + 76 * MS)                  # the state would get only 4 ms
    assert c.next_due_ns == P + 76 * MS + P
    assert c.tick(5 * P).early                       # the stale wake-up on the old phase
    tick = c.tick(P + 76 * MS + P)
    assert tick == Tick(False, 0, P)


def test_after_a_stall_the_old_phase_is_kept_when_it_leaves_enough_of_a_period():
    c = TickClock(P, rephase_ns=5 * MS)
    c.tick(0)
    c.tick(P + 63 * MS)                              # next due on the old phase: 5P
    assert not c.published(P + 64 * MS)              # 16 ms left
    assert c.next_due_ns == 5 * P


def test_a_stall_inside_the_tick_restarts_the_period_too():
    c = TickClock(P, rephase_ns=5 * MS)
    c.tick(0)
    assert c.published(22 * MS)                      # stepping took 22 ms: past the due time
    assert c.next_due_ns == 22 * MS + P


def test_a_small_loss_keeps_the_phase():
    c = TickClock(P, rephase_ns=5 * MS)
    c.tick(0)
    assert not c.published(4 * MS)                   # 16 ms left: within the 5 ms allowance
    assert c.next_due_ns == P


def test_without_rephasing_the_missed_periods_are_skipped_on_the_old_phase():
    c = TickClock(P, rephase_ns=0)
    c.tick(0)
    assert c.tick(P + 63 * MS) == Tick(False, 63 * MS, 0)
    assert not c.published(P + 64 * MS)
    # due times 2P, 3P, 4P have passed: the next one is 5P, only 16 ms after that state
    assert c.next_due_ns == 5 * P
    assert c.tick(5 * P) == Tick(False, 0, 16 * MS)


def _steady(c: TickClock, step_ns: int, n: int) -> int:
    """``n`` on-time ticks, each step publishing its state ``step_ns`` after its tick; returns
    the time of the next tick due."""
    c.tick(0)
    for k in range(1, n + 1):
        c.published((k - 1) * P + step_ns)
        c.tick(k * P)
    return n * P


def test_a_slow_step_of_its_own_is_not_a_stall_a_late_or_short_tick_is():
    """The controller's window is a period minus the simulator's usual step time (a 3D step takes
    about 2 ms): only a tick that came late, or a window shorter than that by more than the stall
    threshold, counts as a stall of the simulator."""
    stall = 2 * MS
    for step_ns in (300_000, int(2.4 * MS)):   # planar-like, 3D-like
        c = TickClock(P, rephase_ns=5 * MS)
        t = _steady(c, step_ns, 40)
        c.published(t + step_ns)
        usual = c.tick(t + P)
        assert usual.window_ns == P - step_ns and not c.stalled(usual, stall)
        t += P
        c.published(t + step_ns + int(2.5 * MS))     # this step took 2.5 ms longer than usual
        short = c.tick(t + P)
        assert c.stalled(short, stall)
        t += P
        c.published(t + step_ns)
        late = c.tick(t + P + 3 * MS)                # the tick itself 3 ms behind
        assert late.behind_ns == 3 * MS and c.stalled(late, stall)
