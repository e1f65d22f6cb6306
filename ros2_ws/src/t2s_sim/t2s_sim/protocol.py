"""What the simulator node needs of a plant's simulator (ROS-free), and how it finds it.

A plant names its simulator as ``'module:Class'`` (:attr:`t2s_common.plants.Plant.simulator`);
:func:`simulator_class` imports it. Every simulator satisfies :class:`SimulatorProtocol`: one
episode is ``from_node_params`` (built from the simulator node's parameters and the episode's
generator; in the ROS-free loop ``for_episode``, from the plant and a disturbance description),
``reset(x0)``, then ``step(u)`` once per control period until ``done``. The step's
result carries the command as applied, the true state and the measured one at the end of the step
and the true disturbance as the vector the plant's disturbance topic carries
(:func:`t2s_common.ros.conversions.disturbance_vector_to_msg`).
"""
from __future__ import annotations

import importlib
from typing import Any, Protocol, runtime_checkable

import numpy as np

from t2s_sim.sim_base import SimConfig


@runtime_checkable
class StepOutcome(Protocol):
    """What every simulator's ``step`` returns (its own result class has more)."""

    applied_u: np.ndarray
    """Command after clipping to the bounds, (nu,)."""
    clipped: bool
    """Whether any entry of the command was outside the bounds."""
    state: np.ndarray
    """True state at the end of the step, (nx,)."""
    step: int
    """Index k of the step."""

    @property
    def measured(self) -> np.ndarray:
        """What the sensor reports at the end of the step, (nx,)."""

    @property
    def disturbance(self) -> np.ndarray:
        """The true disturbance over the step, as the plant's disturbance topic carries it."""


@runtime_checkable
class SimulatorProtocol(Protocol):
    """A plant's simulator as the simulator node drives it."""

    DEFAULT_PHYSICS_RATE_HZ: float
    """Physics rate when the node's ``physics_rate_hz`` is NaN."""

    @classmethod
    def from_node_params(cls, p: dict[str, Any], config: SimConfig,
                         rng: np.random.Generator) -> SimulatorProtocol:
        """The simulator of one episode from the node's parameters ``p`` (its effects and
        disturbance seeded from ``rng``). Raises ValueError naming a bad parameter.
        """

    @classmethod
    def for_episode(cls, plant: Any, disturbance: Any, config: SimConfig,
                    rng: np.random.Generator) -> SimulatorProtocol:
        """The simulator of one episode of the ROS-free loop: the parameters of ``plant`` under
        the disturbance description ``disturbance``
        (:meth:`t2s_common.plants.Plant.disturbance_config`), its effects and disturbance seeded
        from ``rng``.
        """

    @property
    def config(self) -> SimConfig:
        """Timing."""

    @property
    def step_index(self) -> int:
        """Index of the next step."""

    @property
    def done(self) -> bool:
        """Whether the episode's steps have been run."""

    @property
    def u_min(self) -> np.ndarray:
        """Lower command bound of the true plant, (nu,)."""

    @property
    def u_max(self) -> np.ndarray:
        """Upper command bound of the true plant, (nu,)."""

    @property
    def u_hover(self) -> np.ndarray:
        """Command that holds the nominal vehicle in hover (the failsafe), (nu,)."""

    @property
    def measurement_delay_steps(self) -> int:
        """Control steps by which :meth:`measured_state` lags :meth:`state`."""

    @property
    def oracle_announcement(self) -> dict[str, Any]:
        """What the episode announcement tells the oracle about this episode's true plant beyond
        the node parameters (JSON values; planar: nothing, quad3d: ``motor_gains``).
        """

    crash: str | None
    """Why the vehicle crashed (the episode's end reason), None while it flies."""

    def reset(self, x0: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Start an episode at the true state ``x0``; returns the first measurement."""

    def state(self) -> np.ndarray:
        """The true state now, (nx,)."""

    def measured_state(self) -> np.ndarray:
        """The sensor's latest report, (nx,)."""

    def step(self, u: np.ndarray) -> StepOutcome:
        """Apply ``u`` for one control period (ValueError if malformed: nothing applied)."""

    def close(self) -> None:
        """Release the physics engine (idempotent)."""


def simulator_class(plant) -> type:
    """The simulator class a plant names (``plant.simulator``, ``'module:Class'``).

    Raises:
        ValueError: the name is not of that form or does not resolve.
    """
    module, sep, name = str(plant.simulator).partition(':')
    if not (sep and module and name):
        raise ValueError(f'plant {plant.name!r}: simulator {plant.simulator!r} is not module:Class')
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'plant {plant.name!r}: cannot load its simulator {plant.simulator!r} '
                         f'({exc})') from exc


__all__ = ['SimulatorProtocol', 'StepOutcome', 'simulator_class']
