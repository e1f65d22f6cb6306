"""The planar (x-z) quadrotor as a plant (:class:`PlanarPlant`).

What the stack asks of the vehicle beyond its nominal model (:mod:`t2s_common.plants.planar_model`:
state and input layout, parameters, NumPy and CasADi dynamics): the initial-state box of the
tasks (:mod:`t2s_common.plants.planar_reference`), the disturbances
(:mod:`t2s_common.plants.planar_disturbance`) and the oracle's schedule, the messages and the
viewer's shape (two rotors on the body x axis; the vehicle's x-z plane is the world's, y = 0,
pitch about +y), and the MPC's and the estimator's defaults.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Callable, Mapping

import casadi as ca
import numpy as np

from t2s_common.core import topics
from t2s_common.core.vehicle_shape import VehicleShape
from t2s_common.plants import planar_reference
from t2s_common.plants.planar_disturbance import (
    DISTURBANCE_KINDS,
    Disturbance,
    DisturbanceConfig,
    make_disturbance_config,
)
from t2s_common.plants.planar_model import (
    NP_STAGE,
    NU,
    NX,
    POS_IDX,
    VEL_IDX,
    InputIdx,
    PlantParams,
    StateIdx,
    accelerations,
    continuous_dynamics,
    pitch_to_quaternion,
    quaternion_to_pitch,
    rk4_step,
)

#: Lower and upper bounds of the uniform initial state [x, vx, z, vz, phi, vphi], the same for
#: every task.
INITIAL_STATE_LOW: np.ndarray = np.array([-1.0, -0.1, 0.5, -0.1, -0.2, -0.1])
INITIAL_STATE_HIGH: np.ndarray = np.array([1.0, 0.1, 1.5, 0.1, 0.2, 0.1])
#: Why the planar plant has no ``dob`` method (:meth:`PlanarPlant.estimated_disturbance`).
DOB_UNSUPPORTED = ("dob needs the estimator's disturbance estimate; the planar plant has no "
                   'estimator (its sensing is perfect) and its model cannot hold the estimate')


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


def hover_thrusts(plant: PlantParams, n_rotors: int = 2) -> np.ndarray:
    """Thrust per rotor that holds the vehicle in hover, shape (n_rotors,), N."""
    return np.full(n_rotors, plant.mass_kg * plant.gravity_mps2 / n_rotors)


@dataclass(frozen=True)
class PlanarPlant:
    """The planar quadrotor as a :class:`t2s_common.plants.Plant`."""

    params: PlantParams = field(default_factory=PlantParams)
    """Physical parameters of the nominal model."""
    duration_s: float = 20.0
    """Episode length; the tracking tasks run one lap in it."""

    name: str = field(default='planar', init=False)
    nx: int = field(default=NX, init=False)
    nu: int = field(default=NU, init=False)
    n_stage_params: int = field(default=NP_STAGE, init=False)
    state_idx: type[IntEnum] = field(default=StateIdx, init=False)
    input_idx: type[IntEnum] = field(default=InputIdx, init=False)
    residual_idx: tuple[int, ...] = field(default=tuple(int(i) for i in VEL_IDX), init=False)
    position_idx: tuple[int, ...] = field(default=tuple(int(i) for i in POS_IDX), init=False)
    tasks: tuple[str, ...] = field(default=planar_reference.TASKS, init=False)
    #: The feature models' inputs (indices into [x, u]): the velocities vx, vz, the attitude phi,
    #: the rate vphi and both thrusts, no position.
    feature_inputs: tuple[int, ...] = field(
        default=(StateIdx.VX, StateIdx.VZ, StateIdx.PHI, StateIdx.VPHI) + tuple(NX + i for i in InputIdx),
        init=False)

    @property
    def u_min(self) -> np.ndarray:
        return self.params.u_min

    @property
    def u_max(self) -> np.ndarray:
        return self.params.u_max

    @property
    def u_hover(self) -> np.ndarray:
        return np.full(NU, self.params.hover_thrust_n)

    def dynamics(self) -> ca.Function:
        return continuous_dynamics(self.params)

    def project(self, x: ca.SX) -> ca.SX:
        return x

    def nominal_stage_params(self) -> np.ndarray:
        return np.array([0.0, self.params.mass_kg])

    def reference(self, task: str) -> planar_reference.Reference:
        return planar_reference.Reference(task, self.duration_s)

    def sample_initial_state(self, rng: np.random.Generator, task: str) -> np.ndarray:
        if task not in self.tasks:
            raise ValueError(f'task must be one of {self.tasks}, got {task!r}')
        return rng.uniform(INITIAL_STATE_LOW, INITIAL_STATE_HIGH)

    def tracking_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        return planar_reference.tracking_error(states, refs)

    def attitude_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """``|phi - phi_ref|`` wrapped to [0, pi]: the geodesic angle of two rotations about y."""
        x = np.atleast_2d(np.asarray(states, dtype=float))
        r = np.atleast_2d(np.asarray(refs, dtype=float))
        if x.shape[1:] != (NX,) or r.shape != x.shape:
            raise ValueError(f'states and refs must both have shape (n, {NX}), got '
                             f'{np.shape(states)} and {np.shape(refs)}')
        diff = x[:, StateIdx.PHI] - r[:, StateIdx.PHI]
        return np.abs(np.arctan2(np.sin(diff), np.cos(diff)))

    fallback_error_growth_m: float = field(default=0.5, init=False)
    """Growth of the position error above the episode's smallest that means a learned flight has
    degraded (m): the controller's default for switching to the nominal model."""

    # --- messages and simulator: how the state, the command and the disturbance travel -------
    command_names: tuple[str, ...] = field(default=tuple(i.name for i in InputIdx), init=False)
    """``name`` entries of the command messages (sensor_msgs/JointState), in input order."""
    disturbances: tuple[str, ...] = field(default=DISTURBANCE_KINDS, init=False)
    """Values of the simulator's ``disturbance`` parameter."""
    disturbance_topic: str = field(default=topics.DISTURBANCE, init=False)
    """Topic of the true disturbance (geometry_msgs/Vector3Stamped: a_w, its deterministic part,
    the true mass)."""
    simulator: str = field(default='t2s_sim.simulator:Simulator', init=False)
    """``module:Class`` of the simulator of this plant (imported only by the simulator node)."""
    run_figure: str = field(default='t2s_tools.figures.run:plot_run', init=False)
    """``module:function`` drawing one recorded run of this plant (``analyze.py --plot``)."""

    def to_odometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """State (6,) -> (position (3,), quaternion x, y, z, w (4,), linear velocity (3,), angular
        velocity (3,)), world frame; the vehicle lives in the x-z plane (y = 0), pitch about +y.
        """
        qx, qy, qz, qw = pitch_to_quaternion(x[StateIdx.PHI])
        return (np.array([x[StateIdx.X], 0.0, x[StateIdx.Z]], dtype=float),
                np.array([qx, qy, qz, qw]),
                np.array([x[StateIdx.VX], 0.0, x[StateIdx.VZ]], dtype=float),
                np.array([0.0, x[StateIdx.VPHI], 0.0], dtype=float))

    def from_odometry(self, pos: np.ndarray, quat_xyzw: np.ndarray, lin_vel: np.ndarray,
                      ang_vel: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_odometry`: pitch ``2 atan2(q.y, q.w)``; y components ignored, (6,)."""
        x = np.empty(NX)
        x[StateIdx.X] = pos[0]
        x[StateIdx.Z] = pos[2]
        x[StateIdx.PHI] = quaternion_to_pitch(quat_xyzw[1], quat_xyzw[3])
        x[StateIdx.VX] = lin_vel[0]
        x[StateIdx.VZ] = lin_vel[2]
        x[StateIdx.VPHI] = ang_vel[1]
        return x

    def vehicle_shape(self, scale: float = 1.0, arrow_m_per_n: float = 0.5) -> VehicleShape:
        """What a viewer draws: two rotors on the body x axis (``planar_shape``), ``scale`` times
        the true size, thrust arrows of ``arrow_m_per_n`` m per newton.
        """
        return planar_shape(self.params, scale, arrow_m_per_n)

    def disturbance_acceleration(self, disturbance: np.ndarray) -> np.ndarray:
        """World-frame acceleration (m/s^2, (3,)) of the disturbance vector ``[a_w, ...]``: a_w
        along x.
        """
        return np.array([float(disturbance[0]), 0.0, 0.0])

    # --- learner: the nominal model evaluated numerically, the network's input centre ----------
    # The numpy formulas of t2s_common.plants.planar_model (the learner's targets as they always were).
    def nominal_acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal [ddx, ddz, ddphi] (:func:`t2s_common.plants.planar_model.accelerations`), shape (3,)."""
        return accelerations(x, u, self.params)

    def learner_state_offset(self) -> np.ndarray:
        """z = 1 m (the hover height of every task), the rest 0, shape (6,)."""
        offset = np.zeros(NX)
        offset[StateIdx.Z] = 1.0
        return offset

    # --- Controller side: MPC defaults, the episode's reference, the oracle, the residual gate ---
    #: Kind of each residual output (residual_idx order): linear or angular acceleration.
    residual_kinds: tuple[str, ...] = field(default=('linear', 'linear', 'angular'), init=False)

    @property
    def mpc_defaults(self) -> dict[str, tuple[float, ...]]:
        """Default MPC weights: ``q_diag`` (state order), ``r_diag`` (input order)."""
        return {'q_diag': (5.0, 0.1, 5.0, 0.1, 0.1, 0.1), 'r_diag': (0.1, 0.1)}

    def episode_reference(self, task: str, duration_s: float) -> planar_reference.Reference:
        """The reference of ``task`` in an episode of ``duration_s`` (one lap in the episode)."""
        return planar_reference.Reference(task, duration_s)

    def oracle_truth(self, params: Mapping[str, Any]) -> DisturbanceConfig:
        """The true disturbance the oracle knows, from the flat parameters ``disturbance``,
        ``protocol`` and (None or NaN: the protocol's default) ``amplitude``, ``period_s``, ``slope``.
        """
        overrides = {k: params.get(k) for k in ('amplitude', 'period_s', 'slope')}
        overrides = {k: (None if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                     for k, v in overrides.items()}
        return make_disturbance_config(params['disturbance'], params['protocol'], **overrides)

    def oracle_schedule(self, truth: DisturbanceConfig | None
                        ) -> Callable[[np.ndarray], np.ndarray] | None:
        """The oracle's stage parameters as a function of the stage times ``tau`` (N,) -> (N, 2):
        the true deterministic a_w and mass of ``truth`` (which must be given).
        """
        if truth is None:
            raise ValueError('the oracle method needs the true disturbance configuration')
        disturbance = Disturbance(truth, np.random.default_rng(0))
        mass_kg = self.params.mass_kg

        def stage_params(tau: np.ndarray) -> np.ndarray:
            mass = mass_kg * np.array([disturbance.mass_factor(t) for t in tau])
            return np.column_stack([disturbance.deterministic_array(tau), mass])
        return stage_params

    def oracle_held(self, truth: Any, measured: np.ndarray, x: np.ndarray,
                    u: np.ndarray | None) -> np.ndarray:
        """``measured`` as it is (the planar oracle follows :meth:`oracle_schedule` instead)."""
        return np.array(measured, dtype=float)

    def estimated_disturbance(self, disturbance: np.ndarray) -> np.ndarray:
        """Not supported: the stage parameters (a deterministic wind acceleration and the mass)
        cannot carry the estimator's three acceleration disturbances.
        """
        raise ValueError(DOB_UNSUPPORTED)

    def nominal_step(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """One RK4 interval of the nominal model (no disturbance, no residual) per row of ``x``
        (n, 6) and ``u`` (n, 2), shape (n, 6).
        """
        return np.array([rk4_step(xi, ui, dt_s, self.params) for xi, ui in zip(x, u)])

    # --- tools: the ROS-free loop's episodes, the defaults of run_stack.py and the scripts -----
    #: The disturbance ``run_stack.py`` flies when none is given.
    default_disturbance: str = field(default='periodic', init=False)
    #: The ``task/disturbance`` conditions ``sweep.py`` runs when none are given.
    sweep_conditions: tuple[str, ...] = field(default=(
        'stabilization/linear', 'stabilization/periodic', 'stabilization/payload', 'circle/linear',
        'stabilization/linear_step', 'stabilization/polynomial'), init=False)
    #: Task and disturbance of the closed loop ``bench_mpc.py`` times.
    benchmark_condition: tuple[str, str] = field(default=('stabilization', 'periodic'), init=False)

    def disturbance_config(self, kind: str, protocol: str = 'scaled') -> DisturbanceConfig:
        """The :class:`DisturbanceConfig` of ``kind`` with the magnitudes of ``protocol``
        (:func:`make_disturbance_config`): what the planar simulator of the ROS-free loop takes.
        """
        return make_disturbance_config(kind, protocol)

    def episode_oracle_truth(self, disturbance: DisturbanceConfig,
                             announcement: Mapping[str, Any]) -> DisturbanceConfig:
        """``disturbance`` itself: the oracle knows the configuration it is flown under."""
        return disturbance

    # --- estimator: the filter's error state and the sensor it is configured for -------------
    #: How a flight of this plant can end before its time: never (no ground).
    crash_reasons: tuple[str, ...] = field(default=(), init=False)
    #: The stack's estimator for this plant by default (``run_stack.py --estimator``).
    default_estimator: str = field(default='none', init=False)
    #: What the learner's samples are made of when the controller flies on the estimator's
    #: estimate (the learner node's ``state_source``): the sensor's states (exact and immediate).
    learner_state_source: str = field(default='sensor', init=False)
    #: Size of the error state: the state itself (a vector space).
    error_dim: int = field(default=NX, init=False)
    #: Error index of each nav_msgs/Odometry covariance slot (x, y, z, rotation about x, y, z;
    #: linear and angular velocity x, y, z); -1: a slot the plane does not move in.
    error_odometry_idx: tuple[int, ...] = field(default=(
        StateIdx.X, -1, StateIdx.Z, -1, StateIdx.PHI, -1,
        StateIdx.VX, -1, StateIdx.VZ, -1, StateIdx.VPHI, -1), init=False)

    def retract(self, x: ca.SX, dx: ca.SX) -> ca.SX:
        """``x + dx`` (6,)."""
        return x + dx

    def difference(self, x: ca.SX, y: ca.SX) -> ca.SX:
        """``y - x`` (6,)."""
        return y - x

    @property
    def estimator_defaults(self) -> dict[str, Any]:
        """The planar sensor is exact and immediate; the stack runs no estimator for it by default.
        These defaults (state order) make ``--estimator ekf`` follow the measurement closely.
        """
        return {'delay_steps': 0, 'measurement_std': (1e-4,) * NX,
                'measurement_time_constant_s': 0.0, 'process_std': (0.01,) * NX,
                'disturbance_std': (0.5,) * len(VEL_IDX), 'initial_std': (0.01,) * NX,
                'initial_disturbance_std': (1.0,) * len(VEL_IDX)}
