"""The learner core of a method: its trainer's (:attr:`MethodConfig.trainer`), the same verbs.

:class:`~t2s_learner.learner.Learner` (gradient steps on the network) or
:class:`~t2s_learner.stgp_learner.StgpLearner` (its GP's posterior mean, which builds on the
former's configuration and updates).
"""
from __future__ import annotations

from t2s_common.plants import PlantLike
from t2s_learner.learner import Learner, LearnerConfig
from t2s_learner.stgp_learner import StgpLearner


def make_learner(config: LearnerConfig, plant: PlantLike = None) -> Learner | StgpLearner:
    """The learner core of ``config.method`` for ``plant`` (None: the planar plant)."""
    if config.method.trainer == 'stgp':
        return StgpLearner(config, plant)
    return Learner(config, plant)
