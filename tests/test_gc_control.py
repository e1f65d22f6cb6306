"""Garbage-collector control of the node processes (t2s_common.ros.gc_control)."""
import gc

from t2s_common.ros.gc_control import GcPauses, freeze_heap, thaw_heap


def test_pauses_are_timed_per_generation_and_long_ones_logged():
    lines: list[str] = []
    pauses = GcPauses(lines.append, long_ms=0.0).install()
    try:
        junk = [[i] for i in range(50_000)]
        gc.collect(0)
        gc.collect()
        del junk
    finally:
        pauses.remove()
    s = pauses.summary()
    assert s['gc_collections'] >= 2 and s['gc_full_collections'] >= 1
    assert s['gc_full_max_ms'] > 0.0 and s['gc_total_ms'] >= s['gc_max_ms']
    assert s['gc_long_pauses'] == s['gc_collections'] == len(lines)   # long_ms=0: every one
    assert 'garbage collection (generation 2) paused this process for' in lines[-1]
    n = s['gc_collections']
    gc.collect()                                       # removed: no longer counted
    assert pauses.summary()['gc_collections'] == n


def test_short_pauses_are_counted_but_not_logged():
    lines: list[str] = []
    pauses = GcPauses(lines.append, long_ms=1e9).install()
    gc.collect()
    pauses.remove()
    assert pauses.summary()['gc_full_collections'] == 1 and lines == []


def test_freeze_moves_the_heap_out_of_the_collectors_sight_and_thaw_returns_it():
    thaw_heap()
    try:
        assert freeze_heap() > 1000 and gc.get_freeze_count() > 1000
        kept = [[i] for i in range(1000)]
        assert gc.collect() == 0 and len(kept) == 1000
    finally:
        thaw_heap()
    assert gc.get_freeze_count() == 0
