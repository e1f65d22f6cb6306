"""Unit quaternions and rotations for the 3D plant (numpy, vectorised over leading axes).

Convention: a quaternion is ``q = [w, x, y, z]`` (scalar first), Hamilton product, and it maps
body-frame vectors to the world frame: ``v_world = R(q) v_body``. PyBullet and ROS messages order
quaternions ``[x, y, z, w]``; :func:`wxyz_from_xyzw` and :func:`xyzw_from_wxyz` convert.

Because ``q`` and ``-q`` are the same rotation, :func:`normalize` returns the representative with
``w >= 0`` (unique except for half turns, which lie far outside the flown envelope). The attitude
error is the geodesic angle on SO(3), ``theta = angle(R_ref^T R)`` in [0, pi] (rad), computed as
``2 atan2(|vec(q_e)|, |w(q_e)|)`` with ``q_e = conj(q_ref) q``, which is accurate near 0 where
``arccos((trace - 1) / 2)`` loses half its digits.
"""
from __future__ import annotations

import numpy as np

#: The identity rotation as [w, x, y, z].
IDENTITY_WXYZ: np.ndarray = np.array([1.0, 0.0, 0.0, 0.0])


def _as_quat(q: np.ndarray) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape[-1:] != (4,):
        raise ValueError(f'a quaternion array must end in an axis of 4, got shape {a.shape}')
    return a


def normalize(q: np.ndarray) -> np.ndarray:
    """``q / |q|`` with the sign chosen so that ``w >= 0``, shape of ``q`` (..., 4).

    Raises:
        ValueError: a quaternion of zero or non-finite norm.
    """
    a = _as_quat(q)
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm)) or np.any(norm == 0.0):
        raise ValueError('cannot normalise a quaternion of zero or non-finite norm')
    sign = np.where(a[..., :1] < 0.0, -1.0, 1.0)
    return sign * a / norm


def multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 q2`` (apply q2, then q1), shape (..., 4)."""
    a, b = _as_quat(q1), _as_quat(q2)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=-1)


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``[w, -x, -y, -z]`` (the inverse of a unit quaternion), shape (..., 4)."""
    a = _as_quat(q)
    return a * np.array([1.0, -1.0, -1.0, -1.0])


def to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R(q)`` (body to world) of unit quaternions (..., 4), shape (..., 3, 3)."""
    a = _as_quat(q)
    w, x, y, z = np.moveaxis(a, -1, 0)
    return np.stack([
        np.stack([1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)], -1),
        np.stack([2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)], -1),
        np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], -1),
    ], axis=-2)


def from_rotation_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of rotation matrices (..., 3, 3), shape (..., 4).

    Shepperd's method: the largest of ``w, x, y, z`` is taken from the diagonal, the others from
    the off-diagonal terms, so no branch divides by a small number.
    """
    m = np.asarray(rot, dtype=float)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f'rotation matrices must end in (3, 3), got shape {m.shape}')
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        cand = np.array([tr, r[0, 0], r[1, 1], r[2, 2]])
        k = int(np.argmax(cand))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
        out[i] = q
    return normalize(out).reshape(m.shape[:-2] + (4,))


def from_rotation_vector(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation by ``|rotvec|`` rad about ``rotvec / |rotvec|``, (..., 3) -> (..., 4)."""
    v = np.asarray(rotvec, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError(f'rotation vectors must end in an axis of 3, got shape {v.shape}')
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 as a -> 0 (series to second order, exact in double below 1e-4 rad)
    small = angle < 1e-4
    scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), scale * v], axis=-1)


def to_rotation_vector(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle in [0, pi], rad) of unit quaternions (..., 4), (..., 3)."""
    a = normalize(q)
    vec = a[..., 1:]
    sin_half = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, a[..., :1])
    small = sin_half < 1e-12
    return np.where(small, 2.0 * vec, vec * angle / np.where(small, 1.0, sin_half))


def from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion of ``R = Rz(yaw) Ry(pitch) Rx(roll)``, shape (4,)."""
    qx = from_rotation_vector(np.array([roll_rad, 0.0, 0.0]))
    qy = from_rotation_vector(np.array([0.0, pitch_rad, 0.0]))
    qz = from_rotation_vector(np.array([0.0, 0.0, yaw_rad]))
    return normalize(multiply(qz, multiply(qy, qx)))


def attitude_error(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Geodesic angle between the rotations ``q`` and ``q_ref`` (..., 4), rad in [0, pi], shape (...)."""
    e = multiply(conjugate(_as_quat(q_ref)), _as_quat(q))
    return 2.0 * np.arctan2(np.linalg.norm(e[..., 1:], axis=-1), np.abs(e[..., 0]))


def rotation_matrix_error(rot: np.ndarray, rot_ref: np.ndarray) -> np.ndarray:
    """Geodesic angle ``arccos((trace(R_ref^T R) - 1) / 2)`` between rotation matrices, rad, shape (...)."""
    m = np.asarray(rot, dtype=float)
    r = np.asarray(rot_ref, dtype=float)
    tr = np.einsum('...ji,...ji->...', r, m)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder ``[x, y, z, w]`` (PyBullet, ROS) to ``[w, x, y, z]``, shape (..., 4)."""
    a = _as_quat(q_xyzw)
    return np.concatenate([a[..., 3:], a[..., :3]], axis=-1)


def xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder ``[w, x, y, z]`` to ``[x, y, z, w]`` (PyBullet, ROS), shape (..., 4)."""
    a = _as_quat(q_wxyz)
    return np.concatenate([a[..., 1:], a[..., :1]], axis=-1)
