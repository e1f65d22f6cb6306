"""Reading recorded runs (ROS-free): raw and decoded messages, and an episode as arrays.

Decoding uses the schemas stored in the file (``mcap_ros2``'s dynamic ``ros2msg`` decoder), so no
ROS installation or running graph is needed. :func:`iter_log_messages` is the raw boundary used by
``scripts/replay.py`` (republishing) and by anything that re-runs a node on a log.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from t2s_common.core import topics as T
from t2s_common.plants import get_plant
from t2s_tools.bag import metrics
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


def odometry_to_state(msg: Any, plant=None) -> np.ndarray:
    """``nav_msgs/Odometry`` (interfaces.md layout) -> the plant's state (nx,) through
    ``plant.from_odometry`` (default planar: ``[x, vx, z, vz, phi, vphi]``, phi = 2 atan2(q.y, q.w)).
    """
    plant = plant or get_plant('planar')
    pose, twist = msg.pose.pose, msg.twist.twist
    p, q, v, w = pose.position, pose.orientation, twist.linear, twist.angular
    return plant.from_odometry((p.x, p.y, p.z), (q.x, q.y, q.z, q.w), (v.x, v.y, v.z),
                               (w.x, w.y, w.z))


def point_to_position(msg: Any, plant) -> np.ndarray:
    """``geometry_msgs/PointStamped`` -> the position entries of the plant's state
    (``plant.position_idx`` order; planar ``(x, z)``).
    """
    pt = msg.point
    x = plant.from_odometry((pt.x, pt.y, pt.z), (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0))
    return x[list(plant.position_idx)]


def episode_announcement(messages: list[LoggedMessage]) -> dict[str, Any]:
    """The last recorded ``/t2s/episode`` announcement as a dict ({} if none)."""
    for lm in reversed(messages):
        try:
            data = json.loads(lm.msg.data)
        except (TypeError, ValueError):
            continue
        if isinstance(data, dict):
            return data
    return {}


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
    """A recorded run as arrays (shapes in the field docs; n states, m commands; nx, nu and the
    position size k are the plant's: planar 6, 2, 2; quad3d 13, 4, 3).
    """

    stamps_s: np.ndarray
    """(n,) state stamps t_k (sim time, s)."""
    stamps_ns: np.ndarray
    """(n,) state stamps, integer ns (the pairing key)."""
    states: np.ndarray
    """(n, nx) true states (``/t2s/sim/ground_truth``, else ``/t2s/state``: :attr:`state_topic`);
    planar ``[x, vx, z, vz, phi, vphi]``."""
    references: np.ndarray
    """(n, k) position reference (planar ``(x_ref, z_ref)``, quad3d ``(x, y, z)``) with the same
    stamp as each state, NaN if none."""
    errors: np.ndarray
    """(n,) position error (``plant.tracking_error``; planar ``np.hypot`` of the x and z errors),
    NaN where there is no reference."""
    cmd_stamps_s: np.ndarray
    """(m,) stamps of the commands (= stamp of the state each answers)."""
    commands: np.ndarray
    """(m, nu) thrusts (N), in ``plant.command_names`` order."""
    disturbance_stamps_s: np.ndarray
    """(d,) start of the step each disturbance sample applies to."""
    disturbance: np.ndarray
    """(d, 3) planar ``[a_w applied, a_w deterministic part, true mass]``; (d, 6) quad3d
    ``[wind force (world, N), wind torque (body, N m)]`` (``plant.disturbance_topic``)."""
    mpc: dict[str, np.ndarray] = field(default_factory=dict)
    """MPC diagnostics per key (see :func:`diagnostics_to_arrays`)."""
    learner: dict[str, np.ndarray] = field(default_factory=dict)
    """Learner diagnostics per key."""
    sim: dict[str, np.ndarray] = field(default_factory=dict)
    """Simulator status per key (``/t2s/sim/status``: counts, ``done``, ``reason``)."""
    weight_counts: dict[str, int] = field(default_factory=dict)
    """Number of weight messages per set (``fast``, ``slow``)."""
    topic_counts: dict[str, int] = field(default_factory=dict)
    """Messages per recorded topic."""
    plant_name: str = 'planar'
    """The plant of the run (the recorded announcement's ``plant``; planar without one)."""
    task: str | None = None
    """The announced task (None: no announcement recorded)."""
    state_topic: str = T.STATE
    """Where :attr:`states` come from (``/t2s/sim/ground_truth`` when recorded)."""
    measured_states: np.ndarray | None = None
    """(n, nx) the states on ``/t2s/state`` at the same stamps (what the controller got; NaN
    where none), None if there were none."""
    applied_stamps_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(a,) stamps of the commands as the simulator applied them."""
    applied: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """(a, nu) the commands as applied (after clipping or failsafe), N."""

    @property
    def plant(self):
        """The plant object (:func:`t2s_common.plants.get_plant`)."""
        return get_plant(self.plant_name)

    @property
    def attitude_errors(self) -> np.ndarray:
        """(n,) SO(3) attitude error (rad) against the task's reference attitude (NaN: no task)."""
        if self.task is None:
            return np.full(self.stamps_s.shape, np.nan)
        return metrics.attitude_errors(self.plant, self.task, self.stamps_s, self.states)

    @property
    def mean_attitude_error(self) -> float:
        """Time mean of :attr:`attitude_errors` over the paired steps (rad; NaN without a task)."""
        m = self.paired
        return metrics.mean_attitude_error(self.plant, self.task, self.stamps_s[m], self.states[m]) \
            if m.any() else math.nan

    @property
    def thrust_rate_rms(self) -> float:
        """Step-to-step RMS change of the applied commands over the hover command, in stamp order
        (:func:`t2s_tools.bag.metrics.thrust_rate_rms`; NaN with fewer than two).
        """
        order = np.argsort(self.applied_stamps_s, kind='stable')
        return metrics.thrust_rate_rms(self.applied[order], self.plant.u_hover)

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

        Computed with :func:`t2s_tools.bag.metrics.mean_error` on the paired arrays, the same
        function and order as the live episode monitor, so the value is bit-identical.
        """
        m = self.paired
        return metrics.mean_error(self.plant, self.states[m], self.references[m]) if m.any() \
            else math.nan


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

    The plant and task are the recorded announcement's (``/t2s/episode``; planar without one).
    States come from ``/t2s/sim/ground_truth`` when it was recorded, else from ``/t2s/state`` (one
    per distinct stamp, the first received; sorted by stamp), references from ``/t2s/reference``
    paired by identical header stamp (integer ns; the last one received for a stamp) - the same
    rules as the live episode monitor. The state after the last control step has no reference and
    is excluded from ē.
    """
    wanted = [T.STATE, T.GROUND_TRUTH, T.REFERENCE, T.CMD, T.APPLIED_CMD, T.DISTURBANCE,
              T.DISTURBANCE_WRENCH, T.EPISODE, T.MPC_DIAGNOSTICS, T.LEARNER_DIAGNOSTICS,
              T.WEIGHTS_FAST, T.WEIGHTS_SLOW, T.SIM_STATUS]
    counts = {name: info.message_count for name, info in topic_infos(path).items()}
    present = [t for t in wanted if t in counts]
    msgs = read_messages(path, present) if present else {}
    announced = episode_announcement(msgs.get(T.EPISODE, []))
    plant = get_plant(announced.get('plant') or 'planar')
    task = announced.get('task')

    state_topic = T.GROUND_TRUTH if msgs.get(T.GROUND_TRUTH) else T.STATE
    states_by_stamp = _by_stamp(msgs.get(state_topic, []), keep='first')
    refs_by_stamp = _by_stamp(msgs.get(T.REFERENCE, []), keep='last')
    stamps = np.array(sorted(states_by_stamp), dtype=np.int64)
    n = stamps.size
    states = np.full((n, plant.nx), np.nan)
    refs = np.full((n, len(plant.position_idx)), np.nan)
    for i, s in enumerate(stamps):
        states[i] = odometry_to_state(states_by_stamp[int(s)].msg, plant)
        ref = refs_by_stamp.get(int(s))
        if ref is not None:
            refs[i] = point_to_position(ref.msg, plant)
    errors = metrics.position_errors(plant, states, refs) if n else np.zeros(0)  # NaN: no reference
    measured = None
    if state_topic != T.STATE and msgs.get(T.STATE):
        measured_by_stamp = _by_stamp(msgs[T.STATE], keep='first')
        measured = np.full((n, plant.nx), np.nan)
        for i, s in enumerate(stamps):
            if int(s) in measured_by_stamp:
                measured[i] = odometry_to_state(measured_by_stamp[int(s)].msg, plant)

    def efforts(messages: list[LoggedMessage]) -> np.ndarray:
        out = np.full((len(messages), plant.nu), np.nan)
        for i, lm in enumerate(messages):
            effort = list(lm.msg.effort)[:plant.nu]
            out[i, :len(effort)] = effort
        return out

    cmds = msgs.get(T.CMD, [])
    commands = efforts(cmds)
    applied = msgs.get(T.APPLIED_CMD, [])
    dist = msgs.get(plant.disturbance_topic, [])
    if plant.disturbance_topic == T.DISTURBANCE_WRENCH:
        dist_rows = [(w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z)
                     for w in (lm.msg.wrench for lm in dist)]
        dist_size = 6
    else:
        dist_rows = [(lm.msg.vector.x, lm.msg.vector.y, lm.msg.vector.z) for lm in dist]
        dist_size = 3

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
        disturbance=np.array(dist_rows, dtype=float).reshape(-1, dist_size),
        mpc=diagnostics_to_arrays(msgs.get(T.MPC_DIAGNOSTICS, [])),
        learner=diagnostics_to_arrays(msgs.get(T.LEARNER_DIAGNOSTICS, [])),
        sim=diagnostics_to_arrays(msgs.get(T.SIM_STATUS, [])),
        weight_counts=weight_counts,
        topic_counts=counts,
        plant_name=plant.name,
        task=task,
        state_topic=state_topic,
        measured_states=measured,
        applied_stamps_s=np.array([stamp_ns(lm.msg.header.stamp) * 1e-9 for lm in applied]),
        applied=efforts(applied),
    )


__all__ = [
    'Episode', 'LoggedMessage', 'RawMessage', 'TopicInfo', 'diagnostics_to_arrays',
    'episode_announcement', 'episode_from_log', 'iter_log_messages', 'odometry_to_state',
    'point_to_position', 'read_messages', 'stamp_ns',
    'topic_infos', 'weight_label_fields',
]
