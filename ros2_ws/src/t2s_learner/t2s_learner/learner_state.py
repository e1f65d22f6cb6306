"""What every trainer of a learned method holds and shows the learner node (ROS-free): its
settings, the plant, the published network's spec, the sample buffer and the version of each
parameter set. :class:`~t2s_learner.learner.Learner` (the gradient schedules) and
:class:`~t2s_learner.stgp_learner.StgpLearner` (the Kalman-updated GP) build on it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from t2s_common.core.network import NetworkSpec
from t2s_common.plants import Plant
from t2s_learner.buffers import SampleBuffer

if TYPE_CHECKING:
    from t2s_learner.learner import LearnerConfig


class LearnerState:
    """The accessors shared by the trainers; a subclass sets the attributes in its ``__init__``."""

    _config: LearnerConfig
    _plant: Plant
    _spec: NetworkSpec
    _buffer: SampleBuffer
    _versions: dict[str, int]

    @property
    def config(self) -> LearnerConfig:
        return self._config

    @property
    def spec(self) -> NetworkSpec:
        return self._spec

    @property
    def plant(self) -> Plant:
        return self._plant

    @property
    def buffer(self) -> SampleBuffer:
        return self._buffer

    @property
    def n_samples(self) -> int:
        """Number of samples added so far (the next sample's index)."""
        return self._buffer.n_added

    @property
    def versions(self) -> dict[str, int]:
        """Current version of each parameter set (0: the initial weights)."""
        return dict(self._versions)
