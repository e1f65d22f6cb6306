"""Headless matplotlib figures of recorded episodes (no ROS needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from t2s_common.plants.planar_model import StateIdx  # noqa: E402
from t2s_tools.bag.reader import Episode  # noqa: E402


def plot_comparison(episodes: Mapping[str, Episode], out: str | Path, title: str = '') -> Path:
    """Per-step error over time and the x-z paths of several episodes of the same condition."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax_e, ax_p) = plt.subplots(1, 2, figsize=(12, 4.5))
    ref_drawn = False
    for label, ep in episodes.items():
        m = ep.paired
        ax_e.plot(ep.stamps_s[m], ep.errors[m], lw=1.2, label=f'{label} (ē = {ep.mean_error:.4f} m)')
        ax_p.plot(ep.states[m, StateIdx.X], ep.states[m, StateIdx.Z], lw=1.2, label=label)
        if not ref_drawn:
            ax_p.plot(ep.references[m, 0], ep.references[m, 1], 'k--', lw=1.0, marker='+', ms=14,
                      markevery=[0], label='reference')  # the marker shows a fixed set-point
            ref_drawn = True
    ax_e.set_xlabel('t (s)')
    ax_e.set_ylabel('position error e(t) (m)')
    ax_e.set_yscale('log')
    ax_e.grid(True, which='both', alpha=0.3)
    ax_e.legend()
    ax_p.set_xlabel('x (m)')
    ax_p.set_ylabel('z (m)')
    ax_p.set_aspect('equal', adjustable='datalim')
    ax_p.grid(True, alpha=0.3)
    ax_p.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
