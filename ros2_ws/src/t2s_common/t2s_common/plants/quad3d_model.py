"""Nominal model of the 3D quadrotor (Crazyflie 2.x class): named indices, parameters, CasADi dynamics.

State (nx = 13)::

    x = [px, py, pz,  qw, qx, qy, qz,  vx, vy, vz,  wx, wy, wz]

position (m, world frame, z up), attitude as a unit quaternion body -> world (scalar first), linear
velocity (m/s, world frame), body rates (rad/s, body frame). Input (nu = 4): the four rotor
thrusts ``[T1, T2, T3, T4]`` (N). The quaternion is singularity-free over every attitude; the
state keeps the ``w >= 0`` representative, so the MPC's quadratic cost on ``q - q_ref`` is a
monotone attitude penalty over the whole flown envelope (tilts below 180 degrees).

Rotors (X layout, body frame, x forward, y left, z up, ``d = L / sqrt(2)``), numbered clockwise
seen from above; rotors 1 and 3 spin counter-clockwise, 2 and 4 clockwise, so the reaction
torque about body z of rotor i is ``s_i kappa T_i`` with ``s = (-1, +1, -1, +1)`` and
``kappa = k_m / k_f`` (m)::

    T1 front-right (+d, -d)    T2 back-right (-d, -d)    T3 back-left (-d, +d)    T4 front-left (+d, +d)

Nominal dynamics (rigid body, no drag, ideal motors)::

    p_dot = v
    q_dot = 1/2 q (x) [0, w]
    v_dot = R(q) [0, 0, sum T] / m - [0, 0, g] + F_ext / m          + r[0:3]
    w_dot = J^-1 (tau(T) + tau_ext - w x J w)                     + r[3:6]

``tau(T) = (d (-T1 - T2 + T3 + T4), d (-T1 + T2 + T3 - T4), kappa (-T1 + T2 - T3 + T4))``,
``J = diag(Ixx, Iyy, Izz)``. The per-stage parameters ``p = [F_ext (3, N, world frame), tau_ext
(3, N m, body frame)]`` are zero for the nominal model; the oracle method puts the true wind force
and torque there. The residual ``r`` (6) corrects the 3 translational and the 3 angular
accelerations (:data:`RESIDUAL_IDX`).

Quaternion normalisation: ``f`` uses ``R(q)`` of the unit-quaternion formula and leaves ``|q|``
alone; :func:`t2s_common.plants.discretize` integrates ``f`` with RK4 (where ``|q|`` drifts by
O(dt^5) per interval: ~1e-10 at dt = 50 ms and 1 rad/s) and then divides the quaternion by its norm,
so that the drift never accumulates over a horizon or a rollout. The division is smooth near the
unit sphere, so the linearisation of the RTI sees no discontinuity. The sign flip to ``w >= 0`` is
done only on measured or simulated states (:func:`t2s_common.plants.rotations.normalize`), never
inside the model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import casadi as ca
import numpy as np

NX = 13
NU = 4
#: Size of the per-stage parameters p = [F_ext world (3), tau_ext body (3)].
NP_STAGE = 6


class StateIdx(IntEnum):
    """Index of each state component."""

    PX = 0
    PY = 1
    PZ = 2
    QW = 3
    QX = 4
    QY = 5
    QZ = 6
    VX = 7
    VY = 8
    VZ = 9
    WX = 10
    WY = 11
    WZ = 12


class InputIdx(IntEnum):
    """Index of each rotor thrust."""

    T1 = 0
    T2 = 1
    T3 = 2
    T4 = 3


#: Position, quaternion, velocity and body-rate slices of the state.
POS = slice(StateIdx.PX, StateIdx.PZ + 1)
QUAT = slice(StateIdx.QW, StateIdx.QZ + 1)
VEL = slice(StateIdx.VX, StateIdx.VZ + 1)
RATE = slice(StateIdx.WX, StateIdx.WZ + 1)
#: State indices whose derivatives the residual corrects: 3 translational, 3 angular accelerations.
RESIDUAL_IDX: tuple[int, ...] = (StateIdx.VX, StateIdx.VY, StateIdx.VZ,
                                 StateIdx.WX, StateIdx.WY, StateIdx.WZ)
#: Position components used by the tracking error.
POSITION_IDX: tuple[int, ...] = (StateIdx.PX, StateIdx.PY, StateIdx.PZ)
#: Sign of each rotor's reaction torque about body z (rotor spin, see the module docstring).
YAW_SIGNS: tuple[float, ...] = (-1.0, 1.0, -1.0, 1.0)
#: Unit rotor positions (body frame) in units of d = L / sqrt(2).
_ROTOR_UNIT = ((1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0))


@dataclass(frozen=True)
class Quad3dParams:
    """Physical parameters of the Crazyflie-class quadrotor."""

    mass_kg: float = 0.027
    """Mass m."""
    ixx_kgm2: float = 1.4e-5
    """Roll moment of inertia."""
    iyy_kgm2: float = 1.4e-5
    """Pitch moment of inertia."""
    izz_kgm2: float = 2.17e-5
    """Yaw moment of inertia."""
    arm_length_m: float = 0.0397
    """Distance L of each rotor from the centre (X layout)."""
    thrust_coeff_n_per_rpm2: float = 3.16e-10
    """k_f in T = k_f rpm^2."""
    torque_coeff_nm_per_rpm2: float = 7.94e-12
    """k_m in Q = k_m rpm^2 (rotor drag torque)."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration g."""
    thrust_min_n: float = 0.0281
    """Lower bound of each rotor's thrust."""
    thrust_max_n: float = 0.1488
    """Upper bound of each rotor's thrust."""

    def __post_init__(self) -> None:
        for name in ('mass_kg', 'ixx_kgm2', 'iyy_kgm2', 'izz_kgm2', 'arm_length_m',
                     'thrust_coeff_n_per_rpm2', 'torque_coeff_nm_per_rpm2', 'gravity_mps2'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'Quad3dParams.{name} must be finite and > 0, got {value!r}')
        if not 0.0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError(
                'Quad3dParams thrust bounds must satisfy 0 <= thrust_min_n < thrust_max_n, got '
                f'{self.thrust_min_n!r} and {self.thrust_max_n!r}')
        if not self.thrust_min_n <= self.hover_thrust_n <= self.thrust_max_n:
            raise ValueError(f'Quad3dParams: the hover thrust {self.hover_thrust_n:.4g} N per rotor '
                             'lies outside the thrust bounds')

    @property
    def moment_arm_m(self) -> float:
        """Rotor offset along each body axis, d = L / sqrt(2)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def yaw_torque_coeff_m(self) -> float:
        """kappa = k_m / k_f: yaw reaction torque per newton of thrust (N m / N)."""
        return self.torque_coeff_nm_per_rpm2 / self.thrust_coeff_n_per_rpm2

    @property
    def inertia_diag(self) -> np.ndarray:
        """``[Ixx, Iyy, Izz]`` (kg m^2), shape (3,)."""
        return np.array([self.ixx_kgm2, self.iyy_kgm2, self.izz_kgm2])

    @property
    def hover_thrust_n(self) -> float:
        """Thrust per rotor that holds the vehicle in hover, m g / 4."""
        return 0.25 * self.mass_kg * self.gravity_mps2

    @property
    def rotor_positions_m(self) -> np.ndarray:
        """Rotor positions in the body frame, shape (4, 3) (row i: rotor i+1)."""
        d = self.moment_arm_m
        return np.array([[d * ux, d * uy, 0.0] for ux, uy in _ROTOR_UNIT])

    @property
    def allocation_matrix(self) -> np.ndarray:
        """``A`` with ``[sum T, tau_x, tau_y, tau_z] = A T``, shape (4, 4)."""
        pos = self.rotor_positions_m
        return np.array([
            np.ones(NU),
            pos[:, 1],                                               # tau_x = sum y_i T_i
            -pos[:, 0],                                              # tau_y = -sum x_i T_i
            [self.yaw_torque_coeff_m * s for s in YAW_SIGNS],        # tau_z = sum s_i kappa T_i
        ])

    @property
    def u_min(self) -> np.ndarray:
        """Lower input bound, shape (4,)."""
        return np.full(NU, self.thrust_min_n)

    @property
    def u_max(self) -> np.ndarray:
        """Upper input bound, shape (4,)."""
        return np.full(NU, self.thrust_max_n)

    @property
    def u_hover(self) -> np.ndarray:
        """Hover input, m g / 4 on every rotor, shape (4,)."""
        return np.full(NU, self.hover_thrust_n)


def rotation_matrix_sx(q: ca.SX) -> ca.SX:
    """``R(q)`` (3x3, body to world) of a quaternion [w, x, y, z] as a CasADi expression."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def continuous_dynamics(params: Quad3dParams) -> ca.Function:
    """CasADi ``f(x[13], u[4], p[6], r[6]) -> xdot[13]`` of the module docstring."""
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', len(RESIDUAL_IDX))
    q = x[QUAT]
    w = x[RATE]
    inertia = params.inertia_diag
    alloc = ca.DM(params.allocation_matrix)
    wrench = ca.mtimes(alloc, u)  # [sum T, tau_x, tau_y, tau_z]
    thrust_world = ca.mtimes(rotation_matrix_sx(q), ca.vertcat(0, 0, wrench[0]))
    acc = thrust_world / params.mass_kg + p[0:3] / params.mass_kg \
        - ca.vertcat(0, 0, params.gravity_mps2)
    jw = ca.DM(inertia) * w
    ang_acc = (wrench[1:4] + p[3:6] - ca.cross(w, jw)) / ca.DM(inertia)
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    wx, wy, wz = w[0], w[1], w[2]
    q_dot = 0.5 * ca.vertcat(
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx)
    xdot = ca.vertcat(x[VEL], q_dot, acc + r[0:3], ang_acc + r[3:6])
    return ca.Function('quad3d_f', [x, u, p, r], [xdot], ['x', 'u', 'p', 'r'], ['xdot'])


def project(x: ca.SX) -> ca.SX:
    """The state with its quaternion divided by its norm (symbolic, (13,))."""
    q = x[QUAT]
    return ca.vertcat(x[POS], q / ca.norm_2(q), x[VEL], x[RATE])


def quat_multiply_sx(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product ``a b`` of quaternions [w, x, y, z] as a CasADi expression (4,)."""
    return ca.vertcat(a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                      a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                      a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                      a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])
