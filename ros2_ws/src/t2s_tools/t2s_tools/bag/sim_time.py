"""Log times in sim time, as ``ros2 bag record --use-sim-time`` writes them.

A lockstep episode runs several times faster than real time, so a log whose log times are the wall
clock plays its 20 s of sim time in a few seconds. Recorded in sim time, a message's log time is the
latest ``/clock`` the recorder received before it (0 before the first one, as a ROS node's sim clock
reads), so every viewer and ``replay.py --rate 1`` play a 20 s episode in 20 s. The publish time
stays the publisher's (wall-clock) send time, and the wall receive times of the first and last
message go into the log's ``t2s_recording`` metadata record (:meth:`SimClock.metadata`).
"""
from __future__ import annotations

from dataclasses import dataclass

from t2s_common.core import topics

#: Name of the MCAP metadata record that says which clock the log times are on.
METADATA_NAME = 't2s_recording'


def clock_ns(data: bytes) -> int:
    """Time (ns) of a serialized ``rosgraph_msgs/Clock``.

    Raises:
        ValueError: the bytes are not a ``rosgraph_msgs/Clock``.
    """
    # rclpy here only: the bag package is ROS-free, this is the recorder's and bridge's path
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    try:
        stamp = deserialize_message(data, Clock).clock
    except Exception as exc:  # noqa: BLE001 - rclpy raises its own error types for bad bytes
        raise ValueError(f'not a clock message ({len(data)} bytes): {exc}') from None
    return stamp.sec * 1_000_000_000 + stamp.nanosec


@dataclass
class SimClock:
    """The sim time a recorder reads from ``/clock``, and the wall times it saw messages at."""

    now_ns: int = 0
    """Latest ``/clock`` (0 before the first)."""
    clocks: int = 0
    """``/clock`` messages taken."""
    malformed: int = 0
    """``/clock`` messages that could not be read (the sim time stays where it was)."""
    first_wall_ns: int | None = None
    last_wall_ns: int | None = None

    def log_time(self, topic: str, data: bytes, wall_ns: int) -> int:
        """Log time of a message of ``topic`` received at ``wall_ns``: the sim time after taking it
        (a ``/clock`` message is logged at its own time); never goes backwards.
        """
        if topic == topics.CLOCK:
            try:
                self.now_ns = max(self.now_ns, clock_ns(data))
                self.clocks += 1
            except ValueError:
                self.malformed += 1
        if self.first_wall_ns is None:
            self.first_wall_ns = wall_ns
        self.last_wall_ns = wall_ns
        return self.now_ns

    def metadata(self) -> dict[str, str]:
        """The ``t2s_recording`` metadata record (string values, as MCAP stores them)."""
        return {'log_time': 'sim', 'clock_topic': topics.CLOCK, 'clock_messages': str(self.clocks),
                'malformed_clock_messages': str(self.malformed),
                'wall_first_receive_ns': str(self.first_wall_ns or 0),
                'wall_last_receive_ns': str(self.last_wall_ns or 0)}


__all__ = ['METADATA_NAME', 'SimClock', 'clock_ns']
