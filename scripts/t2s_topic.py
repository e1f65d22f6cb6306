#!/usr/bin/env python3
"""Topic introspection on the rclpy graph API, like ``ros2 topic``.

    t2s_topic.py list [-v] [--domain-id N] [--timeout S]
    t2s_topic.py info TOPIC [-v] [--domain-id N] [--timeout S]
    t2s_topic.py echo TOPIC [-n COUNT] [--domain-id N] [--timeout S]
    t2s_topic.py hz   TOPIC [--window N] [--domain-id N] [--timeout S]

``list`` prints every topic with its type and publisher/subscriber counts (``-v`` adds each
endpoint's QoS); ``info`` shows one topic's endpoints and QoS; ``echo`` prints messages as YAML
documents separated by ``---``; ``hz`` prints the average rate over the last ``--window``
messages once per second. ``--timeout`` bounds the wait for discovery (list/info) or the whole
run (echo/hz; 0 = until Ctrl-C).
"""
from __future__ import annotations

import argparse
import array
import math
import os
import signal
import sys
import threading
import time
from typing import Any

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import rclpy  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402

from t2s_tools.nodes.recorder_node import import_message_type, qos_to_dict  # noqa: E402

try:  # full ROS installs have it; the pip wheels used here may not
    from rosidl_runtime_py import message_to_yaml as _message_to_yaml  # type: ignore
except ImportError:  # pragma: no cover - depends on the installation
    _message_to_yaml = None


# ------------------------------------------------------------------------------------------------
# YAML-like formatting
# ------------------------------------------------------------------------------------------------
def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        if math.isnan(value):
            return '.nan'
        if math.isinf(value):
            return '.inf' if value > 0 else '-.inf'
        return repr(value)
    if isinstance(value, (bytes, bytearray)):  # a ROS 'byte' field: show its value
        return str(value[0]) if len(value) == 1 else repr(bytes(value))
    if isinstance(value, str):
        needs_quotes = (value == '' or value.strip() != value or value[0] in '!&*[]{}|>%@`\'"#-?:,'
                        or ': ' in value or ' #' in value
                        or value.lower() in ('true', 'false', 'null', '~', 'yes', 'no'))
        if not needs_quotes:
            try:
                float(value)
                needs_quotes = True
            except ValueError:
                pass
        return "'" + value.replace("'", "''") + "'" if needs_quotes else value
    return str(value)


def _is_message(value: Any) -> bool:
    return hasattr(value, 'get_fields_and_field_types')


def _as_list(value: Any) -> list | None:
    if isinstance(value, (list, tuple, array.array)):
        return list(value)
    if hasattr(value, 'tolist') and not isinstance(value, (str, bytes)):
        return value.tolist()
    return None


def format_yaml(value: Any, indent: int = 0) -> list[str]:
    """Lines of a block-YAML rendering of a ROS message (field order of the message)."""
    pad = '  ' * indent
    lines: list[str] = []
    for name in value.get_fields_and_field_types():
        field = getattr(value, name)
        items = _as_list(field)
        if _is_message(field):
            lines.append(f'{pad}{name}:')
            lines.extend(format_yaml(field, indent + 1))
        elif items is not None:
            if not items:
                lines.append(f'{pad}{name}: []')
                continue
            lines.append(f'{pad}{name}:')
            for item in items:
                if _is_message(item):
                    sub = format_yaml(item, indent + 1)
                    if not sub:
                        lines.append(f'{pad}- {{}}')
                        continue
                    lines.append(f'{pad}- {sub[0].lstrip()}')
                    lines.extend(sub[1:])
                else:
                    lines.append(f'{pad}- {_scalar(item)}')
        else:
            lines.append(f'{pad}{name}: {_scalar(field)}')
    return lines


def message_to_yaml(msg: Any) -> str:
    if _message_to_yaml is not None:
        return _message_to_yaml(msg)
    return '\n'.join(format_yaml(msg)) + '\n'


# ------------------------------------------------------------------------------------------------
# Graph helpers
# ------------------------------------------------------------------------------------------------
def spin_for(node: Node, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=min(0.05, max(0.0, end - time.monotonic())))


