"""Nominal model of the planar (x-z) quadrotor: named indices, parameters, dynamics (NumPy, CasADi).

State ``x = [x, vx, z, vz, phi, vphi]`` (m, m/s, m, m/s, rad, rad/s), input ``u = [T1, T2]``
(left/right thrust, N). Dynamics (safe-control-gym convention; docs/design.md)::

    ddx   = sin(phi) (T1 + T2) / m + a_w(t)
    ddz   = cos(phi) (T1 + T2) / m - g
    ddphi = (T2 - T1) d / Iyy,     d = L / sqrt(2)

:func:`continuous_dynamics` states the same formulas in CasADi with the per-stage parameters
``p = [a_w (m/s^2), mass (kg)]`` (nominal value ``[0, m]``) and the residual on [ddx, ddz, ddphi].
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np

NX = 6
NU = 2
#: Per-stage parameters p = [a_w, mass].
NP_STAGE = 2


class StateIdx(IntEnum):
    """Index of each state component."""

    X = 0
    VX = 1
    Z = 2
    VZ = 3
    PHI = 4
    VPHI = 5


class InputIdx(IntEnum):
    """Index of each input component."""

    T1 = 0
    T2 = 1


#: State components whose derivatives are accelerations (where a residual acts), in residual order.
VEL_IDX: tuple[int, int, int] = (StateIdx.VX, StateIdx.VZ, StateIdx.VPHI)
#: Position components used by the tracking error metric.
POS_IDX: tuple[int, int] = (StateIdx.X, StateIdx.Z)


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the planar quadrotor (true plant)."""

    mass_kg: float = 0.027
    """Mass m."""
    iyy_kgm2: float = 1.4e-5
    """Pitch moment of inertia."""
    arm_length_m: float = 0.0397
    """Arm length L (X configuration)."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration g."""
    thrust_min_n: float = 0.0563
    """Lower bound of each side's thrust."""
    thrust_max_n: float = 0.2967
    """Upper bound of each side's thrust."""

    def __post_init__(self) -> None:
        for name in ('mass_kg', 'iyy_kgm2', 'arm_length_m', 'gravity_mps2'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'PlantParams.{name} must be > 0, got {getattr(self, name)!r}')
        if not 0.0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError(
                f'PlantParams thrust bounds must satisfy 0 <= thrust_min_n < thrust_max_n, got '
                f'{self.thrust_min_n!r} and {self.thrust_max_n!r}')

    @property
    def moment_arm_m(self) -> float:
        """Moment arm of each side's thrust, d = L / sqrt(2)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def hover_thrust_n(self) -> float:
        """Thrust per side that holds the nominal mass in hover, m g / 2."""
        return 0.5 * self.mass_kg * self.gravity_mps2

    @property
    def u_min(self) -> np.ndarray:
        """Lower input bound, shape (2,)."""
        return np.full(NU, self.thrust_min_n)

    @property
    def u_max(self) -> np.ndarray:
        """Upper input bound, shape (2,)."""
        return np.full(NU, self.thrust_max_n)


def accelerations(x: np.ndarray, u: np.ndarray, params: PlantParams, a_w: float = 0.0,
                  mass_kg: float | None = None) -> np.ndarray:
    """Nominal accelerations [ddx, ddz, ddphi] (shape (3,)) at state ``x`` (6,) and input ``u`` (2,).

    ``a_w`` (m/s^2) is an extra x-acceleration, ``mass_kg`` overrides the mass (payload).
    """
    m = params.mass_kg if mass_kg is None else mass_kg
    phi = x[StateIdx.PHI]
    thrust = u[InputIdx.T1] + u[InputIdx.T2]
    return np.array([
        math.sin(phi) * thrust / m + a_w,
        math.cos(phi) * thrust / m - params.gravity_mps2,
        (u[InputIdx.T2] - u[InputIdx.T1]) * params.moment_arm_m / params.iyy_kgm2,
    ])


def dynamics(x: np.ndarray, u: np.ndarray, params: PlantParams, a_w: float = 0.0,
             mass_kg: float | None = None) -> np.ndarray:
    """Continuous-time state derivative dx/dt, shape (6,). See :func:`accelerations`."""
    acc = accelerations(x, u, params, a_w, mass_kg)
    dx = np.empty(NX)
    dx[StateIdx.X] = x[StateIdx.VX]
    dx[StateIdx.Z] = x[StateIdx.VZ]
    dx[StateIdx.PHI] = x[StateIdx.VPHI]
    dx[list(VEL_IDX)] = acc
    return dx


def rk4_step(x: np.ndarray, u: np.ndarray, dt_s: float, params: PlantParams, a_w: float = 0.0,
             mass_kg: float | None = None) -> np.ndarray:
    """One explicit RK4 step of :func:`dynamics` over ``dt_s`` with zero-order-hold input, shape (6,)."""
    k1 = dynamics(x, u, params, a_w, mass_kg)
    k2 = dynamics(x + 0.5 * dt_s * k1, u, params, a_w, mass_kg)
    k3 = dynamics(x + 0.5 * dt_s * k2, u, params, a_w, mass_kg)
    k4 = dynamics(x + dt_s * k3, u, params, a_w, mass_kg)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def continuous_dynamics(params: PlantParams) -> ca.Function:
    """CasADi ``f(x[6], u[2], p[2], r[3]) -> xdot[6]`` of the planar quadrotor."""
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', len(VEL_IDX))
    thrust = u[InputIdx.T1] + u[InputIdx.T2]
    phi = x[StateIdx.PHI]
    acc = [
        ca.sin(phi) * thrust / p[1] + p[0],
        ca.cos(phi) * thrust / p[1] - params.gravity_mps2,
        (u[InputIdx.T2] - u[InputIdx.T1]) * params.moment_arm_m / params.iyy_kgm2,
    ]
    xdot = [None] * NX
    xdot[StateIdx.X] = x[StateIdx.VX]
    xdot[StateIdx.Z] = x[StateIdx.VZ]
    xdot[StateIdx.PHI] = x[StateIdx.VPHI]
    for i, idx in enumerate(VEL_IDX):
        xdot[idx] = acc[i] + r[i]
    return ca.Function('planar_f', [x, u, p, r], [ca.vertcat(*xdot)], ['x', 'u', 'p', 'r'], ['xdot'])


def pitch_to_quaternion(phi_rad: float) -> tuple[float, float, float, float]:
    """Rotation of ``phi_rad`` about +y as a unit quaternion (x, y, z, w)."""
    half = 0.5 * float(phi_rad)
    return 0.0, math.sin(half), 0.0, math.cos(half)


def quaternion_to_pitch(qy: float, qw: float) -> float:
    """Pitch angle (rad) of a rotation about +y given its quaternion's y and w components."""
    return 2.0 * math.atan2(qy, qw)


def as_transmitted(x: np.ndarray) -> np.ndarray:
    """The state as a receiver of the state message sees it (pitch through the quaternion), (6,)."""
    out = np.array(x, dtype=float)
    _, qy, _, qw = pitch_to_quaternion(out[StateIdx.PHI])
    out[StateIdx.PHI] = quaternion_to_pitch(qy, qw)
    return out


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
