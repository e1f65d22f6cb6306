#!/usr/bin/env python3
"""How long the machine stops running a top-priority thread, with nothing of the stack running:
the floor under the realtime benchmark's deadline misses.

On each CPU a process pinned to it, under SCHED_FIFO (``--priority``, default 90: above every node
of the stack), sleeps 1 ms at a time and records every wake-up that comes more than
``--threshold-ms`` after the previous one. Nothing in user space can delay such a thread on its
CPU; what remains is the kernel (interrupts, non-preemptible sections) and the hypervisor not
running the virtual CPU (the ``steal`` column of /proc/stat, per CPU, is printed next to it). A gap
of a control period (20 ms) or more stops the simulator and the controller together.

Last line with ``--json``: ``{"duration_s", "cpus": {cpu: {"gaps_over_ms": {"5": n, ...}, "max_ms",
"steal_s"}}, "machine": {...}}``. Without the permission for SCHED_FIFO the probes run at normal
priority and say so (``"policy": "other"``).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_machine import machine_end, machine_info  # noqa: E402

#: Gap lengths (ms) the report counts: a gap is counted under every bound it exceeds.
BOUNDS_MS = (2, 5, 10, 20, 50)


def cpu_steal_s(cpu: int) -> float | None:
    """CPU time (s) the hypervisor took from virtual CPU ``cpu`` since boot, or None."""
    try:
        with open('/proc/stat') as fh:
            for line in fh:
                if line.startswith(f'cpu{cpu} '):
                    return int(line.split()[8]) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        pass
    return None


def probe(cpu: int, duration_s: float, priority: int, threshold_ms: float, out: mp.Queue) -> None:
    """Sleep 1 ms at a time on ``cpu`` for ``duration_s``; put the gaps (ms) and the steal on ``out``."""
    os.sched_setaffinity(0, {cpu})
    policy = 'other'
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        policy = 'fifo'
    except (OSError, AttributeError):
        pass
    steal0 = cpu_steal_s(cpu)
    gaps: list[float] = []
    threshold_ns = threshold_ms * 1e6
    end = time.monotonic_ns() + int(duration_s * 1e9)
    last = time.monotonic_ns()
    while last < end:
        time.sleep(0.001)
        now = time.monotonic_ns()
        if now - last > threshold_ns:
            gaps.append((now - last) * 1e-6)
        last = now
    steal1 = cpu_steal_s(cpu)
    out.put({'cpu': cpu, 'policy': policy, 'gaps_ms': gaps,
             'steal_s': None if steal0 is None or steal1 is None else round(steal1 - steal0, 2)})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--duration', type=float, default=60.0, help='probe length (s)')
    ap.add_argument('--priority', type=int, default=90, help='SCHED_FIFO priority of the probes')
    ap.add_argument('--threshold-ms', type=float, default=2.0,
                    help='a wake-up this much later than the previous one is a gap (ms)')
    ap.add_argument('--json', action='store_true', help='print the figures as one JSON line')
    args = ap.parse_args(argv)
    machine = machine_info()
    cpus = sorted(os.sched_getaffinity(0))
    queue: mp.Queue = mp.Queue()
    procs = [mp.Process(target=probe, args=(cpu, args.duration, args.priority, args.threshold_ms,
                                            queue)) for cpu in cpus]
    for p in procs:
        p.start()
    results = sorted((queue.get() for _ in procs), key=lambda r: r['cpu'])
    for p in procs:
        p.join()
    machine_end(machine)
    out = {'duration_s': args.duration, 'threshold_ms': args.threshold_ms, 'machine': machine,
           'cpus': {}}
    for r in results:
        gaps = r['gaps_ms']
        entry = {'policy': r['policy'], 'gaps': len(gaps),
                 'gaps_over_ms': {str(b): sum(g > b for g in gaps) for b in BOUNDS_MS},
                 'max_ms': round(max(gaps), 2) if gaps else 0.0, 'steal_s': r['steal_s']}
        out['cpus'][str(r['cpu'])] = entry
        print(f"CPU {r['cpu']} ({r['policy']}): {len(gaps)} gaps over {args.threshold_ms:g} ms in "
              f"{args.duration:g} s, max {entry['max_ms']:.1f} ms; over "
              + ', '.join(f'{b} ms: {n}' for b, n in entry['gaps_over_ms'].items())
              + f"; stolen by the hypervisor {r['steal_s']} s")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
