"""rosbag2-compatible MCAP writing and recovery of truncated recordings (ROS-free).

Layout (what ``ros2 bag record -s mcap`` writes in Jazzy): header profile ``ros2``; one schema per
message type named ``pkg/msg/Type`` with encoding ``ros2msg`` and the concatenated definition of
:func:`t2s_tools.bag.msgdefs.schema_text`; one channel per topic with message encoding ``cdr`` and
channel metadata ``offered_qos_profiles`` (the YAML sequence rosbag2 serialises, version-9 enum
strings) plus ``topic_type_hash`` when known; messages with ``log_time`` = receive time and
``publish_time`` = send time in integer nanoseconds; on close a ``rosbag2`` metadata record
(``serialized_metadata`` = the bag's metadata.yaml content, ``ros_distro: jazzy``) and the summary
with statistics, chunk and message indexes. Chunks are not compressed (rosbag2's default).

Data at risk: a chunk only reaches the file when it is closed. :class:`BagWriter` closes the
open chunk when it holds ``chunk_size`` bytes, when the first message in it is
``flush_interval_s`` of log time old (checked on every write), and on :meth:`BagWriter.flush_if_due`
(the recorder calls it from a wall-clock timer), and then flushes the Python file buffer, so a
killed writer loses at most the open chunk: <= ``flush_interval_s`` (0.5 s) plus one timer period.
"""
from __future__ import annotations

import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import yaml
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC
from mcap.writer import CompressionType, Writer

from t2s_tools.bag import msgdefs

ROS_DISTRO = 'jazzy'
PROFILE = 'ros2'
SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'
LIBRARY = 't2s_tools.bag.writer'
#: rosbag2 metadata version written into ``serialized_metadata`` (Jazzy).
BAG_METADATA_VERSION = 9

#: Default chunk size: 64 KiB (about 0.5 s of this stack's ~120 kB/s; see module docstring).
DEFAULT_CHUNK_SIZE = 64 * 1024
#: Default age (s of log time) of the oldest message in the open chunk before it is closed.
DEFAULT_FLUSH_INTERVAL_S = 0.5

#: ``RMW_DURATION_INFINITE`` as rosbag2 writes it (seconds, nanoseconds).
INFINITE_DURATION = {'sec': 9223372036, 'nsec': 854775807}
INFINITE_NS = 9223372036854775807


