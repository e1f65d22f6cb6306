"""Explicit QoS of every stack topic (docs/interfaces.md)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Samples a stream writer keeps for a reader that lags: 100 s of a 50 Hz stream.
STREAM_DEPTH = 5000
#: Commands, states, clock and per-step diagnostics: reliable, volatile, keep last
#: :data:`STREAM_DEPTH`. A reliable KEEP_LAST writer drops its oldest unacknowledged sample once
#: ``depth`` are pending, so the writer's depth bounds how far a reader (recorder, monitor on a
#: loaded machine) may fall behind without losing data: a whole episode of up to 100 s (a 20 s
#: episode publishes 1,001 states). Memory is used only while a reader lags.
STREAM = QoSProfile(depth=STREAM_DEPTH, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Latest weights and episode status: reliable, transient local, keep last 1 (late joiners get it).
LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Subscriptions that must not lose a message of a fast lockstep run even when their callback is
#: briefly slower than the stream (learner during an update, monitor): reliable, depth
#: :data:`STREAM_DEPTH`.
BUFFERED = QoSProfile(depth=STREAM_DEPTH, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

#: Environment variable naming Fast DDS's default XML profiles file.
PROFILES_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'
#: The stack's participants: UDP on the loopback interface only, plus shared memory.
HOST_ONLY_PROFILE = 'fastdds_host_only.xml'
#: The recorder's participant: the same, its shared-memory port sized for a stall.
RECORDER_PROFILE = 'fastdds_recorder.xml'


def profile_path(name: str = HOST_ONLY_PROFILE) -> str:
    """Path of one of t2s_common's Fast DDS profiles (config/)."""
    from t2s_common.core.config import config_dir

    return str(config_dir('t2s_common', __file__) / name)
