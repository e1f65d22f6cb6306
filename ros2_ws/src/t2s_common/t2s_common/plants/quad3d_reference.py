"""Task references of the 3D quadrotor, as functions of time, vectorised over a horizon.

With ``omega = 2 pi / period_s`` (one lap per period, 8 s by default), radius ``R = 1 m`` and the
altitude ``h = 1 m`` (world z up)::

    hover    p = (0, 0, h)
    circle   p = (R cos(omega t), R sin(omega t), h)                 counter-clockwise from (R, 0, h)
    figure8  p = (R sin(omega t), (R / 2) sin(2 omega t), h)         a horizontal lemniscate through
                                                                     (0, 0, h), 2R wide and R deep

Velocities and accelerations are the analytic derivatives. The reference attitude is level with
yaw 0 (the identity quaternion) and the reference body rates are 0: the MPC's attitude weight is
a regulariser, the task is the position. The reference state rows are laid out as the plant state
(:class:`t2s_common.plants.quad3d_model.StateIdx`).
"""
from __future__ import annotations

import math

import numpy as np

#: Names of the tasks.
TASKS: tuple[str, ...] = ('hover', 'circle', 'figure8')
#: Radius of the circle and half-width of the figure-8, m.
RADIUS_M: float = 1.0
#: Altitude of the hover point and of the tracking tasks, m.
ALTITUDE_M: float = 1.0
#: Default lap time of the circle and the figure-8, s.
PERIOD_S: float = 8.0

_NX = 13
_POS = slice(0, 3)
_QW = 3
_VEL = slice(7, 10)


class Quad3dReference:
    """State reference of one task of the 3D quadrotor.

    Args:
        task: one of :data:`TASKS`.
        period_s: lap time of the circle and the figure-8 (s, > 0).
        radius_m: circle radius and figure-8 half-width (m, > 0).
        altitude_m: height of the task (m).

    Raises:
        ValueError: unknown task or a non-positive period or radius.
    """

    def __init__(self, task: str, period_s: float = PERIOD_S, radius_m: float = RADIUS_M,
                 altitude_m: float = ALTITUDE_M) -> None:
        if task not in TASKS:
            raise ValueError(f'task must be one of {TASKS}, got {task!r}')
        for name, value in (('period_s', period_s), ('radius_m', radius_m)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
        if not math.isfinite(altitude_m):
            raise ValueError(f'altitude_m must be finite, got {altitude_m!r}')
        self.task = task
        self.period_s = float(period_s)
        self.radius_m = float(radius_m)
        self.altitude_m = float(altitude_m)
        self.omega_radps = 2.0 * math.pi / self.period_s

    def kinematics(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (m), velocity (m/s) and acceleration (m/s^2) at the times ``t_s`` (n,), each
        of shape (n, 3).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise ValueError(f't_s must be a scalar or 1-D, got shape {t.shape}')
        n = t.size
        pos, vel, acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        pos[:, 2] = self.altitude_m
        w, r = self.omega_radps, self.radius_m
        if self.task == 'circle':
            s, c = np.sin(w * t), np.cos(w * t)
            pos[:, 0], pos[:, 1] = r * c, r * s
            vel[:, 0], vel[:, 1] = -r * w * s, r * w * c
            acc[:, 0], acc[:, 1] = -r * w * w * c, -r * w * w * s
        elif self.task == 'figure8':
            s, c = np.sin(w * t), np.cos(w * t)
            s2, c2 = np.sin(2.0 * w * t), np.cos(2.0 * w * t)
            pos[:, 0], pos[:, 1] = r * s, 0.5 * r * s2
            vel[:, 0], vel[:, 1] = r * w * c, r * w * c2
            acc[:, 0], acc[:, 1] = -r * w * w * s, -2.0 * r * w * w * s2
        return pos, vel, acc

    def states(self, t_s: np.ndarray) -> np.ndarray:
        """Reference states at the times ``t_s`` (n,), shape (n, 13)."""
        pos, vel, _ = self.kinematics(t_s)
        out = np.zeros((pos.shape[0], _NX))
        out[:, _POS] = pos
        out[:, _QW] = 1.0
        out[:, _VEL] = vel
        return out

    def state(self, t_s: float) -> np.ndarray:
        """Reference state at ``t_s`` (s), shape (13,)."""
        return self.states(np.asarray([t_s], dtype=float))[0]

    def position(self, t_s: float) -> np.ndarray:
        """Reference position at ``t_s`` (s), m, shape (3,)."""
        return self.kinematics(np.asarray([t_s], dtype=float))[0][0]

    def horizon(self, t0_s: float, dt_s: float, n: int) -> np.ndarray:
        """References at ``t0_s + k dt_s`` for ``k = 0 .. n-1``, shape (n, 13)."""
        if n < 0:
            raise ValueError(f'n must be >= 0, got {n!r}')
        return self.states(t0_s + dt_s * np.arange(n, dtype=float))