def duration_to_yaml(ns: int | None) -> dict[str, int]:
    """Nanoseconds -> rosbag2's ``{sec, nsec}``; ``None``/infinite -> ``RMW_DURATION_INFINITE``."""
    if ns is None or ns >= INFINITE_NS:
        return dict(INFINITE_DURATION)
    return {'sec': int(ns) // 1_000_000_000, 'nsec': int(ns) % 1_000_000_000}


def qos_profile_dict(history: str = 'keep_last', depth: int = 10, reliability: str = 'reliable',
                     durability: str = 'volatile', deadline_ns: int | None = None,
                     lifespan_ns: int | None = None, liveliness: str = 'automatic',
                     liveliness_lease_duration_ns: int | None = None,
                     avoid_ros_namespace_conventions: bool = False) -> dict[str, Any]:
    """One offered QoS profile in rosbag2's (metadata version 9) key order and enum spelling.

    Enum values are the ``rmw_qos_*_policy_to_str`` strings: history ``keep_last|keep_all|
    system_default|unknown``, reliability ``reliable|best_effort|system_default|best_available|
    unknown``, durability ``volatile|transient_local|system_default|best_available|unknown``,
    liveliness ``automatic|manual_by_topic|system_default|best_available|unknown``.
    """
    return {
        'history': history,
        'depth': int(depth),
        'reliability': reliability,
        'durability': durability,
        'deadline': duration_to_yaml(deadline_ns),
        'lifespan': duration_to_yaml(lifespan_ns),
        'liveliness': liveliness,
        'liveliness_lease_duration': duration_to_yaml(liveliness_lease_duration_ns),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    return str(value)


def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """Serialise offered QoS profiles as rosbag2 does (yaml-cpp block style, no trailing newline).

    ``[]`` for no profiles, else one ``- key: value`` block per profile, durations as nested
    ``sec``/``nsec`` maps.
    """
    if not profiles:
        return '[]'
    lines: list[str] = []
    for profile in profiles:
        first = True
        for key, value in profile.items():
            lead = '- ' if first else '  '
            first = False
            if isinstance(value, Mapping):
                lines.append(f'{lead}{key}:')
                lines.extend(f'    {k}: {_yaml_scalar(v)}' for k, v in value.items())
            else:
                lines.append(f'{lead}{key}: {_yaml_scalar(value)}')
    return '\n'.join(lines)


def parse_qos_profiles(text: str | Sequence[Mapping[str, Any]] | None) -> list[dict[str, Any]]:
    """Parse ``offered_qos_profiles`` (YAML string or already-parsed list) to a list of dicts.

    Integer enums of metadata version <= 8 are translated to the version-9 strings.
    """
    if not text:
        return []
    items = yaml.safe_load(text) if isinstance(text, str) else list(text)
    if not items:
        return []
    enums = {
        'history': ['system_default', 'keep_last', 'keep_all', 'unknown'],
        'reliability': ['system_default', 'reliable', 'best_effort', 'unknown', 'best_available'],
        'durability': ['system_default', 'transient_local', 'volatile', 'unknown',
                       'best_available'],
        'liveliness': ['system_default', 'automatic', 'manual_by_node', 'manual_by_topic',
                       'unknown', 'best_available'],
    }
    out = []
    for item in items:
        prof = dict(item)
        for key, names in enums.items():
            if isinstance(prof.get(key), int):
                idx = prof[key]
                prof[key] = names[idx] if 0 <= idx < len(names) else 'unknown'
        out.append(prof)
    return out


@dataclass
class _Topic:
    name: str
    type_name: str
    channel_id: int
    offered_qos: list[dict[str, Any]]
    type_hash: str
    count: int = 0


@dataclass
class _Stats:
    start_ns: int | None = None
    end_ns: int | None = None
    count: int = 0


class BagWriter:
    """Writes one rosbag2-layout MCAP file; :meth:`close` makes it complete.

    Args:
        path: output file (parent directories are created).
        chunk_size: close the open chunk once it holds this many bytes.
        flush_interval_s: close the open chunk once its first message is this old (log time).
        schema_source: ``type_name -> schema text``; default :func:`msgdefs.schema_text`.
    """

    def __init__(self, path: str | os.PathLike, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 schema_source=None) -> None:
        if chunk_size <= 0:
            raise ValueError(f'chunk_size must be > 0, got {chunk_size}')
        if flush_interval_s <= 0:
            raise ValueError(f'flush_interval_s must be > 0, got {flush_interval_s}')
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.chunk_size = int(chunk_size)
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self._schema_source = schema_source or msgdefs.schema_text
        self._file = open(self.path, 'wb')
        # The Writer's own size trigger is set above ours so that every chunk close goes through
        # flush() below (which also flushes the file buffer).
        self._writer = Writer(self._file, chunk_size=2 * self.chunk_size + (1 << 20),
                              compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._stats = _Stats()
        self._chunk_bytes = 0
        self._chunk_t0_ns: int | None = None
        self._chunk_wall0_ns: int | None = None
        self._closed = False
        self.chunks_written = 0

    # -- topics ---------------------------------------------------------------------------------
    def add_topic(self, topic: str, type_name: str,
                  offered_qos: str | Sequence[Mapping[str, Any]] | None = None,
                  type_hash: str = '', schema_data: str | bytes | None = None) -> int:
        """Register ``topic`` (idempotent for the same type) and return its channel id.

        Args:
            topic: topic name.
            type_name: ``pkg/msg/Type`` (``pkg/Type`` is normalised).
            offered_qos: the publishers' QoS profiles (list of :func:`qos_profile_dict` or the
                serialised YAML).
            type_hash: ``RIHS01_...`` type hash, written as channel metadata if given.
            schema_data: schema text to use instead of looking up the installed .msg files.
        """
        self._check_open()
        type_name = msgdefs.long_name(type_name)
        if topic in self._topics:
            known = self._topics[topic]
            if known.type_name != type_name:
                raise ValueError(f'topic {topic} already recorded as {known.type_name}, '
                                 f'not {type_name}')
            return known.channel_id
        schema_id = self._schemas.get(type_name)
        if schema_id is None:
            data = schema_data if schema_data is not None else self._schema_source(type_name)
            if isinstance(data, str):
                data = data.encode('utf-8')
            schema_id = self._writer.register_schema(type_name, SCHEMA_ENCODING, data)
            self._schemas[type_name] = schema_id
        profiles = parse_qos_profiles(offered_qos)
        metadata = {'offered_qos_profiles': qos_profiles_yaml(profiles)}
        if type_hash:
            metadata['topic_type_hash'] = type_hash
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id, metadata)
        self._topics[topic] = _Topic(topic, type_name, channel_id, profiles, type_hash)
        return channel_id

    def has_topic(self, topic: str) -> bool:
        return topic in self._topics

    # -- messages -------------------------------------------------------------------------------
    def write(self, topic: str, type_name: str | None, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """Append one serialized message (registering the topic on first use).

        Args:
            topic: topic name.
            type_name: ``pkg/msg/Type``; may be ``None`` for an already registered topic.
            cdr_bytes: the CDR-serialized message exactly as received.
            log_time_ns: receive time, ns.
            publish_time_ns: send time, ns; default ``log_time_ns``.
            sequence: publisher sequence number, if known.
        """
        self._check_open()
        info = self._topics.get(topic)
        if info is None:
            if type_name is None:
                raise KeyError(f'topic {topic} not registered and no type given')
            self.add_topic(topic, type_name)
            info = self._topics[topic]
        elif type_name is not None and msgdefs.long_name(type_name) != info.type_name:
            raise ValueError(f'topic {topic} is {info.type_name}, not {type_name}')
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        self._writer.add_message(info.channel_id, log_time=log_time_ns, data=bytes(cdr_bytes),
                                 publish_time=publish_time_ns, sequence=int(sequence) & 0xFFFFFFFF)
        info.count += 1
        st = self._stats
        st.count += 1
        st.start_ns = log_time_ns if st.start_ns is None else min(st.start_ns, log_time_ns)
        st.end_ns = log_time_ns if st.end_ns is None else max(st.end_ns, log_time_ns)
        self._chunk_bytes += len(cdr_bytes) + 31  # payload + message record overhead
        if self._chunk_t0_ns is None:
            self._chunk_t0_ns = log_time_ns
            self._chunk_wall0_ns = time.time_ns()
        if (self._chunk_bytes >= self.chunk_size
                or log_time_ns - self._chunk_t0_ns >= self.flush_interval_ns):
            self.flush()

    def flush_if_due(self, now_ns: int | None = None) -> bool:
        """Close the open chunk if its first message arrived ``flush_interval_s`` ago (wall clock).

        Returns whether a chunk was written.
        """
        if self._closed or self._chunk_wall0_ns is None:
            return False
        now_ns = time.time_ns() if now_ns is None else now_ns
        if now_ns - self._chunk_wall0_ns >= self.flush_interval_ns:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the open chunk (if it has messages) and flush it to the file."""
        self._check_open()
        if self._chunk_t0_ns is not None:
            self.chunks_written += 1
        self._writer.flush()
        self._chunk_bytes = 0
        self._chunk_t0_ns = None
        self._chunk_wall0_ns = None

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (``rosbag2`` is written by :meth:`close`)."""
        self._check_open()
        self._writer.add_metadata(name, dict(data))

    # -- finishing ------------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: t.count for name, t in self._topics.items()}

    @property
    def message_count(self) -> int:
        return self._stats.count

    def bag_metadata(self) -> dict[str, Any]:
        """The rosbag2 ``metadata.yaml`` content (version 9) for what has been written so far."""
        st = self._stats
        start = st.start_ns or 0
        duration = (st.end_ns - st.start_ns) if st.count else 0
        name = self.path.name
        topics = [{
            'topic_metadata': {
                'name': t.name,
                'type': t.type_name,
                'serialization_format': MESSAGE_ENCODING,
                'offered_qos_profiles': t.offered_qos,
                'type_description_hash': t.type_hash,
            },
            'message_count': t.count,
        } for t in self._topics.values()]
        return {'rosbag2_bagfile_information': {
            'version': BAG_METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': st.count,
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [{
                'path': name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': duration},
                'message_count': st.count,
            }],
            'custom_data': {},
            'ros_distro': ROS_DISTRO,
        }}

    def close(self) -> dict[str, int]:
        """Write the last chunk, the ``rosbag2`` metadata record and the summary; return counts."""
        if self._closed:
            return self.counts
        self.flush()
        serialized = yaml.safe_dump(self.bag_metadata(), sort_keys=False, default_flow_style=False)
        self._writer.add_metadata('rosbag2', {'serialized_metadata': serialized,
                                              'ROS_DISTRO': ROS_DISTRO})
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True
        return self.counts

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'BagWriter for {self.path} is closed')

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------
# Recovery
# ------------------------------------------------------------------------------------------------
def _chunk_is_complete(chunk: Chunk) -> bool:
    if chunk.compression:
        return True  # size/CRC checked after decompression by breakup_chunk
    if len(chunk.data) != chunk.uncompressed_size:
        return False
    return chunk.uncompressed_crc == 0 or zlib.crc32(chunk.data) == chunk.uncompressed_crc


def recover(broken_path: str | os.PathLike, out_path: str | os.PathLike,
            chunk_size: int = DEFAULT_CHUNK_SIZE) -> dict[str, Any]:
    """Copy every complete chunk/message of a possibly truncated MCAP into a clean file.

    Reads ``broken_path`` front to back with the non-seeking :class:`mcap.stream_reader.
    StreamReader` (no summary needed), keeps schemas, channels (with their metadata) and every
    message of each chunk whose bytes and CRC are complete, stops at the first incomplete record,
    and writes ``out_path`` with :class:`BagWriter` (fresh ``rosbag2`` metadata and summary).

    Returns:
        ``{'messages': n, 'topics': {topic: n}, 'chunks': n_complete_chunks,
        'complete': bool, 'truncated': bool, 'error': str | None, 'bytes_read': int,
        'bytes_total': int}``.
    """
    broken_path = Path(broken_path)
    size = broken_path.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    extra_metadata: list[Metadata] = []
    chunks = 0
    data_end = False
    error: str | None = None
    stream = open(broken_path, 'rb')
    reader = StreamReader(stream, skip_magic=False, emit_chunks=True, record_size_limit=size)

    def take(record) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            messages.append(record)

    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                if not _chunk_is_complete(record):
                    error = 'incomplete chunk'
                    break
                inner = breakup_chunk(record, validate_crc=True)
                chunks += 1
                for rec in inner:
                    take(rec)
            elif isinstance(record, (Schema, Channel, Message)):
                take(record)
            elif isinstance(record, Metadata):
                if record.name != 'rosbag2':
                    extra_metadata.append(record)
            elif isinstance(record, (DataEnd, Footer)):
                data_end = True
                break  # the summary only repeats what the data section held
            elif isinstance(record, Header):
                if record.profile not in ('', PROFILE):
                    error = f'profile {record.profile!r} is not ros2'
    except Exception as exc:  # noqa: BLE001 - any read error marks the truncation point
        error = f'{type(exc).__name__}: {exc}'
    finally:
        bytes_read = stream.tell()
        stream.seek(max(0, size - len(MCAP_MAGIC)))
        ends_with_magic = stream.read() == MCAP_MAGIC
        stream.close()
    complete = data_end and error is None and ends_with_magic

    out_counts: dict[str, int] = {}
    writer = BagWriter(out_path, chunk_size=chunk_size)
    skipped = 0
    try:
        for channel in channels.values():  # every topic, also those without messages
            schema = schemas.get(channel.schema_id)
            if schema is not None and not writer.has_topic(channel.topic):
                writer.add_topic(channel.topic, schema.name,
                                 offered_qos=channel.metadata.get('offered_qos_profiles'),
                                 type_hash=channel.metadata.get('topic_type_hash', ''),
                                 schema_data=schema.data)
        for msg in messages:
            channel = channels.get(msg.channel_id)
            if channel is None or not writer.has_topic(channel.topic):
                skipped += 1
                continue
            writer.write(channel.topic, None, msg.data, msg.log_time, msg.publish_time,
                         msg.sequence)
            out_counts[channel.topic] = out_counts.get(channel.topic, 0) + 1
        for meta in extra_metadata:
            writer.add_metadata(meta.name, meta.metadata)
    finally:
        writer.close()
    return {
        'messages': sum(out_counts.values()),
        'topics': out_counts,
        'chunks': chunks,
        'skipped': skipped,
        'complete': complete,
        'truncated': not complete,
        'error': error,
        'bytes_read': bytes_read,
        'bytes_total': size,
    }


__all__ = [
    'BagWriter', 'DEFAULT_CHUNK_SIZE', 'DEFAULT_FLUSH_INTERVAL_S',
    'duration_to_yaml',
    'parse_qos_profiles', 'qos_profile_dict', 'qos_profiles_yaml', 'recover',
]
