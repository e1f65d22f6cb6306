"""Recorder logic without ROS: settings, topic selection, QoS choice and the recording session.

The rclpy adapter is :mod:`t2s_tools.nodes.recorder_node`; it feeds graph snapshots and received
messages into :class:`RecordSession`, which owns the :class:`~t2s_tools.bag.writer.BagWriter`.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from t2s_tools.bag.sim_time import METADATA_NAME, SimClock
from t2s_tools.bag.writer import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_INTERVAL_S, BagWriter

#: Minimum history depth of a reliable subscription (50 Hz must never overflow it).
MIN_RELIABLE_DEPTH = 100


@dataclass(frozen=True)
class RecorderSettings:
    """What and how to record."""

    output: str
    """Path of the .mcap file to write."""
    topics: tuple[str, ...] = ()
    """Topics to record; empty = every topic on the graph (``--all``)."""
    exclude: str = ''
    """Regular expression of topics not to record (``re.fullmatch``); empty = none."""
    duration_s: float = 0.0
    """Stop after this many seconds (wall clock); 0 = until SIGINT/SIGTERM."""
    scan_period_s: float = 0.25
    """Period of the graph re-scan that picks up late publishers."""
    depth: int = MIN_RELIABLE_DEPTH
    """History depth of every subscription (at least :data:`MIN_RELIABLE_DEPTH`)."""
    chunk_size: int = DEFAULT_CHUNK_SIZE
    """Close an MCAP chunk once it holds this many bytes."""
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    """Close an MCAP chunk at the latest this long after its first message."""
    include_hidden: bool = False
    """Also record hidden topics (a path component starting with ``_``)."""
    use_sim_time: bool = False
    """Log times in sim time: the latest ``/clock`` at receipt (:mod:`t2s_tools.bag.sim_time`)."""

    def __post_init__(self) -> None:
        if not self.output:
            raise ValueError('RecorderSettings.output must be a path')
        if self.duration_s < 0:
            raise ValueError(f'duration_s must be >= 0, got {self.duration_s}')
        if self.scan_period_s <= 0:
            raise ValueError(f'scan_period_s must be > 0, got {self.scan_period_s}')
        if self.depth < MIN_RELIABLE_DEPTH:
            raise ValueError(f'depth must be >= {MIN_RELIABLE_DEPTH}, got {self.depth}')
        if self.exclude:
            re.compile(self.exclude)


def is_hidden(topic: str) -> bool:
    """A ROS hidden topic: some name component starts with ``_``."""
    return any(part.startswith('_') for part in topic.split('/') if part)


def wanted(topic: str, settings: RecorderSettings) -> bool:
    """Whether ``topic`` is to be recorded under ``settings``."""
    if settings.topics:
        return topic in settings.topics
    if settings.exclude and re.fullmatch(settings.exclude, topic):
        return False
    return settings.include_hidden or not is_hidden(topic)


@dataclass(frozen=True)
class RequestedQos:
    """The subscription QoS chosen for a topic (policy names as in rmw: see qos_profile_dict)."""

    reliability: str
    durability: str
    depth: int


def request_for_offers(offers: Sequence[Mapping[str, Any]], depth: int) -> RequestedQos:
    """Subscription QoS compatible with every publisher, like rosbag2's adapt_request_to_offers.

    Reliable if all publishers are reliable (else best effort); transient-local if all publishers
    are transient-local, so their latched messages are delivered (else volatile).
    """
    if not offers:
        return RequestedQos('reliable', 'volatile', depth)
    reliable = all(o.get('reliability') == 'reliable' for o in offers)
    latched = all(o.get('durability') == 'transient_local' for o in offers)
    return RequestedQos('reliable' if reliable else 'best_effort',
                        'transient_local' if latched else 'volatile', depth)


@dataclass
class RecordSession:
    """One recording: topics subscribed, messages written, the summary at the end."""

    settings: RecorderSettings
    writer: BagWriter = field(init=False)
    subscribed: dict[str, str] = field(default_factory=dict, init=False)
    """topic -> type of every topic with a subscription."""
    skipped: dict[str, str] = field(default_factory=dict, init=False)
    """topic -> reason it is not recorded (reported once)."""
    sim_clock: SimClock | None = field(default=None, init=False)
    """With ``use_sim_time``: the sim time the log times are taken from."""

    def __post_init__(self) -> None:
        self.writer = BagWriter(self.settings.output, chunk_size=self.settings.chunk_size,
                                flush_interval_s=self.settings.flush_interval_s)
        if self.settings.use_sim_time:
            self.sim_clock = SimClock()

    def plan(self, graph: Mapping[str, Sequence[str]]) -> list[tuple[str, str]]:
        """New ``(topic, type)`` pairs to subscribe to, from ``{topic: [types]}`` of the graph."""
        todo = []
        for topic, types in sorted(graph.items()):
            known = topic in self.subscribed or topic in self.skipped
            if known or not wanted(topic, self.settings):
                continue
            if len(types) != 1:
                self.skipped[topic] = f'{len(types)} types on the graph: {list(types)}'
                continue
            todo.append((topic, types[0]))
        return todo

    def add_topic(self, topic: str, type_name: str, offers: Sequence[Mapping[str, Any]],
                  type_hash: str = '') -> None:
        """Register a subscribed topic in the file (channel with the publishers' QoS)."""
        self.writer.add_topic(topic, type_name, offered_qos=list(offers), type_hash=type_hash)
        self.subscribed[topic] = type_name

    def on_message(self, topic: str, data: bytes, log_time_ns: int,
                   publish_time_ns: int | None, sequence: int = 0) -> None:
        """Write one received message (``log_time_ns``: wall receive time)."""
        if self.sim_clock is not None:  # sim time: log time = /clock at receipt
            log_time_ns = self.sim_clock.log_time(topic, data, log_time_ns)
        self.writer.write(topic, self.subscribed[topic], data, log_time_ns, publish_time_ns,
                          sequence)

    def tick(self, now_ns: int | None = None) -> None:
        """Periodic upkeep: close the open chunk once it is old enough."""
        self.writer.flush_if_due(now_ns)

    def close(self) -> dict[str, int]:
        """Finish the file; return messages per subscribed topic (0 for silent ones)."""
        if self.sim_clock is not None:
            self.writer.add_metadata(METADATA_NAME, self.sim_clock.metadata())
        counts = self.writer.close()
        return {topic: counts.get(topic, 0) for topic in sorted(self.subscribed)}

    def report(self, counts: Mapping[str, int], as_json: bool = False) -> str:
        """Per-topic counts as a table, or as one JSON line."""
        total = sum(counts.values())
        if as_json:
            return json.dumps({'output': str(self.writer.path), 'messages': dict(counts),
                               'total': total, 'skipped': dict(self.skipped)}, sort_keys=True)
        width = max([len(t) for t in counts] + [5])
        lines = [f'recorded {total} messages to {self.writer.path}']
        lines += [f'  {topic:<{width}}  {n:>8d}' for topic, n in counts.items()]
        lines += [f'  (not recorded: {topic}: {why})' for topic, why in self.skipped.items()]
        return '\n'.join(lines)


__all__ = [
    'MIN_RELIABLE_DEPTH', 'RecordSession', 'RecorderSettings', 'RequestedQos', 'is_hidden',
    'request_for_offers', 'wanted',
]
