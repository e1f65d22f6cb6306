"""rclpy recorder: subscribes to the graph's topics and writes rosbag2-layout MCAP.

Every ``scan_period_s`` the node lists the graph's topics, and for each new wanted topic that has
publishers it subscribes with ``raw=True`` (bytes as received), a QoS compatible with all
publishers (reliable/transient-local when they all are, so latched messages arrive), keeping all
received samples of a reliable topic until they are written (KEEP_ALL). ``log_time`` is the
middleware's receive timestamp, ``publish_time`` the publisher's source timestamp (both from the
``MessageInfo`` rclpy passes to two-argument callbacks); the writer's sequence number counts
what was missed (:class:`~t2s_tools.bag.recording.LossTracker`, in the summary and the log).
With ``--use-sim-time`` the log time is the latest ``/clock`` at receipt instead
(:mod:`t2s_tools.bag.sim_time`).

A recorder that was not scheduled for a while (a loaded machine, SIGSTOP) must still get everything:
the stack's writers keep a whole episode for it (t2s_common.ros.qos.STREAM), its subscriptions keep
everything received until written, its stop request takes the whole backlog (:data:`DRAIN_MAX_S`),
and its Fast DDS profile (t2s_common's ``config/fastdds_recorder.xml``, in place of the stack's
host-only one: :func:`use_recorder_profile`) sizes its shared-memory port for a whole episode and
keeps the writers from declaring it broken after 1 s without the recorder running. What it still
misses is counted and reported.

SIGINT and SIGTERM end the recording: pending messages are taken, the file is finished, and the
per-topic counts are printed (plus one JSON line with ``--json``).

The episode runner starts one recorder process per episode. The executor is the
SingleThreadedExecutor.

Usage: ``recorder_node [-o OUT.mcap] [--all | --topics T ...] [--duration S] [--json]``.
"""
from __future__ import annotations

import argparse
import functools
import importlib
import os
import signal
import sys
import threading
import time
from datetime import datetime
from typing import Any

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from t2s_common.ros.qos import (
    HOST_ONLY_PROFILE,
    PROFILES_ENV,
    RECORDER_PROFILE,
    apply_fastdds_log_level,
    profile_path,
)
from t2s_tools.bag.recording import RecorderSettings, RecordSession, request_for_offers
from t2s_tools.bag.writer import qos_profile_dict


def import_message_type(type_name: str) -> type:
    """``pkg/msg/Type`` -> the generated Python message class."""
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def _duration_ns(d: Any) -> int | None:
    ns = getattr(d, 'nanoseconds', None)
    return None if ns is None else int(ns)


