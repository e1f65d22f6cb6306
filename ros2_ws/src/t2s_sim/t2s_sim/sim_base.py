"""What the PyBullet simulators share, free of ROS: an episode's timing and the simulator skeleton.

:class:`SimConfig` is the timing. :class:`PybulletSimulator` owns the private PyBullet client, the
step count and the episode time, and the checks of a state and a command; its verb
:meth:`~PybulletSimulator.step` clips the command to the thrust bounds, hands it to the plant's
physics for one control period and counts the step. A plant's simulator adds its body, its reset
and its physics, its result and the plant-specific members of :mod:`t2s_sim.protocol`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Generic, Self, TypeVar

import numpy as np
import pybullet as p

#: The result of one step of a plant's simulator.
ResultT = TypeVar('ResultT')


@dataclass(frozen=True)
class SimConfig:
    """Timing of the simulator."""

    physics_rate_hz: float = 250.0
    """PyBullet step rate; an integer multiple of control_rate_hz."""
    control_rate_hz: float = 50.0
    """Rate of :meth:`PybulletSimulator.step`; the input (planar: and a_w) is held over one control
    period."""
    duration_s: float = 20.0
    """Episode length; :attr:`PybulletSimulator.done` after duration_s * control_rate_hz steps."""
    gui: bool = False
    """Open the PyBullet GUI instead of a headless (DIRECT) client."""

    def __post_init__(self) -> None:
        for name in ('physics_rate_hz', 'control_rate_hz', 'duration_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'SimConfig.{name} must be finite and > 0, got {value!r}')
        ratio = self.physics_rate_hz / self.control_rate_hz
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ValueError(
                'SimConfig.physics_rate_hz must be an integer multiple of control_rate_hz, got '
                f'{self.physics_rate_hz!r} and {self.control_rate_hz!r}')

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(self.physics_rate_hz / self.control_rate_hz))

    @property
    def physics_dt_s(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_rate_hz

    @property
    def control_dt_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_rate_hz

    @property
    def n_steps(self) -> int:
        """Control steps per episode, the smallest k with k >= duration_s * control_rate_hz."""
        steps = self.duration_s * self.control_rate_hz
        return max(1, int(math.ceil(steps - 1e-9 * steps)))


class PybulletSimulator(Generic[ResultT]):
    """A vehicle in a private PyBullet client; one verb, :meth:`step`.

    A plant's simulator sets ``_NX`` and ``_NU`` (state and command sizes) and implements
    ``_setup`` (its body and first state, once the client runs), ``_restart`` (a checked initial
    state put in place) and ``_advance`` (the physics of one control period).

    Args:
        config: timing.
        params: true physical parameters; the skeleton reads ``gravity_mps2``, ``thrust_min_n``,
            ``thrust_max_n``, ``u_min`` and ``u_max``.
        setup_args: handed to ``_setup``.
    """

    _NX: int
    _NU: int

    crash: str | None = None
    """Why the vehicle crashed (:attr:`t2s_sim.protocol.SimulatorProtocol.crash`), None while it flies."""

    def __init__(self, config: SimConfig, params: Any, *setup_args: Any) -> None:
        self._config = config
        self._params = params
        self._step_index = 0
        self._client = p.connect(p.GUI if config.gui else p.DIRECT)
        if self._client < 0:
            raise RuntimeError('could not connect to PyBullet')
        self._closed = False
        try:
            cid = self._client
            p.setGravity(0.0, 0.0, -params.gravity_mps2, physicsClientId=cid)
            p.setPhysicsEngineParameter(fixedTimeStep=config.physics_dt_s, numSubSteps=0,
                                        deterministicOverlappingPairs=1, physicsClientId=cid)
            self._setup(*setup_args)
        except Exception:
            self.close()
            raise

    # ----------------------------------------------------------------------------- plant hooks
    def _setup(self, *args: Any) -> None:
        """Build the body (and the world around it) in the running client; put it in its first state."""
        raise NotImplementedError

    def _restart(self, x: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Put the body at the checked state ``x`` (nx,); return the first measurement."""
        raise NotImplementedError

    def _advance(self, applied: np.ndarray, clipped: bool, step: int, t_s: float) -> ResultT:
        """Run the physics of step ``step`` (starting at ``t_s``) under the clipped command
        ``applied`` (nu,) and return its result.
        """
        raise NotImplementedError

    # ----------------------------------------------------------------------------- properties
    @property
    def config(self) -> SimConfig:
        """Timing of this simulator."""
        return self._config

    @property
    def t_s(self) -> float:
        """Current time (start of the next step), s."""
        return self._step_index / self._config.control_rate_hz

    @property
    def step_index(self) -> int:
        """Index of the next step (number of steps since :meth:`reset`)."""
        return self._step_index

    @property
    def done(self) -> bool:
        """Whether the episode's duration_s * control_rate_hz steps have been run."""
        return self._step_index >= self._config.n_steps

    @property
    def physics_client_id(self) -> int:
        """Id of this simulator's PyBullet client."""
        return self._client

    @property
    def u_min(self) -> np.ndarray:
        """Lower thrust bound per rotor, (nu,)."""
        return self._params.u_min

    @property
    def u_max(self) -> np.ndarray:
        """Upper thrust bound per rotor, (nu,)."""
        return self._params.u_max

    # ----------------------------------------------------------------------------- verbs
    def reset(self, x0: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Put the body at state ``x0`` (nx,) and restart time and the step count at 0; returns the
        first measurement. With ``rng`` the plant's random streams restart from it (a new episode);
        without, they go on (the plant's class says what that means for it).

        Raises:
            ValueError: ``x0`` of the wrong size or not finite (or not a state of the plant).
        """
        x = np.asarray(x0, dtype=float).reshape(-1)
        if x.size != self._NX or not np.all(np.isfinite(x)):
            raise ValueError(f'x0 must be {self._NX} finite values, got {x0!r}')
        first = self._restart(x, rng)
        self._step_index = 0
        return first

    def step(self, u: np.ndarray) -> ResultT:
        """Apply the thrusts ``u`` (nu,) (N) for one control period and advance time.

        The command is clipped to [thrust_min_n, thrust_max_n] per rotor and held over all physics
        substeps (zero-order hold).

        Raises:
            ValueError: ``u`` not of size nu or not finite (nothing is applied).
        """
        cmd = np.asarray(u, dtype=float).reshape(-1)
        if cmd.size != self._NU or not np.all(np.isfinite(cmd)):
            raise ValueError(f'u must be {self._NU} finite thrusts, got {u!r}')
        applied = np.clip(cmd, self._params.thrust_min_n, self._params.thrust_max_n)
        clipped = bool(np.any(applied != cmd))
        k = self._step_index
        result = self._advance(applied, clipped, k, self.t_s)
        self._step_index = k + 1
        return result

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if not self._closed:
            self._closed = True
            p.disconnect(physicsClientId=self._client)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
