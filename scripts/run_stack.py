#!/usr/bin/env python3
"""Run episodes through the real nodes: simulator, controller, learner (learned methods only),
recorder; print one summary line per episode (JSON with ``--json``).

The node processes start once and are driven through their lifecycle services, one
configure/activate/deactivate/cleanup cycle per episode (t2s_tools/stack/runner.py). The arguments
are validated with the nodes' own parameter tables before anything is spawned (exit status 2
naming the parameter). Ctrl-C (SIGINT) or SIGTERM stops every node - the recorder last, so its
log is finished - and exits with status 130; a node that dies ends the run with its log's tail.

``--seeds 42-44`` (or ``42,43,44``) runs those episodes one after the other on the same node
processes, each with its own log (``--record`` may contain ``{seed}``; default
``<log-dir>/run-s{seed}.mcap``) and summary line (plus ``episode_index``); the numbers are those
of ``--seed`` runs of the same seeds. A node that dies, a transition that fails or an episode that
times out fails the remaining episodes of the batch (a line each with ``"reason": "batch_failed"``),
every node is stopped and the exit status is 1.

``--plant quad3d`` flies the 3D quadrotor (tasks hover, circle, figure8; ``--disturbance`` is then
the wind scenario none, mwi, tii, combined or strong); every node follows the simulator's announcement.
The JSON has ``mean_error`` (time-mean position error, m) and ``mean_attitude_error_rad``
(time-mean SO(3) attitude error), both from the true states, as ``analyze.py`` computes them.

Example::

    python scripts/run_stack.py --method t2s --task stabilization --disturbance periodic --seed 42 --json
    python scripts/run_stack.py --method t2s --seeds 42-44 --json
    python scripts/run_stack.py --plant quad3d --method nominal --task circle --disturbance combined --seed 42 --json
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.stack.cli import main as _main  # noqa: E402
from t2s_tools.stack.cli import parse_args, print_summary  # noqa: E402,F401
from t2s_tools.stack.episode_params import node_params  # noqa: E402,F401
from t2s_tools.stack.runner import run, run_batch  # noqa: E402,F401


def main(argv: list[str] | None = None) -> int:
    return _main(argv, __doc__)


if __name__ == '__main__':
    raise SystemExit(main())
