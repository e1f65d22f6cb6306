"""PyBullet 3D quadrotor under the real-time wind protocol, free of ROS.

The vehicle is a single free rigid body (a PyBullet multibody base, box collision shape of the
frame's size) with the Crazyflie's mass and diagonal inertia about
its centre of mass, no damping and gravity along world -z. Its state is the plant state of
:mod:`t2s_common.plants.quad3d`: PyBullet's base position, orientation (reordered to [w, x, y, z],
sign w >= 0), world-frame linear velocity and the world angular velocity rotated into the body.

At every physics substep (500 Hz under a 50 Hz control step; the command is held, zero-order
hold) the simulator reads the pose and velocity and applies, in world coordinates computed from
that pose (forces with ``WORLD_FRAME`` at the rotors' world positions, so PyBullet adds their
moment about the centre of mass; the yaw reaction torque with ``applyExternalTorque`` in
``WORLD_FRAME``):

* each rotor's thrust along body z plus its rotor drag, at the rotor;
* the sum of the rotors' reaction torques ``s_i kappa T_i`` about body z.

The effects (:mod:`t2s_sim.quad3d_effects`) decide the thrusts (motor lag, gain error, noise), the
wind at each rotor (:mod:`t2s_sim.quad3d_wind`: Dryden turbulence about a ramped mean, scaled
across the vehicle by the spatial gradient) and the drag; the sensor delays and perturbs the state
the controller gets. Each effect has its own generator, spawned from the episode's, so switching
one off leaves the others' random streams unchanged.

:meth:`Quad3dSimulator.step` returns the true state at the end of the step, the measured state,
the thrusts and the true wind force (world frame) and torque (body frame) averaged over the
step's substeps: the disturbance the nominal model lacks, as an oracle would be given it.

The world has a ground plane at z = 0 (:class:`WorldConfig`); the episode's vehicle crashes
(:attr:`Quad3dSimulator.crash`) when it touches the ground faster than ``touchdown_speed_mps``
(``ground_impact``), tilts past ``max_tilt_deg`` (``flipped``) or leaves the geofence, a box of
``geofence_m`` about the origin horizontally and up to ``geofence_m`` high (``geofence``). The
simulator node ends the episode with that reason.

PyBullet integrates with semi-implicit Euler at the physics step; against the nominal RK4 model
at the control period the body agrees to O(a dt_phys t) in position (see the tests).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p

from t2s_common.plants import rotations
from t2s_common.plants.quad3d import CRASH_REASONS, hover_state
from t2s_common.plants.quad3d_model import NU, NX, POS, QUAT, RATE, VEL, YAW_SIGNS, Quad3dParams
from t2s_sim.quad3d_effects import (
    Motors,
    Quad3dEffectsConfig,
    RotorDrag,
    Sensor,
    make_effects_config,
    rotor_speeds_radps,
)
from t2s_sim.quad3d_wind import DrydenWind, rotor_wind_scales
from t2s_sim.sim_base import PybulletSimulator, SimConfig

#: Timing of the protocol: 500 Hz physics, 50 Hz control, 20 s episodes.
QUAD3D_SIM_CONFIG: SimConfig = SimConfig(physics_rate_hz=500.0, control_rate_hz=50.0, duration_s=20.0)
GROUND_IMPACT, FLIPPED, GEOFENCE = CRASH_REASONS
#: Half height of the collision box, m.
_FRAME_HALF_HEIGHT_M = 0.01


@dataclass(frozen=True)
class WorldConfig:
    """The ground and the limits past which the vehicle has crashed."""

    ground: bool = True
    """A ground plane at z = 0."""
    touchdown_speed_mps: float = 1.0
    """Fastest ground contact that is not a crash (m/s, speed just before the contact)."""
    max_tilt_deg: float = 90.0
    """Tilt of the body z axis from the vertical past which the vehicle has flipped (deg)."""
    geofence_m: float = 10.0
    """Horizontal half-width and height of the box the vehicle must stay in (m)."""

    def __post_init__(self) -> None:
        for name in ('touchdown_speed_mps', 'max_tilt_deg', 'geofence_m'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f'WorldConfig.{name} must be > 0, got {v!r}')


@dataclass(frozen=True)
class Quad3dStepResult:
    """Outcome of one :meth:`Quad3dSimulator.step`."""

    state: np.ndarray
    """True state at the end of the step, shape (13,)."""
    measured_state: np.ndarray
    """What the sensor reports at the end of the step (delayed, noisy), shape (13,)."""
    applied_u: np.ndarray
    """Commanded thrusts after clipping to the bounds, N, shape (4,)."""
    clipped: bool
    """Whether any commanded thrust was outside the bounds."""
    rotor_thrusts_n: np.ndarray
    """Thrusts the rotors delivered, mean over the step (after lag, gain and noise), N, (4,)."""
    wind_force_n: np.ndarray
    """Aerodynamic (rotor drag) force on the body, world frame, mean over the step, N, (3,)."""
    wind_torque_nm: np.ndarray
    """Its torque about the centre of mass, body frame, mean over the step, N m, (3,)."""
    wind_velocity_mps: np.ndarray
    """Wind at the centre of mass at the step's start, world frame, m/s, (3,)."""
    t_s: float
    """Time at the start of the step, s."""
    step: int
    """Index k of the step (t_s = k / control_rate_hz)."""

    # --- the simulator protocol (t2s_sim.protocol) -------------------------------------------
    @property
    def measured(self) -> np.ndarray:
        """:attr:`measured_state`, (13,)."""
        return self.measured_state

    @property
    def disturbance(self) -> np.ndarray:
        """``[wind force (3, world, N), wind torque (3, body, N m)]``, the wrench topic's vector
        and the oracle's stage parameters ``p``, shape (6,).
        """
        return np.concatenate([self.wind_force_n, self.wind_torque_nm])


