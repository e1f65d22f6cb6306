"""The figure of one recorded 3D quadrotor run (headless matplotlib, no ROS needed).

Six panels: the horizontal path (x-y) against the reference, the altitude against the reference,
the position error with its time mean ē, the SO(3) attitude error with its time mean, the four
rotor thrusts as the simulator applied them, and the wind force on the vehicle (world frame).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from t2s_tools.bag.reader import Episode  # noqa: E402


def _no_data(ax) -> None:
    if not ax.lines:
        ax.text(0.5, 0.5, 'no data', ha='center', va='center', transform=ax.transAxes, color='0.5')


def plot_quad3d_run(ep: Episode, out: str | Path) -> Path:
    """Write the six-panel figure of ``ep`` (a quad3d run) to ``out`` (PNG); returns the path."""
    out = Path(out)
    plant = ep.plant
    idx = plant.state_idx
    px, py, pz = (int(idx.PX), int(idx.PY), int(idx.PZ))
    t = ep.stamps_s
    ref = ep.references   # (n, 3): x, y, z
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))

    ax = axes[0, 0]
    ax.plot(ref[:, 0], ref[:, 1], 'k--', lw=1, marker='+', ms=14, markevery=[0],
            label='reference')   # the marker shows a fixed set-point
    ax.plot(ep.states[:, px], ep.states[:, py], lw=1, label='vehicle')
    if len(t):
        ax.plot(ep.states[0, px], ep.states[0, py], 'o', ms=4, color='C0', label='start')
    ax.set(title='horizontal path', xlabel='x [m]', ylabel='y [m]')
    ax.set_aspect('equal', adjustable='datalim')
    ax.legend(loc='upper right')

    ax = axes[0, 1]
    ax.plot(t, ref[:, 2], 'k--', lw=1, label='reference')
    ax.plot(t, ep.states[:, pz], lw=1, label='vehicle')
    ax.set(title='altitude', xlabel='t [s]', ylabel='z [m]')
    ax.legend(loc='upper right')

    ax = axes[0, 2]
    m = ep.paired
    ax.plot(t[m], ep.errors[m], lw=1)
    if m.any():
        ax.axhline(ep.mean_error, color='k', ls='--', lw=0.8, label=f'ē = {ep.mean_error:.4f} m')
        ax.legend(loc='upper right')
    ax.set(title='position error', xlabel='t [s]', ylabel='e [m]')

    ax = axes[1, 0]
    att = ep.attitude_errors
    if np.any(np.isfinite(att)):
        ax.plot(t, np.degrees(att), lw=1)
        mean = ep.mean_attitude_error
        ax.axhline(np.degrees(mean), color='k', ls='--', lw=0.8,
                   label=f'mean = {mean:.4f} rad ({np.degrees(mean):.2f}°)')
        ax.legend(loc='upper right')
    ax.set(title='attitude error (SO(3) geodesic)', xlabel='t [s]', ylabel='angle [deg]')

    ax = axes[1, 1]
    thrusts = ep.applied if ep.applied.size else ep.commands
    stamps = ep.applied_stamps_s if ep.applied.size else ep.cmd_stamps_s
    for i, name in enumerate(plant.command_names):
        if thrusts.shape[0]:
            ax.plot(stamps, thrusts[:, i], lw=0.8, label=name)
    if ax.lines:
        ax.axhline(float(plant.u_hover[0]), color='k', ls=':', lw=0.8, label='hover')
        ax.legend(loc='upper right', ncol=3)
    ax.set(title='rotor thrusts (applied)', xlabel='t [s]', ylabel='T [N]')

    ax = axes[1, 2]
    if ep.disturbance.shape[0]:
        for i, axis in enumerate('xyz'):
            ax.plot(ep.disturbance_stamps_s, 1e3 * ep.disturbance[:, i], lw=0.8, label=f'F_{axis}')
        ax.legend(loc='upper right')
    ax.set(title='wind force (world frame)', xlabel='t [s]', ylabel='F [mN]')

    for ax in axes.flat:
        _no_data(ax)
    fig.suptitle(f'{plant.name} {ep.task or ""}: ē = {ep.mean_error:.4f} m, attitude error '
                 f'{ep.mean_attitude_error:.4f} rad')
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

