"""The 3D quadrotor of the Crazyflie 2.x class as a plant (:class:`Quad3dPlant`).

What the stack asks of the vehicle beyond its nominal model (:mod:`t2s_common.plants.quad3d_model`:
state and input layout, parameters, CasADi dynamics): the hover state and the initial-state
distribution of the tasks, the simulator's wind scenarios and crash reasons, the messages, and
the MPC's and the estimator's defaults.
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
from t2s_common.plants.base import discretize
from t2s_common.plants.quad3d_model import (
    NP_STAGE,
    NU,
    NX,
    POS,
    POSITION_IDX,
    QUAT,
    RATE,
    RESIDUAL_IDX,
    VEL,
    InputIdx,
    Quad3dParams,
    StateIdx,
    continuous_dynamics,
    project,
    quat_multiply_sx,
)
from t2s_common.plants.quad3d_reference import TASKS, Quad3dReference

#: How the simulator ends a crashed flight (t2s_sim.quad3d_sim): a ground contact faster than the
#: touchdown speed, a tilt past the limit, leaving the geofence.
CRASH_REASONS: tuple[str, ...] = ('ground_impact', 'flipped', 'geofence')
#: Wind scenarios of the simulator's ``disturbance`` parameter (t2s_sim.quad3d_wind).
DISTURBANCES: tuple[str, ...] = ('none', 'mwi', 'tii', 'combined', 'strong')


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
    #: The feature models' inputs (indices into [x, u]): attitude quaternion, velocity, body
    #: rates and the four rotor thrusts, no position.
    feature_inputs: tuple[int, ...] = field(
        default=tuple(range(StateIdx.QW, StateIdx.WZ + 1)) + tuple(NX + i for i in InputIdx),
        init=False)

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

    def estimated_disturbance(self, disturbance: np.ndarray) -> np.ndarray:
        """The wrench ``[F (3, world, N), tau (3, body, N m)]`` of the estimator's acceleration
        disturbances ``[a (3, world, m/s^2), alpha (3, body, rad/s^2)]`` (6,): ``F = m a``,
        ``tau = J alpha`` (the model adds ``F / m`` and ``J^-1 tau``: the same accelerations),
        in the units of the simulator's wind wrench, shape (6,).
        """
        b = np.asarray(disturbance, dtype=float).reshape(-1)
        if b.shape != (len(RESIDUAL_IDX),) or not np.all(np.isfinite(b)):
            raise ValueError(f'the disturbance estimate must be {len(RESIDUAL_IDX)} finite values, '
                             f'got {disturbance!r}')
        return np.concatenate([self.params.mass_kg * b[:3],
                               np.asarray(self.params.inertia_diag, dtype=float) * b[3:]])

    def nominal_step(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """One RK4 interval (quaternion normalised) of the nominal model (no wind, no residual)
        per row of ``x`` (n, 13) and ``u`` (n, 4), shape (n, 13).
        """
        x2, u2 = np.atleast_2d(x), np.atleast_2d(u)
        f = _discrete_model(self.params, float(dt_s))
        zero_p, zero_r = np.zeros(NP_STAGE), np.zeros(len(RESIDUAL_IDX))
        return np.array([np.asarray(f(xi, ui, zero_p, zero_r)).ravel() for xi, ui in zip(x2, u2)])

    # --- tools: the ROS-free loop's episodes, the defaults of run_stack.py and the scripts -----
    #: The disturbance ``run_stack.py`` flies when none is given: no wind.
    default_disturbance: str = field(default='none', init=False)
    #: The ``task/disturbance`` conditions ``sweep.py`` runs when none are given: the circle in
    #: every wind scenario, and the two other tasks under the combined one.
    sweep_conditions: tuple[str, ...] = field(default=(
        'circle/mwi', 'circle/tii', 'circle/combined', 'hover/combined', 'figure8/combined'),
        init=False)
    #: Task and disturbance of the closed loop ``bench_mpc.py`` times.
    benchmark_condition: tuple[str, str] = field(default=('circle', 'combined'), init=False)

    def disturbance_config(self, kind: str, protocol: str = '') -> str:
        """The wind scenario ``kind`` itself (the protocol's other effects on): the 3D plant has
        one protocol, ``protocol`` is ignored.
        """
        return kind

    def episode_oracle_truth(self, disturbance: Any, announcement: Mapping[str, Any]) -> np.ndarray:
        """The rotors' gains the simulator announced (:meth:`oracle_truth`)."""
        return self.oracle_truth(announcement)


    # --- estimator: the filter's error state and the sensor it is configured for -------------
    #: How a flight of this plant can end before its time (the simulator's episode-end reasons).
    crash_reasons: tuple[str, ...] = field(default=CRASH_REASONS, init=False)
    #: The stack's estimator for this plant by default (``run_stack.py --estimator``).
    default_estimator: str = field(default='ekf', init=False)
    #: What the learner's samples are made of when the controller flies on the estimator's
    #: estimate (the learner node's ``state_source``): the estimates, which measured a lower
    #: tracking error than the sensor's states ("What the learner trains on", docs/quad3d.md).
    learner_state_source: str = field(default='estimate', init=False)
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
    return discretize(Quad3dPlant(params=params), dt_s)


# --- learner: the CasADi functions of the nominal model, built once per parameter set ----------
@functools.lru_cache(maxsize=8)
def _nominal_dynamics(params: Quad3dParams) -> ca.Function:
    return continuous_dynamics(params)
