"""3D quadrotor of the Crazyflie 2.x class: named indices, parameters, nominal rigid-body model.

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

import functools
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Mapping

import casadi as ca
import numpy as np

from t2s_common.core import topics
from t2s_common.core.vehicle_shape import VehicleShape
from t2s_common.plants import rotations
from t2s_common.plants.quad3d_reference import TASKS, Quad3dReference

NX = 13
NU = 4
#: Size of the per-stage parameters p = [F_ext world (3), tau_ext body (3)].
NP_STAGE = 6
#: How the simulator ends a crashed flight (t2s_sim.quad3d_sim): a ground contact faster than the
#: touchdown speed, a tilt past the limit, leaving the geofence.
CRASH_REASONS: tuple[str, ...] = ('ground_impact', 'flipped', 'geofence')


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
#: Wind scenarios of the simulator's ``disturbance`` parameter (t2s_sim.quad3d_effects).
DISTURBANCES: tuple[str, ...] = ('none', 'mwi', 'tii', 'combined')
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


def hover_state(position_m: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """State at rest, level, yaw 0 at ``position_m`` (3,), shape (13,)."""
    x = np.zeros(NX)
    x[POS] = np.asarray(position_m, dtype=float)
    x[QUAT] = rotations.IDENTITY_WXYZ
    return x


@dataclass(frozen=True)
class InitialStateSpread:
    """Half-widths of the uniform perturbation of an episode's initial state about the reference
    start (position and velocity of the reference at t = 0, level attitude, no rotation).
    """

    position_m: float = 0.1
    """Per axis, m."""
    velocity_mps: float = 0.1
    """Per axis, m/s."""
    attitude_rad: float = 0.1
    """Per component of the rotation vector of the attitude perturbation, rad."""
    rate_radps: float = 0.1
    """Per body axis, rad/s."""

    def __post_init__(self) -> None:
        for name in ('position_m', 'velocity_mps', 'attitude_rad', 'rate_radps'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'InitialStateSpread.{name} must be finite and >= 0, got {value!r}')


def sample_initial_state(rng: np.random.Generator, reference_start: np.ndarray,
                         spread: InitialStateSpread = InitialStateSpread()) -> np.ndarray:
    """Initial state near ``reference_start`` (13,), shape (13,).

    Draws, in this order, 3 uniforms each for position, velocity, rotation vector and body rates
    (12 draws, always, so the stream does not depend on the spread).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
    ref = np.asarray(reference_start, dtype=float)
    if ref.shape != (NX,):
        raise ValueError(f'reference_start must have shape ({NX},), got {ref.shape}')
    half = np.repeat([spread.position_m, spread.velocity_mps, spread.attitude_rad,
                      spread.rate_radps], 3)
    draw = rng.uniform(-1.0, 1.0, 12) * half
    x = ref.copy()
    x[POS] += draw[0:3]
    x[VEL] += draw[3:6]
    x[QUAT] = rotations.normalize(rotations.multiply(ref[QUAT], rotations.from_rotation_vector(draw[6:9])))
    x[RATE] += draw[9:12]
    return x


