"""Recorder logic without ROS: settings, topic selection, QoS choice and the recording session.

The rclpy adapter is :mod:`t2s_tools.nodes.recorder_node`; it feeds graph snapshots and received
messages into :class:`RecordSession`, which owns the :class:`~t2s_tools.bag.writer.BagWriter`.

Nothing is lost silently: every message carries its writer's sequence number (1, 2, ... per
writer), so :class:`LossTracker` counts the messages of a writer the recorder never received
between the first one and the last one it did (and before the first, on volatile topics). The
counts go into the log as the ``t2s_recorder`` metadata record (:data:`LOSS_METADATA`) and into the
recorder's summary; :func:`read_losses` reads them back.
"""
from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from mcap.reader import make_reader

from t2s_common.core import topics
from t2s_tools.bag.sim_time import METADATA_NAME, SimClock
from t2s_tools.bag.writer import DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_INTERVAL_S, BagWriter

#: Minimum history depth of a reliable subscription (50 Hz must never overflow it).
MIN_RELIABLE_DEPTH = 100
#: Name of the MCAP metadata record with the recorder's per-topic receive and loss counts.
LOSS_METADATA = 't2s_recorder'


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
    keep_all: bool = True
    """Reliable subscriptions keep every received sample until it is written (KEEP_ALL): a full
    reader history refuses (and the writer re-sends later) instead of dropping the oldest. False:
    KEEP_LAST ``depth``."""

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
    history: str = 'keep_last'
    """``keep_all`` (reliable topics with :attr:`RecorderSettings.keep_all`) or ``keep_last``."""


def request_for_offers(offers: Sequence[Mapping[str, Any]], depth: int,
                       keep_all: bool = False) -> RequestedQos:
    """Subscription QoS compatible with every publisher, like rosbag2's adapt_request_to_offers.

    Reliable if all publishers are reliable (else best effort); transient-local if all publishers
    are transient-local, so their latched messages are delivered (else volatile). ``keep_all``: a
    reliable subscription keeps all samples (best effort ones keep the last ``depth``).
    """
    if not offers:
        return RequestedQos('reliable', 'volatile', depth, 'keep_all' if keep_all else 'keep_last')
    reliable = all(o.get('reliability') == 'reliable' for o in offers)
    latched = all(o.get('durability') == 'transient_local' for o in offers)
    return RequestedQos('reliable' if reliable else 'best_effort',
                        'transient_local' if latched else 'volatile', depth,
                        'keep_all' if keep_all and reliable else 'keep_last')


@dataclass
class TopicLoss:
    """Receive and loss counts of one topic (all its writers)."""

    received: int = 0
    lost: int = 0
    """Messages of a writer missing between the first and the last received one (sequence gaps),
    plus on volatile topics those before the first (sequence numbers start at 1)."""
    superseded: int = 0
    """Gaps on a latest-value (transient-local) topic: values replaced by a newer one in the
    writer's history before the recorder took them."""
    writers: int = 0
    """Writers seen (a new one is recognised by its sequence numbers starting over)."""
    first_sequence: int = 0
    last_sequence: int = 0
    unsequenced: int = 0
    """Messages without a sequence number (middleware did not report one): not checked."""
    middleware_lost: int = 0
    """Samples the middleware itself reported lost (message-lost event), if it reports any."""


