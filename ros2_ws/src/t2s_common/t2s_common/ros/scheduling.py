"""CPU pinning, real-time scheduling and locked memory of a node process (realtime mode).

Five parameters every node declares (:data:`SCHEDULING_PARAMS`):

* ``cpu_mask``: the CPUs the process may run on, as a ``taskset`` bit mask (``1`` = CPU 0,
  ``2`` = CPU 1, ``3`` = both); ``0`` (default) leaves the affinity alone. The realtime benchmark
  puts the simulator and the controller on CPU 0 and the learner on CPU 1, so that training never
  preempts the control loop.
* ``realtime_priority``: ``0`` (default) keeps the normal time-sharing policy; ``1``-``99`` runs the
  node's executor thread under ``SCHED_FIFO`` with that priority, so a control-loop wake-up
  preempts any normal process at once (Linux caps the real-time class at 95 % of each second by
  default, so a runaway node cannot lock the machine).
* ``nice``: the niceness of every thread of the process (-20..19; ``0``, the default, leaves it).
  A negative value keeps the time-sharing policy but weighs the node's threads above every normal
  process (at -15 about 28 times a niceness-0 process), so a busy machine no longer starves the
  control loop. Unlike ``SCHED_FIFO`` it cannot starve anything itself: a thread that waits in a
  loop for another still lets it run. The fault tests, where nodes die and restart mid-episode,
  fly their realtime nodes this way.
* ``lock_memory``: ``mlockall`` the process (current and future pages), so that no page it uses is
  reclaimed and faulted back in mid-loop. On this machine the kernel's proactive reclaim (DAMON)
  is active, and the simulator's resident size fell by 20 MB during a 5-minute realtime run.
  Locked, every page a process maps is faulted in at once, so the first BLAS/LAPACK call, which
  maps the library's workspace, took 64-89 ms (three to four control periods: the estimator's
  first step, and with it the first steps of every realtime 3D episode, came late). The lock is
  therefore followed by one small solve, which pays that cost while the node is configured.

* ``gc_freeze``: ``true`` (default) freezes the Python heap once the node is built
  (:mod:`t2s_common.ros.gc_control`), so the cyclic collector's rare full collections do not
  pause the loop for tens of milliseconds. Applied by ``node_main``, not here.

The CPU mask applies to every thread the process has when the node starts (rclpy's and the DDS
threads); the real-time policy only to the thread that builds and spins the node, the one that runs
the callbacks (with every thread under SCHED_FIFO on one CPU, the stack's start-up never completed
discovery in a trial). Threads started later by that thread inherit both. At activation, once
discovery is done, Fast DDS's threads follow one level below (:func:`raise_middleware_threads`):
every message the node takes passes through them. Without the permission
(``CAP_SYS_NICE`` / ``RLIMIT_RTPRIO``, ``CAP_IPC_LOCK`` / ``RLIMIT_MEMLOCK``), or on a system
without these calls, the node logs a warning and runs without: realtime mode still works, with
the jitter of an unprivileged process.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from t2s_common.ros.params import ParamSpec, non_negative


def cpus_of_mask(mask: int) -> set[int]:
    """CPU set of a ``taskset``-style bit mask: ``1`` -> {0}, ``2`` -> {1}, ``3`` -> {0, 1}; ``0`` -> {}."""
    if not isinstance(mask, int) or mask < 0:
        raise ValueError(f'bad CPU mask {mask!r}')
    return {bit for bit in range(mask.bit_length()) if mask >> bit & 1}


SCHEDULING_PARAMS = (
    ParamSpec('cpu_mask', 0, 'CPUs this process may run on, as a taskset bit mask (1 = CPU 0, '
              '2 = CPU 1, 3 = both); 0 = any', non_negative),
    ParamSpec('realtime_priority', 0, 'SCHED_FIFO priority 1-99 for this process; 0 = normal '
              'scheduling (needs CAP_SYS_NICE, else a warning)',
              lambda v: None if isinstance(v, int) and 0 <= v <= 99 else 'must be 0..99'),
    ParamSpec('nice', 0, 'niceness -20..19 of every thread of this process under the normal '
              'policy (negative = favoured over normal processes; needs CAP_SYS_NICE, else a '
              'warning); 0 = unchanged',
              lambda v: None if isinstance(v, int) and -20 <= v <= 19 else 'must be -20..19'),
    ParamSpec('lock_memory', False, 'mlockall the process (current and future pages): no page '
              'fault stalls on reclaimed pages (needs CAP_IPC_LOCK, else a warning)'),
    ParamSpec('gc_freeze', True, 'after the node is built, freeze the Python heap out of the '
              'garbage collector (gc.freeze): collections then scan only what the episode allocates'),
)

#: mlockall(2) flags.
MCL_CURRENT, MCL_FUTURE = 1, 2


def _mlockall() -> None:
    """Lock every current and future page of this process in RAM (raises OSError)."""
    libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _fault_in_linear_algebra() -> None:
    """One 2x2 solve: with memory locked, the BLAS/LAPACK workspace is mapped and faulted in
    now, not at the first linear algebra of the episode.
    """
    np.linalg.solve(np.eye(2), np.ones(2))


def _threads() -> list[int]:
    """Thread ids of this process (the calls below act on one thread each)."""
    try:
        return [int(t) for t in os.listdir('/proc/self/task')]
    except OSError:
        return [0]


def apply_scheduling(values: dict[str, Any], log: Callable[[str, str], None]) -> dict[str, Any]:
    """Apply ``cpu_mask``, ``realtime_priority``, ``nice`` and ``lock_memory`` from a node's
    parameter ``values`` to all of this process's threads; ``log(level, text)`` with level 'info'
    or 'warning'.

    Returns what is in force: ``{'cpus': sorted list or None, 'policy': 'fifo' | 'other',
    'priority': int, 'nice': int, 'memory_locked': bool}``.
    """
    cpus = cpus_of_mask(int(values.get('cpu_mask', 0)))
    priority = int(values.get('realtime_priority', 0))
    state: dict[str, Any] = {'cpus': None, 'policy': 'other', 'priority': 0}
    if cpus:
        try:
            available = os.sched_getaffinity(0)
            if not cpus <= available:
                raise OSError(f'CPUs {sorted(cpus - available)} are not available '
                              f'(this process may use {sorted(available)})')
            for tid in _threads():
                os.sched_setaffinity(tid, cpus)
            state['cpus'] = sorted(cpus)
        except (OSError, AttributeError) as exc:
            log('warning', f'cpu_mask {values["cpu_mask"]} (CPUs {sorted(cpus)}) not applied ({exc}); '
                'running on any CPU')
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # this thread only
            state.update(policy='fifo', priority=priority)
        except (OSError, AttributeError) as exc:
            log('warning', f'realtime_priority {priority} not applied ({exc}); running with the '
                'normal scheduling policy')
    nice = int(values.get('nice', 0))
    state['nice'] = 0
    if nice:
        try:
            for tid in _threads():
                os.setpriority(os.PRIO_PROCESS, tid, nice)   # Linux: a thread id sets that thread
            state['nice'] = nice
        except (OSError, AttributeError) as exc:
            log('warning', f'nice {nice} not applied ({exc}); running at the default niceness')
    state['memory_locked'] = False
    if values.get('lock_memory', False):
        try:
            _mlockall()
            state['memory_locked'] = True
            _fault_in_linear_algebra()
        except (OSError, AttributeError) as exc:
            log('warning', f'lock_memory not applied ({exc}); pages may be reclaimed')
    if state['cpus'] is not None or state['policy'] == 'fifo' or state['memory_locked'] or state['nice']:
        fifo = f' priority {priority}' if state['policy'] == 'fifo' else ''
        niceness = f', nice {state["nice"]}' if state['nice'] else ''
        locked = ', memory locked' if state['memory_locked'] else ''
        log('info', f'scheduling: CPUs {state["cpus"] or "any"}, policy {state["policy"]}{fifo}'
            f'{niceness}{locked} ({len(_threads())} threads)')
    return state


def apply_node_scheduling(node, values: dict[str, Any]) -> dict[str, Any]:
    """:func:`apply_scheduling` with the node's logger (called right after ``declare``)."""
    logger = node.get_logger()
    return apply_scheduling(values, lambda level, text: getattr(logger, level)(text))


