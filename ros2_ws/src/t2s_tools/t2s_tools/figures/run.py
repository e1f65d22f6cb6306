"""The figure of one recorded run (headless matplotlib, no ROS needed): :func:`plot_episode` draws
the one the run's plant names, :func:`plot_run` the planar four-panel figure.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from t2s_common.plants.planar_model import StateIdx  # noqa: E402
from t2s_tools.bag.analysis import losses_by_set  # noqa: E402
from t2s_tools.bag.reader import Episode  # noqa: E402


def plot_run(ep: Episode, out: str | Path) -> Path:
    """Error over time, the x-z trajectory against the reference, the disturbance and the losses."""
    out = Path(out)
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
    for name, d in losses_by_set(ep).items():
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
    return out


def plot_episode(ep: Episode, out: str | Path) -> Path:
    """The figure of ``ep``'s plant (``plant.run_figure``, ``module:function``) written to ``out``."""
    module, _, name = ep.plant.run_figure.partition(':')
    return getattr(importlib.import_module(module), name)(ep, out)
