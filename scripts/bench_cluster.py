#!/usr/bin/env python3
"""Episodes per minute of run_experiment.py locally (--jobs 1/2) and on a one- and a two-node Ray
cluster on this machine, and the per-task cost of Ray (:mod:`t2s_tools.experiments.throughput`).

    python scripts/bench_cluster.py --json
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.experiments.throughput import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main())
