"""The one ``main()`` pattern every node uses (ros2/examples style)."""
from __future__ import annotations

import signal
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from t2s_common.ros.params import ParameterError

#: Exit status of a node that refused to start because of a parameter.
EXIT_BAD_PARAMETER = 2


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
            node.destroy_node()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status
