#!/usr/bin/env python3
"""Republish a recorded MCAP log on its topics with the recorded timing (like ``ros2 bag play``).

    replay.py LOG.mcap [--rate R] [--topics T ...] [--loop] [--domain-id N]
                       [--wait-subscribers S] [--json]

Messages go out as the recorded CDR bytes (``Publisher.publish(bytes)``), spaced by their
recorded log times divided by ``--rate``. ``/clock`` is republished from the log like any other
topic, so nodes with ``use_sim_time`` follow it. Each topic's publisher QoS comes from the
recorded ``offered_qos_profiles``: the reliability and durability of the first recorded
publisher, keep-last depth 1 for transient-local topics (the latest latched value, as the stack's
weights) and 100 otherwise.

The pieces are separate for re-use (e.g. a ``--reproduce`` mode that feeds a controller):
``t2s_tools.bag.reader.iter_log_messages`` yields the raw messages, :func:`make_publishers` builds
publishers from the log's topics, :func:`play` paces and publishes.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from typing import Iterable

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import rclpy  # noqa: E402
from rclpy.duration import Duration  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.signals import SignalHandlerOptions  # noqa: E402

from t2s_common.plants import PLANTS  # noqa: E402
from t2s_tools.bag.reader import RawMessage, TopicInfo, iter_log_messages, topic_infos  # noqa: E402
from t2s_tools.experiments.reproduce import reproduce  # noqa: E402
from t2s_tools.nodes.recorder_node import import_message_type  # noqa: E402

#: Publisher depth of volatile topics on replay.
VOLATILE_DEPTH = 100


def qos_for_replay(info: TopicInfo) -> QoSProfile:
    """Publisher QoS for a recorded topic (see module docstring)."""
    offer = info.offered_qos[0] if info.offered_qos else {}
    latched = offer.get('durability') == 'transient_local'
    best_effort = offer.get('reliability') == 'best_effort'
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1 if latched else VOLATILE_DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def make_publishers(node: Node, infos: dict[str, TopicInfo],
                    topics: Iterable[str] | None = None) -> dict[str, object]:
    """One publisher per recorded topic (restricted to ``topics`` if given)."""
    wanted = set(topics) if topics else None
    pubs = {}
    for name, info in sorted(infos.items()):
        if wanted is not None and name not in wanted:
            continue
        try:
            msg_type = import_message_type(info.type_name)
        except (ImportError, AttributeError, ValueError) as exc:
            node.get_logger().warning(f'skipping {name}: cannot import {info.type_name}: {exc}')
            continue
        pubs[name] = node.create_publisher(msg_type, name, qos_for_replay(info))
    return pubs


def wait_for_subscribers(pubs: dict[str, object], timeout_s: float,
                         stop: threading.Event) -> bool:
    """Wait until every publisher has a matched subscription (or the timeout). Returns success."""
    end = time.monotonic() + timeout_s
    while not stop.is_set():
        if all(p.get_subscription_count() > 0 for p in pubs.values()):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.02)
    return False


def play(pubs: dict[str, object], messages: Iterable[RawMessage], rate: float,
         stop: threading.Event, counts: dict[str, int]) -> None:
    """Publish ``messages`` on ``pubs``, spaced by their log times divided by ``rate``."""
    t_wall0 = None
    t_log0 = 0
    for m in messages:
        pub = pubs.get(m.topic)
        if pub is None:
            continue
        if t_wall0 is None:
            t_wall0, t_log0 = time.monotonic(), m.log_time_ns
        target = t_wall0 + (m.log_time_ns - t_log0) * 1e-9 / rate
        while not stop.is_set():
            delay = target - time.monotonic()
            if delay <= 0:
                break
            time.sleep(min(delay, 0.05))
        if stop.is_set():
            return
        pub.publish(m.data)
        counts[m.topic] = counts.get(m.topic, 0) + 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('log', help='recorded .mcap file')
    parser.add_argument('--rate', type=float, default=1.0, help='playback speed factor')
    parser.add_argument('--topics', nargs='+', default=None, metavar='TOPIC',
                        help='replay only these topics')
    parser.add_argument('--loop', action='store_true', help='repeat until interrupted')
    parser.add_argument('--domain-id', type=int, default=None, help='ROS domain id')
    parser.add_argument('--wait-subscribers', type=float, default=0.0, metavar='S',
                        help='first wait up to S s until every topic has a subscriber')
    parser.add_argument('--json', action='store_true', help='print counts as one JSON line')
    parser.add_argument('--reproduce', action='store_true',
                        help='no publishing: feed the recorded states and weights to a fresh '
                             'controller and compare its commands with the recorded ones')
    parser.add_argument('--tolerance', type=float, default=1e-9,
                        help='--reproduce: largest accepted command difference (N)')
    parser.add_argument('--plant', default=None, choices=PLANTS,
                        help='--reproduce: the plant of the log (default: as recorded, else planar)')
    args = parser.parse_args(argv)
    if args.rate <= 0:
        parser.error('--rate must be > 0')
    if args.reproduce:
        return reproduce_main(args)

    infos = topic_infos(args.log)
    stop = threading.Event()
    rclpy.init(domain_id=args.domain_id, signal_handler_options=SignalHandlerOptions.NO)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    node = Node('t2s_replay', start_parameter_services=False)
    counts: dict[str, int] = {}
    try:
        pubs = make_publishers(node, infos, args.topics)
        if not pubs:
            print('nothing to replay', file=sys.stderr)
            return 1
        if args.wait_subscribers > 0 and not wait_for_subscribers(pubs, args.wait_subscribers,
                                                                  stop):
            missing = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
            node.get_logger().warning(f'no subscriber yet on {missing}; playing anyway')
        while not stop.is_set():
            play(pubs, iter_log_messages(args.log, list(pubs)), args.rate, stop, counts)
            if not args.loop:
                break
        deadline = time.monotonic() + 2.0  # let reliable subscribers get the tail before we exit
        for pub in pubs.values():
            pub.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    total = sum(counts.values())
    print(f'replayed {total} messages from {args.log}')
    for topic, n in sorted(counts.items()):
        print(f'  {topic}  {n}')
    if args.json:
        print(json.dumps({'log': args.log, 'messages': counts, 'total': total}, sort_keys=True))
    return 0


def reproduce_main(args: argparse.Namespace) -> int:
    """``--reproduce``: exit 0 if the fresh controller reproduces every recorded command."""
    res = reproduce(args.log, tol_n=args.tolerance, plant=args.plant)
    verdict = 'reproduced' if res.ok(args.tolerance) else 'MISMATCH'
    print(f'{verdict}: {res.steps} steps of {res.method}, max |du| = {res.max_abs_diff_n:.3e} N, '
          f'{res.weight_sets_applied} weight sets applied'
          + ('' if res.first_mismatch_step is None else f', first mismatch at step {res.first_mismatch_step}'))
    if args.json:
        print(json.dumps({'log': args.log, 'steps': res.steps, 'method': res.method,
                          'max_abs_diff_n': res.max_abs_diff_n,
                          'first_mismatch_step': res.first_mismatch_step,
                          'weight_sets_applied': res.weight_sets_applied,
                          'ok': res.ok(args.tolerance)}))
    return 0 if res.ok(args.tolerance) else 1


if __name__ == '__main__':
    sys.exit(main())
