#!/usr/bin/env python3
"""Benchmark of the estimator core (t2s_controller.estimator): the wall time of one step.

A nominal 3D flight of ``--steps`` lockstep steps (``circle``, no wind, the protocol's sensor,
seed 100) is flown in the reference loop, and its measurements and applied commands are fed again
to a fresh :class:`~t2s_controller.estimator.Estimator`, each :meth:`step` timed - target: median
below 0.3 ms (the estimator node adds that to every 20 ms step before the MPC).

Last line with ``--json``: ``{"target_ms": 0.3, "met": bool, "step": {"median_ms", "p99_ms",
"mean_ms", "max_ms", "n"}, "machine": {...}}``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402

from t2s_common.core.methods import load_method  # noqa: E402
from t2s_common.plants import get_plant  # noqa: E402
from t2s_controller.estimator import Estimator, estimator_config_for  # noqa: E402
from t2s_tools.experiments.reference_loop import run_episode  # noqa: E402

#: Median step time the estimator must stay below (ms).
TARGET_MS = 0.3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--steps', type=int, default=1000, help='control steps of the flight')
    ap.add_argument('--json', action='store_true', help='also print the figures as one JSON line')
    args = ap.parse_args(argv)
    out = {'target_ms': TARGET_MS, 'machine': machine_info()}
    plant = get_plant('quad3d')
    cfg = estimator_config_for(plant, 0.02)
    flight = run_episode(load_method('nominal', plant=plant), 'circle', 'none', 100,
                         duration_s=args.steps * 0.02, plant=plant, estimator=cfg)
    est = Estimator(plant, cfg)
    times = []
    for k, y in enumerate(flight.measured):
        if k:
            est.add_command(k - 1, flight.commands[k - 1])
        t0 = time.perf_counter()
        est.step(y, k)
        times.append((time.perf_counter() - t0) * 1e3)
    out['step'] = stats_ms(np.array(times[10:]))
    out['met'] = out['step']['median_ms'] < TARGET_MS
    print(f"estimator step: median {out['step']['median_ms']:.3f} ms, p99 "
          f"{out['step']['p99_ms']:.3f} ms over {out['step']['n']} steps (target < {TARGET_MS} ms "
          f"median: {'met' if out['met'] else 'NOT met'})")
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
