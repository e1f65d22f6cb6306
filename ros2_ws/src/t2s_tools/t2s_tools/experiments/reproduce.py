"""Re-run a fresh controller on a recorded log and compare its commands with the recorded ones.

The controller is rebuilt from the recorded ``/t2s/mpc/config`` (the node's parameters) with the
same code the node uses (:func:`t2s_controller.factory.controller_from_params`). It is fed the
recorded states in order and, before step k, every recorded weight set trained through a step < k
(the lockstep semantics of Algorithm 1). A controller that still produces the same plan gives the
same commands bit for bit; ``max_abs_diff_n`` says how far a changed one drifted.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from t2s_common.core import topics as T
from t2s_common.core.weights import WeightSet
from t2s_common.plants import get_plant
from t2s_controller.factory import controller_from_params
from t2s_tools.bag.reader import episode_announcement, odometry_to_state, read_messages, stamp_ns


@dataclass(frozen=True)
class ReproduceResult:
    """Comparison of recorded and reproduced commands."""

    steps: int
    max_abs_diff_n: float
    first_mismatch_step: int | None
    weight_sets_applied: int
    method: str

    def ok(self, tol_n: float = 1e-9) -> bool:
        """Whether every reproduced command is within ``tol_n`` of the recorded one."""
        return self.steps > 0 and self.max_abs_diff_n <= tol_n


def _weight_set(msg) -> WeightSet:
    dims = [(d.label, int(d.size), int(d.stride)) for d in msg.layout.dim]
    return WeightSet.from_layout(dims, np.asarray(msg.data, dtype=np.float32))


def reproduce(path: str | Path, tol_n: float = 1e-9, max_steps: int | None = None,
              plant: str | None = None) -> ReproduceResult:
    """Feed the log's states and weights to a fresh controller; compare commands (N).

    ``plant``: the plant of the log (default: the recorded controller configuration's, else the
    recorded episode announcement's, else planar); it is handed to the controller's parameters.
    """
    msgs = read_messages(path, [T.MPC_CONFIG, T.STATE, T.CMD, T.WEIGHTS_FAST, T.WEIGHTS_SLOW,
                                T.EPISODE])
    if not msgs.get(T.MPC_CONFIG):
        raise ValueError(f'{path}: no {T.MPC_CONFIG} message: cannot rebuild the controller')
    params = json.loads(msgs[T.MPC_CONFIG][0].msg.data)
    params = {k: (float('nan') if v is None else v) for k, v in params.items()}
    plant = (plant or params.get('plant') or episode_announcement(msgs.get(T.EPISODE, [])).get('plant')
             or 'planar')
    params['plant'] = plant
    plant_obj = get_plant(plant)
    controller = controller_from_params(params)
    period_ns = int(round(1e9 / params['control_rate_hz']))

    states: dict[int, np.ndarray] = {}
    for lm in msgs.get(T.STATE, []):
        states.setdefault(stamp_ns(lm.msg.header.stamp), odometry_to_state(lm.msg, plant_obj))
    commands: dict[int, np.ndarray] = {}
    for lm in msgs.get(T.CMD, []):
        commands.setdefault(stamp_ns(lm.msg.header.stamp), np.asarray(lm.msg.effort, dtype=float))
    weights = [(lm.log_time_ns, _weight_set(lm.msg))
               for topic in (T.WEIGHTS_FAST, T.WEIGHTS_SLOW) for lm in msgs.get(topic, [])]
    weights = [ws for _, ws in sorted(weights, key=lambda item: (item[1].step, item[0]))]

    steps = sorted(s for s in commands if s in states)
    if max_steps is not None:
        steps = steps[:max_steps]
    max_diff, first_bad, applied, w = 0.0, None, 0, 0
    for stamp in steps:
        k = stamp // period_ns
        while w < len(weights) and weights[w].step < k:
            if controller.offer(weights[w]) is None:
                applied += 1
            w += 1
        result, _ = controller.solve(states[stamp], stamp * 1e-9)
        diff = float(np.max(np.abs(result.u - commands[stamp])))
        max_diff = max(max_diff, diff)
        if first_bad is None and diff > tol_n:
            first_bad = int(k)
    return ReproduceResult(steps=len(steps), max_abs_diff_n=max_diff, first_mismatch_step=first_bad,
                           weight_sets_applied=applied, method=params['method'])
