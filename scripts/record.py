#!/usr/bin/env python3
"""Record the stack's topics to a rosbag2-layout MCAP file (see t2s_tools.nodes.recorder_node).

    record.py [-o OUT.mcap] [--all | --topics T ...] [--duration S] [--json] [--domain-id N]

SIGINT/SIGTERM finish the file and print per-topic message counts.
"""
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.nodes.recorder_node import main  # noqa: E402

if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
