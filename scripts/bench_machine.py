"""What every benchmark records about the machine it ran on, and its timing statistics.

Kept free of the stack's imports (no PyBullet, no rclpy), so that a probe such as
``bench_stalls.py`` loads nothing it does not measure.
"""
from __future__ import annotations

import json
import os
import platform

import numpy as np


def _casadi_version() -> str | None:
    try:
        import casadi
    except ImportError:
        return None
    return casadi.__version__


def stats_ms(values_ms: np.ndarray) -> dict:
    """Median, p99, mean and max of a sample of times (ms)."""
    v = np.asarray(values_ms, dtype=float)
    return {'median_ms': float(np.median(v)), 'p99_ms': float(np.percentile(v, 99)),
            'mean_ms': float(v.mean()), 'max_ms': float(v.max()), 'n': int(v.size)}


def steal_s() -> float | None:
    """CPU time the hypervisor took from this virtual machine since boot, all CPUs (s; the
    ``steal`` column of /proc/stat), or None where there is no such figure.
    """
    try:
        with open('/proc/stat') as fh:
            fields = fh.readline().split()
        return int(fields[8]) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return None


def machine_end(machine: dict) -> None:
    """Add the load average at the end and the CPU time stolen by the hypervisor during the run
    (``steal_s``, over all CPUs; a noisy neighbour slows every figure) to ``machine``.
    """
    machine['loadavg_end'] = [round(x, 2) for x in os.getloadavg()]
    now = steal_s()
    if now is not None and machine.get('steal_s_at_start') is not None:
        machine['steal_s'] = round(now - machine.pop('steal_s_at_start'), 2)


def report_end(out: dict, as_json: bool) -> None:
    """Close a benchmark's output: the load average at the end, and the JSON line if asked."""
    machine_end(out['machine'])
    print(f"load average {out['machine']['loadavg']} -> {out['machine']['loadavg_end']} on "
          f"{out['machine']['cores']} x {out['machine']['cpu']}; CPU time stolen by the "
          f"hypervisor during the run: {out['machine'].get('steal_s')} s")
    if as_json:
        print(json.dumps(out))


def machine_info() -> dict:
    """CPU model, core count and load average (the figures are only comparable with these)."""
    model = platform.processor()
    try:
        with open('/proc/cpuinfo') as fh:
            model = next(line.split(':', 1)[1].strip() for line in fh if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    return {'cpu': model, 'cores': os.cpu_count(), 'loadavg': [round(x, 2) for x in os.getloadavg()],
            'python': platform.python_version(), 'casadi': _casadi_version(),
            'steal_s_at_start': steal_s()}
