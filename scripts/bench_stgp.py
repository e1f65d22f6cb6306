#!/usr/bin/env python3
"""Benchmark of one stgp transition: :class:`~t2s_learner.stgp.SpatioTemporalGP` at the 3D sizes.

The GP (:class:`~t2s_learner.stgp.StgpConfig` defaults: M = 80 inducing inputs, 13 normalised
inputs, 6 outputs in two covariance groups) is fed ``--steps`` transitions of seeded synthetic data
(inputs uniform in the grid's box, targets standard normal; the cost does not depend on the values)
at ``--dt`` s, one process thread (NumPy's BLAS and torch limited to one thread). Timed per call,
after ``--warmup`` untimed transitions: :meth:`~t2s_learner.stgp.SpatioTemporalGP.predict`,
:meth:`~t2s_learner.stgp.SpatioTemporalGP.update`, both together (``step``, what the learner runs
per transition) and :meth:`~t2s_learner.stgp.SpatioTemporalGP.mean_weights` (the weights it
publishes).

Last line with ``--json``: ``{"config": {...}, "predict": {"median_ms", "p99_ms", ...}, "update": {...},
"step": {...}, "mean_weights": {...}, "machine": {...}}``.
"""
from __future__ import annotations

import os

for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bench_machine import machine_info, report_end, stats_ms  # noqa: E402

from t2s_learner.stgp import SpatioTemporalGP, StgpConfig  # noqa: E402


def time_transitions(config: StgpConfig, steps: int, warmup: int, dt_s: float, seed: int) -> dict:
    """Per-call times (ms) of predict, update, step and mean_weights over ``steps`` transitions."""
    gp = SpatioTemporalGP(config)
    rng = np.random.default_rng(seed)
    lo, hi = config.box()
    n = warmup + 2 * steps
    z = rng.uniform(lo, hi, size=(n, config.n_inputs))
    y = rng.standard_normal((n, config.n_outputs))
    for i in range(warmup):
        gp.step(dt_s, z[i], y[i])
    times = {'predict': [], 'update': [], 'step': [], 'mean_weights': []}
    clock = time.perf_counter
    for i in range(warmup, warmup + steps):
        t0 = clock()
        gp.predict(dt_s)
        t1 = clock()
        gp.update(z[i], y[i])
        t2 = clock()
        gp.mean_weights()
        t3 = clock()
        times['predict'].append(t1 - t0)
        times['update'].append(t2 - t1)
        times['mean_weights'].append(t3 - t2)
    for i in range(warmup + steps, warmup + 2 * steps):
        t0 = clock()
        gp.step(dt_s, z[i], y[i])
        times['step'].append(clock() - t0)
    return {name: stats_ms(1e3 * np.asarray(v)) for name, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--steps', type=int, default=2000, help='timed transitions')
    parser.add_argument('--warmup', type=int, default=200, help='untimed transitions first')
    parser.add_argument('--dt', type=float, default=0.02, help='time between transitions (s)')
    parser.add_argument('--seed', type=int, default=42, help='seed of the synthetic data')
    parser.add_argument('--json', action='store_true', help='print the results as one JSON line last')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config = StgpConfig()
    out = {'config': {**dataclasses.asdict(config), 'dt_s': args.dt, 'steps': args.steps},
           'machine': machine_info()}
    out.update(time_transitions(config, args.steps, args.warmup, args.dt, args.seed))
    print(f'stgp M={config.n_inducing} n_in={config.n_inputs} n_out={config.n_outputs} '
          f'({len(set(config.output_variances))} covariance groups), {args.steps} transitions:')
    for name in ('predict', 'update', 'step', 'mean_weights'):
        print(f"  {name:13s} median {out[name]['median_ms']:.3f} ms  p99 {out[name]['p99_ms']:.3f} ms")
    report_end(out, args.json)


if __name__ == '__main__':
    main()
