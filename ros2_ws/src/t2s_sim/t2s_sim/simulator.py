"""PyBullet planar-quadrotor plant, free of ROS (the plant of docs/design.md).

The body is a PyBullet multibody with a fixed, massless base and three joints in series:

    base --prismatic x--> slider_x --prismatic z--> slider_z --revolute y--> quadrotor

The two sliders have zero mass and inertia, so the x and z joints carry exactly the quadrotor's
mass ``m`` and the pitch joint (on the quadrotor's centre of mass) exactly its ``Iyy``; the joint
coordinates are the state ``[x, z, phi]`` and their rates ``[vx, vz, vphi]`` (world frame). There
are no collision shapes, no damping, no friction and no joint motors.

Forces, re-applied at every physics substep (PyBullet clears them after each step):

* thrust along the body z axis at the rotors, in the body frame: ``T1`` at ``+d`` and ``T2`` at
  ``-d`` along the body x axis (``d = L / sqrt(2)``). A positive pitch joint angle is a right-hand
  rotation about +y, which tilts the body z axis toward +x, so ``ddx = sin(phi) (T1 + T2) / m``;
  the rotor that gives ``ddphi = (T2 - T1) d / Iyy`` (the convention of ``planar_model.py``) is
  then the one on the body's -x side, i.e. ``T2`` at ``-d``. (Seen from +y, +x is on the left, so
  T1 is the left and T2 the right rotor in that view.)
* gravity ``-g`` along world z (PyBullet gravity on the true mass);
* the disturbance as a world-frame force ``m_true a_w`` along x through the centre of mass.

Control inputs and ``a_w`` are held constant over a control step (zero-order hold); ``a_w`` is
drawn once per control step at the step's start time.

PyBullet integrates with semi-implicit (symplectic) Euler, ``v += a dt; q += v dt``: the body
follows that scheme applied to ``planar_model.accelerations`` to round-off (~1e-15). Against the
exact solution (``planar_model.rk4_step`` at the physics rate), velocities are exact while the
acceleration is constant, and positions run ahead by ``a dt_phys t / 2`` along the acceleration:
3.9e-4 m in free fall over one 20 ms control step at 250 Hz. Raising physics_rate_hz shrinks it
proportionally.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p

from t2s_common.plants.planar import INITIAL_STATE_HIGH, INITIAL_STATE_LOW
from t2s_common.plants.planar_disturbance import Disturbance, DisturbanceConfig, make_disturbance_config
from t2s_common.plants.planar_model import NU, NX, PlantParams, StateIdx
from t2s_sim.sim_base import PybulletSimulator, SimConfig

#: PyBullet link (and joint) index of each generalized coordinate; the quadrotor is the last link.
_JOINT_X, _JOINT_Z, _JOINT_PHI = 0, 1, 2
_JOINTS = [_JOINT_X, _JOINT_Z, _JOINT_PHI]
_BODY_LINK = _JOINT_PHI
#: State indices of (position, velocity) of each joint, in joint order.
_JOINT_STATE_IDX = ((StateIdx.X, StateIdx.VX), (StateIdx.Z, StateIdx.VZ),
                    (StateIdx.PHI, StateIdx.VPHI))
#: Roll and yaw inertia of the visual body (kg m^2); they do not enter the planar dynamics.
_IXX_KGM2 = 1.4e-5
_IZZ_KGM2 = 2.17e-5


def sample_initial_state(rng: np.random.Generator) -> np.ndarray:
    """Uniform initial state in the planar plant's box (:mod:`t2s_common.plants.planar`), shape (6,),
    drawn in the order x, vx, z, vz, phi, vphi.
    """
    return rng.uniform(INITIAL_STATE_LOW, INITIAL_STATE_HIGH)


@dataclass(frozen=True)
class StepResult:
    """Outcome of one :meth:`Simulator.step`."""

    state: np.ndarray
    """State [x, vx, z, vz, phi, vphi] at the end of the step, shape (6,)."""
    applied_u: np.ndarray
    """Thrusts [T1, T2] actually applied (after clipping), N, shape (2,)."""
    clipped: bool
    """Whether any component of the command was outside the thrust bounds."""
    a_w: float
    """Disturbance acceleration applied over the step (deterministic + noise), m/s^2."""
    a_w_deterministic: float
    """Deterministic part of a_w, m/s^2."""
    mass_kg: float
    """True mass of the plant over the step, kg."""
    t_s: float
    """Time at the start of the step, s."""
    step: int
    """Index k of the step (t_s = k / control_rate_hz)."""

    # --- the simulator protocol (t2s_sim.protocol) -------------------------------------------
    @property
    def measured(self) -> np.ndarray:
        """What the sensor reports at the end of the step: the true state (no sensor model), (6,)."""
        return self.state

    @property
    def disturbance(self) -> np.ndarray:
        """``[a_w, a_w_deterministic, mass_kg]``, the disturbance topic's vector, shape (3,)."""
        return np.array([self.a_w, self.a_w_deterministic, self.mass_kg])