def _graph_signature(node: Node) -> tuple:
    """Topics, types and endpoint counts: discovery is complete once this stops changing."""
    return tuple((topic, tuple(types), node.count_publishers(topic),
                  node.count_subscribers(topic))
                 for topic, types in sorted(node.get_topic_names_and_types()))


def wait_for_graph(node: Node, timeout_s: float, topic: str | None = None,
                   settle_s: float = 1.0) -> dict[str, list[str]]:
    """Graph topics after discovery: until ``topic`` has a publisher, or the graph (topics and
    endpoint counts) has been stable for ``settle_s`` with another node present, or timeout.
    """
    end = time.monotonic() + timeout_s
    last: tuple = ()
    stable_since = time.monotonic()
    while True:
        graph = dict(node.get_topic_names_and_types())
        if topic is not None and topic in graph and node.count_publishers(topic) > 0:
            return graph
        sig = _graph_signature(node)
        if sig != last:
            last, stable_since = sig, time.monotonic()
        elif (topic is None and time.monotonic() - stable_since >= settle_s
              and len(node.get_node_names()) > 1):  # someone besides us has been discovered
            return graph
        if time.monotonic() >= end:
            return graph
        spin_for(node, 0.05)


UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'


def endpoints(node: Node, topic: str, max_wait_s: float = 2.0) -> tuple[list, list]:
    """Publishers and subscriptions of ``topic``, waiting briefly until their node names resolve."""
    end = time.monotonic() + max_wait_s
    while True:
        pubs = node.get_publishers_info_by_topic(topic)
        subs = node.get_subscriptions_info_by_topic(topic)
        if (all(i.node_name != UNKNOWN_NODE for i in pubs + subs)
                or time.monotonic() >= end):
            return pubs, subs
        spin_for(node, 0.05)


def endpoint_name(info: Any) -> str:
    return info.node_namespace.rstrip('/') + '/' + info.node_name


def qos_text(qos: Any) -> str:
    d = qos_to_dict(qos)
    return (f"{d['reliability']}, {d['durability']}, history {d['history']}"
            f"{'' if d['history'] == 'unknown' else ' ' + str(d['depth'])}")


def subscription_qos(node: Node, topic: str, depth: int = 100) -> QoSProfile:
    """Compatible with every publisher; transient-local if they all are (latched values)."""
    offers = [i.qos_profile for i in node.get_publishers_info_by_topic(topic)]
    reliable = bool(offers) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offers)
    latched = bool(offers) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                   for q in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------
def cmd_list(node: Node, args: argparse.Namespace) -> int:
    graph = wait_for_graph(node, args.timeout)
    width = max([len(t) for t in graph] + [5])
    for topic, types in sorted(graph.items()):
        pubs, subs = endpoints(node, topic, 1.0 if args.verbose else 0.0)
        print(f'{topic:<{width}}  [{", ".join(types)}]  {len(pubs)} pub  {len(subs)} sub')
        if args.verbose:
            for kind, infos in (('pub', pubs), ('sub', subs)):
                for i in infos:
                    print(f'    {kind} {endpoint_name(i)}: {qos_text(i.qos_profile)}')
    return 0


def cmd_info(node: Node, args: argparse.Namespace) -> int:
    graph = wait_for_graph(node, args.timeout)  # settled, so that all endpoints are counted
    if args.topic not in graph:
        print(f'unknown topic {args.topic}', file=sys.stderr)
        return 1
    pubs, subs = endpoints(node, args.topic)
    print(f'Type: {", ".join(graph[args.topic])}')
    print(f'Publisher count: {len(pubs)}')
    print(f'Subscription count: {len(subs)}')
    for title, infos in (('Publishers', pubs), ('Subscriptions', subs)):
        if infos:
            print(f'{title}:')
        for i in infos:
            print(f'  {endpoint_name(i)}: {qos_text(i.qos_profile)}')
            if args.verbose:
                print('    ' + str(i).replace('\n', '\n    '))
    return 0


