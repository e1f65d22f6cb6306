"""The one ``main()`` pattern every node uses (ros2/examples style)."""
from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from t2s_common.ros.params import ParameterError

#: Exit status of a node that refused to start because of a parameter.
EXIT_BAD_PARAMETER = 2


#: How long a stopping node waits for its reliable subscribers to acknowledge what it published (s).
#: Below :meth:`t2s_tools.stack.Stack.stop`'s 5 s before SIGKILL.
FLUSH_TIMEOUT_S = 3.0


def flush_publishers(node: 'rclpy.node.Node', timeout_s: float = FLUSH_TIMEOUT_S) -> list[str]:
    """Wait (at most ``timeout_s`` in all) until every reliable subscriber has acknowledged every
    message ``node`` published; returns the topics still unacknowledged (logged as a warning).

    A writer's unacknowledged samples die with its process, so a reader that lags (a recorder on a
    loaded machine) would lose the end of the stream if the writer exited at once.
    """
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    pending = []
    for pub in list(node.publishers):
        remaining = max(0.0, deadline - time.monotonic())
        try:
            acked = pub.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))
        except Exception:  # noqa: BLE001 - a publisher in a broken state must not block the exit
            acked = False
        if not acked:
            pending.append(pub.topic_name)
    if pending:
        node.get_logger().warning(f'stopping with unacknowledged messages after {timeout_s:.1f} s on '
                                  f'{", ".join(pending)}: a subscriber did not receive them')
    return pending


def run_node(factory: Callable[[], 'rclpy.node.Node'], args: list[str] | None = None) -> int:
    """Initialise rclpy, build the node, spin until shutdown; returns the process exit status.

    SIGINT and SIGTERM only ask the loop to stop (it does within one ``spin_once``): an exception
    raised inside a callback that the C++ executor is running would come out of ``spin_once`` as
    an unrelated RuntimeError and kill the node with a traceback instead of a clean exit 0.
    """
    stop = threading.Event()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    status = 0
    try:
        node = factory()
        # The C++ events executor: about half the per-callback overhead of SingleThreadedExecutor
        # (docs/performance.md, P1).
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not stop.is_set() and not getattr(node, 'finished', False):
            executor.spin_once(timeout_sec=0.1)
    except ParameterError as exc:
        print(f'[FATAL] refusing to start: {exc}', file=sys.stderr, flush=True)
        status = EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            flush_publishers(node)
            node.destroy_node()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status
