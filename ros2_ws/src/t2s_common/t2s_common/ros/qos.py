"""Explicit QoS of every stack topic (docs/interfaces.md)."""
from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import re
import sys

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from t2s_common.core.config import config_dir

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
    return str(config_dir('t2s_common', __file__) / name)


#: Environment variable: Fast DDS's own log level in this process (``error``, its default;
#: ``warning``; ``info``). Its warnings name transport losses (a shared-memory buffer invalidated,
#: a history limit) that the stack's counters see only as their effect.
FASTDDS_LOG_ENV = 'T2S_FASTDDS_LOG'
_FASTDDS_LEVELS = {'error': 0, 'warning': 1, 'info': 2}
#: eprosima::fastdds::dds::Log::SetVerbosity(Log::Kind) in the Fast DDS 2.x library.
_SET_VERBOSITY = '_ZN8eprosima7fastdds3dds3Log12SetVerbosityENS2_4KindE'


def apply_fastdds_log_level() -> str | None:
    """Set Fast DDS's log level from :data:`FASTDDS_LOG_ENV` (unset: Fast DDS's default);
    returns the level set, or None. An unknown level or a library without the call is said on
    stderr and changes nothing.
    """
    level = os.environ.get(FASTDDS_LOG_ENV, '').strip().lower()
    if not level:
        return None
    if level not in _FASTDDS_LEVELS:
        print(f'{FASTDDS_LOG_ENV}={level!r}: expected one of {", ".join(_FASTDDS_LEVELS)}; '
              'Fast DDS keeps its log level', file=sys.stderr, flush=True)
        return None
    # The library by its soname (libfastrtps.so.2.14), the file the rmw loads: the wheels ship
    # copies under other names, and a copy loaded under another name is a second instance.
    names = sorted(n for n in glob.glob(os.path.join(sys.prefix, 'lib', 'libfastrtps.so.*'))
                   if re.search(r'\.so\.\d+\.\d+$', n))
    for name in names + [ctypes.util.find_library('fastrtps')]:
        if not name:
            continue
        try:
            getattr(ctypes.CDLL(name), _SET_VERBOSITY)(ctypes.c_int(_FASTDDS_LEVELS[level]))
            return level
        except (OSError, AttributeError):
            continue
    print(f'{FASTDDS_LOG_ENV}: no Fast DDS 2.x library with Log::SetVerbosity found; Fast DDS '
          'keeps its log level', file=sys.stderr, flush=True)
    return None
