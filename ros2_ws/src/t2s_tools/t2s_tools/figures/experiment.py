"""Figures of the experiment (paper Fig. 3b, 4/5, 6) from recorded logs, headless matplotlib.

What a figure draws of an episode (:class:`Series`) is kept beside the figures
(``<out>/figures/series/<key>.npz``, committed with them), so that a table flown over several
machines - whose MCAP logs stay where they were flown - is drawn whole on any of them.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from t2s_common.plants.planar_disturbance import Disturbance, make_disturbance_config  # noqa: E402
from t2s_tools.bag.reader import episode_from_log  # noqa: E402
from t2s_tools.experiments.tables import LEARNED_AND_NOMINAL, table_def  # noqa: E402

#: The provenance fields of an episode file (:mod:`t2s_tools.experiments.provenance`) a stored
#: series must share with it to be drawn.
SERIES_STAMP = ('source_hash', 'config_hash')


@dataclass(frozen=True)
class Series:
    """What the figures draw of one episode: its paired steps (a state and a reference of the
    same stamp), N of them.
    """

    stamps_s: np.ndarray
    """(N,) time of each step (s)."""
    errors: np.ndarray
    """(N,) position error of each step (m)."""
    positions: np.ndarray
    """(N, P) the plant's position components (m; planar x, z; 3D x, y, z)."""
    references: np.ndarray
    """(N, P) the reference position (m)."""
    mean_error: float
    """The episode's ē (m)."""


def episode_series(out: Path, key: str) -> Series | None:
    """The series of episode ``key`` under ``out``: from its MCAP log if it is here (and then kept
    in ``<out>/figures/series/<key>.npz`` with the episode file's source and configuration
    hashes), else the kept one if those hashes are still the episode file's; ``None`` without
    either.
    """
    log = out / 'logs' / f'{key}.mcap'
    kept = out / 'figures' / 'series' / f'{key}.npz'
    try:
        stored = json.loads((out / 'episodes' / f'{key}.json').read_text())
    except (OSError, json.JSONDecodeError):
        stored = {}
    stamp = {k: str(stored.get(k, '')) for k in SERIES_STAMP}
    if log.exists():
        ep = episode_from_log(log)
        m = ep.paired
        series = Series(ep.stamps_s[m], ep.errors[m], ep.states[m][:, list(ep.plant.position_idx)],
                        ep.references[m], ep.mean_error)
        kept.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(kept, stamps_s=series.stamps_s, errors=series.errors.astype(np.float32),
                            positions=series.positions.astype(np.float32),
                            references=series.references.astype(np.float32),
                            mean_error=series.mean_error, **stamp)
        return series
    if not kept.exists():
        return None
    with np.load(kept) as z:
        if any(str(z[k]) != v for k, v in stamp.items()):
            return None   # the episode was flown again since: its series is another one
        return Series(z['stamps_s'], z['errors'].astype(float), z['positions'].astype(float),
                      z['references'].astype(float), float(z['mean_error']))