@dataclass(frozen=True)
class Quad3dPlant:
    """The 3D quadrotor as a :class:`t2s_common.plants.Plant`."""

    params: Quad3dParams = field(default_factory=Quad3dParams)
    """Physical parameters of the nominal model."""
    spread: InitialStateSpread = field(default_factory=InitialStateSpread)
    """Initial-state perturbation of :meth:`sample_initial_state`."""
    period_s: float = 8.0
    """Lap time of the circle and the figure-8."""

    name: str = field(default='quad3d', init=False)
    nx: int = field(default=NX, init=False)
    nu: int = field(default=NU, init=False)
    n_stage_params: int = field(default=NP_STAGE, init=False)
    state_idx: type[IntEnum] = field(default=StateIdx, init=False)
    input_idx: type[IntEnum] = field(default=InputIdx, init=False)
    residual_idx: tuple[int, ...] = field(default=RESIDUAL_IDX, init=False)
    position_idx: tuple[int, ...] = field(default=POSITION_IDX, init=False)
    tasks: tuple[str, ...] = field(default=TASKS, init=False)

    @property
    def u_min(self) -> np.ndarray:
        return self.params.u_min

    @property
    def u_max(self) -> np.ndarray:
        return self.params.u_max

    @property
    def u_hover(self) -> np.ndarray:
        return self.params.u_hover

    def dynamics(self) -> ca.Function:
        return continuous_dynamics(self.params)

    def project(self, x: ca.SX) -> ca.SX:
        return project(x)

    def nominal_stage_params(self) -> np.ndarray:
        return np.zeros(NP_STAGE)

    def reference(self, task: str) -> Quad3dReference:
        return Quad3dReference(task, period_s=self.period_s)

    def sample_initial_state(self, rng: np.random.Generator, task: str) -> np.ndarray:
        return sample_initial_state(rng, self.reference(task).states(0.0)[0], self.spread)

    def tracking_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        x = np.atleast_2d(np.asarray(states, dtype=float))
        r = np.atleast_2d(np.asarray(refs, dtype=float))
        if x.shape[1:] != (NX,) or r.shape != x.shape:
            raise ValueError(f'states and refs must both have shape (n, {NX}), got '
                             f'{np.shape(states)} and {np.shape(refs)}')
        return np.linalg.norm(x[:, POS] - r[:, POS], axis=1)

    def attitude_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """SO(3) geodesic angle between the attitudes of states and refs (n, 13), rad, shape (n,)."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        r = np.atleast_2d(np.asarray(refs, dtype=float))
        return rotations.attitude_error(x[:, QUAT], r[:, QUAT])

    fallback_error_growth_m: float = field(default=0.1, init=False)
    """Growth of the position error above the episode's smallest that means a learned flight has
    degraded (m): the controller's default for switching to the nominal model. About five times
    the nominal controller's mean error: a learned 3D flight that degrades saturates its rotors
    within a second, and a switch at 0.5 m came too late to recover."""

    # --- messages and simulator: how the state, the command and the disturbance travel -------
    command_names: tuple[str, ...] = field(default=tuple(i.name for i in InputIdx), init=False)
    """``name`` entries of the command messages (sensor_msgs/JointState), in rotor order."""
    disturbances: tuple[str, ...] = field(default=DISTURBANCES, init=False)
    """Wind scenarios, the values of the simulator's ``disturbance`` parameter."""
    disturbance_topic: str = field(default=topics.DISTURBANCE_WRENCH, init=False)
    """Topic of the true wind wrench (geometry_msgs/WrenchStamped: force world frame, N; torque
    body frame, N m; the mean over the step that starts at the stamp)."""
    simulator: str = field(default='t2s_sim.quad3d_sim:Quad3dSimulator', init=False)
    """``module:Class`` of the simulator of this plant (imported only by the simulator node)."""
    run_figure: str = field(default='t2s_tools.figures.quad3d:plot_quad3d_run', init=False)
    """``module:function`` drawing one recorded run of this plant (``analyze.py --plot``)."""

    def to_odometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """State (13,) -> (position (3,), quaternion x, y, z, w (4,), linear velocity (3,) world
        frame, body rates (3,)).
        """
        x = np.asarray(x, dtype=float)
        return (x[POS].copy(), rotations.xyzw_from_wxyz(x[QUAT]), x[VEL].copy(), x[RATE].copy())

    def from_odometry(self, pos: np.ndarray, quat_xyzw: np.ndarray, lin_vel: np.ndarray,
                      ang_vel: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_odometry`, the quaternion normalised to ``w >= 0``, (13,).

        Raises:
            ValueError: a quaternion of zero or non-finite norm.
        """
        x = np.empty(NX)
        x[POS] = pos
        x[QUAT] = rotations.normalize(rotations.wxyz_from_xyzw(np.asarray(quat_xyzw, dtype=float)))
        x[VEL] = lin_vel
        x[RATE] = ang_vel
        return x

    def vehicle_shape(self, scale: float = 1.0, arrow_m_per_n: float = 0.5) -> VehicleShape:
        """What a viewer draws: the four rotors of the X layout, ``scale`` times the true size,
        thrust arrows of ``arrow_m_per_n`` m per newton.
        """
        d = self.params.moment_arm_m * scale
        rotors = tuple(tuple(float(c) * scale for c in r) for r in self.params.rotor_positions_m)
        return VehicleShape(rotor_positions_m=rotors, body_size_m=(1.2 * d, 1.2 * d, 0.4 * d),
                            rotor_radius_m=0.6 * d, arrow_m_per_n=arrow_m_per_n)

    def disturbance_acceleration(self, disturbance: np.ndarray) -> np.ndarray:
        """World-frame acceleration (m/s^2, (3,)) of the wind wrench ``[F (3), tau (3)]``: F / m."""
        return np.asarray(disturbance[:3], dtype=float) / self.params.mass_kg

    # --- learner: the nominal model evaluated numerically, the network's input centre ----------
    def nominal_acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal [v_dot (3), w_dot (3)] of :meth:`dynamics` (p = 0, r = 0), shape (6,)."""
        xdot = _nominal_dynamics(self.params)(x, u, np.zeros(NP_STAGE), np.zeros(len(RESIDUAL_IDX)))
        return np.asarray(xdot, dtype=float).reshape(-1)[list(RESIDUAL_IDX)]

    def learner_state_offset(self) -> np.ndarray:
        """The hover state at (0, 0, 1) m (level: q = [1, 0, 0, 0]), shape (13,)."""
        return hover_state()

    # --- Controller side: MPC defaults, the episode's reference, the oracle, the residual gate ---
    #: Kind of each residual output (residual_idx order): linear or angular acceleration.
    residual_kinds: tuple[str, ...] = field(default=('linear',) * 3 + ('angular',) * 3, init=False)

    @property
    def mpc_defaults(self) -> dict[str, Any]:
        """Default MPC settings, tuned once for the three tasks: ``q_diag`` (state order: position,
        quaternion, velocity, body rates), ``r_diag`` (rotor order) on the deviation from the hover
        input (``input_cost_about_safe``: hovering at the reference is the MPC's equilibrium).
        """
        return {'q_diag': MPC_Q_DIAG, 'r_diag': MPC_R_DIAG, 'input_cost_about_safe': True}

    def episode_reference(self, task: str, duration_s: float) -> Quad3dReference:
        """The reference of ``task``; its lap time is :attr:`period_s` whatever the episode length."""
        return self.reference(task)

    def oracle_truth(self, params: Mapping[str, Any]) -> np.ndarray:
        """The per-rotor gains the oracle knows, shape (4,): the announced ``motor_gains`` (ones
        where the episode has none). Its wind it is given as measured at every step.
        """
        gains = params.get('motor_gains')
        if gains is None or (isinstance(gains, float) and math.isnan(gains)):   # null: none
            return np.ones(NU)
        gains = np.asarray(gains, dtype=float).reshape(-1)
        if gains.shape != (NU,) or not np.all(np.isfinite(gains)) or np.any(gains <= 0.0):
            raise ValueError(f'motor_gains must be {NU} positive numbers, got {params["motor_gains"]!r}')
        return gains

    def oracle_schedule(self, truth: Any) -> None:
        """None: the oracle holds a disturbance over its horizon (:meth:`oracle_held`)."""
        return None

    def oracle_held(self, truth: np.ndarray, measured: np.ndarray, x: np.ndarray,
                    u: np.ndarray | None) -> np.ndarray:
        """Stage parameters ``[F (3, world, N), tau (3, body, N m)]`` the oracle holds over its
        horizon: the measured wind wrench ``measured`` (6,) of the latest step plus what the rotors'
        gains ``truth`` (4,) add to the command ``u`` (4,; None: nothing yet) at the attitude of
        ``x`` (13,): the thrust error ``(g_i - 1) u_i`` along body z and its torques.
        """
        held = np.array(measured, dtype=float)
        if u is None:
            return held
        wrench = self.params.allocation_matrix @ ((np.asarray(truth) - 1.0) * np.asarray(u))
        rot = rotations.to_rotation_matrix(np.asarray(x, dtype=float)[QUAT])
        held[:3] += rot[:, 2] * wrench[0]
        held[3:] += wrench[1:]
        return held

    def nominal_step(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """One RK4 interval (quaternion normalised) of the nominal model (no wind, no residual)
        per row of ``x`` (n, 13) and ``u`` (n, 4), shape (n, 13).
        """
        x2, u2 = np.atleast_2d(x), np.atleast_2d(u)
        f = _discrete_model(self.params, float(dt_s))
        zero_p, zero_r = np.zeros(NP_STAGE), np.zeros(len(RESIDUAL_IDX))
        return np.array([np.asarray(f(xi, ui, zero_p, zero_r)).ravel() for xi, ui in zip(x2, u2)])


    # --- estimator: the filter's error state and the sensor it is configured for -------------
    #: How a flight of this plant can end before its time (the simulator's episode-end reasons).
    crash_reasons: tuple[str, ...] = field(default=CRASH_REASONS, init=False)
    #: The stack's estimator for this plant by default (``run_stack.py --estimator``).
    default_estimator: str = field(default='ekf', init=False)
    #: Size of the error state: position, attitude (body-frame rotation vector), velocity, rates.
    error_dim: int = field(default=12, init=False)
    #: Error index of each nav_msgs/Odometry covariance slot (x, y, z, rotation about x, y, z;
    #: linear and angular velocity x, y, z): the error state is in that order.
    error_odometry_idx: tuple[int, ...] = field(default=tuple(range(12)), init=False)

    def retract(self, x: ca.SX, dx: ca.SX) -> ca.SX:
        """``x (+) dx`` (13,): position, velocity and rates plus theirs; the quaternion times the
        rotation of the body-frame rotation vector ``dx[3:6]`` (to first order, normalised).
        """
        q = quat_multiply_sx(x[QUAT], ca.vertcat(1.0, 0.5 * dx[3:6]))
        return ca.vertcat(x[POS] + dx[0:3], q / ca.norm_2(q), x[VEL] + dx[6:9], x[RATE] + dx[9:12])

    def difference(self, x: ca.SX, y: ca.SX) -> ca.SX:
        """``y (-) x`` (12,): the error state taking ``x`` to ``y`` (attitude: twice the vector part
        of ``conj(q_x) q_y``, sign of its scalar part, the rotation vector to first order).
        """
        dq = quat_multiply_sx(ca.vertcat(x[QUAT][0], -x[QUAT][1:4]), y[QUAT])
        return ca.vertcat(y[POS] - x[POS], 2.0 * ca.sign(dq[0]) * dq[1:4], y[VEL] - x[VEL],
                          y[RATE] - x[RATE])

    @property
    def estimator_defaults(self) -> dict[str, Any]:
        """The sensor the estimator is configured for (the protocol's: one step of delay,
        correlated noise of 0.1 s; error-state order) and its process model's uncertainty
        (docs/quad3d.md).
        """
        return dict(ESTIMATOR_DEFAULTS)


def quat_multiply_sx(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product ``a b`` of quaternions [w, x, y, z] as a CasADi expression (4,)."""
    return ca.vertcat(a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                      a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                      a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                      a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


#: The estimator's defaults (t2s_controller.estimator.EstimatorConfig), per error-state group
#: position, attitude, velocity, rates: the sensor's delay and correlated noise, and the process
#: noise densities of the nominal model (per sqrt(s)) and of its acceleration disturbances.
ESTIMATOR_DEFAULTS: dict[str, Any] = {
    'delay_steps': 1,
    'input_lag_s': 0.025,
    'measurement_std': (0.01,) * 3 + (0.01,) * 3 + (0.02,) * 3 + (0.02,) * 3,
    'measurement_time_constant_s': 0.1,
    'process_std': (0.001,) * 3 + (0.01,) * 3 + (0.05,) * 3 + (1.0,) * 3,
    'disturbance_std': (0.2,) * 3 + (5.0,) * 3,
    'initial_std': (0.02,) * 3 + (0.02,) * 3 + (0.05,) * 3 + (0.05,) * 3,
    'initial_disturbance_std': (0.5,) * 3 + (10.0,) * 3,
}


#: Default MPC state weights, in state order: position (m), quaternion [w, x, y, z], velocity
#: (m/s), body rates (rad/s). The rotors' gain errors give torques the nominal model lacks: the
#: stiff position and yaw (qz) weights keep the offsets they cause small (docs/quad3d.md).
MPC_Q_DIAG: tuple[float, ...] = (1000.0, 1000.0, 1000.0, 1.0, 10.0, 10.0, 1000.0,
                                 10.0, 10.0, 10.0, 0.1, 0.1, 0.1)
#: Default MPC input weights (per rotor thrust, N).
MPC_R_DIAG: tuple[float, ...] = (10.0, 10.0, 10.0, 10.0)


@functools.lru_cache(maxsize=8)
def _discrete_model(params: Quad3dParams, dt_s: float) -> ca.Function:
    """:func:`t2s_common.plants.discretize` of the nominal model (built once per params and dt)."""
    from t2s_common.plants import discretize
    return discretize(Quad3dPlant(params=params), dt_s)


# --- learner: the CasADi functions of the nominal model, built once per parameter set ----------
@functools.lru_cache(maxsize=8)
def _nominal_dynamics(params: Quad3dParams) -> ca.Function:
    return continuous_dynamics(params)
