"""What a viewer draws of the vehicle: rotor layout and thrust arrows (ROS-free, plant-independent).

A plant is drawn as a body box and ``R`` rotors, each at a fixed position in the body frame
(``base_link``: x forward, z up) pushing along the body +z axis. Every plant describes itself with
a :class:`VehicleShape` (:meth:`t2s_common.plants.Plant.vehicle_shape`) and gives its pose
(position, unit quaternion) through :meth:`t2s_common.plants.Plant.to_odometry`; the same
:func:`thrust_arrows` then draws any of them.

Quaternions are ``(x, y, z, w)`` as in ``geometry_msgs/Quaternion``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleShape:
    """Body and rotor layout of a vehicle, body frame, metres."""

    rotor_positions_m: tuple[tuple[float, float, float], ...]
    """Centre of each rotor, in the order of the thrust command's entries."""
    body_size_m: tuple[float, float, float] = (0.06, 0.06, 0.015)
    """Edge lengths (x, y, z) of the body box."""
    rotor_radius_m: float = 0.023
    """Radius of each rotor disc."""
    arrow_m_per_n: float = 0.5
    """Length of a thrust arrow per newton of thrust."""

    def __post_init__(self) -> None:
        if not self.rotor_positions_m:
            raise ValueError('VehicleShape needs at least one rotor')
        if any(len(p) != 3 for p in self.rotor_positions_m):
            raise ValueError('VehicleShape.rotor_positions_m: every position is (x, y, z)')
        if not (self.rotor_radius_m > 0 and self.arrow_m_per_n > 0
                and all(s > 0 for s in self.body_size_m)):
            raise ValueError('VehicleShape sizes must be > 0')

    @property
    def n_rotors(self) -> int:
        """Number of rotors R (entries of the thrust command)."""
        return len(self.rotor_positions_m)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) ``v`` (3,) or (n, 3) by the unit quaternion ``q`` (x, y, z, w)."""
    u, w = np.asarray(q[:3], dtype=float), float(q[3])
    v = np.asarray(v, dtype=float)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def thrust_arrows(position: np.ndarray, quaternion: np.ndarray, shape: VehicleShape,
                  thrusts_n: np.ndarray) -> np.ndarray:
    """Start and end point of each rotor's thrust arrow in the world frame, shape (R, 2, 3).

    Each arrow starts at its rotor and points along the body +z axis, ``arrow_m_per_n`` metres
    per newton of that rotor's thrust (a negative or non-finite thrust draws a zero-length arrow).
    """
    thrusts = np.asarray(thrusts_n, dtype=float).reshape(-1)
    if thrusts.size != shape.n_rotors:
        raise ValueError(f'{thrusts.size} thrusts for {shape.n_rotors} rotors')
    thrusts = np.where(np.isfinite(thrusts), np.maximum(thrusts, 0.0), 0.0)
    starts = np.asarray(position, float) + rotate(quaternion, np.array(shape.rotor_positions_m))
    axis = rotate(quaternion, np.array([0.0, 0.0, 1.0]))
    ends = starts + np.outer(thrusts * shape.arrow_m_per_n, axis)
    return np.stack([starts, ends], axis=1)


__all__ = ['VehicleShape', 'rotate', 'thrust_arrows']
