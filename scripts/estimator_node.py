#!/usr/bin/env python3
"""Start the estimator node without the launch system; arguments (e.g. `--ros-args -p k:=v`) pass through.

Equivalent to `ros2 run t2s_controller estimator_node` in a colcon workspace.
"""
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_controller.estimator_node import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main(sys.argv))
