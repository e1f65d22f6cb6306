"""The planar quadrotor's MPC model by its physical parameters (ROS-free).

The dynamics are those of the plant module (:func:`t2s_common.plants.planar_model.continuous_dynamics`);
this module only keeps the shorthand of building the model from :class:`PlantParams`.
"""
from __future__ import annotations

from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_model import PlantParams
from t2s_controller.mpc import MpcModel, mpc_model


def planar_model(plant: PlantParams) -> MpcModel:
    """The MPC's model of the planar quadrotor with the parameters ``plant``
    (:func:`t2s_controller.mpc.mpc_model` of :class:`PlanarPlant`): hover thrust on both sides as
    the safe command.
    """
    return mpc_model(PlanarPlant(params=plant))
