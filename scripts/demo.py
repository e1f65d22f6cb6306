#!/usr/bin/env python3
"""`make demo`: fly nominal and t2s through the real nodes, print both mean errors and the
improvement, say where the logs and the comparison plot were written.

    python scripts/demo.py                  # planar: stabilization, periodic disturbance (scaled), seed 42
    python scripts/demo.py --plant quad3d   # 3D quadrotor: circle under the combined wind, seed 42
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from typing import Callable

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import run_stack  # noqa: E402  (scripts/ is on sys.path when run as a script)

from t2s_tools.bag.reader import episode_from_log  # noqa: E402
from t2s_tools.figures.episode import plot_comparison  # noqa: E402
from t2s_tools.figures.experiment import plot_runs  # noqa: E402
from t2s_tools.stack.processes import REPO_ROOT  # noqa: E402


@dataclass(frozen=True)
class Demo:
    """What the demo flies for one plant."""

    task: str
    disturbance: str
    extra: tuple[str, ...]
    """More run_stack.py arguments."""
    title: str
    plot: Callable
    attitude: bool
    """Print the time-mean attitude error too."""


DEMOS = {
    'planar': Demo('stabilization', 'periodic', (), 'stabilization, periodic disturbance (scaled), seed 42',
                   plot_comparison, False),
    'quad3d': Demo('circle', 'combined', ('--plant', 'quad3d'),
                   '3D quadrotor, circle, combined wind, seed 42', plot_runs, True),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--plant', default='planar', choices=tuple(DEMOS))
    demo = DEMOS[ap.parse_args(argv).plant]
    out_dir = REPO_ROOT / 'runs' / f'demo-{time.strftime("%Y%m%d-%H%M%S")}'
    results = {}
    for method in ('nominal', 't2s'):
        print(f'running {method} ({demo.title}) ...', flush=True)
        args = run_stack.parse_args(['--method', method, '--task', demo.task,
                                     '--disturbance', demo.disturbance, '--seed', '42',
                                     *demo.extra, '--log-dir', str(out_dir / method)])
        summary = run_stack.run(args)
        if summary['reason'] != 'duration_reached' or summary['steps'] != 1000:
            print(f'{method}: episode did not complete: {summary}', file=sys.stderr)
            return 1
        results[method] = summary
        print(f'  {method}: mean error {summary["mean_error"]:.5f} m over {summary["steps"]} steps '
              f'({summary["fast_updates"]} fast / {summary["slow_updates"]} slow updates), '
              f'episode wall {summary["wall_s"]:.1f} s', flush=True)
    e_nom, e_t2s = results['nominal']['mean_error'], results['t2s']['mean_error']
    plot = demo.plot({m: episode_from_log(results[m]['log']) for m in results},
                     out_dir / 'comparison.png', demo.title)
    print()
    for label, method in (('nominal MPC', 'nominal'), ('T2S-MPC', 't2s')):
        line = f'{label:<12}: mean error {results[method]["mean_error"]:.5f} m'
        if demo.attitude:
            line += f', attitude error {results[method]["mean_attitude_error_rad"]:.4f} rad'
        print(line)
    print(f'improvement : {100.0 * (e_nom - e_t2s) / e_nom:.1f} %')
    print(f'logs        : {results["nominal"]["log"]}, {results["t2s"]["log"]}')
    print(f'plot        : {plot}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
