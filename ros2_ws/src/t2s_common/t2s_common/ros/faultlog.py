"""Logging bad inputs: every kind once right away, then at most once per period with a count.

A node that rejects a message says why in one log line. A stream of bad messages must not flood
the log, but one kind of fault must not hide another either (rclpy's ``throttle_duration_sec`` is
per call site). :class:`FaultLog` keys the throttle by the reason with its numbers and quoted text
masked, so "stamp 40000000 ns is older than ..." and "stamp 60000000 ns is older than ..." are one
kind and "state contains NaN or Inf" another.
"""
from __future__ import annotations

import re
import time
from typing import Callable

#: What varies within one kind of fault: numbers and quoted text (names, labels, frame ids).
_VARIABLE = re.compile(r"\d+|'[^']*'|\"[^\"]*\"")
#: Kinds remembered at most (a flood of distinct kinds starts the bookkeeping over).
_MAX_KINDS = 256


class FaultLog:
    """Per-kind throttled fault messages on an rclpy logger.

    Args:
        logger: the node's logger (``node.get_logger()``).
        period_s: shortest time between two lines of one kind.
        clock: monotonic time source (s), replaceable in tests.
    """

    def __init__(self, logger, period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._logger = logger
        self._period_s = period_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def report(self, message: str, level: str = 'warning') -> bool:
        """Log ``message`` (``level``: error, warning or info) unless a line of its kind went out
        less than ``period_s`` ago.

        Returns whether it was logged.
        """
        kind = level + ':' + _VARIABLE.sub('#', message)
        now = self._clock()
        last = self._last.get(kind)
        if last is not None and now - last < self._period_s:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False
        if last is None and len(self._last) >= _MAX_KINDS:
            self._last.clear()
            self._suppressed.clear()
        more = self._suppressed.pop(kind, 0)
        self._last[kind] = now
        suffix = f' ({more} more like it since the last report)' if more else ''
        text = message + suffix
        # One call site per severity: rclpy refuses a call site whose severity changes.
        if level == 'error':
            self._logger.error(text)
        elif level == 'warning':
            self._logger.warning(text)
        else:
            self._logger.info(text)
        return True