class Quad3dSimulator(PybulletSimulator[Quad3dStepResult]):
    """The 3D quadrotor in a private PyBullet client; one verb, :meth:`step`.

    :meth:`reset` also normalises the quaternion (ValueError if it is zero) and starts the motors
    at the hover thrust. With ``rng`` every effect is re-seeded from it (a new episode: new gains,
    new streams), so a simulator built with a generator seeded s and reset once runs exactly as
    any simulator reset with a generator seeded s; without, the effects' streams go on and the
    wind filters restart from a new stationary draw.

    Args:
        config: timing (:data:`QUAD3D_SIM_CONFIG` for the protocol).
        params: true physical parameters.
        effects: the protocol's effects and their switches.
        rng: the episode's generator; each effect gets a child generator spawned from it.
        world: the ground and the crash limits (default :class:`WorldConfig`).
    """

    _NX = NX
    _NU = NU

    def __init__(self, config: SimConfig, params: Quad3dParams, effects: Quad3dEffectsConfig,
                 rng: np.random.Generator, world: WorldConfig | None = None) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f'rng must be a numpy.random.Generator, got {type(rng).__name__}')
        self._effects = effects
        self._rotor_pos = params.rotor_positions_m
        self._yaw_coeff = params.yaw_torque_coeff_m * np.asarray(YAW_SIGNS)
        self._drag = RotorDrag(effects.drag, self._rotor_pos)
        self._world = world or WorldConfig()
        self._cos_tilt = math.cos(math.radians(self._world.max_tilt_deg))
        # the body's lowest point is within this of its centre (the frame box's half diagonal)
        self._reach_m = math.sqrt(2.0 * params.arm_length_m ** 2 + _FRAME_HALF_HEIGHT_M ** 2)
        self._ground = -1
        self.crash: str | None = None
        """Why the vehicle crashed (:data:`CRASH_REASONS`), None while it flies."""
        self.crash_step: int | None = None
        """Control step during which it crashed."""
        self._touching = False
        super().__init__(config, params, rng)

    def _setup(self, rng: np.random.Generator) -> None:
        cid = self._client
        self._body = self._build_body()
        if self._world.ground:
            plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
            self._ground = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=plane,
                                             basePosition=[0.0, 0.0, 0.0], physicsClientId=cid)
        self._seed_effects(rng)
        self._place(hover_state())
        self._sensor.prime(hover_state())
        self._measured = hover_state()

    def _build_body(self) -> int:
        cid, prm = self._client, self._params
        half = [prm.arm_length_m, prm.arm_length_m, _FRAME_HALF_HEIGHT_M]
        collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = -1
        if self._config.gui:
            visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.2, 0.4, 0.9, 1.0],
                                         physicsClientId=cid)
        body = p.createMultiBody(baseMass=prm.mass_kg, baseCollisionShapeIndex=collision,
                                 baseVisualShapeIndex=visual, basePosition=[0.0, 0.0, 1.0],
                                 baseOrientation=[0.0, 0.0, 0.0, 1.0], physicsClientId=cid)
        p.changeDynamics(body, -1, localInertiaDiagonal=list(prm.inertia_diag), linearDamping=0.0,
                         angularDamping=0.0, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                         physicsClientId=cid)
        return body

    def _seed_effects(self, rng: np.random.Generator) -> None:
        wind_rng, motor_rng, sensor_rng = rng.spawn(3)
        e, c = self._effects, self._config
        # The wind filters start from a stationary draw; the first reset keeps it.
        self._fresh_streams = True
        self._wind = DrydenWind(e.wind, wind_rng, c.physics_dt_s)
        self._motors = Motors(e.motors, motor_rng, c.physics_dt_s, self._params.u_hover)
        self._sensor = Sensor(e.sensor, sensor_rng, c.control_dt_s)

    # ----------------------------------------------------------------------------- properties
    @property
    def params(self) -> Quad3dParams:
        """True physical parameters."""
        return self._params

    @property
    def effects(self) -> Quad3dEffectsConfig:
        """The effects and their switches."""
        return self._effects

    @property
    def motor_gains(self) -> np.ndarray:
        """This episode's per-rotor gains 1 + e_i, shape (4,)."""
        return self._motors.gain.copy()

    @property
    def oracle_announcement(self) -> dict[str, Any]:
        """``motor_gains``: the per-rotor gains (the oracle models them; nothing else reads them)."""
        return {'motor_gains': [float(g) for g in self._motors.gain]}

    @property
    def wind(self) -> DrydenWind:
        """The wind model (its mean and sigma as functions of time)."""
        return self._wind

    # ----------------------------------------------------------------------------- verbs
    def _restart(self, x: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        x = x.copy()
        x[QUAT] = rotations.normalize(x[QUAT])
        if rng is not None:
            self._seed_effects(rng)
        if not self._fresh_streams:
            self._wind.reset()
        self._fresh_streams = False
        self._place(x)
        self.crash = self.crash_step = None
        self._touching = False
        self._motors.reset(self._params.u_hover)
        self._measured = self._sensor.reset(self.state())
        return self._measured.copy()

    def _place(self, x: np.ndarray) -> None:
        """Set the body's pose and velocity to the state ``x`` (13,), unit quaternion."""
        rot = rotations.to_rotation_matrix(x[QUAT])
        cid = self._client
        p.resetBasePositionAndOrientation(self._body, list(x[POS]),
                                          list(rotations.xyzw_from_wxyz(x[QUAT])), physicsClientId=cid)
        p.resetBaseVelocity(self._body, list(x[VEL]), list(rot @ x[RATE]), physicsClientId=cid)

    def state(self) -> np.ndarray:
        """True state read from PyBullet, shape (13,)."""
        pos, quat_xyzw, vel, ang_world = self._read()
        x = np.empty(NX)
        x[POS] = pos
        q = rotations.normalize(rotations.wxyz_from_xyzw(np.asarray(quat_xyzw)))
        x[QUAT] = q
        x[VEL] = vel
        x[RATE] = rotations.to_rotation_matrix(q).T @ ang_world
        return x

    def measured_state(self) -> np.ndarray:
        """The sensor's latest report (after :meth:`reset` or the last :meth:`step`), shape (13,)."""
        return self._measured.copy()

    def _advance(self, applied: np.ndarray, clipped: bool, step: int, t_s: float) -> Quad3dStepResult:
        """The delivered thrusts, the rotor drag in the wind and the yaw torques over the substeps;
        then the crash checks and the sensor.
        """
        prm = self._params
        cfg, eff = self._config, self._effects
        wind_on = eff.wind.active
        drag_on = eff.drag.enabled
        cid, body = self._client, self._body
        force_sum = np.zeros(3)
        torque_sum = np.zeros(3)
        n = cfg.substeps
        thrust_block = self._motors.step_block(applied, n)
        wind_block = self._wind.sample_block(t_s, n) if wind_on else np.zeros((n, 3))
        speed_block = rotor_speeds_radps(thrust_block, prm.thrust_coeff_n_per_rpm2)
        forces_body = np.zeros((NU, 3))
        for j in range(n):
            pos, quat_xyzw, vel, ang_world = self._read()
            rot = np.array(p.getMatrixFromQuaternion(quat_xyzw, physicsClientId=cid)).reshape(3, 3)
            thrusts = thrust_block[j]
            forces_body[:] = 0.0
            forces_body[:, 2] = thrusts
            if drag_on:
                winds = wind_block[j]
                if wind_on:
                    winds = rotor_wind_scales(rot, self._rotor_pos, eff.wind)[:, None] * winds
                drag = self._drag.forces(speed_block[j], vel, ang_world @ rot, rot, winds)
                forces_body += drag
                f_w, t_b = self._drag.wrench(drag, rot)
                force_sum += f_w
                torque_sum += t_b
            forces_world = (forces_body @ rot.T).tolist()
            rotor_world = (pos + self._rotor_pos @ rot.T).tolist()
            for i in range(NU):
                p.applyExternalForce(body, -1, forces_world[i], rotor_world[i], p.WORLD_FRAME,
                                     physicsClientId=cid)
            yaw_world = rot[:, 2] * float(self._yaw_coeff @ thrusts)
            p.applyExternalTorque(body, -1, yaw_world.tolist(), p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            if self._ground >= 0 and pos[2] < self._reach_m + 0.05:
                self._check_contact(vel, step)
        x_true = self.state()
        self._check_limits(x_true, step)
        self._measured = self._sensor.measure(x_true)
        return Quad3dStepResult(
            state=x_true, measured_state=self._measured.copy(), applied_u=applied, clipped=clipped,
            rotor_thrusts_n=thrust_block.mean(axis=0), wind_force_n=force_sum / n, wind_torque_nm=torque_sum / n,
            wind_velocity_mps=wind_block[0].copy(), t_s=t_s, step=step)

    def _check_contact(self, vel_before: np.ndarray, step: int) -> None:
        """A ground contact that begins faster than the touchdown speed is a crash."""
        touching = bool(p.getContactPoints(self._body, self._ground, physicsClientId=self._client))
        if touching and not self._touching and self.crash is None \
                and float(np.linalg.norm(vel_before)) > self._world.touchdown_speed_mps:
            self.crash, self.crash_step = GROUND_IMPACT, step
        self._touching = touching

    def _check_limits(self, x: np.ndarray, step: int) -> None:
        """Tilted past the limit, or out of the geofence: a crash (the first reason stays)."""
        if self.crash is not None:
            return
        q = x[QUAT]
        up = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])   # body z . world z
        fence = self._world.geofence_m
        if up < self._cos_tilt:
            self.crash, self.crash_step = FLIPPED, step
        elif abs(x[0]) > fence or abs(x[1]) > fence or x[2] > fence:
            self.crash, self.crash_step = GEOFENCE, step

    # --- the simulator protocol (t2s_sim.protocol) -------------------------------------------
    #: Physics rate of the protocol (the node's ``physics_rate_hz`` NaN).
    DEFAULT_PHYSICS_RATE_HZ = QUAD3D_SIM_CONFIG.physics_rate_hz

    @classmethod
    def from_node_params(cls, p: dict, config: SimConfig, rng: np.random.Generator) -> Quad3dSimulator:
        """The 3D simulator of the node parameters ``p``: ``thrust_min_n``, ``thrust_max_n`` (N,
        resolved), ``disturbance`` (the wind scenario) and the switches ``rotor_drag``,
        ``motor_lag``, ``motor_gain_error``, ``thrust_noise``, ``measurement_delay_steps``,
        ``measurement_noise`` (:func:`t2s_sim.quad3d_effects.make_effects_config`); every effect
        is seeded from ``rng``.
        """
        params = Quad3dParams(thrust_min_n=float(p['thrust_min_n']),
                              thrust_max_n=float(p['thrust_max_n']))
        effects = make_effects_config(
            p['disturbance'], rotor_drag=p['rotor_drag'], motor_lag=p['motor_lag'],
            motor_gain_error=p['motor_gain_error'], thrust_noise=p['thrust_noise'],
            measurement_delay_steps=int(p['measurement_delay_steps']),
            measurement_noise=p['measurement_noise'])
        d = WorldConfig()
        world = WorldConfig(ground=bool(p.get('ground', d.ground)),
                            touchdown_speed_mps=float(p.get('touchdown_speed_mps',
                                                            d.touchdown_speed_mps)),
                            max_tilt_deg=float(p.get('max_tilt_deg', d.max_tilt_deg)),
                            geofence_m=float(p.get('geofence_m', d.geofence_m)))
        return cls(config, params, effects, rng, world)

    @classmethod
    def for_episode(cls, plant, disturbance: Any, config: SimConfig,
                    rng: np.random.Generator) -> Quad3dSimulator:
        """The 3D simulator of one episode of the ROS-free loop: the parameters of ``plant`` (a
        :class:`~t2s_common.plants.quad3d.Quad3dPlant`) under ``disturbance``, a wind scenario
        (the protocol's other effects on) or a :class:`Quad3dEffectsConfig`; every effect is
        seeded from ``rng``.
        """
        effects = disturbance if isinstance(disturbance, Quad3dEffectsConfig) \
            else make_effects_config(str(disturbance))
        return cls(config, plant.params, effects, rng)

    @property
    def u_hover(self) -> np.ndarray:
        """Hover thrust m g / 4 per rotor, (4,)."""
        return self._params.u_hover

    @property
    def measurement_delay_steps(self) -> int:
        """Age of the measured state in control steps (the sensor's delay)."""
        return self._effects.sensor.delay_steps

    def _read(self) -> tuple[np.ndarray, tuple[float, ...], np.ndarray, np.ndarray]:
        """Base position (world), orientation [x, y, z, w], linear and angular velocity (world)."""
        cid = self._client
        pos, quat = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        vel, ang = p.getBaseVelocity(self._body, physicsClientId=cid)
        return np.array(pos), quat, np.array(vel), np.array(ang)

