"""The realtime simulator's tick schedule (t2s_sim.tick_clock): phase kept, restarted after a stall."""
from t2s_sim.tick_clock import TickClock

P = 20_000_000


def test_on_time_ticks_keep_the_phase_and_are_not_behind():
    c = TickClock(P, rephase_ns=5_000_000)
    assert c.tick(1_000) == (0, False)
    for k in range(1, 5):
        behind, rephase = c.tick(1_000 + k * P + 300_000)   # 0.3 ms of wake-up jitter
        assert (behind, rephase) == (300_000, False)
    assert c.next_due_ns == 1_000 + 5 * P


def test_a_stalled_tick_restarts_the_period_from_itself():
    c = TickClock(P, rephase_ns=5_000_000)
    c.tick(0)
    now = P + 63_000_000           # a 63 ms stall
    assert c.tick(now) == (63_000_000, True)
    assert c.next_due_ns == now + P   # the state of this tick gets a full period
    assert c.tick(now + P) == (0, False)


def test_lateness_below_the_threshold_keeps_the_phase():
    c = TickClock(P, rephase_ns=5_000_000)
    c.tick(0)
    assert c.tick(P + 4_999_999) == (4_999_999, False)
    assert c.next_due_ns == 2 * P


def test_without_rephasing_the_missed_periods_are_skipped_on_the_old_phase():
    c = TickClock(P, rephase_ns=0)
    c.tick(0)
    assert c.tick(P + 63_000_000) == (63_000_000, False)
    # due times 2P, 3P, 4P have passed: the next one is 5P, only 17 ms after this late tick
    assert c.next_due_ns == 5 * P
    assert c.tick(5 * P) == (0, False)
