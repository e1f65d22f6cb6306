"""Explicit QoS of every stack topic (docs/interfaces.md)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Commands, states, clock and per-step diagnostics: reliable, volatile, keep last 1000. A reliable
#: KEEP_LAST writer drops its oldest unacknowledged sample once ``depth`` are pending, so the
#: writer's depth bounds how far a reader (recorder, monitor on a loaded machine) may fall behind
#: without losing data: 1000 = a whole 20 s episode at 50 Hz. Memory is used only while a reader lags.
STREAM = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Latest weights and episode status: reliable, transient local, keep last 1 (late joiners get it).
LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Subscriptions that must not lose a message of a fast lockstep run even when their callback is
#: briefly slower than the stream (learner during an update, monitor, recorder): reliable, depth 1000.
BUFFERED = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
