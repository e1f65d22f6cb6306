"""The plant contract: what the MPC, the learner, the simulator and the tools need to know of a vehicle.

A plant is one module exposing an object that satisfies :class:`Plant`. Everything vehicle-
specific lives there: dimensions and named indices, the nominal continuous dynamics as a CasADi
function, input bounds and the hover input, which state derivatives a learned residual corrects,
the task references and the initial-state distribution. Code outside the plant modules asks the
plant, never branches on its name.

The nominal dynamics have one signature for every plant::

    f(x[nx], u[nu], p[np], r[nr]) -> xdot[nx]

``p`` are per-stage plant parameters (their nominal value is :meth:`Plant.nominal_stage_params`;
the ``oracle`` method replaces it with the true disturbance), ``r`` is the residual, added to
``xdot`` at :attr:`Plant.residual_idx` (so ``nr = len(residual_idx)``). :func:`discretize` turns
``f`` into one explicit RK4 interval followed by :meth:`Plant.project`, which puts the state back
on its manifold (the unit quaternion of the 3D plant; the identity for the planar one).
"""
from __future__ import annotations

from enum import IntEnum
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import casadi as ca
import numpy as np


@runtime_checkable
class TaskReference(Protocol):
    """State reference of one task of a plant."""

    task: str

    def states(self, t_s: np.ndarray) -> np.ndarray:
        """Reference states at the times ``t_s`` (n,), shape (n, nx)."""

    def horizon(self, t0_s: float, dt_s: float, n: int) -> np.ndarray:
        """References at ``t0_s + k dt_s``, k = 0 .. n-1, shape (n, nx)."""


