#!/usr/bin/env python3
"""Benchmark of the safety gate (t2s_controller.safety): what it costs per weight update and per
solve.

Every learned method flies ``--steps`` lockstep steps of the stabilization task (periodic
disturbance, seed 42) with its real learner in the reference loop
(:meth:`t2s_tools.experiments.reference_loop.Episode.steps`, no ROS), and the wall time of each part
is collected:

* ``gate``: :meth:`UpdateGate.check` of each update (evaluating the candidate and the weights in
  use on the latest samples) - target below 0.3 ms per update;
* ``offer``: the whole :meth:`Controller.offer` (validation, version rules, gate);
* ``watch``: what each solve adds (the transition into the sample window, the flight monitor);
* ``repeat_fast`` / ``repeat_slow``: the check of the flight's last fast / slow update repeated
  ``--repeat`` times on the final window (caches cold each time), the figure least disturbed by
  other processes (``min_ms``).

Last line with ``--json``: ``{"target_ms": 0.3, "met": bool, "methods": {name: {"gate": {...},
"offer": {...}, "watch": {...}, "updates": n}}, "machine": {...}}``.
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
from t2s_common.core.weights import WeightSet  # noqa: E402
from t2s_common.plants.planar_disturbance import make_disturbance_config  # noqa: E402
from t2s_common.plants.planar_model import PlantParams  # noqa: E402
from t2s_controller.controller import Controller  # noqa: E402
from t2s_tools.experiments.reference_loop import start_episode  # noqa: E402

#: Cost per applied update the gate must stay below (ms).
TARGET_MS = 0.3
METHODS = ('t2s', 't2s_no_time', 't2s_one_scale', 'neural')
#: Control period of the protocol (s).
DT_S = 0.02


def timed(obj, name: str, out: list[float]):
    """Wrap ``obj.name`` to append each call's wall time (ms) to ``out``."""
    inner = getattr(obj, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            out.append((time.perf_counter() - t0) * 1e3)

    setattr(obj, name, wrapper)


def measure(method: str, steps: int, seed: int = 42, repeat: int = 200) -> dict:
    gate_ms: list[float] = []
    offer_ms: list[float] = []
    watch_ms: list[float] = []
    last: dict[str, WeightSet] = {}

    def offer(ctrl: Controller, ws: WeightSet) -> None:
        reason = ctrl.offer(ws)
        if reason is not None:
            raise RuntimeError(f'{method}: a genuine update was rejected: {reason}')
        if ws.version > 0:
            last[ws.set_name] = ws

    with start_episode(load_method(method), 'stabilization',
                       make_disturbance_config('periodic', 'scaled'), seed, steps * DT_S,
                       plant=PlantParams()) as ep:
        ctrl = ep.controller
        timed(ctrl._gate, 'check', gate_ms)       # noqa: SLF001 - the benchmark's subject
        timed(ctrl, 'offer', offer_ms)
        timed(ctrl, '_watch_flight', watch_ms)
        for _ in ep.steps(offer):
            pass
    out = {'gate': stats_ms(np.array(gate_ms)), 'offer': stats_ms(np.array(offer_ms)),
           'watch': stats_ms(np.array(watch_ms)), 'updates': len(gate_ms)}
    gate = ctrl._gate                            # noqa: SLF001
    accepted = ctrl._accepted                    # noqa: SLF001
    for set_name, ws in last.items():
        candidate = accepted.copy()
        candidate[ctrl._slices[set_name]] = ws.data  # noqa: SLF001
        times = []
        for _ in range(repeat):
            gate._feature_cache = gate._error_cache = None  # noqa: SLF001 - cold each time
            t0 = time.perf_counter()
            gate.check(candidate, accepted, ctrl._window)   # noqa: SLF001
            times.append((time.perf_counter() - t0) * 1e3)
        out[f'repeat_{set_name}'] = {**stats_ms(np.array(times)), 'min_ms': float(np.min(times))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=500, help='control steps per method')
    ap.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    ap.add_argument('--repeat', type=int, default=200, help='repetitions of the final checks')
    ap.add_argument('--json', action='store_true', help='also print the figures as one JSON line')
    args = ap.parse_args(argv)
    out = {'target_ms': TARGET_MS, 'machine': machine_info(), 'methods': {}}
    for method in args.methods:
        res = measure(method, args.steps, repeat=args.repeat)
        out['methods'][method] = res
        print(f"{method:14s} {res['updates']:4d} updates: gate median {res['gate']['median_ms']:.3f} "
              f"ms, p99 {res['gate']['p99_ms']:.3f} ms; offer p99 {res['offer']['p99_ms']:.3f} ms; "
              f"per solve +{res['watch']['median_ms']:.3f} ms; repeated check fast/slow median "
              f"{res['repeat_fast']['median_ms']:.3f}/{res['repeat_slow']['median_ms']:.3f} ms, min "
              f"{res['repeat_fast']['min_ms']:.3f}/{res['repeat_slow']['min_ms']:.3f} ms", flush=True)
    out['met'] = all(r['gate']['median_ms'] < TARGET_MS for r in out['methods'].values())
    print(f"gate median below {TARGET_MS} ms for every method: {out['met']} (p99 includes the "
          'preemptions of a loaded machine)')
    report_end(out, args.json)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
