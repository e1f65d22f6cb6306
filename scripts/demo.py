#!/usr/bin/env python3
"""`make demo`: fly nominal and t2s on stabilization with the periodic disturbance (seed 42, scaled
protocol) through the real nodes, print both mean errors and the improvement, say where the logs
and the comparison plot were written.
"""
from __future__ import annotations

import os
import sys
import time

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import run_stack  # noqa: E402  (scripts/ is on sys.path when run as a script)

from t2s_tools.bag.reader import episode_from_log  # noqa: E402
from t2s_tools.figures.episode import plot_comparison  # noqa: E402
from t2s_tools.stack.processes import REPO_ROOT  # noqa: E402


def main() -> int:
    out_dir = REPO_ROOT / 'runs' / f'demo-{time.strftime("%Y%m%d-%H%M%S")}'
    results = {}
    for method in ('nominal', 't2s'):
        print(f'running {method} (stabilization, periodic disturbance, seed 42) ...', flush=True)
        args = run_stack.parse_args(['--method', method, '--task', 'stabilization',
                                     '--disturbance', 'periodic', '--seed', '42',
                                     '--log-dir', str(out_dir / method)])
        summary = run_stack.run(args)
        if summary['reason'] != 'duration_reached' or summary['steps'] != 1000:
            print(f'{method}: episode did not complete: {summary}', file=sys.stderr)
            return 1
        results[method] = summary
        print(f'  {method}: mean error {summary["mean_error"]:.5f} m over {summary["steps"]} steps '
              f'({summary["fast_updates"]} fast / {summary["slow_updates"]} slow updates), '
              f'episode wall {summary["wall_s"]:.1f} s', flush=True)
    e_nom, e_t2s = results['nominal']['mean_error'], results['t2s']['mean_error']
    plot = plot_comparison({m: episode_from_log(results[m]['log']) for m in results},
                           out_dir / 'comparison.png',
                           'stabilization, periodic disturbance (scaled), seed 42')
    print()
    print(f'nominal MPC : mean error {e_nom:.5f} m')
    print(f'T2S-MPC     : mean error {e_t2s:.5f} m')
    print(f'improvement : {100.0 * (e_nom - e_t2s) / e_nom:.1f} %')
    print(f'logs        : {results["nominal"]["log"]}, {results["t2s"]["log"]}')
    print(f'plot        : {plot}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