def proc_threads_scheduling(pid: int) -> list[tuple[int, set[int], int]]:
    """(tid, allowed CPUs, SCHED policy) of every thread of process ``pid`` (for tests/benchmarks)."""
    out = []
    for tid_dir in sorted(Path(f'/proc/{pid}/task').iterdir()):
        tid = int(tid_dir.name)
        try:
            out.append((tid, os.sched_getaffinity(tid), os.sched_getscheduler(tid)))
        except OSError:
            continue
    return out


def hand_over(state: dict[str, Any]) -> None:
    """Right after publishing a message a peer on this CPU waits for: under ``SCHED_FIFO``
    (``state`` from :func:`apply_scheduling`), yield the CPU to the threads of the same priority.

    The peer's receive thread runs one level below its own executor, which can be this thread's
    level (the simulator's at 49 takes the controller's command, published at 49). Under FIFO
    a woken thread of equal priority waits until the running one blocks, so without the yield the
    command stays in the simulator's port while the controller builds its reference, diagnostics
    and paths (figures: docs/performance.md). Without FIFO, nothing.
    """
    if state.get('policy') == 'fifo':
        os.sched_yield()


# ---------------------------------------------------------------- middleware threads (realtime)
#: Name prefix of Fast DDS's own threads (receive, event, shared-memory watchdog).
DDS_THREAD_PREFIX = 'dds.'


def raise_middleware_threads(values: dict[str, Any], log: Callable[[str, str], None]) -> int:
    """With ``realtime_priority`` > 0: put this process's Fast DDS threads under ``SCHED_FIFO``
    one level below the executor; returns how many were raised.

    Every message a node takes passes through one of them (the receive thread puts it in the
    reader's queue and wakes the executor): left at the normal policy, a command that reached the
    simulator's port in time waited there behind any busy normal process, and the tick ran without
    it. Called at activation, once discovery is done (see the module docstring).
    """
    priority = int(values.get('realtime_priority', 0))
    if priority <= 0:
        return 0
    raised = 0
    for tid in _threads():
        try:
            name = Path(f'/proc/self/task/{tid}/comm').read_text().strip()
            if name.startswith(DDS_THREAD_PREFIX):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
                raised += 1
        except (OSError, AttributeError) as exc:
            log('warning', f'middleware thread {tid} not raised to SCHED_FIFO ({exc})')
    if raised:
        log('info', f'{raised} middleware threads under SCHED_FIFO priority {max(1, priority - 1)}')
    return raised
