"""The planar quadrotor as the MPC's model (:class:`~t2s_controller.mpc.MpcModel`), ROS-free.

State ``[x, vx, z, vz, phi, vphi]``, input ``[T1, T2]`` (:mod:`t2s_common.core.model`). Per-stage
parameters ``p = [a_w (m/s^2), mass (kg)]``: ``[0, m]`` for every method but the oracle, which
gets the true deterministic disturbance and mass at each stage time. The residual ``r`` (3) is
added to ``[ddx, ddz, ddphi]`` (:data:`~t2s_common.core.model.VEL_IDX`).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from t2s_common.core.model import NU, NX, VEL_IDX, InputIdx, PlantParams, StateIdx
from t2s_controller.mpc import MpcModel

#: Per-stage plant parameters p_k = [a_w (m/s^2), mass (kg)].
NP_STAGE = 2
#: Number of residual outputs (the accelerations of VEL_IDX).
NR = len(VEL_IDX)


def planar_dynamics(plant: PlantParams) -> ca.Function:
    """CasADi ``f(x[6], u[2], p[2], r[3]) -> xdot[6]``: the nominal dynamics with a_w = p[0],
    mass = p[1], plus the residual r on [ddx, ddz, ddphi].
    """
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    p = ca.SX.sym('p', NP_STAGE)
    r = ca.SX.sym('r', NR)
    thrust = u[InputIdx.T1] + u[InputIdx.T2]
    phi = x[StateIdx.PHI]
    acc = [
        ca.sin(phi) * thrust / p[1] + p[0],
        ca.cos(phi) * thrust / p[1] - plant.gravity_mps2,
        (u[InputIdx.T2] - u[InputIdx.T1]) * plant.moment_arm_m / plant.iyy_kgm2,
    ]
    xdot = [None] * NX
    xdot[StateIdx.X] = x[StateIdx.VX]
    xdot[StateIdx.Z] = x[StateIdx.VZ]
    xdot[StateIdx.PHI] = x[StateIdx.VPHI]
    for i, idx in enumerate(VEL_IDX):
        xdot[idx] = acc[i] + r[i]
    return ca.Function('f', [x, u, p, r], [ca.vertcat(*xdot)], ['x', 'u', 'p', 'r'], ['xdot'])


def planar_model(plant: PlantParams) -> MpcModel:
    """The MPC's model of ``plant``: hover thrust on both sides as the safe command."""
    u_min, u_max = np.asarray(plant.u_min, float), np.asarray(plant.u_max, float)
    return MpcModel(dynamics=planar_dynamics(plant), u_min=u_min, u_max=u_max,
                    u_safe=np.clip(np.full(NU, plant.hover_thrust_n), u_min, u_max),
                    stage_params=np.array([0.0, plant.mass_kg]))

