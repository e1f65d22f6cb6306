#!/usr/bin/env python3
"""Summarise a recorded run without ROS running: tracking error, solve times, learner updates.

    analyze.py LOG.mcap [--json] [--plot OUT.png]

The plant and task are the recorded episode announcement's (planar without one). ē
(``mean_error``, the time-mean position error in m) is recomputed from the true states of
``/t2s/sim/ground_truth`` (``/t2s/state`` in logs without it) and ``/t2s/reference`` (paired by
stamp; the final state after the last step has no reference and is excluded), and
``mean_attitude_error_rad`` (the time-mean SO(3) geodesic attitude error against the task's
reference attitude) from the same states - the numbers ``run_stack.py --json`` reports. Solve
times come from the MPC diagnostics key ``solve_ms``, losses and update counts from the learner
diagnostics and the weight topics (:func:`t2s_tools.bag.analysis.summarize`). ``--plot`` draws
the plant's figure (:func:`t2s_tools.figures.run.plot_episode`): planar, the error over time, the
x-z trajectory against the reference, the disturbance and the losses; quad3d, the horizontal path
against the reference, the altitude, the position and attitude errors, the rotor thrusts and the
wind.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.bag.analysis import summarize  # noqa: E402
from t2s_tools.bag.reader import episode_from_log  # noqa: E402
from t2s_tools.figures.run import plot_episode  # noqa: E402


def _fmt(value: Any, unit: str = '') -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    return f'{value:.4f}{unit}' if isinstance(value, float) else f'{value}{unit}'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('log', help='recorded .mcap file')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    parser.add_argument('--plot', metavar='OUT.png', help="write the plant's figure of the run")
    args = parser.parse_args(argv)

    ep = episode_from_log(args.log)
    summary = summarize(ep)
    if args.plot:
        plot_episode(ep, args.plot)
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary, sort_keys=True))
        return 0
    s = summary['solve_ms']
    print(f'log: {args.log} ({summary["plant"]}, task {summary["task"] or "not recorded"}, '
          f'states from {summary["state_topic"]})')
    print(f'ē = {summary["mean_error"]!r} m over {summary["n_steps"]} steps '
          f'({summary["n_states"]} states, {summary["n_commands"]} commands)')
    print(f'mean attitude error = {_fmt(summary["mean_attitude_error_rad"], " rad")}')
    print(f'solve time: median {_fmt(s["median"], " ms")}, p99 {_fmt(s["p99"], " ms")}, '
          f'max {_fmt(s["max"], " ms")} ({s["count"]} solves)')
    weights = summary['weight_messages']
    print('weight messages: ' + ', '.join(f'{k} {v}' for k, v in weights.items()))
    for name, d in summary['losses'].items():
        print(f'updates {name}: {summary["updates"][name]}, loss first {_fmt(d["first"])} '
              f'last {_fmt(d["last"])} mean {_fmt(d["mean"])}')
    if args.plot:
        print(f'plot: {args.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
