#!/usr/bin/env python3
"""Start the viewer markers node (vehicle and wind markers; t2s_tools.nodes.viz_node)."""
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.nodes.viz_node import main  # noqa: E402

if __name__ == '__main__':
    raise SystemExit(main(sys.argv))