def qos_to_dict(qos: QoSProfile) -> dict[str, Any]:
    """rclpy QoS profile (as reported by the graph) -> rosbag2 offered-QoS dict."""
    return qos_profile_dict(
        history=qos.history.name.lower(),
        depth=qos.depth,
        reliability=qos.reliability.name.lower(),
        durability=qos.durability.name.lower(),
        deadline_ns=_duration_ns(qos.deadline),
        lifespan_ns=_duration_ns(qos.lifespan),
        liveliness=qos.liveliness.name.lower(),
        liveliness_lease_duration_ns=_duration_ns(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions,
    )


#: A gap between two upkeep ticks (every 0.1 s) longer than this is logged (s).
STALL_REPORT_S = 1.0


class RecorderNode(Node):
    """Discovers topics, subscribes raw, hands every message to a :class:`RecordSession`."""

    def __init__(self, settings: RecorderSettings) -> None:
        super().__init__('t2s_recorder', start_parameter_services=False)
        self.settings = settings
        self.session = RecordSession(settings)
        self._subs: dict[str, Any] = {}
        self._matched: dict[str, int] = {}
        self._last_tick = time.monotonic()
        self.received = 0
        self.create_timer(settings.scan_period_s, self.scan)
        self.create_timer(0.1, self._tick)
        self.get_logger().info(f'recording to {self.session.writer.path}')
        self.scan()

    def scan(self) -> None:
        """Subscribe to wanted topics that appeared since the last scan; note topics with several
        writers at once (their losses cannot be counted).
        """
        for topic, tracker in self.session.losses.items():
            if not tracker.shared:
                tracker.note_writers(self.count_publishers(topic))
            matched = self._subs[topic].get_publisher_count()
            if matched != self._matched.get(topic):
                self.get_logger().info(f'{topic}: {matched} matched publisher(s) '
                                       f'({tracker.stats.received} received)')
                self._matched[topic] = matched
        graph = dict(self.get_topic_names_and_types())
        for topic, type_name in self.session.plan(graph):
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue  # only subscribers so far: wait for a publisher to learn its QoS
            try:
                msg_type = import_message_type(type_name)
            except (ImportError, AttributeError, ValueError) as exc:
                self.session.skipped[topic] = f'cannot import {type_name}: {exc}'
                self.get_logger().warning(f'not recording {topic}: {self.session.skipped[topic]}')
                continue
            offers = [qos_to_dict(i.qos_profile) for i in infos]
            req = request_for_offers(offers, self.settings.depth, self.settings.keep_all)
            qos = QoSProfile(
                history=(HistoryPolicy.KEEP_ALL if req.history == 'keep_all'
                         else HistoryPolicy.KEEP_LAST), depth=req.depth,
                reliability=(ReliabilityPolicy.RELIABLE if req.reliability == 'reliable'
                             else ReliabilityPolicy.BEST_EFFORT),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if req.durability == 'transient_local'
                            else DurabilityPolicy.VOLATILE))
            type_hash = str(infos[0].topic_type_hash)
            self.session.add_topic(topic, type_name, offers,
                                   type_hash if type_hash.startswith('RIHS') else '')
            events = SubscriptionEventCallbacks(
                message_lost=functools.partial(self._on_lost, topic))
            self._subs[topic] = self.create_subscription(
                msg_type, topic, functools.partial(self._on_message, topic), qos, raw=True,
                event_callbacks=events)
            self.get_logger().info(
                f'subscribed {topic} [{type_name}] {req.reliability}/{req.durability} '
                f'{req.history} {req.depth} ({len(infos)} publisher(s))')

    def _on_lost(self, topic: str, info: Any) -> None:
        """The middleware reports samples of ``topic`` lost (counted, logged)."""
        change = int(getattr(info, 'total_count_change', 0))
        self.session.losses[topic].stats.middleware_lost += change
        self.get_logger().error(f'{change} message(s) on {topic} lost (middleware report)')

    def _on_message(self, topic: str, data: bytes, info: dict) -> None:
        now = time.time_ns()
        recv = int(info.get('received_timestamp') or 0) or now
        sent = int(info.get('source_timestamp') or 0) or recv
        seq = int(info.get('publication_sequence_number') or 0)
        self.session.on_message(topic, data, recv, sent, seq)
        self.received += 1

    def _tick(self) -> None:
        now = time.monotonic()
        if now - self._last_tick > STALL_REPORT_S:
            self.get_logger().warning(f'the recorder was not scheduled for {now - self._last_tick:.1f} s '
                                      f'({self.received} messages received so far)')
        self._last_tick = now
        self.session.tick()

    def finish(self) -> dict[str, int]:
        """Close the file; return messages per topic."""
        return self.session.close()


def use_recorder_profile(env) -> None:
    """In ``env``: the recorder's Fast DDS profile in place of the stack's host-only one (or of
    none, with localhost discovery); a profile of the user's is left alone.
    """
    current = env.get(PROFILES_ENV, '')
    if current == profile_path(HOST_ONLY_PROFILE) or (
            not current and env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'):
        env[PROFILES_ENV] = profile_path(RECORDER_PROFILE)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog='recorder_node', description=__doc__.split('\n')[0])
    parser.add_argument('-o', '--output', default=None,
                        help='output .mcap file (default t2s_<date>_<time>.mcap)')
    sel = parser.add_mutually_exclusive_group()
    sel.add_argument('--all', action='store_true', help='record every topic (default)')
    sel.add_argument('--topics', nargs='+', default=[], metavar='TOPIC',
                     help='record only these topics (subscribed when they appear)')
    parser.add_argument('--exclude', default='', metavar='REGEX',
                        help='with --all: topics matching this regex are not recorded')
    parser.add_argument('--include-hidden', action='store_true', help='also record hidden topics')
    parser.add_argument('--duration', type=float, default=0.0, metavar='S',
                        help='stop after S seconds (default: until SIGINT/SIGTERM)')
    parser.add_argument('--scan-period', type=float, default=0.25, metavar='S',
                        help='graph re-scan period (default 0.25 s)')
    parser.add_argument('--chunk-size', type=int, default=None, metavar='BYTES')
    parser.add_argument('--flush-interval', type=float, default=None, metavar='S',
                        help='close a chunk at the latest S seconds after its first message')
    parser.add_argument('--depth', type=int, default=1000,
                        help='subscription depth (>= 100) of best-effort topics (and of reliable '
                             'ones with --keep-last)')
    parser.add_argument('--keep-last', action='store_true',
                        help='reliable topics too keep only the last --depth samples (default: '
                             'all until written)')
    parser.add_argument('--domain-id', type=int, default=None, help='ROS domain id')
    parser.add_argument('--use-sim-time', action='store_true',
                        help='log times in sim time: the latest /clock at receipt, as ros2 bag '
                             'record --use-sim-time (lockstep runs)')
    parser.add_argument('--json', action='store_true', help='also print the counts as JSON')
    return parser.parse_args(argv)


