"""Sample storage of the learner: the ring buffer of the latest samples and the reservoir of older
ones, with the batch draws of the update schedules (:data:`t2s_common.core.methods.BATCH_MODES`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Batch:
    """Samples taken from a :class:`SampleBuffer` (row j is one sample)."""

    indices: np.ndarray
    """Global sample indices i, shape (n,)."""
    x: np.ndarray
    """States x_i, shape (n, nx)."""
    u: np.ndarray
    """Inputs u_i, shape (n, nu)."""
    t_s: np.ndarray
    """Sample times t_i (s), shape (n,)."""
    target: np.ndarray
    """Residual targets, shape (n, n_target)."""

    def __len__(self) -> int:
        return int(self.indices.size)


class SampleBuffer:
    """Ring buffer of the latest ``capacity`` samples (x, u, t, target) in preallocated arrays.

    ``nx``, ``nu``, ``n_target``: sample sizes (the plant's ``nx``, ``nu`` and
    ``len(residual_idx)``).
    """

    def __init__(self, capacity: int = 5000, *, nx: int, nu: int, n_target: int) -> None:
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ValueError(f'buffer capacity must be an integer >= 1, got {capacity!r}')
        self._capacity = int(capacity)
        self._x = np.zeros((self._capacity, nx))
        self._u = np.zeros((self._capacity, nu))
        self._t = np.zeros(self._capacity)
        self._target = np.zeros((self._capacity, n_target))
        self._n_added = 0

    @property
    def capacity(self) -> int:
        """Maximum number of samples kept."""
        return self._capacity

    @property
    def n_added(self) -> int:
        """Number of samples ever added (the next sample's global index)."""
        return self._n_added

    def __len__(self) -> int:
        return min(self._n_added, self._capacity)

    def add(self, x: np.ndarray, u: np.ndarray, t_s: float, target: np.ndarray) -> int:
        """Store one sample, overwriting the oldest when full; returns its global index."""
        k = self._n_added % self._capacity
        self._x[k] = x
        self._u[k] = u
        self._t[k] = t_s
        self._target[k] = target
        self._n_added += 1
        return self._n_added - 1

    def get(self, indices: np.ndarray) -> Batch:
        """Samples with the given global indices (each must still be in the buffer)."""
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        first = self._n_added - len(self)
        if indices.size and (indices.min() < first or indices.max() >= self._n_added):
            raise IndexError(f'sample indices must be in [{first}, {self._n_added}), '
                             f'got [{indices.min()}, {indices.max()}]')
        k = indices % self._capacity
        return Batch(indices, self._x[k].copy(), self._u[k].copy(), self._t[k].copy(), self._target[k].copy())

    def latest(self, n: int) -> Batch:
        """The newest ``min(n, len)`` samples, oldest first."""
        n = min(int(n), len(self))
        return self.get(np.arange(self._n_added - n, self._n_added))

    def sample_uniform(self, n: int, rng: np.random.Generator, recent_fraction: float = 0.0) -> Batch:
        """``min(n, len)`` distinct samples drawn uniformly without replacement (in draw order).

        With ``recent_fraction`` > 0, the first ``int(n * recent_fraction)`` rows are the newest
        samples (oldest first) and the rest are drawn uniformly without replacement from the older
        ones.
        """
        n = min(int(n), len(self))
        k = int(n * float(recent_fraction))
        older = len(self) - k
        offsets = rng.choice(older, size=min(n - k, older), replace=False)
        first = self._n_added - len(self)
        if k == 0:
            return self.get(first + offsets)
        return self.get(np.concatenate([np.arange(self._n_added - k, self._n_added), first + offsets]))

    def sample_fifo_reservoir(self, n: int, rng: np.random.Generator, fifo_size: int,
                              reservoir: Reservoir) -> Batch:
        """A batch half from the FIFO, half from ``reservoir``: ``min(n // 2, len(reservoir))``
        samples drawn without replacement from the reservoir, then up to ``n`` in all drawn without
        replacement from the newest ``fifo_size`` samples (the FIFO rows first, in draw order).
        While the reservoir holds fewer than ``n // 2`` samples the FIFO gives the rest.
        """
        n = int(n)
        n_fifo_all = min(int(fifo_size), len(self))
        n_res = min(n // 2, len(reservoir))
        offsets = rng.choice(n_fifo_all, size=min(n - n_res, n_fifo_all), replace=False)
        fifo = self.get(self._n_added - n_fifo_all + offsets)
        if n_res == 0:
            return fifo
        old = reservoir.sample(n_res, rng)
        return Batch(np.concatenate([fifo.indices, old.indices]), np.concatenate([fifo.x, old.x]),
                     np.concatenate([fifo.u, old.u]), np.concatenate([fifo.t_s, old.t_s]),
                     np.concatenate([fifo.target, old.target]))


class Reservoir:
    """A uniform random subset of fixed size of a stream of samples (reservoir sampling).

    The j-th sample offered (j = 0, 1, ...) fills slot j while there is room; after that it
    replaces a uniformly chosen slot with probability ``capacity / (j + 1)``. After n offers every
    one of them is in the reservoir with the same probability ``min(1, capacity / n)``. The
    learner offers each sample as it leaves the FIFO of the ``fifo_reservoir`` batches, so the
    reservoir is an unbiased memory of all older data (not only what the ring buffer still holds).

    Args:
        capacity: number of samples kept (>= 1).
        rng: the generator of the replacement draws (one draw per offer once full).
        nx, nu, n_target: sample sizes (the plant's ``nx``, ``nu`` and ``len(residual_idx)``).
    """

    def __init__(self, capacity: int, rng: np.random.Generator, *, nx: int, nu: int,
                 n_target: int) -> None:
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ValueError(f'reservoir capacity must be an integer >= 1, got {capacity!r}')
        self._capacity = int(capacity)
        self._rng = rng
        self._index = np.zeros(self._capacity, dtype=np.int64)
        self._x = np.zeros((self._capacity, nx))
        self._u = np.zeros((self._capacity, nu))
        self._t = np.zeros(self._capacity)
        self._target = np.zeros((self._capacity, n_target))
        self._n_seen = 0

    @property
    def capacity(self) -> int:
        """Maximum number of samples kept."""
        return self._capacity

    @property
    def n_seen(self) -> int:
        """Number of samples offered so far."""
        return self._n_seen

    def __len__(self) -> int:
        return min(self._n_seen, self._capacity)

    def offer(self, index: int, x: np.ndarray, u: np.ndarray, t_s: float, target: np.ndarray) -> bool:
        """Offer sample ``index`` (its global index and data); returns whether it was kept."""
        j = self._n_seen
        self._n_seen += 1
        if j < self._capacity:
            slot = j
        else:
            slot = int(self._rng.integers(0, j + 1))
            if slot >= self._capacity:
                return False
        self._index[slot] = index
        self._x[slot] = x
        self._u[slot] = u
        self._t[slot] = t_s
        self._target[slot] = target
        return True

    def indices(self) -> np.ndarray:
        """Global indices of the samples kept, shape (len,) (slot order)."""
        return self._index[:len(self)].copy()

    def sample(self, n: int, rng: np.random.Generator) -> Batch:
        """``min(n, len)`` distinct kept samples drawn uniformly without replacement."""
        k = rng.choice(len(self), size=min(int(n), len(self)), replace=False)
        return Batch(self._index[k].copy(), self._x[k].copy(), self._u[k].copy(), self._t[k].copy(),
                     self._target[k].copy())
