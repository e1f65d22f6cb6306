"""The episode metrics of every plant (ROS-free): position error and SO(3) attitude error.

The live episode monitor (``run_stack.py --json``) and the recorded-log analysis
(``analyze.py``) both call these functions on the same arrays in the same order, so their numbers
are equal to the bit:

* ``mean_error`` - time mean of the position error ``plant.tracking_error`` (m) over the steps that
  have both a state and a position reference (``/t2s/reference``, paired by stamp);
* ``mean_attitude_error_rad`` - time mean of the geodesic angle on SO(3) between the attitude and
  the task's reference attitude at the same time (``plant.attitude_error``, rad);
* ``thrust_rate_rms`` - root mean square, over the steps and the inputs, of the step-to-step
  change of the applied command divided by the hover command (``plant.u_hover``): how much the
  commands chatter (0.15: each rotor's thrust jumps by about 15 % of hover every step).

The state is the true one (``/t2s/sim/ground_truth``) where it was published, else the state topic
(logs from before the ground-truth topic; for the planar plant both carry the same state).
"""
from __future__ import annotations

import math

import numpy as np

#: The controller's safety counts (``/t2s/mpc/diagnostics``, cumulative over the episode) that
#: every summary carries: updates the safety gate refused, switches to the nominal model and the
#: control steps flown on it (the residual off), degradations of the flight (with the fallback
#: disabled too) and failed solves (the safe command used).
SAFETY_COUNTS = ('gate_refusals', 'fallbacks', 'fallback_steps', 'degradations', 'failed_solves')


def safety_counts(last: dict) -> dict[str, int | None]:
    """The :data:`SAFETY_COUNTS` of the latest controller diagnostics ``last`` (key -> value);
    None for a count it does not carry (a log of a controller without it), never a guessed 0.
    """
    out: dict[str, int | None] = {}
    for key in SAFETY_COUNTS:
        try:
            value = float(last[key])
        except (KeyError, TypeError, ValueError):
            value = math.nan
        out[key] = int(value) if math.isfinite(value) else None
    return out


def reference_rows(plant, positions: np.ndarray) -> np.ndarray:
    """Position references (n, len(position_idx)) as state rows (n, nx), NaN off the position."""
    pos = np.asarray(positions, dtype=float).reshape(-1, len(plant.position_idx))
    rows = np.full((pos.shape[0], plant.nx), np.nan)
    rows[:, list(plant.position_idx)] = pos
    return rows


def position_errors(plant, states: np.ndarray, ref_positions: np.ndarray) -> np.ndarray:
    """Position error (m) per row of states (n, nx) and position references (n, k), shape (n,)."""
    states = np.asarray(states, dtype=float).reshape(-1, plant.nx)
    return plant.tracking_error(states, reference_rows(plant, ref_positions))


def mean_error(plant, states: np.ndarray, ref_positions: np.ndarray) -> float:
    """Time mean of :func:`position_errors` (NaN for no rows)."""
    if len(states) == 0:
        return math.nan
    return float(np.mean(position_errors(plant, states, ref_positions)))


def attitude_errors(plant, task: str, stamps_s: np.ndarray, states: np.ndarray) -> np.ndarray:
    """SO(3) attitude error (rad) of each state (n, nx) against the task's reference attitude at
    its stamp (s), shape (n,).
    """
    states = np.asarray(states, dtype=float).reshape(-1, plant.nx)
    if states.shape[0] == 0:
        return np.zeros(0)
    refs = plant.reference(task).states(np.asarray(stamps_s, dtype=float))
    return np.asarray(plant.attitude_error(states, refs), dtype=float)


def mean_attitude_error(plant, task: str | None, stamps_s: np.ndarray,
                        states: np.ndarray) -> float:
    """Time mean of :func:`attitude_errors` (NaN without rows or without a task)."""
    if task is None or len(states) == 0:
        return math.nan
    return float(np.mean(attitude_errors(plant, task, stamps_s, states)))


def thrust_rate_rms(commands: np.ndarray, u_hover: np.ndarray) -> float:
    """RMS of the step-to-step change of ``commands`` (n, nu) over ``u_hover`` (nu,) (NaN for
    fewer than two rows).
    """
    u = np.asarray(commands, dtype=float)
    if u.ndim != 2 or u.shape[0] < 2:
        return math.nan
    return float(np.sqrt(np.mean((np.diff(u, axis=0) / np.asarray(u_hover, dtype=float)) ** 2)))


__all__ = ['attitude_errors', 'mean_attitude_error', 'mean_error', 'position_errors',
           'reference_rows', 'thrust_rate_rms']
