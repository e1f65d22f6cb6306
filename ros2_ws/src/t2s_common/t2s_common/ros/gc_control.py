"""Python's cyclic garbage collector in a node process (realtime mode: no long collection pauses).

A node process holds ~180 000 long-lived objects once rclpy, NumPy, CasADi, PyBullet and torch
are imported and the node is built. CPython 3.11 runs a full (generation 2) collection whenever
the objects that survived younger collections grow by a quarter of that long-lived heap, and a
full collection walks all of it: 54-65 ms on a 2-core VM, about three control periods, on the
thread that runs the callbacks. The nodes allocate few container objects per step (a 90-s
realtime run had 5-9 collections per process, none of them full, the longest 1.6 ms), so this is
a guard against a change that would start them, and a way to see it if one does.

Two tools:

* :func:`freeze_heap` collects once and then moves every object alive into the permanent
  generation (``gc.freeze``) which collections never scan. A node calls it at the end of its
  configure transition (``managed``), so later collections only look at objects made during the
  episode. Garbage among frozen objects is never reclaimed; a node process therefore calls
  :func:`thaw_heap` after each episode, so that one episode's leftovers are collected before the
  next freeze. Enabled by the ``gc_freeze`` parameter every node declares (default true); with
  several nodes in one process, only if every one of them wants it.
* :class:`GcPauses` times every collection with ``gc.callbacks`` and logs those over a threshold,
  so that a pause is a log line with its generation and length, not a mystery stall. Its
  :meth:`GcPauses.summary` goes into the node's final status.
"""
from __future__ import annotations

import gc
import time
from typing import Any, Callable

#: A collection at least this long (ms) is logged as a warning.
LONG_PAUSE_MS = 5.0


def freeze_heap() -> int:
    """Collect all generations, then freeze every surviving object; returns the frozen count."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def thaw_heap() -> None:
    """Undo :func:`freeze_heap`: the frozen objects go back to the oldest generation."""
    gc.unfreeze()


class GcPauses:
    """Times the collections of this process while installed (``gc.callbacks``).

    ``log(text)`` is called for each collection of at least ``long_ms`` milliseconds (outside the
    collection, at the next one's start or at :meth:`summary`; a callback must not log from
    inside the collector). Not thread-safe across nodes: one instance per process.
    """

    def __init__(self, log: Callable[[str], None] | None = None,
                 long_ms: float = LONG_PAUSE_MS) -> None:
        self.log = log
        self.long_ms = float(long_ms)
        self.collections = [0, 0, 0]
        self.max_ms = [0.0, 0.0, 0.0]
        self.total_ms = 0.0
        self.long_pauses: list[tuple[int, float]] = []   # (generation, ms)
        self._unlogged: list[tuple[int, float, int]] = []
        self._t0 = 0
        self._installed = False

    def install(self) -> 'GcPauses':
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True
        return self

    def remove(self) -> None:
        if self._installed:
            gc.callbacks.remove(self._callback)
            self._installed = False
        self._flush_log()

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == 'start':
            self._t0 = time.perf_counter_ns()
            return
        ms = (time.perf_counter_ns() - self._t0) * 1e-6
        gen = int(info.get('generation', 0))
        self.collections[gen] += 1
        self.total_ms += ms
        if ms > self.max_ms[gen]:
            self.max_ms[gen] = ms
        if ms >= self.long_ms:
            self.long_pauses.append((gen, ms))
            self._unlogged.append((gen, ms, int(info.get('collected', 0))))

    def _flush_log(self) -> None:
        pending, self._unlogged = self._unlogged, []
        if self.log is not None:
            for gen, ms, collected in pending:
                self.log(f'garbage collection (generation {gen}) paused this process for '
                         f'{ms:.1f} ms ({collected} objects collected)')

    def poll(self) -> None:
        """Log the long pauses seen since the last call (call from the node's loop)."""
        if self._unlogged:
            self._flush_log()

    def summary(self) -> dict[str, float | int]:
        """``{'gc_collections', 'gc_full_collections', 'gc_max_ms', 'gc_full_max_ms', 'gc_total_ms',
        'gc_long_pauses'}`` since install (ms rounded to 0.01).
        """
        self.poll()
        return {'gc_collections': int(sum(self.collections)),
                'gc_full_collections': int(self.collections[2]),
                'gc_max_ms': round(max(self.max_ms), 2),
                'gc_full_max_ms': round(self.max_ms[2], 2),
                'gc_total_ms': round(self.total_ms, 2),
                'gc_long_pauses': len(self.long_pauses)}


_PROCESS_PAUSES: GcPauses | None = None


def set_process_pauses(pauses: GcPauses | None) -> None:
    """Make ``pauses`` the instance :func:`process_pauses` returns (``managed`` does, per episode)."""
    global _PROCESS_PAUSES
    _PROCESS_PAUSES = pauses


def process_pauses() -> GcPauses | None:
    """The episode's :class:`GcPauses` of this process, or None outside a configured node."""
    return _PROCESS_PAUSES