def make_figures(out: Path, results: dict[str, dict], seeds: list[int],
                 protocol: str = 'scaled') -> list[Path]:
    """Write the figures that the available logs allow; returns their paths."""
    fig_dir = out / 'figures'
    fig_dir.mkdir(parents=True, exist_ok=True)
    seed = seeds[0]
    paths = [disturbance_profiles(fig_dir / 'disturbances.png')]
    # Fig. 4/5: per-step error of the five methods (+ oracle) under linear and periodic.
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    drawn = False
    for ax, dist in zip(axes, ('linear', 'periodic')):
        for method in LEARNED_AND_NOMINAL + ('oracle',):
            ep = episode_series(out, f'{protocol}-stabilization-{dist}-{method}-s{seed}')
            if ep is None:
                continue
            ax.plot(ep.stamps_s, ep.errors, lw=1.0,
                    ls='--' if method == 'oracle' else '-', label=f'{method} ({ep.mean_error:.4f})')
            drawn = True
        ax.set_title(f'stabilization, {dist} ({protocol}), seed {seed}')
        ax.set_xlabel('t (s)')
        ax.set_yscale('log')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel('position error e(t) (m)')
    if drawn:
        fig.tight_layout()
        paths.append(fig_dir / 'error_over_time.png')
        fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    # Fig. 6: x-z paths on circle and figure8.
    fig, axes = plt.subplots(2, 2, figsize=(11, 10))
    drawn = False
    for row, dist in enumerate(('linear', 'periodic')):
        for col, task in enumerate(('circle', 'figure8')):
            ax = axes[row, col]
            ref_done = False
            for method in ('nominal', 'neural', 't2s'):
                ep = episode_series(out, f'{protocol}-{task}-{dist}-{method}-s{seed}')
                if ep is None:
                    continue
                if not ref_done:
                    ax.plot(ep.references[:, 0], ep.references[:, 1], 'k--', lw=1.0,
                            label='reference')
                    ref_done = True
                ax.plot(ep.positions[:, 0], ep.positions[:, 1], lw=1.0,
                        label=f'{method} ({ep.mean_error:.4f})')
                drawn = True
            ax.set_title(f'{task}, {dist} ({protocol}), seed {seed}')
            ax.set_xlabel('x (m)')
            ax.set_ylabel('z (m)')
            ax.set_aspect('equal', adjustable='datalim')
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
    if drawn:
        fig.tight_layout()
        paths.append(fig_dir / 'tracking_paths.png')
        fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def disturbance_profiles(path: Path, duration_s: float = 20.0) -> Path:
    """Deterministic a_w(t) of every disturbance under both protocols (paper Fig. 3b)."""
    t = np.linspace(0.0, duration_s, 1001)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, protocol in zip(axes, ('paper', 'scaled')):
        for kind in ('linear', 'periodic', 'polynomial', 'linear_step'):
            dist = Disturbance(make_disturbance_config(kind, protocol), np.random.default_rng(0))
            ax.plot(t, dist.deterministic_array(t), label=kind)
        ax.set_title(f'a_w(t), {protocol} protocol (noise σ = 5e-4 not shown)')
        ax.set_xlabel('t (s)')
        ax.set_ylabel('a_w (m/s²)')
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# Figures of any table from its definition (the 3D tables: error over time, horizontal paths)
# ----------------------------------------------------------------------------------------------
#: Methods drawn in the path figure (the error figure draws every method of the table).
PATH_METHODS = ('nominal', 'neural', 't2s', 'oracle')
#: Margin around the reference's extent of a paths panel (m).
PATH_MARGIN_M = 0.5


def _grid(conds) -> tuple[list[str], list[str]]:
    """Rows (tasks) and columns (disturbances) of a table's conditions, in first-seen order."""
    tasks = list(dict.fromkeys(c.task for c in conds))
    dists = list(dict.fromkeys(c.disturbance for c in conds))
    return tasks, dists


def make_table_figures(out: Path, table: str, seeds: list[int]) -> list[Path]:
    """Figures of ``table`` (a :class:`~t2s_tools.experiments.tables.TableDef` that reports more
    than the position error, i.e. the 3D tables; none for the paper's tables, see
    :func:`make_figures`) from the episodes under ``out`` (:func:`episode_series`), seed
    ``seeds[0]``:

    * ``<stem>_error.png``: the position error over time of every method, one panel per (task,
      disturbance);
    * ``<stem>_paths.png``: the paths (the first two position components: the 3D vehicle's
      horizontal x-y plane, the planar vehicle's x-z plane, :func:`path_axes`) of
      :data:`PATH_METHODS` against the reference, one panel per (task, disturbance).

    A panel without an episode says so; returns the paths written (none without any episode).
    """
    tdef = table_def(table)
    if tdef.columns == ('position',):
        return []
    seed = seeds[0]
    protocol = tdef.protocols_for(('scaled',))[0]
    conds = tdef.conditions(protocol)
    tasks, dists = _grid(conds)
    episodes = {}
    for cond in conds:
        for method in tdef.methods:
            ep = episode_series(out, tdef.spec(protocol, method, cond, seed).key)
            if ep is not None:
                episodes[(cond.task, cond.disturbance, method)] = ep
    if not episodes:
        return []
    fig_dir = out / 'figures'
    fig_dir.mkdir(parents=True, exist_ok=True)
    shape = (len(tasks), len(dists))
    size = (4.8 * len(dists), 3.6 * len(tasks))
    written = []

    fig, axes = plt.subplots(*shape, figsize=size, squeeze=False, sharex=True)
    for (r, task), (c, dist) in ((rt, cd) for rt in enumerate(tasks) for cd in enumerate(dists)):
        ax = axes[r, c]
        for method in tdef.methods:
            ep = episodes.get((task, dist, method))
            if ep is None:
                continue
            ax.plot(ep.stamps_s, ep.errors, lw=0.9, ls='--' if method == 'oracle' else '-',
                    label=f'{method} ({ep.mean_error:.4f})')
        ax.set_title(f'{task}, {dist}, seed {seed}')
        ax.set_xlabel('t (s)')
        ax.set_ylabel('position error (m)')
        if ax.lines:
            ax.set_yscale('log')   # a method that leaves the reference must not flatten the rest
        _finish_panel(ax)
    fig.suptitle(f'{tdef.title}: position error over time')
    written.append(_save(fig, fig_dir / f'{tdef.stem}_error.png'))

    labels = path_axes(next(iter(episodes.values())).positions.shape[1])
    fig, axes = plt.subplots(*shape, figsize=size, squeeze=False)
    for (r, task), (c, dist) in ((rt, cd) for rt in enumerate(tasks) for cd in enumerate(dists)):
        ax = axes[r, c]
        ref_done = False
        for method in PATH_METHODS:
            ep = episodes.get((task, dist, method))
            if ep is None:
                continue
            if not ref_done:
                ax.plot(ep.references[:, 0], ep.references[:, 1], 'k--', lw=1.0,
                        marker='+', ms=12, markevery=[0], label='reference')
                ref_done = True
                ref_box = (ep.references[:, 0], ep.references[:, 1])
            ax.plot(ep.positions[:, 0], ep.positions[:, 1], lw=0.9,
                    ls='--' if method == 'oracle' else '-', label=f'{method} ({ep.mean_error:.4f})')
        ax.set_title(f'{task}, {dist}, seed {seed}')
        ax.set_xlabel(f'{labels[0]} (m)')
        ax.set_ylabel(f'{labels[1]} (m)')
        if ref_done:   # framed on the reference: a path that leaves it is seen leaving
            ax.set_xlim(ref_box[0].min() - PATH_MARGIN_M, ref_box[0].max() + PATH_MARGIN_M)
            ax.set_ylim(ref_box[1].min() - PATH_MARGIN_M, ref_box[1].max() + PATH_MARGIN_M)
        ax.set_aspect('equal', adjustable='box')
        _finish_panel(ax)
    fig.suptitle(f'{tdef.title}: paths in the {labels[0]}-{labels[1]} plane')
    written.append(_save(fig, fig_dir / f'{tdef.stem}_paths.png'))
    return written


