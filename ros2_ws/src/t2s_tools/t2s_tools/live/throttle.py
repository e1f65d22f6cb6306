"""Per-topic rate limits of the live bridge (ROS-free).

``--max-rate TOPIC=HZ`` caps how many messages of ``TOPIC`` per wall-clock second are forwarded to
the viewers; ``--max-rate HZ`` (no topic) sets the cap of every other topic. 0 means no cap. A
message that comes sooner than ``1 / HZ`` after the last forwarded one of its topic is dropped (the
viewer sees the newest state of the stack at that rate, never a backlog).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping

#: Key of the cap that applies to every topic not named (``--max-rate HZ``).
ALL_TOPICS = '*'


def parse_max_rates(items: Iterable[str]) -> dict[str, float]:
    """``['/t2s/state=30', '60']`` -> ``{'/t2s/state': 30.0, '*': 60.0}``.

    Raises:
        ValueError: a rate that is not a finite number >= 0, or a topic not starting with ``/``.
    """
    rates: dict[str, float] = {}
    for item in items:
        topic, sep, text = item.rpartition('=')
        topic = topic if sep else ALL_TOPICS
        try:
            hz = float(text)
        except ValueError:
            raise ValueError(f'--max-rate {item!r}: {text!r} is not a number of Hz') from None
        if not math.isfinite(hz) or hz < 0:
            raise ValueError(f'--max-rate {item!r}: the rate must be a finite number >= 0 (0: no cap)')
        if topic != ALL_TOPICS and not topic.startswith('/'):
            raise ValueError(f'--max-rate {item!r}: a topic name starts with "/"')
        rates[topic] = hz
    return rates


@dataclass
class Throttle:
    """Decides per message whether to forward it; counts what it forwards and drops."""

    rates_hz: Mapping[str, float] = field(default_factory=dict)
    """Cap per topic (Hz), :data:`ALL_TOPICS` for the rest; missing or 0: no cap."""
    forwarded: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    _last_ns: dict[str, int] = field(default_factory=dict)

    def period_ns(self, topic: str) -> int:
        """Shortest spacing of two forwarded messages of ``topic`` (ns; 0 = every message)."""
        hz = self.rates_hz.get(topic, self.rates_hz.get(ALL_TOPICS, 0.0))
        return int(round(1e9 / hz)) if hz > 0 else 0

    def allow(self, topic: str, now_ns: int) -> bool:
        """Whether to forward a message of ``topic`` received at ``now_ns`` (monotonic ns)."""
        period = self.period_ns(topic)
        last = self._last_ns.get(topic)
        if period and last is not None and now_ns - last < period:
            self.dropped[topic] = self.dropped.get(topic, 0) + 1
            return False
        self._last_ns[topic] = now_ns
        self.forwarded[topic] = self.forwarded.get(topic, 0) + 1
        return True


__all__ = ['ALL_TOPICS', 'Throttle', 'parse_max_rates']