class Simulator(PybulletSimulator[StepResult]):
    """The planar quadrotor in a private PyBullet client; one verb, :meth:`step`.

    :meth:`reset` also sets the true mass back to its value at t = 0; until the first reset the
    body sits at ``[0, 0, 1, 0, 0, 0]``. With ``rng`` the disturbance draws its noise from it from
    then on (a new episode); without, its stream goes on. :meth:`step` samples ``a_w`` once at the
    step's start time and holds it, like the command, over all physics substeps. The planar
    vehicle never crashes (no ground; :attr:`crash` stays None).

    Args:
        config: timing.
        plant: true physical parameters (mass, inertia, arm, gravity, thrust bounds).
        disturbance: the seeded disturbance; :meth:`step` draws one sample from it per step.
    """

    _NX = NX
    _NU = NU

    def __init__(self, config: SimConfig, plant: PlantParams, disturbance: Disturbance) -> None:
        self._disturbance = disturbance
        super().__init__(config, plant)

    def _setup(self) -> None:
        self._body = self._build_body()
        self._mass_kg = self._params.mass_kg
        # Body-frame rotor positions of T1 and T2 (see the module docstring for the sign).
        d = self._params.moment_arm_m
        self._rotor_pos_m = ((d, 0.0, 0.0), (-d, 0.0, 0.0))
        self.reset(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))

    def _build_body(self) -> int:
        cid = self._client
        visual = -1
        if self._config.gui:
            arm = self._params.arm_length_m
            visual = p.createVisualShape(p.GEOM_BOX, halfExtents=[arm, arm, 0.01],
                                         rgbaColor=[0.2, 0.4, 0.9, 1.0], physicsClientId=cid)
        n = len(_JOINTS)
        body = p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1,
            basePosition=[0.0, 0.0, 0.0], baseOrientation=[0.0, 0.0, 0.0, 1.0],
            linkMasses=[0.0, 0.0, self._params.mass_kg],
            linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=[-1, -1, visual],
            linkPositions=[[0.0, 0.0, 0.0]] * n,
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkParentIndices=[0, 1, 2],
            linkJointTypes=[p.JOINT_PRISMATIC, p.JOINT_PRISMATIC, p.JOINT_REVOLUTE],
            linkJointAxis=[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
            physicsClientId=cid)
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0,
                         activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=cid)
        for link in _JOINTS:
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             lateralFriction=0.0, maxJointVelocity=1e6, physicsClientId=cid)
        # Joints start with velocity motors that would hold them: switch them off.
        p.setJointMotorControlArray(body, _JOINTS, p.VELOCITY_CONTROL, targetVelocities=[0.0] * n,
                                    forces=[0.0] * n, physicsClientId=cid)
        return body

    # ----------------------------------------------------------------------------- properties
    @property
    def plant(self) -> PlantParams:
        """True parameters (nominal mass; see :attr:`mass_kg` for the current one)."""
        return self._params

    @property
    def disturbance(self) -> Disturbance:
        """The disturbance applied to the plant."""
        return self._disturbance

    @property
    def mass_kg(self) -> float:
        """Current true mass of the body, kg."""
        return self._mass_kg

    # ----------------------------------------------------------------------------- verbs
    def _restart(self, x: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        for joint, (i_pos, i_vel) in zip(_JOINTS, _JOINT_STATE_IDX):
            p.resetJointState(self._body, joint, targetValue=float(x[i_pos]),
                              targetVelocity=float(x[i_vel]), physicsClientId=self._client)
        if rng is not None:
            self._disturbance = Disturbance(self._disturbance.config, rng)
        self._set_mass(self._params.mass_kg * self._disturbance.mass_factor(0.0))
        return self.state()

    def state(self) -> np.ndarray:
        """Current state [x, vx, z, vz, phi, vphi] read from PyBullet, shape (6,)."""
        joints = p.getJointStates(self._body, _JOINTS, physicsClientId=self._client)
        x = np.empty(NX)
        for (pos, vel, _, _), (i_pos, i_vel) in zip(joints, _JOINT_STATE_IDX):
            x[i_pos] = pos
            x[i_vel] = vel
        return x

    def _advance(self, applied: np.ndarray, clipped: bool, step: int, t_s: float) -> StepResult:
        """Thrusts ``applied = [T1, T2]`` and the disturbance force ``m a_w`` over the substeps."""
        mass_kg = self._params.mass_kg * self._disturbance.mass_factor(t_s)
        if mass_kg != self._mass_kg:
            self._set_mass(mass_kg)
        a_w_det = self._disturbance.deterministic(t_s)
        a_w = self._disturbance.sample(t_s)
        force_x_n = mass_kg * a_w

        cid, body = self._client, self._body
        thrust_1 = [0.0, 0.0, float(applied[0])]
        thrust_2 = [0.0, 0.0, float(applied[1])]
        for _ in range(self._config.substeps):
            # applyExternalForce maps LINK_FRAME forces (and WORLD_FRAME positions) with the link's
            # cached world transform, which stepSimulation leaves at the pose of the *start* of
            # the step it took; recompute it so the forces act at the current pose.
            com_world = p.getLinkState(body, _BODY_LINK, computeForwardKinematics=1,
                                       physicsClientId=cid)[0]
            p.applyExternalForce(body, _BODY_LINK, thrust_1, self._rotor_pos_m[0], p.LINK_FRAME,
                                 physicsClientId=cid)
            p.applyExternalForce(body, _BODY_LINK, thrust_2, self._rotor_pos_m[1], p.LINK_FRAME,
                                 physicsClientId=cid)
            if force_x_n != 0.0:  # through the centre of mass: no torque
                p.applyExternalForce(body, _BODY_LINK, [force_x_n, 0.0, 0.0], com_world,
                                     p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
        return StepResult(state=self.state(), applied_u=applied, clipped=clipped, a_w=a_w,
                          a_w_deterministic=a_w_det, mass_kg=mass_kg, t_s=t_s, step=step)

    # --- the simulator protocol (t2s_sim.protocol) -------------------------------------------
    #: Physics rate of the planar protocol (the node's ``physics_rate_hz`` NaN).
    DEFAULT_PHYSICS_RATE_HZ = 250.0

    @classmethod
    def from_node_params(cls, p: dict, config: SimConfig, rng: np.random.Generator) -> Simulator:
        """The planar simulator of the node parameters ``p``: ``thrust_min_n``, ``thrust_max_n``
        (N, resolved), ``disturbance``, ``protocol`` and the magnitudes ``amplitude``,
        ``period_s``, ``slope``, ``noise_std`` (NaN: the protocol's); the disturbance noise is
        drawn from ``rng``.
        """
        plant = PlantParams(thrust_min_n=float(p['thrust_min_n']),
                            thrust_max_n=float(p['thrust_max_n']))
        overrides = {k: (None if math.isnan(p[k]) else p[k])
                     for k in ('amplitude', 'period_s', 'slope', 'noise_std')}
        dist_cfg = make_disturbance_config(p['disturbance'], p['protocol'], **overrides)
        return cls(config, plant, Disturbance(dist_cfg, rng))

    @classmethod
    def for_episode(cls, plant, disturbance: DisturbanceConfig, config: SimConfig,
                    rng: np.random.Generator) -> Simulator:
        """The planar simulator of one episode of the ROS-free loop: the parameters of ``plant`` (a
        :class:`~t2s_common.plants.planar.PlanarPlant`) under ``disturbance``, its noise drawn from
        ``rng``.
        """
        return cls(config, plant.params, Disturbance(disturbance, rng))

    @property
    def u_hover(self) -> np.ndarray:
        """Hover thrust of the nominal mass on both sides, (2,)."""
        return np.full(NU, self._params.hover_thrust_n)

    @property
    def measurement_delay_steps(self) -> int:
        """The state is measured without delay: 0."""
        return 0

    @property
    def oracle_announcement(self) -> dict[str, Any]:
        """Nothing: the planar oracle's truth is the disturbance the parameters describe."""
        return {}

    def measured_state(self) -> np.ndarray:
        """What the controller gets: the true state (no sensor model), (6,)."""
        return self.state()

    def _set_mass(self, mass_kg: float) -> None:
        """Set the body's mass; its inertia stays the plant's (PyBullet zeroes it on a mass change,
        so it is set again after).
        """
        cid = self._client
        p.changeDynamics(self._body, _BODY_LINK, mass=mass_kg, physicsClientId=cid)
        p.changeDynamics(self._body, _BODY_LINK,
                         localInertiaDiagonal=[_IXX_KGM2, self._params.iyy_kgm2, _IZZ_KGM2],
                         physicsClientId=cid)
        self._mass_kg = mass_kg
