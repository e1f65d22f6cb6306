#!/usr/bin/env python3
"""The disturbance observer against its bounds: nominal, dob and oracle on the 3D quadrotor.

Every method flies on the estimator's estimate (the plant's defaults, as ``run_stack.py`` flies
the 3D plant) in the ROS-free reference loop (lockstep: equal to the nodes bit for bit), one
episode per (wind, seed, method). Prints one JSON line per episode and, at the end, a markdown
table of the mean position error per wind and the share of the oracle's gain that dob captures,
``(nominal - dob) / (nominal - oracle)`` (docs/quad3d.md, "The disturbance observer").

Usage: ``bench_dob.py [--task circle] [--winds none,mwi,combined] [--seeds 100-104]
[--duration 20] [--methods nominal,dob,oracle]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_common.core.methods import load_method  # noqa: E402
from t2s_common.plants import get_plant  # noqa: E402
from t2s_controller.estimator import estimator_config_for  # noqa: E402
from t2s_tools.experiments.reference_loop import run_episode  # noqa: E402
from t2s_tools.experiments.tables import parse_seeds  # noqa: E402


def episode(method: str, task: str, wind: str, seed: int, duration_s: float) -> float:
    """Mean position error (m) of one reference-loop episode on the estimator's estimate."""
    plant = get_plant('quad3d')
    result = run_episode(load_method(method, plant=plant), task, wind, seed,
                         duration_s=duration_s, plant=plant,
                         estimator=estimator_config_for(plant, 1.0 / 50.0))
    return result.mean_error


def share(nominal: float, ours: float, oracle: float) -> float:
    """``(nominal - ours) / (nominal - oracle)``; NaN without a gain."""
    gain = nominal - oracle
    return (nominal - ours) / gain if gain != 0.0 else math.nan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument('--task', default='circle')
    ap.add_argument('--winds', default='none,mwi,combined')
    ap.add_argument('--seeds', default='100-104')
    ap.add_argument('--duration', type=float, default=20.0, help='episode length (s)')
    ap.add_argument('--methods', default='nominal,dob,oracle')
    args = ap.parse_args(argv)
    methods = args.methods.split(',')
    means: dict[tuple[str, str], float] = {}
    for wind in args.winds.split(','):
        errs: dict[str, list[float]] = {m: [] for m in methods}
        for seed in parse_seeds(args.seeds):
            row = {'task': args.task, 'wind': wind, 'seed': seed}
            for m in methods:
                row[m] = episode(m, args.task, wind, seed, args.duration)
                errs[m].append(row[m])
            print(json.dumps(row), flush=True)
        for m in methods:
            means[(wind, m)] = sum(errs[m]) / len(errs[m])
    print(f'\n| wind | {" | ".join(methods)} | dob share of the oracle\'s gain |')
    print('|---' * (len(methods) + 2) + '|')
    for wind in args.winds.split(','):
        cells = [f'{means[(wind, m)]:.5f}' for m in methods]
        s = (share(means[(wind, 'nominal')], means[(wind, 'dob')], means[(wind, 'oracle')])
             if {'nominal', 'dob', 'oracle'} <= set(methods) else math.nan)
        print(f'| {wind} | {" | ".join(cells)} | {s:.2f} |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
