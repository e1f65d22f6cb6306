#!/usr/bin/env python3
r"""Sweep method overrides × conditions × seeds through the reference loop or the stack, locally or
on a Ray cluster; one table ranked by the mean captured share.

    python scripts/sweep.py --methods t2s --set schedules.fast.iterations=5,10,20 --seeds 42-44
    python scripts/sweep.py --methods t2s neural --through stack --backend ray --address auto

The sweep is :mod:`t2s_tools.experiments.sweep` (``--help`` for every option).
"""
from __future__ import annotations

import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.experiments.sweep import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main())
