"""The summary of one recorded run (ROS-free): tracking error, solve times, learner updates.

:func:`summarize` turns an :class:`~t2s_tools.bag.reader.Episode` into JSON-serialisable numbers,
named as in ``run_stack.py --json`` where both report a figure (``mean_error`` in metres).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from t2s_tools.bag import metrics
from t2s_tools.bag.reader import Episode


def _finite(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[np.isfinite(values)]


def _none_if_nan(value: float) -> float | None:
    return None if math.isnan(value) else value


def _last(diagnostics: dict[str, np.ndarray], key: str) -> str | None:
    """The last recorded value of ``key`` as text (None: never recorded)."""
    values = [v for v in diagnostics.get(key, []) if v is not None and v == v]
    return str(values[-1]) if values else None


def losses_by_set(ep: Episode) -> dict[str, dict[str, np.ndarray]]:
    """``{set: {'step': (k,) sample steps, 'loss': (k,) losses}}`` from the learner diagnostics."""
    learner = ep.learner
    if 'loss' not in learner:
        return {}
    loss = np.asarray(learner['loss'], dtype=float)
    sets = learner.get('set', np.array(['all'] * loss.size, dtype=object))
    step = np.asarray(learner.get('step', np.arange(loss.size)), dtype=float)
    out = {}
    for name in sorted({str(s) for s in sets}):
        mask = np.array([str(s) == name for s in sets])
        out[name] = {'step': step[mask], 'loss': loss[mask]}
    return out


def summarize(ep: Episode) -> dict[str, Any]:
    """ē (``mean_error``, m) and the time-mean SO(3) attitude error (``mean_attitude_error_rad``)
    of the true states (:mod:`t2s_tools.bag.metrics`), step and message counts, solve-time
    statistics (ms), updates and losses per set.
    """
    solve = _finite(ep.mpc.get('solve_ms', np.array([])))
    losses = losses_by_set(ep)
    return {
        'plant': ep.plant_name,
        'task': ep.task,
        'mean_error': ep.mean_error,
        'mean_attitude_error_rad': _none_if_nan(ep.mean_attitude_error),   # None: no task recorded
        'thrust_rate_rms': _none_if_nan(ep.thrust_rate_rms),
        'reason': _last(ep.sim, 'reason'),
        **metrics.safety_counts({k: v[-1] for k, v in ep.mpc.items() if len(v)}),
        'state_topic': ep.state_topic,
        'n_steps': ep.n_steps,
        'n_states': int(ep.states.shape[0]),
        'n_commands': int(ep.commands.shape[0]),
        'solve_ms': {
            'count': int(solve.size),
            'median': float(np.median(solve)) if solve.size else None,
            'p99': float(np.percentile(solve, 99)) if solve.size else None,
            'max': float(solve.max()) if solve.size else None,
        },
        'weight_messages': dict(ep.weight_counts),
        'updates': {name: int(d['loss'].size) for name, d in losses.items()},
        'losses': {name: {
            'first': float(d['loss'][0]) if d['loss'].size else None,
            'last': float(d['loss'][-1]) if d['loss'].size else None,
            'mean': float(np.nanmean(d['loss'])) if d['loss'].size else None,
        } for name, d in losses.items()},
        'topic_counts': dict(ep.topic_counts),
    }