def settings_from_args(args: argparse.Namespace) -> RecorderSettings:
    extra = {}
    if args.chunk_size is not None:
        extra['chunk_size'] = args.chunk_size
    if args.flush_interval is not None:
        extra['flush_interval_s'] = args.flush_interval
    output = args.output or datetime.now().strftime('t2s_%Y%m%d_%H%M%S.mcap')
    return RecorderSettings(output=output, topics=tuple(args.topics), exclude=args.exclude,
                            duration_s=args.duration, scan_period_s=args.scan_period,
                            depth=args.depth, include_hidden=args.include_hidden,
                            use_sim_time=args.use_sim_time, keep_all=not args.keep_last, **extra)


#: How long the recorder, asked to stop, keeps taking what is already queued (s): a recorder that
#: was not scheduled for a while has its whole backlog in its subscriptions' histories (the writers
#: have it acknowledged and may be gone), and all of it must reach the file. Below the 15 s
#: :meth:`t2s_tools.stack.processes.Stack.stop` waits before SIGKILL.
DRAIN_MAX_S = 12.0
#: The backlog is taken once no message arrived for this long (s).
DRAIN_QUIET_S = 0.25


def _drain(executor: Executor, node: RecorderNode, max_s: float = DRAIN_MAX_S) -> None:
    """Take what is already queued: spin until nothing new arrives for :data:`DRAIN_QUIET_S` (at
    most ``max_s``; logged if that is not enough).
    """
    deadline = time.monotonic() + max_s
    quiet_since = time.monotonic()
    last = node.received
    while time.monotonic() - quiet_since < DRAIN_QUIET_S:
        if time.monotonic() >= deadline:
            node.get_logger().error(f'still receiving {max_s:.0f} s after the stop request: what '
                                    'arrives later is not in the log')
            return
        executor.spin_once(timeout_sec=0.02)
        if node.received != last:
            last = node.received
            quiet_since = time.monotonic()


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = rclpy.utilities.remove_ros_args(sys.argv)[1:]
    args = parse_args(argv)
    settings = settings_from_args(args)
    stop = threading.Event()
    use_recorder_profile(os.environ)

    def on_signal(signum, _frame) -> None:
        stop.set()

    apply_fastdds_log_level()   # T2S_FASTDDS_LOG (docs/interfaces.md)
    rclpy.init(args=sys.argv, domain_id=args.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        node, counts = _record(settings, stop)
    finally:
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(node.session.report(counts), flush=True)
    if args.json:
        print(node.session.report(counts, as_json=True), flush=True)
    return 0


def _record(settings: RecorderSettings,
            stop: threading.Event) -> tuple[RecorderNode, dict[str, int]]:
    """Record one file until ``stop``, shutdown or ``settings.duration_s``;
    returns the node (destroyed) and the messages per topic.
    """
    node = RecorderNode(settings)
    # Not the EventsExecutor: it fails on raw subscriptions with message info (rclpy 7.1).
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    end = time.monotonic() + settings.duration_s if settings.duration_s > 0 else None
    counts: dict[str, int] = {}
    try:
        while not stop.is_set() and rclpy.ok():
            if end is not None and time.monotonic() >= end:
                break
            executor.spin_once(timeout_sec=0.05)
        if rclpy.ok():
            _drain(executor, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        counts = node.finish()
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_node()
    return node, counts


if __name__ == '__main__':
    sys.exit(main())