def path_axes(n_position: int) -> tuple[str, str]:
    """Names of the two position components a path panel draws: the planar vehicle's x-z plane
    (two position components), the 3D vehicle's horizontal x-y plane (three).
    """
    return ('x', 'z') if n_position == 2 else ('x', 'y')


def _finish_panel(ax) -> None:
    """Grid, and a legend, or 'no run' on a panel without an episode."""
    ax.grid(True, alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, 'no run', ha='center', va='center', transform=ax.transAxes)


def _save(fig, path: Path) -> Path:
    """Lay out, write and close ``fig``; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

def plot_runs(episodes: dict, out: Path, title: str = '') -> Path:
    """Several runs of one condition, any plant: position error over time (log scale), the path in
    the plane of the first two position components against the reference, and (where the plant
    has one) the attitude error over time. Returns ``out`` (PNG).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax_e, ax_p, ax_a) = plt.subplots(1, 3, figsize=(17, 4.8))
    ref_drawn = False
    for label, ep in episodes.items():
        m = ep.paired
        pos = list(ep.plant.position_idx)
        names = [ep.plant.state_idx(i).name.lower() for i in pos[:2]]
        ax_e.plot(ep.stamps_s[m], ep.errors[m], lw=1.1, label=f'{label} (ē = {ep.mean_error:.4f} m)')
        if not ref_drawn:
            ax_p.plot(ep.references[m, 0], ep.references[m, 1], 'k--', lw=1.0, marker='+', ms=14,
                      markevery=[0], label='reference')
            ax_p.set(xlabel=f'{names[0]} (m)', ylabel=f'{names[1]} (m)')
            ref_drawn = True
        ax_p.plot(ep.states[m, pos[0]], ep.states[m, pos[1]], lw=1.1, label=label)
        att = ep.attitude_errors
        if np.any(np.isfinite(att)):
            ax_a.plot(ep.stamps_s, np.degrees(att), lw=1.0,
                      label=f'{label} (mean {ep.mean_attitude_error:.4f} rad)')
    ax_e.set(xlabel='t (s)', ylabel='position error e(t) (m)', yscale='log')
    ax_e.grid(True, which='both', alpha=0.3)
    ax_e.legend()
    ax_p.set_aspect('equal', adjustable='datalim')
    ax_p.grid(True, alpha=0.3)
    ax_p.legend()
    ax_a.set(xlabel='t (s)', ylabel='attitude error (deg)', title='attitude error (SO(3))')
    ax_a.grid(True, alpha=0.3)
    if ax_a.lines:
        ax_a.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
