"""The registered plants: :func:`get_plant` by name, :func:`as_plant` for anything of
:data:`PlantLike`, and the plant contract of :mod:`t2s_common.plants.base` (:class:`Plant`,
:class:`TaskReference`, the stack's one RK4 :func:`rk4_interval`, :func:`discretize`).

Registered plants (:data:`PLANTS`): ``planar`` (:mod:`t2s_common.plants.planar` and its
``planar_*`` modules) and ``quad3d`` (:mod:`t2s_common.plants.quad3d`, ``quad3d_*``);
:func:`as_plant` takes a plant, a name, the planar
:class:`~t2s_common.plants.planar_model.PlantParams` or None (planar).
"""
from __future__ import annotations

from t2s_common.plants.base import Plant, TaskReference, discretize, rk4_expression, rk4_interval
from t2s_common.plants.planar import PlanarPlant
from t2s_common.plants.planar_model import PlantParams
from t2s_common.plants.quad3d import Quad3dPlant

__all__ = ['PLANTS', 'Plant', 'PlantLike', 'TaskReference', 'as_plant', 'discretize', 'get_plant',
           'rk4_expression', 'rk4_interval']

#: Names of the registered plants; ``planar`` is the default of the stack.
PLANTS: tuple[str, ...] = ('planar', 'quad3d')


def get_plant(name: str) -> Plant:
    """The registered plant ``name`` with its default parameters.

    Raises:
        ValueError: ``name`` not in :data:`PLANTS`.
    """
    if name == 'planar':
        return PlanarPlant()
    if name == 'quad3d':
        return Quad3dPlant()
    raise ValueError(f'plant must be one of {PLANTS}, got {name!r}')


#: What :func:`as_plant` takes where a plant is expected (the controller, the learner, the loop).
PlantLike = Plant | PlantParams | str | None


def as_plant(plant: PlantLike) -> Plant:
    """``plant`` as a :class:`Plant`: a plant as it is, a registered name (:func:`get_plant`), the
    planar quadrotor's :class:`~t2s_common.plants.planar_model.PlantParams` as the planar plant
    with those parameters, None as the default planar plant.
    """
    if plant is None:
        return get_plant('planar')
    if isinstance(plant, str):
        return get_plant(plant)
    if isinstance(plant, PlantParams):
        return PlanarPlant(params=plant)
    return plant
