#!/usr/bin/env python3
"""Check the claims, cell by cell, on the tables run_experiment.py wrote (no ROS, reads JSON only).

    python scripts/check_claims.py                 # results/*.json -> results/claims.{md,json}
    python scripts/check_claims.py --out results --json

Every table whose results exist is checked: the paper's tables (``table{1,2,3,payload}.json``), the
3D quadrotor's (``quad3d_wind.json``, ``quad3d_wind_none.json``, ``quad3d_wind_realtime.json``) and
the methods table's parts (``methods_planar.json``, ``methods_quad3d.json``,
``methods_quad3d_realtime.json``), one section per plant in ``claims.md``. A claim whose cells are
incomplete is reported as such, never as holding.

Exit status 0 whatever the outcome (a failed claim is a finding, not an error); 2 when no table
exists.
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.experiments.claims import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main())
