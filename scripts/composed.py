#!/usr/bin/env python3
"""Start several of the stack's nodes in one process (composition), without the launch system.

`python scripts/composed.py --nodes controller,learner,sim --ros-args --params-file F ...`;
see t2s_tools/nodes/composed.py.
"""
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.nodes.composed import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main(sys.argv))
