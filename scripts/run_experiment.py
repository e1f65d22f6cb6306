#!/usr/bin/env python3
"""Reproduce the paper's tables through the three-node stack, on this machine or a Ray cluster.

    python scripts/run_experiment.py --table all --jobs 2            # both protocols, seeds 42-51
    python scripts/run_experiment.py --table 1 --protocol scaled --seeds 42-44
    python scripts/run_experiment.py --table all --backend ray --address auto   # docs/cluster.md
    python scripts/run_experiment.py --plant quad3d --table wind --jobs 2      # the 3D wind table
    python scripts/run_experiment.py --plant quad3d --table methods --jobs 2   # every method, 3D

The runner is :mod:`t2s_tools.experiments.runner` (``--help`` for every option).
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.experiments.cli import run_experiment_main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(run_experiment_main())
