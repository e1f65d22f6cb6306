#!/usr/bin/env python3
"""Summarise a recorded run without ROS running: tracking error, solve times, learner updates.

    analyze.py LOG.mcap [--json] [--plot OUT.png]

ē is recomputed from the recorded ``/t2s/state`` and ``/t2s/reference`` (paired by stamp; the
final state after the last step has no reference and is excluded). Solve times come from the MPC
diagnostics key ``solve_ms``, losses and update counts from the learner diagnostics and the weight
topics. ``--plot`` draws error over time, the x-z trajectory against the reference, the
disturbance and the losses.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import numpy as np  # noqa: E402

from t2s_common.core.model import StateIdx  # noqa: E402
from t2s_tools.bag.reader import Episode, episode_from_log  # noqa: E402


def _finite(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[np.isfinite(values)]


def _losses_by_set(ep: Episode) -> dict[str, dict[str, np.ndarray]]:
    """``{set: {'step': array, 'loss': array}}`` from the learner diagnostics."""
    learner = ep.learner
    if 'loss' not in learner:
        return {}
    loss = np.asarray(learner['loss'], dtype=float)
    sets = learner.get('set', np.array(['all'] * loss.size, dtype=object))
    step = np.asarray(learner.get('step', np.arange(loss.size)), dtype=float)
    out = {}
    for name in sorted({str(s) for s in sets}):
        mask = np.array([str(s) == name for s in sets])
        out[name] = {'step': step[mask], 'loss': loss[mask]}
    return out


def summarize(ep: Episode) -> dict[str, Any]:
    """The numbers ``analyze.py`` prints (JSON-serialisable)."""
    solve = _finite(ep.mpc.get('solve_ms', np.array([])))
    losses = _losses_by_set(ep)
    return {
        'mean_error': ep.mean_error,
        'n_steps': ep.n_steps,
        'n_states': int(ep.states.shape[0]),
        'n_commands': int(ep.commands.shape[0]),
        'solve_ms': {
            'count': int(solve.size),
            'median': float(np.median(solve)) if solve.size else None,
            'p99': float(np.percentile(solve, 99)) if solve.size else None,
            'max': float(solve.max()) if solve.size else None,
        },
        'weight_messages': dict(ep.weight_counts),
        'updates': {name: int(d['loss'].size) for name, d in losses.items()},
        'losses': {name: {
            'first': float(d['loss'][0]) if d['loss'].size else None,
            'last': float(d['loss'][-1]) if d['loss'].size else None,
            'mean': float(np.nanmean(d['loss'])) if d['loss'].size else None,
        } for name, d in losses.items()},
        'topic_counts': dict(ep.topic_counts),
    }


def plot(ep: Episode, out: str) -> None:
    """Four panels: error over time, x-z trajectory vs reference, disturbance, losses."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    paired = ep.paired
    ax.plot(ep.stamps_s[paired], ep.errors[paired], lw=1)
    ax.axhline(ep.mean_error, color='k', ls='--', lw=0.8, label=f'ē = {ep.mean_error:.4f} m')
    ax.set(title='position error', xlabel='t [s]', ylabel='e [m]')
    ax.legend(loc='upper right')

    ax = axes[0, 1]
    ax.plot(ep.references[:, 0], ep.references[:, 1], 'k--', lw=1, label='reference')
    ax.plot(ep.states[:, StateIdx.X], ep.states[:, StateIdx.Z], lw=1, label='state')
    ax.set(title='x-z trajectory', xlabel='x [m]', ylabel='z [m]')
    ax.set_aspect('equal', adjustable='datalim')
    ax.legend(loc='upper right')

    ax = axes[1, 0]
    if ep.disturbance.shape[0]:
        ax.plot(ep.disturbance_stamps_s, ep.disturbance[:, 0], lw=0.8, label='a_w applied')
        ax.plot(ep.disturbance_stamps_s, ep.disturbance[:, 1], lw=1.2, label='deterministic')
        ax.legend(loc='upper right')
    ax.set(title='disturbance', xlabel='t [s]', ylabel='a_w [m/s²]')

    ax = axes[1, 1]
    for name, d in _losses_by_set(ep).items():
        if d['loss'].size:
            ax.plot(d['step'], d['loss'], marker='.', lw=0.8, label=name)
    if ax.lines:
        ax.set_yscale('log')
        ax.legend(loc='upper right')
    ax.set(title='learner loss', xlabel='sample step', ylabel='loss')
    for ax in axes.flat:
        if not ax.lines:
            ax.text(0.5, 0.5, 'no data', ha='center', va='center', transform=ax.transAxes,
                    color='0.5')
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _fmt(value: Any, unit: str = '') -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return 'n/a'
    return f'{value:.4f}{unit}' if isinstance(value, float) else f'{value}{unit}'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('log', help='recorded .mcap file')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    parser.add_argument('--plot', metavar='OUT.png', help='write the four-panel figure')
    args = parser.parse_args(argv)

    ep = episode_from_log(args.log)
    summary = summarize(ep)
    if args.plot:
        plot(ep, args.plot)
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary, sort_keys=True))
        return 0
    s = summary['solve_ms']
    print(f'log: {args.log}')
    print(f'ē = {summary["mean_error"]!r} m over {summary["n_steps"]} steps '
          f'({summary["n_states"]} states, {summary["n_commands"]} commands)')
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
