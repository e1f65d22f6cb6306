"""Explicit QoS of every stack topic (docs/interfaces.md)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Commands, states, clock and per-step diagnostics: reliable, volatile, keep last 100.
STREAM = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: Latest weights and episode status: reliable, transient local, keep last 1 (late joiners get it).
LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Subscriptions that must not lose a message of a fast lockstep run even when their callback is
#: briefly slower than the stream (learner during an update, monitor, recorder): reliable, depth 1000.
BUFFERED = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
