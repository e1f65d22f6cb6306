"""An event trace of a node's loop, for finding out why a realtime deadline was missed.

With ``T2S_TRACE_DIR=dir`` in the environment, a node marks its loop's events (a state taken, a
solve done, a command published or received, a tick) with ``CLOCK_MONOTONIC`` nanoseconds, which
all processes of a machine share, and writes them at the end of the episode to
``dir/<node>-<pid>-<episode>.json``: ``{"node": name, "events": [[t_ns, event, step], ...]}``.
``scripts/trace_misses.py`` merges the files of one run and shows what happened around every
late step. Without the variable, :meth:`EventTrace.mark` returns at once (a cost of ~0.1 us).
"""
from __future__ import annotations

import itertools
import json
import os
import time

#: Environment variable naming the trace directory.
TRACE_ENV = 'T2S_TRACE_DIR'
_EPISODES = itertools.count()


class EventTrace:
    """Per-node event list (see the module docstring); ``directory`` None reads ``T2S_TRACE_DIR``."""

    def __init__(self, node: str, directory: str | None = None) -> None:
        self.node = node
        self.directory = directory if directory is not None else os.environ.get(TRACE_ENV) or None
        self.enabled = self.directory is not None
        self.events: list[tuple[int, str, int]] = []

    def mark(self, event: str, step: int) -> None:
        """Record ``event`` of control step ``step`` at the current monotonic time."""
        if self.enabled:
            self.events.append((time.monotonic_ns(), event, int(step)))

    def write(self) -> str | None:
        """Write the events (once); returns the file written, or None when disabled or empty."""
        if not self.enabled or not self.events:
            return None
        os.makedirs(self.directory, exist_ok=True)
        path = os.path.join(self.directory, f'{self.node}-{os.getpid()}-{next(_EPISODES)}.json')
        with open(path, 'w') as f:
            json.dump({'node': self.node, 'events': self.events}, f)
        self.events = []
        return path
