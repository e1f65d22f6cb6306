"""Reading recorded runs (ROS-free): raw and decoded messages, and an episode as arrays.

Decoding uses the schemas stored in the file (``mcap_ros2``'s dynamic ``ros2msg`` decoder), so no
ROS installation or running graph is needed. :func:`iter_log_messages` is the raw boundary used by
``scripts/replay.py`` (republishing) and by anything that re-runs a node on a log.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from t2s_common.core import topics as T
from t2s_common.core.model import NX, StateIdx, quaternion_to_pitch
from t2s_common.core.reference import mean_error, tracking_error
from t2s_tools.bag.writer import parse_qos_profiles

PathLike = str | os.PathLike


@dataclass(frozen=True)
class RawMessage:
    """One recorded message, still CDR-serialized."""

    topic: str
    type_name: str
    """``pkg/msg/Type`` (the schema name)."""
    data: bytes
    log_time_ns: int
    """Receive time at the recorder, ns."""
    publish_time_ns: int
    """Send time reported by the middleware, ns (equals log time if unknown)."""
    sequence: int = 0


@dataclass(frozen=True)
class LoggedMessage:
    """One decoded message with its times."""

    msg: Any
    """The decoded message (attribute access like the ROS message; arrays are lists)."""
    log_time_ns: int
    publish_time_ns: int


@dataclass(frozen=True)
class TopicInfo:
    """A recorded topic."""

    name: str
    type_name: str
    message_count: int
    offered_qos: list[dict[str, Any]]
    """Offered QoS profiles of the recorded publishers (rosbag2 version-9 dicts)."""
    type_hash: str = ''


def _topic_filter(topics: Iterable[str] | str | None) -> list[str] | None:
    if topics is None:
        return None
    if isinstance(topics, str):
        return [topics]
    topics = list(topics)
    return topics or None


def topic_infos(path: PathLike) -> dict[str, TopicInfo]:
    """Topics of a log with type, count (from the summary statistics, else by scanning) and QoS."""
    with open(path, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is not None and summary.statistics is not None:
            channels, schemas = summary.channels, summary.schemas
            counts = dict(summary.statistics.channel_message_counts)
        else:
            channels, schemas, counts = {}, {}, {}
            for schema, channel, _ in reader.iter_messages(log_time_order=False):
                channels[channel.id] = channel
                if schema is not None:
                    schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
    out = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        out[ch.topic] = TopicInfo(
            name=ch.topic,
            type_name=schema.name if schema is not None else '',
            message_count=int(counts.get(cid, 0)),
            offered_qos=parse_qos_profiles(ch.metadata.get('offered_qos_profiles')),
            type_hash=ch.metadata.get('topic_type_hash', ''),
        )
    return out


def iter_log_messages(path: PathLike, topics: Iterable[str] | str | None = None,
                      log_time_order: bool = True) -> Iterator[RawMessage]:
    """Recorded messages (raw CDR) of ``topics`` (default all), in log-time order."""
    with open(path, 'rb') as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(
                topics=_topic_filter(topics), log_time_order=log_time_order):
            yield RawMessage(
                topic=channel.topic,
                type_name=schema.name if schema is not None else '',
                data=bytes(message.data),
                log_time_ns=int(message.log_time),
                publish_time_ns=int(message.publish_time),
                sequence=int(message.sequence),
            )


def read_messages(path: PathLike, topics: Iterable[str] | str | None = None
                  ) -> dict[str, list[LoggedMessage]]:
    """Decoded messages per topic, each list in log-time order."""
    out: dict[str, list[LoggedMessage]] = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(
                topics=_topic_filter(topics), log_time_order=True):
            out.setdefault(channel.topic, []).append(
                LoggedMessage(decoded, int(message.log_time), int(message.publish_time)))
    return out


# ------------------------------------------------------------------------------------------------
# Episode
# ------------------------------------------------------------------------------------------------
def stamp_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def odometry_to_state(msg: Any) -> np.ndarray:
    """``nav_msgs/Odometry`` (interfaces.md layout) -> state ``[x, vx, z, vz, phi, vphi]``."""
    pose, twist = msg.pose.pose, msg.twist.twist
    q = pose.orientation
    state = np.empty(NX)
    state[StateIdx.X] = pose.position.x
    state[StateIdx.VX] = twist.linear.x
    state[StateIdx.Z] = pose.position.z
    state[StateIdx.VZ] = twist.linear.z
    state[StateIdx.PHI] = quaternion_to_pitch(q.y, q.w)  # 2 atan2(q.y, q.w)
    state[StateIdx.VPHI] = twist.angular.y
    return state


def _parse_value(text: str) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def diagnostics_to_arrays(messages: list[LoggedMessage]) -> dict[str, np.ndarray]:
    """DiagnosticArray messages -> ``{key: array}`` over messages, plus ``stamp_s``/``log_time_ns``.

    The key/values of all statuses of one message are merged (a key repeated in two statuses is
    prefixed ``<status name>/``). A key whose values all parse as numbers becomes a float array
    (NaN where a message lacks it); ``true``/``false`` and other text stay strings (object array,
    ``None`` where missing).
    """
    rows: list[dict[str, str]] = []
    for lm in messages:
        row: dict[str, str] = {}
        for status in lm.msg.status:
            for kv in status.values:
                key = kv.key if kv.key not in row else f'{status.name}/{kv.key}'
                row[key] = kv.value
        rows.append(row)
    keys: list[str] = []
    for row in rows:
        keys.extend(k for k in row if k not in keys)
    out: dict[str, np.ndarray] = {
        'stamp_s': np.array([stamp_ns(lm.msg.header.stamp) * 1e-9 for lm in messages]),
        'log_time_ns': np.array([lm.log_time_ns for lm in messages], dtype=np.int64),
    }
    for key in keys:
        values = [row.get(key) for row in rows]
        numbers = [_parse_value(v) if v is not None else math.nan for v in values]
        if all(n is not None for n in numbers):
            out[key] = np.array(numbers, dtype=float)
        else:
            out[key] = np.array(values, dtype=object)
    return out


def weight_label_fields(label: str) -> dict[str, str]:
    """``"t2s_weights;set=fast;version=3;..."`` -> ``{'set': 'fast', 'version': '3', ...}``."""
    fields = {}
    for part in label.split(';')[1:]:
        key, sep, value = part.partition('=')
        if sep:
            fields[key] = value
    return fields


@dataclass
class Episode:
    """A recorded run as arrays (shapes in the field docs; n states, m commands)."""

    stamps_s: np.ndarray
    """(n,) state stamps t_k (sim time, s)."""
    stamps_ns: np.ndarray
    """(n,) state stamps, integer ns (the pairing key)."""
    states: np.ndarray
    """(n, 6) states ``[x, vx, z, vz, phi, vphi]``."""
    references: np.ndarray
    """(n, 2) reference ``(x_ref, z_ref)`` with the same stamp as each state, NaN if none."""
    errors: np.ndarray
    """(n,) position error sqrt((x - x_ref)^2 + (z - z_ref)^2) (``np.hypot``), NaN where there is
    no reference."""
    cmd_stamps_s: np.ndarray
    """(m,) stamps of the commands (= stamp of the state each answers)."""
    commands: np.ndarray
    """(m, 2) thrusts ``[T1, T2]`` (N)."""
    disturbance_stamps_s: np.ndarray
    """(d,) start of the step each disturbance sample applies to."""
    disturbance: np.ndarray
    """(d, 3) ``[a_w applied, a_w deterministic part, true mass]``."""
    mpc: dict[str, np.ndarray] = field(default_factory=dict)
    """MPC diagnostics per key (see :func:`diagnostics_to_arrays`)."""
    learner: dict[str, np.ndarray] = field(default_factory=dict)
    """Learner diagnostics per key."""
    weight_counts: dict[str, int] = field(default_factory=dict)
    """Number of weight messages per set (``fast``, ``slow``)."""
    topic_counts: dict[str, int] = field(default_factory=dict)
    """Messages per recorded topic."""

    @property
    def paired(self) -> np.ndarray:
        """(n,) bool: the state has a reference (the control steps 0..N-1)."""
        return ~np.isnan(self.errors)

    @property
    def n_steps(self) -> int:
        """Number of control steps (states with a reference)."""
        return int(self.paired.sum())

    @property
    def mean_error(self) -> float:
        """ē over the steps with both a state and a reference (stamp order).

        Computed with :func:`t2s_common.core.reference.mean_error` on the paired arrays, the same
        function and order as the live episode monitor, so the value is bit-identical.
        """
        m = self.paired
        return mean_error(self.states[m], self.references[m]) if m.any() else math.nan


def _by_stamp(messages: list[LoggedMessage], keep: str) -> dict[int, LoggedMessage]:
    """Messages keyed by header stamp (ns); ``keep='first'`` or ``'last'`` for repeated stamps."""
    by_stamp: dict[int, LoggedMessage] = {}
    for lm in messages:
        key = stamp_ns(lm.msg.header.stamp)
        if keep == 'last' or key not in by_stamp:
            by_stamp[key] = lm
    return by_stamp


def episode_from_log(path: PathLike) -> Episode:
    """Build an :class:`Episode` from a recorded run.

    States come from ``/t2s/state`` (one per distinct stamp, the first received; sorted by stamp),
    references from ``/t2s/reference`` paired by identical header stamp (integer ns; the last one
    received for a stamp) - the same rules as the live episode monitor. The state after the last
    control step has no reference and is excluded from ē.
    """
    wanted = [T.STATE, T.REFERENCE, T.CMD, T.DISTURBANCE, T.MPC_DIAGNOSTICS,
              T.LEARNER_DIAGNOSTICS, T.WEIGHTS_FAST, T.WEIGHTS_SLOW]
    msgs = read_messages(path, wanted)
    counts = {name: info.message_count for name, info in topic_infos(path).items()}

    states_by_stamp = _by_stamp(msgs.get(T.STATE, []), keep='first')
    refs_by_stamp = _by_stamp(msgs.get(T.REFERENCE, []), keep='last')
    stamps = np.array(sorted(states_by_stamp), dtype=np.int64)
    n = stamps.size
    states = np.full((n, NX), np.nan)
    refs = np.full((n, 2), np.nan)
    for i, s in enumerate(stamps):
        states[i] = odometry_to_state(states_by_stamp[int(s)].msg)
        ref = refs_by_stamp.get(int(s))
        if ref is not None:
            refs[i] = (ref.msg.point.x, ref.msg.point.z)
    errors = tracking_error(states, refs) if n else np.zeros(0)  # NaN where no reference

    cmds = msgs.get(T.CMD, [])
    commands = np.full((len(cmds), 2), np.nan)
    for i, lm in enumerate(cmds):
        effort = list(lm.msg.effort)[:2]
        commands[i, :len(effort)] = effort
    dist = msgs.get(T.DISTURBANCE, [])

    weight_counts = {'fast': 0, 'slow': 0}
    for topic, default_set in ((T.WEIGHTS_FAST, 'fast'), (T.WEIGHTS_SLOW, 'slow')):
        for lm in msgs.get(topic, []):
            dims = lm.msg.layout.dim
            label_set = weight_label_fields(dims[0].label).get('set') if dims else None
            key = label_set or default_set
            weight_counts[key] = weight_counts.get(key, 0) + 1

    return Episode(
        stamps_s=stamps * 1e-9,
        stamps_ns=stamps,
        states=states,
        references=refs,
        errors=errors,
        cmd_stamps_s=np.array([stamp_ns(lm.msg.header.stamp) * 1e-9 for lm in cmds]),
        commands=commands,
        disturbance_stamps_s=np.array([stamp_ns(lm.msg.header.stamp) * 1e-9 for lm in dist]),
        disturbance=np.array([(lm.msg.vector.x, lm.msg.vector.y, lm.msg.vector.z)
                              for lm in dist]).reshape(-1, 3),
        mpc=diagnostics_to_arrays(msgs.get(T.MPC_DIAGNOSTICS, [])),
        learner=diagnostics_to_arrays(msgs.get(T.LEARNER_DIAGNOSTICS, [])),
        weight_counts=weight_counts,
        topic_counts=counts,
    )


__all__ = [
    'Episode', 'LoggedMessage', 'RawMessage', 'TopicInfo', 'diagnostics_to_arrays',
    'episode_from_log', 'iter_log_messages', 'odometry_to_state', 'read_messages', 'stamp_ns',
    'topic_infos', 'weight_label_fields',
]
