"""Task references of the planar quadrotor and its tracking error metric (docs/design.md).

Each task gives a full state reference ``[x, vx, z, vz, phi, vphi]`` with analytic velocities and
zero attitude, with ``omega = 2 pi / duration_s``::

    stabilization  x = 0,                  z = 1
    circle         x = 0.5 cos(omega t),   z = 1 + 0.5 sin(omega t)
    figure8        x = 0.5 sin(omega t),   z = 1 + 0.5 sin(omega t) cos(omega t)

The metric is the position error ``e = sqrt((x - x_ref)^2 + (z - z_ref)^2)`` at each step and its
mean over the episode.
"""
from __future__ import annotations

import math

import numpy as np

from t2s_common.plants.planar_model import NX, POS_IDX, StateIdx

#: Names of the tasks.
TASKS: tuple[str, ...] = ('stabilization', 'circle', 'figure8')

#: Radius (circle) and half-width (figure8) of the tracking tasks, m.
TRACK_RADIUS_M: float = 0.5
#: Height of the hover point and of the centre of the tracking tasks, m.
CENTER_Z_M: float = 1.0


class Reference:
    """State reference of one task.

    Args:
        task: one of :data:`TASKS`.
        duration_s: episode length T_sim (s); the tracking tasks run one lap in it.

    Raises:
        ValueError: unknown task or a non-positive duration.
    """

    def __init__(self, task: str, duration_s: float = 20.0) -> None:
        if task not in TASKS:
            raise ValueError(f'task must be one of {TASKS}, got {task!r}')
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f'duration_s must be finite and > 0, got {duration_s!r}')
        self._task = task
        self._duration_s = float(duration_s)
        self._omega_radps = 2.0 * math.pi / self._duration_s

    @property
    def task(self) -> str:
        """Name of the task."""
        return self._task

    @property
    def duration_s(self) -> float:
        """Episode length T_sim, s."""
        return self._duration_s

    @property
    def omega_radps(self) -> float:
        """Angular rate of the tracking tasks, 2 pi / duration_s (rad/s)."""
        return self._omega_radps

    def states(self, t_s: np.ndarray) -> np.ndarray:
        """Full state references at the times ``t_s`` (shape (n,)), shape (n, 6)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise ValueError(f't_s must be a scalar or 1-D, got shape {t.shape}')
        w = self._omega_radps
        r = TRACK_RADIUS_M
        out = np.zeros((t.size, NX))
        if self._task == 'stabilization':
            out[:, StateIdx.Z] = CENTER_Z_M
        elif self._task == 'circle':
            s, c = np.sin(w * t), np.cos(w * t)
            out[:, StateIdx.X] = r * c
            out[:, StateIdx.VX] = -r * w * s
            out[:, StateIdx.Z] = CENTER_Z_M + r * s
            out[:, StateIdx.VZ] = r * w * c
        else:  # figure8; z = 1 + r sin(wt) cos(wt) = 1 + (r/2) sin(2wt)
            s, c = np.sin(w * t), np.cos(w * t)
            out[:, StateIdx.X] = r * s
            out[:, StateIdx.VX] = r * w * c
            out[:, StateIdx.Z] = CENTER_Z_M + r * s * c
            out[:, StateIdx.VZ] = r * w * (c * c - s * s)
        return out

    def state(self, t_s: float) -> np.ndarray:
        """Full state reference ``[x, vx, z, vz, 0, 0]`` at ``t_s`` (s), shape (6,)."""
        return self.states(np.asarray([t_s], dtype=float))[0]

    def position(self, t_s: float) -> np.ndarray:
        """Position reference ``[x, z]`` (m) at ``t_s`` (s), shape (2,)."""
        return self.state(t_s)[list(POS_IDX)]

    def horizon(self, t0_s: float, dt_s: float, n: int) -> np.ndarray:
        """References at ``t0_s + k dt_s`` for ``k = 0 .. n-1``, shape (n, 6)."""
        if n < 0:
            raise ValueError(f'n must be >= 0, got {n!r}')
        return self.states(t0_s + dt_s * np.arange(n, dtype=float))


def tracking_error(states: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Position error ``sqrt((x - x_ref)^2 + (z - z_ref)^2)`` per row, shape (n,).

    Args:
        states: plant states, shape (n, 6) (or (6,) for one step).
        refs: references, either positions ``[x, z]`` of shape (n, 2) or full states (n, 6)
            (or one row).
    """
    x = np.atleast_2d(np.asarray(states, dtype=float))
    r = np.atleast_2d(np.asarray(refs, dtype=float))
    if x.ndim != 2 or x.shape[1] != NX:
        raise ValueError(f'states must have shape (n, {NX}), got {np.shape(states)}')
    if r.ndim != 2 or r.shape[1] not in (len(POS_IDX), NX):
        raise ValueError(f'refs must have shape (n, 2) or (n, {NX}), got {np.shape(refs)}')
    if r.shape[0] != x.shape[0]:
        raise ValueError(f'states and refs differ in length: {x.shape[0]} and {r.shape[0]}')
    ref_pos = r if r.shape[1] == len(POS_IDX) else r[:, list(POS_IDX)]
    diff = x[:, list(POS_IDX)] - ref_pos
    return np.hypot(diff[:, 0], diff[:, 1])


def mean_error(states: np.ndarray, refs: np.ndarray) -> float:
    """Mean of :func:`tracking_error` over the rows (the metric e-bar)."""
    return float(np.mean(tracking_error(states, refs)))