@runtime_checkable
class Plant(Protocol):
    """The description of one vehicle (see the module docstring)."""

    name: str
    """Registry name (``planar``, ``quad3d``)."""
    nx: int
    """State dimension."""
    nu: int
    """Input dimension."""
    n_stage_params: int
    """Size of the per-stage parameter vector ``p`` of the dynamics."""
    state_idx: type[IntEnum]
    """Named state indices."""
    input_idx: type[IntEnum]
    """Named input indices."""
    residual_idx: tuple[int, ...]
    """State indices whose derivatives the residual corrects (residual output order)."""
    position_idx: tuple[int, ...]
    """State indices of the position used by the tracking error."""
    feature_inputs: tuple[int, ...]
    """Indices into ``[x, u]`` of the inputs a feature model's features see
    (:attr:`t2s_common.core.network.NetworkSpec.feature_inputs`)."""
    tasks: tuple[str, ...]
    """Names of the tasks of :meth:`reference`."""
    u_min: np.ndarray
    """Lower input bound, shape (nu,)."""
    u_max: np.ndarray
    """Upper input bound, shape (nu,)."""
    u_hover: np.ndarray
    """Input that holds the nominal vehicle at rest, shape (nu,)."""
    fallback_error_growth_m: float
    """Position error growth (m) above the episode's smallest at which the controller switches a
    degraded learned flight to the nominal model, by default."""

    def dynamics(self) -> ca.Function:
        """CasADi ``f(x, u, p, r) -> xdot`` of the nominal model (SX, built on each call)."""

    def project(self, x: ca.SX) -> ca.SX:
        """The state put back on its manifold after an integration step (symbolic, (nx,))."""

    def nominal_stage_params(self) -> np.ndarray:
        """``p`` of the nominal model (no disturbance), shape (n_stage_params,)."""

    def reference(self, task: str) -> TaskReference:
        """The state reference of ``task``."""

    def sample_initial_state(self, rng: np.random.Generator, task: str) -> np.ndarray:
        """Initial state of an episode of ``task`` drawn from ``rng``, shape (nx,)."""

    def tracking_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """Euclidean position error per row of states (n, nx) and refs (n, nx), shape (n,)."""

    def attitude_error(self, states: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """Geodesic angle on SO(3) between the attitudes of states and refs (n, nx), rad, (n,)."""

    # --- messages and simulator: how the state, the command and the disturbance travel -------
    command_names: tuple[str, ...]
    """``name`` entries of the command messages (sensor_msgs/JointState), length nu."""
    disturbances: tuple[str, ...]
    """Values of the simulator's ``disturbance`` parameter."""
    disturbance_topic: str
    """Topic on which the simulator publishes the true disturbance (a topic keeps one type:
    ``topics.DISTURBANCE`` Vector3Stamped, ``topics.DISTURBANCE_WRENCH`` WrenchStamped)."""
    simulator: str
    """``module:Class`` of the plant's simulator (``t2s_sim``), resolved only where it runs."""
    run_figure: str
    """``module:function`` ``(episode, out_path) -> Path`` drawing a recorded run (``t2s_tools``)."""

    def to_odometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """State (nx,) -> (position (3,), quaternion x, y, z, w (4,), linear velocity (3,),
        angular velocity (3,)): the nav_msgs/Odometry pose and twist.
        """

    def from_odometry(self, pos: np.ndarray, quat_xyzw: np.ndarray, lin_vel: np.ndarray,
                      ang_vel: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_odometry`, shape (nx,)."""

    def vehicle_shape(self, scale: float = 1.0, arrow_m_per_n: float = 0.5):
        """The :class:`t2s_common.core.vehicle_shape.VehicleShape` a viewer draws (rotors in
        command order).
        """

    def disturbance_acceleration(self, disturbance: np.ndarray) -> np.ndarray:
        """World-frame acceleration (m/s^2, (3,)) of a disturbance vector of the plant's
        disturbance topic (the viewer's wind arrow).
        """

    # --- learner: the nominal model evaluated numerically, the network's input centre ----------
    learner_state_source: str
    """The learner's states when the controller flies on the estimator's estimate: 'sensor' (the
    measurements) or 'estimate' (:data:`t2s_learner.pairing.STATE_SOURCES`)."""

    def nominal_acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal derivatives of the states at :attr:`residual_idx` (p nominal, r = 0) at state
        ``x`` (nx,) and input ``u`` (nu,), shape (len(residual_idx),).
        """

    def nominal_step(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """One RK4 interval of the nominal model over ``dt_s`` (input held, p nominal, r = 0) per
        row of ``x`` (n, nx) and ``u`` (n, nu), shape (n, nx) (the safety gate's prediction too).
        """

    def learner_state_offset(self) -> np.ndarray:
        """State the learner centres the network's state inputs on (the hover state of the
        tasks), shape (nx,).
        """

    # --- controller: MPC defaults, the episode's reference, the oracle, the safety gate --------
    residual_kinds: tuple[str, ...]
    """``'linear'`` or ``'angular'`` per residual output (the safety gate's envelope)."""

    @property
    def mpc_defaults(self) -> dict[str, Any]:
        """Default :class:`t2s_controller.mpc.MpcConfig` fields of the plant (``q_diag``,
        ``r_diag``, ...).
        """

    def episode_reference(self, task: str, duration_s: float) -> TaskReference:
        """The reference of ``task`` in an episode of ``duration_s`` s."""

    def oracle_truth(self, params: Mapping[str, Any]) -> Any:
        """What the oracle knows, from the flat node parameters (``disturbance``, ...), or None
        (the oracle is given the measured disturbance).
        """

    def oracle_schedule(self, truth: Any) -> Callable[[np.ndarray], np.ndarray] | None:
        """The oracle's stage parameters as a function of the stage times, (N,) -> (N, np), from
        :meth:`oracle_truth`; None: the oracle holds the measured disturbance over its horizon.
        """

    def oracle_held(self, truth: Any, measured: np.ndarray, x: np.ndarray,
                    u: np.ndarray | None) -> np.ndarray:
        """Stage parameters (np,) an oracle without a schedule holds over its horizon, from the
        disturbance ``measured`` at the latest step, the received state ``x`` and the command
        ``u`` answered at that step (None: none yet) and its :meth:`oracle_truth`.
        """

    def estimated_disturbance(self, disturbance: np.ndarray) -> np.ndarray:
        """Stage parameters (np,) equal in the model to the estimator's acceleration
        disturbances ``disturbance`` (nr, at :attr:`residual_idx`): what the ``dob`` method holds
        over its horizon, in the units of the disturbance topic.

        Raises:
            ValueError: the plant's stage parameters cannot carry them (no ``dob`` method).
        """

    # --- tools: the ROS-free loop's episodes, the defaults of run_stack.py and the scripts -----
    default_disturbance: str
    """The disturbance ``run_stack.py`` flies when none is given (one of :attr:`disturbances`)."""
    sweep_conditions: tuple[str, ...]
    """The ``task/disturbance`` conditions ``sweep.py`` runs when none are given."""
    benchmark_condition: tuple[str, str]
    """Task and disturbance of the closed loop ``bench_mpc.py`` times."""

    def disturbance_config(self, kind: str, protocol: str = ...) -> Any:
        """The disturbance description the ROS-free loop's simulator takes
        (``SimulatorProtocol.for_episode``) for the disturbance ``kind`` (one of
        :attr:`disturbances`) under ``protocol`` (default: the plant's).
        """

    def episode_oracle_truth(self, disturbance: Any, announcement: Mapping[str, Any]) -> Any:
        """What the oracle knows (:meth:`oracle_truth`) of an episode of the ROS-free loop flown
        under ``disturbance`` (:meth:`disturbance_config`) by a simulator that announced
        ``announcement`` (``oracle_announcement``).
        """


def rk4_expression(plant: Plant, dt_s: float) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """SX symbols ``(x, u, p, r)`` and one RK4 interval of ``plant.dynamics()`` over ``dt_s``,
    followed by :meth:`Plant.project`; the input, ``p`` and ``r`` are held over the interval.
    """
    return rk4_interval(plant.dynamics(), dt_s, plant.project)


def rk4_interval(f: ca.Function, dt_s: float,
                 project: Callable[[ca.SX], ca.SX] | None = None
                 ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """:func:`rk4_expression` of any ``f(x, u, p, r) -> xdot`` (sizes from ``f``) and projection
    (``None``: the identity): the one RK4 of the stack, also the MPC's shooting interval.
    """
    if not dt_s > 0.0:
        raise ValueError(f'dt_s must be > 0, got {dt_s!r}')
    x = ca.SX.sym('x', f.size1_in(0))
    u = ca.SX.sym('u', f.size1_in(1))
    p = ca.SX.sym('p', f.size1_in(2))
    r = ca.SX.sym('r', f.size1_in(3))
    k1 = f(x, u, p, r)
    k2 = f(x + 0.5 * dt_s * k1, u, p, r)
    k3 = f(x + 0.5 * dt_s * k2, u, p, r)
    k4 = f(x + dt_s * k3, u, p, r)
    x_next = x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x, u, p, r, (x_next if project is None else project(x_next))


def discretize(plant: Plant, dt_s: float) -> ca.Function:
    """CasADi ``F(x, u, p, r) -> x_next``: one RK4 interval of ``dt_s`` (see :func:`rk4_expression`)."""
    x, u, p, r, xn = rk4_expression(plant, dt_s)
    return ca.Function(f'{plant.name}_rk4', [x, u, p, r], [xn], ['x', 'u', 'p', 'r'], ['x_next'])
