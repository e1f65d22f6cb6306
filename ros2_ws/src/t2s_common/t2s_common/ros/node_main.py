"""The one ``main()`` every node process uses (ros2/examples style).

:func:`run_node` initialises rclpy, builds the node (or the nodes of a composed process), brings
each node whose ``autostart`` parameter is true to active (configure, activate) and spins until
SIGINT or SIGTERM; then it deactivates and cleans up what is still configured and exits 0. A
parameter of the wrong type, or (autostart) a configure transition that fails, ends the process
with :data:`EXIT_BAD_PARAMETER`. Nodes started with ``autostart:=false`` wait for transitions
through their lifecycle services (``run_stack.py`` drives them so, one episode per cycle).
"""
from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions

from t2s_common.ros import gc_control
from t2s_common.ros.managed import SUCCESS
from t2s_common.ros.params import ParameterError
from t2s_common.ros.qos import apply_fastdds_log_level

#: Exit status of a node that refused to start because of a parameter.
EXIT_BAD_PARAMETER = 2


def run_node(factory: Callable[[], 'rclpy.node.Node'] | list[Callable[[], 'rclpy.node.Node']],
             args: list[str] | None = None) -> int:
    """Initialise rclpy, build the node(s) (in order, on one executor), spin until a signal;
    returns the process exit status.

    SIGINT and SIGTERM only ask the loop to stop (it does within one ``spin_once``): an exception
    raised inside a callback that the C++ executor is running would come out of ``spin_once`` as
    an unrelated RuntimeError and kill the node with a traceback instead of a clean exit 0.
    """
    args = sys.argv if args is None else args
    # SIGUSR1 prints every thread's Python stack to stderr (the node's log) and the node goes on:
    # how to find out where a node that stopped answering is stuck.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = threading.Event()
    apply_fastdds_log_level()   # T2S_FASTDDS_LOG (docs/interfaces.md)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    profile_dir = os.environ.get('T2S_PROFILE_DIR')  # docs/performance.md, "Profiling the nodes"
    profiler = None
    if profile_dir:
        import cProfile
        profiler = cProfile.Profile()
        profiler.enable()
    nodes: list = []
    executor = None
    try:
        for make in (factory if isinstance(factory, list) else [factory]):
            nodes.append(make())
        # The C++ events executor: about half the per-callback overhead of SingleThreadedExecutor.
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        for node in nodes:   # a managed node with autostart (a plain node is active as built)
            if (node.has_parameter('autostart') and node.get_parameter('autostart').value
                    and not _autostart(node)):
                return EXIT_BAD_PARAMETER
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
            pauses = gc_control.process_pauses()
            if pauses is not None:
                pauses.poll()
        return 0
    except ParameterError as exc:
        print(f'[FATAL] refusing to start: {exc}', file=sys.stderr, flush=True)
        return EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        for node in reversed(nodes):   # the simulator (last built) ends its episode first
            if getattr(node, 'active', False):
                node.trigger_deactivate()
            if getattr(node, 'configured', False):
                node.trigger_cleanup()
            close = getattr(node, 'close', None)   # a plain node's end of the run
            if close is not None and not hasattr(node, 'configured'):
                close()
        if executor is not None:
            executor.shutdown()
        for node in nodes:
            node.destroy_node()
        if profiler is not None:
            profiler.disable()
            os.makedirs(profile_dir, exist_ok=True)
            name = os.path.splitext(os.path.basename(args[0] if args else 'node'))[0]
            profiler.dump_stats(os.path.join(profile_dir, f'{name}-{os.getpid()}.prof'))
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)


def _autostart(node) -> bool:
    """Configure and activate ``node``; False (logged) if a transition failed."""
    if node.trigger_configure() != SUCCESS:
        print(f'[FATAL] refusing to start: {node.configure_error}', file=sys.stderr, flush=True)
        return False
    if node.trigger_activate() != SUCCESS:
        print(f'[FATAL] {node.get_name()} could not be activated (see the error above)',
              file=sys.stderr, flush=True)
        return False
    return True