def _resolve_type(node: Node, args: argparse.Namespace):
    graph = wait_for_graph(node, args.timeout or 5.0, args.topic)
    types = graph.get(args.topic)
    if not types:
        print(f'topic {args.topic} not found on the graph', file=sys.stderr)
        return None
    if len(types) != 1:
        print(f'topic {args.topic} has several types: {types}', file=sys.stderr)
        return None
    return import_message_type(types[0])


def _run(node: Node, stop: threading.Event, timeout_s: float, done=lambda: False) -> None:
    end = time.monotonic() + timeout_s if timeout_s > 0 else None
    while not stop.is_set() and not done() and (end is None or time.monotonic() < end):
        rclpy.spin_once(node, timeout_sec=0.05)


def cmd_echo(node: Node, args: argparse.Namespace, stop: threading.Event) -> int:
    msg_type = _resolve_type(node, args)
    if msg_type is None:
        return 1
    seen = [0]

    def on_msg(msg) -> None:
        sys.stdout.write(message_to_yaml(msg) + '---\n')
        sys.stdout.flush()
        seen[0] += 1

    node.create_subscription(msg_type, args.topic, on_msg, subscription_qos(node, args.topic))
    _run(node, stop, args.timeout, lambda: args.count > 0 and seen[0] >= args.count)
    return 0 if seen[0] or args.count == 0 else 2


def cmd_hz(node: Node, args: argparse.Namespace, stop: threading.Event) -> int:
    msg_type = _resolve_type(node, args)
    if msg_type is None:
        return 1
    stamps: list[float] = []
    total = [0]

    def on_msg(_data) -> None:
        stamps.append(time.monotonic())
        del stamps[:-args.window - 1]
        total[0] += 1

    node.create_subscription(msg_type, args.topic, on_msg, subscription_qos(node, args.topic),
                             raw=True)

    def report() -> None:
        if len(stamps) < 2:
            print('no new messages' if not total[0] else f'{total[0]} message(s) so far')
            return
        gaps = [b - a for a, b in zip(stamps, stamps[1:])]
        mean = sum(gaps) / len(gaps)
        std = math.sqrt(sum((g - mean) ** 2 for g in gaps) / len(gaps))
        print(f'average rate: {1.0 / mean:.3f}\n\tmin: {min(gaps):.3f}s max: {max(gaps):.3f}s '
              f'std dev: {std:.5f}s window: {len(gaps) + 1}', flush=True)

    node.create_timer(1.0, report)
    _run(node, stop, args.timeout)
    report()
    return 0 if total[0] else 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--domain-id', type=int, default=None, help='ROS domain id')
    common.add_argument('--timeout', type=float, default=None, metavar='S',
                        help='discovery wait (list/info, default 3 s) or run time (echo/hz, '
                             'default until Ctrl-C)')
    p = sub.add_parser('list', parents=[common], help='topics with types and endpoint counts')
    p.add_argument('-v', '--verbose', action='store_true', help='QoS of every endpoint')
    p = sub.add_parser('info', parents=[common], help='endpoints and QoS of one topic')
    p.add_argument('topic')
    p.add_argument('-v', '--verbose', action='store_true')
    p = sub.add_parser('echo', parents=[common], help='print messages as YAML')
    p.add_argument('topic')
    p.add_argument('-n', '--count', type=int, default=0, help='exit after COUNT messages')
    p = sub.add_parser('hz', parents=[common], help='message rate')
    p.add_argument('topic')
    p.add_argument('--window', type=int, default=100, help='messages in the rate window')
    args = parser.parse_args(argv)
    if args.timeout is None:
        args.timeout = 3.0 if args.command in ('list', 'info') else 0.0

    stop = threading.Event()
    rclpy.init(domain_id=args.domain_id, signal_handler_options=SignalHandlerOptions.NO)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    node = Node('t2s_topic', start_parameter_services=False)
    try:
        if args.command == 'list':
            return cmd_list(node, args)
        if args.command == 'info':
            return cmd_info(node, args)
        if args.command == 'echo':
            return cmd_echo(node, args, stop)
        return cmd_hz(node, args, stop)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