class LossTracker:
    """Counts messages missed on one topic from their writers' sequence numbers.

    The writer of a message is not known (rclpy does not pass it), so a sequence number that does
    not increase starts a new writer; with several writers publishing at once the count would be
    meaningless, so :meth:`note_writers` marks the topic (``shared``) and its ``lost`` is reported
    as unknown (-1).
    """

    def __init__(self, volatile: bool, latest_only: bool = False, count_head: bool = True) -> None:
        self.volatile = volatile
        self.count_head = count_head
        self.latest_only = latest_only
        self.stats = TopicLoss()
        self.shared = False
        self._last = 0

    def note_writers(self, n: int) -> None:
        """``n`` writers are on the topic at once."""
        if n > 1:
            self.shared = True

    def add(self, sequence: int) -> None:
        s = self.stats
        s.received += 1
        if sequence <= 0:
            s.unsequenced += 1
            return
        if sequence <= self._last or s.writers == 0:      # a (new) writer's numbers start over
            s.writers += 1
            s.first_sequence = sequence if s.writers == 1 else s.first_sequence
            if self.volatile and self.count_head:
                s.lost += sequence - 1
        elif self.latest_only:
            s.superseded += sequence - self._last - 1
        else:
            s.lost += sequence - self._last - 1
        self._last = sequence
        s.last_sequence = sequence

    def summary(self) -> dict[str, int]:
        out = dataclasses.asdict(self.stats)
        if self.shared:
            out['lost'] = -1
        return out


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
    losses: dict[str, LossTracker] = field(default_factory=dict, init=False)
    """topic -> its receive and loss counts."""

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
        # Transient-local topics are the stack's latest-value topics (weights, status: their
        # writers keep the newest only; the graph does not tell a writer's depth): their gaps are
        # values replaced before the recorder took them, counted apart as superseded.
        volatile = not all(o.get('durability') == 'transient_local' for o in offers)
        # Only the stack's own streams wait for the recorder before they start (the start-up
        # handshake): a message before the first received counts as lost there, and not on the
        # ROS infrastructure topics (lifecycle transition events, parameter events), whose
        # writers were publishing before this recorder existed.
        stack_stream = topic == topics.CLOCK or topic.startswith(topics.NAMESPACE + '/')
        self.losses[topic] = LossTracker(volatile, latest_only=not volatile,
                                         count_head=stack_stream)
        self.losses[topic].note_writers(len(offers))

    def on_message(self, topic: str, data: bytes, log_time_ns: int,
                   publish_time_ns: int | None, sequence: int = 0) -> None:
        """Write one received message (``log_time_ns``: wall receive time; ``sequence``: its
        writer's sequence number, 0 = unknown).
        """
        if self.sim_clock is not None:  # sim time: log time = /clock at receipt
            log_time_ns = self.sim_clock.log_time(topic, data, log_time_ns)
        self.writer.write(topic, self.subscribed[topic], data, log_time_ns, publish_time_ns,
                          sequence)
        self.losses[topic].add(int(sequence))

    def loss_summary(self) -> dict[str, Any]:
        """``{'topics': {topic: TopicLoss fields}, 'lost': total known lost, 'unknown': topics
        whose loss cannot be counted}``.
        """
        per_topic = {t: self.losses[t].summary() for t in sorted(self.losses)}
        return {'topics': per_topic,
                'lost': sum(v['lost'] for v in per_topic.values() if v['lost'] > 0),
                'unknown': sorted(t for t, v in per_topic.items() if v['lost'] < 0)}

    def tick(self, now_ns: int | None = None) -> None:
        """Periodic upkeep: close the open chunk once it is old enough."""
        self.writer.flush_if_due(now_ns)

    def close(self) -> dict[str, int]:
        """Write the loss record (:data:`LOSS_METADATA`), finish the file; return messages per
        subscribed topic (0 for silent ones).
        """
        self.writer.add_metadata(LOSS_METADATA, {'losses': json.dumps(self.loss_summary(),
                                                                       sort_keys=True)})
        if self.sim_clock is not None:
            self.writer.add_metadata(METADATA_NAME, self.sim_clock.metadata())
        counts = self.writer.close()
        return {topic: counts.get(topic, 0) for topic in sorted(self.subscribed)}

    def report(self, counts: Mapping[str, int], as_json: bool = False) -> str:
        """Per-topic counts as a table, or as one JSON line."""
        total = sum(counts.values())
        loss = self.loss_summary()
        if as_json:
            return json.dumps({'output': str(self.writer.path), 'messages': dict(counts),
                               'total': total, 'skipped': dict(self.skipped),
                               'lost': loss['lost'], 'lost_unknown': loss['unknown'],
                               'lost_per_topic': {t: v['lost'] for t, v in loss['topics'].items()
                                                  if v['lost']}}, sort_keys=True)
        width = max([len(t) for t in counts] + [5])
        lines = [f'recorded {total} messages to {self.writer.path}; lost {loss["lost"]}']
        for topic, n in counts.items():
            stats = loss['topics'].get(topic, {})
            lost = stats.get('lost', 0)
            note = '' if lost == 0 else ('  lost: unknown (several writers)' if lost < 0
                                         else f'  LOST {lost}')
            if stats.get('superseded'):
                note += f'  ({stats["superseded"]} superseded by newer latched values)'
            lines.append(f'  {topic:<{width}}  {n:>8d}{note}')
        lines += [f'  (not recorded: {topic}: {why})' for topic, why in self.skipped.items()]
        return '\n'.join(lines)


def read_losses(path: str) -> dict[str, Any] | None:
    """The :data:`LOSS_METADATA` record of a log (:meth:`RecordSession.loss_summary`), or None
    (a log written without it, or not finished).
    """
    with open(path, 'rb') as fh:
        try:
            for record in make_reader(fh).iter_metadata():
                if record.name == LOSS_METADATA:
                    return json.loads(record.metadata['losses'])
        except Exception:  # noqa: BLE001 - an unfinished file has no summary to read it from
            return None
    return None


def loss_report(path: str, expected: Mapping[str, int] | None = None) -> dict[str, Any]:
    """What a run summary says about the recorder's losses in the log ``path``.

    ``recorder_lost``: messages provably missed (sequence gaps of the :data:`LOSS_METADATA` record,
    plus for each topic of ``expected`` (topic -> messages its writer published) the shortfall of
    the received count, which also catches a lost tail); ``recorder_lost_topics``: the topics with a
    loss; ``recorder_loss_unknown``: topics whose loss cannot be counted (several writers);
    ``recorder_superseded``: latest-value topics with values replaced before they were recorded;
    -1 and a reason in ``recorder_loss_error`` if the log has no loss record.
    """
    losses = read_losses(path)
    if losses is None:
        return {'recorder_lost': -1, 'recorder_lost_topics': {}, 'recorder_loss_unknown': [],
                'recorder_loss_error': f'{path} has no {LOSS_METADATA} record'}
    per_topic = {t: max(0, v['lost']) for t, v in losses['topics'].items()}
    for topic, n in (expected or {}).items():
        received = losses['topics'].get(topic, {}).get('received', 0)
        per_topic[topic] = max(per_topic.get(topic, 0), int(n) - received)
    lost = {t: n for t, n in sorted(per_topic.items()) if n > 0}
    superseded = {t: v['superseded'] for t, v in sorted(losses['topics'].items())
                  if v.get('superseded')}
    return {'recorder_lost': sum(lost.values()), 'recorder_lost_topics': lost,
            'recorder_loss_unknown': losses['unknown'], 'recorder_superseded': superseded}


__all__ = [
    'LOSS_METADATA', 'loss_report', 'LossTracker', 'MIN_RELIABLE_DEPTH', 'RecordSession', 'RecorderSettings',
    'RequestedQos', 'TopicLoss', 'is_hidden', 'read_losses', 'request_for_offers', 'wanted',
]
