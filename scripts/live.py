#!/usr/bin/env python3
"""Serve the running stack's topics to Foxglove / Lichtblick over WebSocket (t2s_tools.live.bridge).

    live.py [--port 8765] [--host 127.0.0.1] [--max-rate [TOPIC=]HZ ...] [--use-sim-time]
            [--domain-id N]

Open ws://localhost:8765 in Foxglove or Lichtblick ("Open connection", Foxglove WebSocket) and
import docs/foxglove/t2s.json as the layout. SIGINT/SIGTERM stop it.
"""
import os
import sys

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from t2s_tools.live.bridge import main  # noqa: E402

if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
