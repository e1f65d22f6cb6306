"""What a viewer draws of the vehicle: rotor layout, poses from states, thrust arrows (ROS-free).

A plant is drawn as a body box and ``R`` rotors, each at a fixed position in the body frame
(``base_link``: x forward, z up) pushing along the body +z axis. The planar plant has two rotors on
the body x axis (its x-z plane is the world's, y = 0, pitch about +y); a plant with a full 3D
attitude (unit quaternion) and four rotors uses the same :class:`VehicleShape` and
:func:`thrust_arrows`, only its own state-to-pose function.

Quaternions are ``(x, y, z, w)`` as in ``geometry_msgs/Quaternion``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t2s_common.core.model import NX, PlantParams, StateIdx, pitch_to_quaternion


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


def planar_shape(plant: PlantParams, scale: float = 1.0, arrow_m_per_n: float = 0.5) -> VehicleShape:
    """Planar quadrotor: rotor 1 (T1) at body x = +d, rotor 2 (T2) at x = -d, d = L / sqrt(2).

    The signs follow the model: ``ddphi = (T2 - T1) d / Iyy`` is a positive pitch about +y, which
    a thrust at negative body x produces. ``scale`` enlarges the drawing (not the physics);
    ``arrow_m_per_n``: thrust arrow length per newton.
    """
    d = plant.moment_arm_m * scale
    return VehicleShape(rotor_positions_m=((d, 0.0, 0.0), (-d, 0.0, 0.0)),
                        body_size_m=(1.2 * d, 1.2 * d, 0.4 * d), rotor_radius_m=0.6 * d,
                        arrow_m_per_n=arrow_m_per_n)


def planar_pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar state (6,) -> (position (3,), quaternion (4,)) in the world frame."""
    pos = np.array([x[StateIdx.X], 0.0, x[StateIdx.Z]], dtype=float)
    return pos, np.array(pitch_to_quaternion(float(x[StateIdx.PHI])), dtype=float)


def planar_poses(xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar states (n, 6) -> positions (n, 3) and quaternions (n, 4)."""
    xs = np.asarray(xs, dtype=float)
    if xs.ndim != 2 or xs.shape[1] != NX:
        raise ValueError(f'states must have shape (n, {NX}), got {xs.shape}')
    pos = np.zeros((xs.shape[0], 3))
    pos[:, 0], pos[:, 2] = xs[:, StateIdx.X], xs[:, StateIdx.Z]
    half = 0.5 * xs[:, StateIdx.PHI]
    quat = np.zeros((xs.shape[0], 4))
    quat[:, 1], quat[:, 3] = np.sin(half), np.cos(half)
    return pos, quat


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


def hover_thrusts(plant: PlantParams, n_rotors: int = 2) -> np.ndarray:
    """Thrust per rotor that holds the vehicle in hover, shape (n_rotors,), N."""
    return np.full(n_rotors, plant.mass_kg * plant.gravity_mps2 / n_rotors)


__all__ = [
    'VehicleShape', 'hover_thrusts', 'planar_pose', 'planar_poses', 'planar_shape', 'rotate',
    'thrust_arrows',
]
