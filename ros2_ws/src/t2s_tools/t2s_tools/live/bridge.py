"""Live bridge: serves the stack's topics to Foxglove / Lichtblick over the Foxglove WebSocket protocol.

A separate process (``scripts/live.py``, ``run_stack.py --live``) that joins the stack's ROS domain
like the recorder does: it re-scans the graph every ``--scan-period`` seconds and subscribes to
every new wanted topic with ``raw=True`` (the serialized CDR bytes, never decoded here). Each topic
becomes one channel of a ``foxglove-sdk`` WebSocket server (subprotocol ``foxglove.sdk.v1``),
message encoding ``cdr``, schema encoding ``ros2msg`` with the same schema text the recorder writes
into its MCAP files (:func:`t2s_tools.bag.msgdefs.schema_text`), so any Foxglove client decodes the
live data exactly as it decodes a recorded log.

It never slows the stack down:

* Subscriptions are best effort (compatible with every publisher): the middleware drops what the
  bridge does not take in time instead of making a reliable writer wait or re-send; only latched
  topics (transient local, one message each) are read reliably, so a late-joining viewer still
  gets the configuration and the latest weights.
* ``--max-rate TOPIC=HZ`` caps each topic's forwarded rate (:mod:`t2s_tools.live.throttle`);
  what comes sooner is dropped before any copy.
* The WebSocket server keeps at most ``--backlog`` messages per client and drops the oldest for a
  slow client.
* It runs at a lower CPU priority (``--nice``, default 10): where the stack's nodes and the bridge
  compete for a core, the kernel gives it to the nodes.
* The executor is rclpy's EventsExecutor: about a third of the CPU time of the
  SingleThreadedExecutor for the same stream (measured: 1.3 s instead of 3.9 s of user time for a
  t2s lockstep episode and 30 s of idling), which matters on a machine the stack's own nodes fill.

A bridge started by hand on the domain of a lockstep stack that is still starting up counts as a
state subscriber in the simulator's start-up handshake and can let the episode start before a
node of the stack is subscribed; ``run_stack.py --live`` counts the bridge in the handshake.

Times: with ``--use-sim-time`` (lockstep runs, as ``run_stack.py`` passes it) a message's log time
is the latest ``/clock`` received, and the server advertises the ``time`` capability and sends the
sim time to its clients, so a viewer's timeline runs in sim time; otherwise the wall clock.

Bound to 127.0.0.1 unless ``--host`` says otherwise. SIGINT/SIGTERM stop it; it then prints one JSON
line with the messages forwarded and dropped per topic.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import re
import signal
import struct
import sys
import threading
import time
from typing import Any

import foxglove
import rclpy
from foxglove.websocket import Capability
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from t2s_common.core import topics
from t2s_tools.bag.msgdefs import MsgDefinitionNotFound, long_name, schema_text
from t2s_tools.bag.recording import is_hidden
from t2s_tools.bag.sim_time import clock_ns
from t2s_tools.live.throttle import Throttle, parse_max_rates
from t2s_tools.nodes.recorder_node import import_message_type

DEFAULT_PORT = 8765
DEFAULT_HOST = '127.0.0.1'
#: Depth of a best-effort stream subscription: what the bridge may hold between two spins.
STREAM_DEPTH = 10
#: Sim time is sent to the clients at most this often (Hz).
TIME_BROADCAST_HZ = 30.0


def qos_for(offers: list[QoSProfile]) -> QoSProfile:
    """Best effort volatile, except reliable transient local if every publisher is latched."""
    latched = bool(offers) and all(o.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                   and o.reliability == ReliabilityPolicy.RELIABLE for o in offers)
    if latched:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(o.depth for o in offers),
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


class BridgeNode(Node):
    """Discovers topics, subscribes raw, logs every forwarded message on its Foxglove channel."""

    def __init__(self, args: argparse.Namespace, context: Any, server: Any) -> None:
        super().__init__('t2s_live_bridge', start_parameter_services=False)
        self._foxglove = foxglove
        self.args = args
        self.fg_context = context
        self.server = server
        self.throttle = Throttle(parse_max_rates(args.max_rate))
        self.channels: dict[str, Any] = {}
        self.skipped: dict[str, str] = {}
        self._subs: dict[str, Any] = {}
        self.sim_ns: int | None = None
        self._last_time_sent = 0
        self._exclude = re.compile(args.exclude) if args.exclude else None
        self.create_timer(args.scan_period, self.scan)
        self.scan()

    def wanted(self, topic: str) -> bool:
        """Topics given with ``--topics``, else every non-hidden topic not ``--exclude``d."""
        if self.args.topics:
            return topic in self.args.topics
        if self._exclude is not None and self._exclude.fullmatch(topic):
            return False
        return not is_hidden(topic)

    def scan(self) -> None:
        """Advertise and subscribe to wanted topics that appeared since the last scan."""
        for topic, types in sorted(self.get_topic_names_and_types()):
            if topic in self.channels or topic in self.skipped or not self.wanted(topic):
                continue
            if len(types) != 1:
                self.skipped[topic] = f'{len(types)} types on the graph: {list(types)}'
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            type_name = long_name(types[0])
            try:
                msg_type = import_message_type(type_name)
                schema = schema_text(type_name)
            except (ImportError, AttributeError, ValueError, MsgDefinitionNotFound) as exc:
                self.skipped[topic] = f'{type_name}: {exc}'
                self.get_logger().warning(f'not bridging {topic}: {exc}')
                continue
            fg = self._foxglove
            self.channels[topic] = fg.Channel(
                topic, message_encoding='cdr', context=self.fg_context,
                schema=fg.Schema(name=type_name, encoding='ros2msg', data=schema.encode()))
            self._subs[topic] = self.create_subscription(
                msg_type, topic, functools.partial(self._on_message, topic),
                qos_for([i.qos_profile for i in infos]), raw=True)
            self.get_logger().info(f'bridging {topic} [{type_name}]')

    def _on_message(self, topic: str, data: bytes) -> None:
        now = time.monotonic_ns()
        if topic == topics.CLOCK and self.args.use_sim_time:
            try:
                self.sim_ns = clock_ns(data)
            except (ValueError, struct.error) as exc:
                self.get_logger().warning(f'ignoring a malformed /clock message: {exc}')
            else:
                if now - self._last_time_sent >= 1e9 / TIME_BROADCAST_HZ:
                    self.server.broadcast_time(self.sim_ns)
                    self._last_time_sent = now
        if not self.throttle.allow(topic, now):
            return
        if self.args.use_sim_time:
            log_time = self.sim_ns if self.sim_ns is not None else 0
        else:
            log_time = time.time_ns()
        self.channels[topic].log(data, log_time=log_time)

    def report(self) -> dict:
        """Messages forwarded and dropped per topic, and topics not bridged."""
        return {'forwarded': dict(sorted(self.throttle.forwarded.items())),
                'dropped': dict(sorted(self.throttle.dropped.items())),
                'skipped': dict(self.skipped)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog='live.py', description=__doc__.split('\n')[0])
    ap.add_argument('--port', type=int, default=DEFAULT_PORT,
                    help=f'WebSocket port (default {DEFAULT_PORT}; 0: any free port, printed)')
    ap.add_argument('--host', default=DEFAULT_HOST,
                    help=f'address to bind (default {DEFAULT_HOST}: this machine only)')
    ap.add_argument('--max-rate', action='append', default=[], metavar='[TOPIC=]HZ',
                    help='forward at most HZ messages per second of TOPIC (without TOPIC: of every '
                         'topic not named); 0 = no cap; repeatable')
    ap.add_argument('--topics', nargs='+', default=[], metavar='TOPIC',
                    help='bridge only these topics (default: every non-hidden topic)')
    ap.add_argument('--exclude', default='', metavar='REGEX', help='topics not to bridge')
    ap.add_argument('--use-sim-time', action='store_true',
                    help='log times and the viewer\'s clock from /clock (lockstep runs)')
    ap.add_argument('--scan-period', type=float, default=0.25, metavar='S',
                    help='graph re-scan period (default 0.25 s)')
    ap.add_argument('--backlog', type=int, default=1024,
                    help='messages buffered per client before the oldest are dropped')
    ap.add_argument('--duration', type=float, default=0.0, metavar='S',
                    help='stop after S seconds (default: until SIGINT/SIGTERM)')
    ap.add_argument('--domain-id', type=int, default=None, help='ROS domain id')
    ap.add_argument('--nice', type=int, default=10, metavar='N',
                    help='run at niceness N (default 10: the stack\'s nodes get the CPU first; '
                         '0: unchanged)')
    args = ap.parse_args(argv)
    if not 0 <= args.nice <= 19:
        ap.error(f'--nice {args.nice}: must be 0..19')
    try:
        parse_max_rates(args.max_rate)
    except ValueError as exc:
        ap.error(str(exc))
    if args.exclude:
        try:
            re.compile(args.exclude)
        except re.error as exc:
            ap.error(f'--exclude {args.exclude!r}: {exc}')
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the bridge until SIGINT/SIGTERM (or ``--duration``); returns the exit status."""
    if argv is None:
        argv = rclpy.utilities.remove_ros_args(sys.argv)[1:]
    args = parse_args(argv)
    if os.nice(0) < args.nice:
        os.nice(args.nice - os.nice(0))
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    context = foxglove.Context()
    try:
        server = foxglove.start_server(
            name='t2s', host=args.host, port=args.port, context=context,
            capabilities=[Capability.Time] if args.use_sim_time else [],
            message_backlog_size=args.backlog)
    except RuntimeError as exc:
        print(f'live.py: cannot serve on {args.host}:{args.port}: {exc}', file=sys.stderr)
        return 1
    print(json.dumps({'listening': f'ws://{args.host}:{server.port}', 'port': server.port}),
          flush=True)
    rclpy.init(args=sys.argv, domain_id=args.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = BridgeNode(args, context, server)
        executor = EventsExecutor()
        executor.add_node(node)
        end = time.monotonic() + args.duration if args.duration > 0 else None
        while not stop.is_set() and rclpy.ok() and (end is None or time.monotonic() < end):
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            print(json.dumps(node.report()), flush=True)
            node.destroy_node()
        server.stop()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


__all__ = ['BridgeNode', 'DEFAULT_HOST', 'DEFAULT_PORT', 'clock_ns', 'main', 'parse_args',
           'qos_for']
