"""The one ``main()`` pattern every node uses (ros2/examples style), and its serve mode.

Serve mode (``--serve`` on the command line, stripped before rclpy sees the arguments) runs many
episodes in one process: rclpy is initialised once, then every episode is one JSON line on stdin
(docs/interfaces.md, "Serve mode"):

* ``{"params": {"seed": 43, ...}}`` builds a fresh node with those parameter overrides (on top of
  the command line's ``--ros-args``) and spins it with a fresh executor;
* ``{"end": true}`` ends it: the node's ``close()`` (if any), ``destroy_node()``, then one JSON
  acknowledgement line on stdout, ``{"ended": true, "status": 0}``.

EOF on stdin, SIGINT or SIGTERM end the process cleanly (exit 0). Without ``--serve`` nothing
changes: one node, spun until shutdown.
"""
from __future__ import annotations

import faulthandler
import json
import os
import queue
import signal
import sys
import threading
import time
from typing import Any, Callable, Iterable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.logging import get_logger
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from t2s_common.ros import gc_control
from t2s_common.ros.params import ParameterError

#: Exit status of a node that refused to start because of a parameter.
EXIT_BAD_PARAMETER = 2
#: Command-line flag of serve mode (several episodes per process, driven through stdin).
SERVE_FLAG = '--serve'


def split_serve_flag(args: Iterable[str]) -> tuple[list[str], bool]:
    """``args`` without ``--serve`` (only before ``--ros-args``), and whether it was there."""
    args = list(args)
    cut = args.index('--ros-args') if '--ros-args' in args else len(args)
    head = [a for a in args[:cut] if a != SERVE_FLAG]
    return head + args[cut:], len(head) != cut


#: How long a stopping node waits for its reliable subscribers to acknowledge what it published (s).
#: A reader that was not scheduled for a while catches up only after the writer's next DDS
#: heartbeat (Fast DDS: every 3 s), so a few seconds are not enough. Below the 15 s
#: :meth:`t2s_tools.stack.processes.Stack.stop` waits before SIGKILL.
FLUSH_TIMEOUT_S = 10.0
#: A node whose end (close, flush, executor shutdown, destroy) takes longer than this writes every
#: thread's Python stack to its log, and again every as long (s).
END_WATCHDOG_S = 20.0
#: How long ``destroy_node()`` may take before the process gives up on it (s, :func:`_destroy_nodes`).
DESTROY_TIMEOUT_S = 10.0
#: :func:`_run_episode`'s status when the episode ended but destroying its node hung.
STATUS_HUNG = -1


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


def run_node(factory: Callable[..., 'rclpy.node.Node'] | list[Callable[..., 'rclpy.node.Node']],
             args: list[str] | None = None) -> int:
    """Initialise rclpy, build the node, spin until shutdown; returns the process exit status.

    SIGINT and SIGTERM only ask the loop to stop (it does within one ``spin_once``): an exception
    raised inside a callback that the C++ executor is running would come out of ``spin_once`` as
    an unrelated RuntimeError and kill the node with a traceback instead of a clean exit 0.

    With ``--serve`` in ``args`` (default ``sys.argv``) the process serves episodes instead
    (module docstring); ``factory`` must then accept ``parameter_overrides`` (a list of
    :class:`rclpy.parameter.Parameter`).
    """
    args, serve = split_serve_flag(sys.argv if args is None else args)
    # SIGUSR1 prints every thread's Python stack to stderr (the node's log) and the node goes on:
    # how a supervisor (t2s_tools.stack.processes) finds out where a node that stopped answering is stuck.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = threading.Event()
    # Serve mode: take stdout over for the acknowledgements before rclpy / DDS can print to it.
    requests = EpisodeRequests(stop) if serve else None
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    profile_dir = os.environ.get('T2S_PROFILE_DIR')  # docs/performance.md, "Profiling the nodes"
    profiler = None
    if profile_dir:
        import cProfile
        profiler = cProfile.Profile()
        profiler.enable()
    try:
        if requests is not None:
            return _serve(factory, requests)
        status = _run_episode(factory, stop, None)
        if status == STATUS_HUNG:  # the episode is complete; rclpy's shutdown would hang as well
            sys.stderr.flush()
            os._exit(0)
        return status
    finally:
        if profiler is not None:
            profiler.disable()
            os.makedirs(profile_dir, exist_ok=True)
            name = os.path.splitext(os.path.basename(args[0] if args else 'node'))[0]
            profiler.dump_stats(os.path.join(profile_dir, f'{name}-{os.getpid()}.prof'))
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)


def _run_episode(factory: Callable[..., 'rclpy.node.Node'] | list[Callable[..., 'rclpy.node.Node']],
                 stop: threading.Event, requests: 'EpisodeRequests | None',
                 overrides: list[Parameter] | None = None) -> int:
    """Build the node (or the nodes of a list of factories, in order, on one executor), spin
    until stop / shutdown / a node is ``finished`` / (serve) an end request.

    Returns 0, or :data:`EXIT_BAD_PARAMETER` if a node refused a parameter.
    """
    factories = factory if isinstance(factory, list) else [factory]
    nodes: list = []
    executor = None
    status = 0
    frozen = False
    pauses = None
    try:
        for make in factories:
            nodes.append(make() if requests is None else make(parameter_overrides=overrides))
        # Everything built so far lives for the episode: out of the collector's sight
        # (gc_control; a full collection of it would pause the loop for 50-65 ms).
        if all(getattr(node, 'p', {}).get('gc_freeze', True) for node in nodes):
            gc_control.freeze_heap()
            frozen = True
        pauses = gc_control.GcPauses(get_logger('gc').warning).install()
        gc_control.set_process_pauses(pauses)
        # The C++ events executor: about half the per-callback overhead of SingleThreadedExecutor
        # (docs/performance.md, P1).
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        while (rclpy.ok() and not stop.is_set()
               and not any(getattr(node, 'finished', False) for node in nodes)):
            executor.spin_once(timeout_sec=0.1 if requests is None else 0.02)
            pauses.poll()
            if requests is not None and requests.end_requested():
                break
    except ParameterError as exc:
        print(f'[FATAL] refusing to start: {exc}', file=sys.stderr, flush=True)
        status = EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # Ending takes a few seconds at most (FLUSH_TIMEOUT_S); if it takes far longer, the stacks
        # go to the log while we wait (no exit: the supervisor decides).
        faulthandler.dump_traceback_later(END_WATCHDOG_S, repeat=True)
        for node in nodes:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
        for node in nodes:
            flush_publishers(node)   # before the executor shutdown, which releases the publishers
        if executor is not None:
            # Releases the node's handles: the events executor holds them, and destroy_node()
            # alone would leave its subscriptions and publishers in the graph (rclpy 7.1) - for a
            # served node, into the next episode's start-up handshake.
            executor.shutdown()
        if not _destroy_nodes(nodes, DESTROY_TIMEOUT_S, requests):
            status = STATUS_HUNG if status == 0 else status
        faulthandler.cancel_dump_traceback_later()
        if pauses is not None:
            pauses.remove()
            gc_control.set_process_pauses(None)
            get_logger('gc').info(f'over the episode: {pauses.summary()}')
        if frozen:   # a served process: this episode's objects become collectable again
            gc_control.thaw_heap()
    return status


def _destroy_nodes(nodes: list, timeout_s: float, requests: 'EpisodeRequests | None') -> bool:
    """``destroy_node()`` each node in a helper thread; False if that did not end within
    ``timeout_s`` (logged with the stacks).

    rclpy 7.1 with Fast DDS was seen (CI, serve mode, about one batch in 30) to hang for good in
    ``Node.destroy_when_not_in_use()``, after every publisher and subscription of the node was
    destroyed. The episode's data are complete by then; the process is not reusable.
    """
    # Fault injection for the tests (tests/test_serve_mode.py), what CI saw: the endpoints are
    # destroyed, then the destruction never returns - in a helper thread ('<index>'), or in the
    # main thread ('<index>:main', as if the hang held the GIL: no acknowledgement at all).
    inject = os.environ.get('T2S_TEST_HANG_DESTROY_AT_EPISODE', '')
    hang = requests is not None and inject.split(':')[0] == str(requests.episode_index)

    def destroy() -> None:
        if hang:
            for node in nodes:
                for pub in list(node.publishers):
                    node.destroy_publisher(pub)
                for sub in list(node.subscriptions):
                    node.destroy_subscription(sub)
            threading.Event().wait()
        for node in nodes:
            node.destroy_node()

    if hang and inject.endswith(':main'):
        destroy()

    worker = threading.Thread(target=destroy, name='destroy-node', daemon=True)
    worker.start()
    worker.join(timeout_s)
    if worker.is_alive():
        print(f'[ERROR] destroying the node did not end within {timeout_s:.0f} s (a known rclpy/Fast '
              'DDS hang); its data are complete; this process must be replaced', file=sys.stderr,
              flush=True)
        faulthandler.dump_traceback(all_threads=True)
        return False
    return True


def _serve(factory: Callable[..., 'rclpy.node.Node'], requests: 'EpisodeRequests') -> int:
    """Serve episodes from stdin until EOF or a signal; exit status 0, or 2 for a bad parameter."""
    stop = requests.stop
    while True:
        request = requests.next_episode()
        if request is None:
            return 0
        overrides = [Parameter(name, value=value)
                     for name, value in request.get('params', {}).items()]
        status = _run_episode(factory, stop, requests, overrides)
        requests.episode_index += 1
        if status == STATUS_HUNG:  # ended its episode, but cannot serve another: ask for a new one
            if requests.wait_for_end():
                requests.ack(status=0, restart=True)
            sys.stderr.flush()
            os._exit(0)  # rclpy's shutdown would wait on the hung destruction
        if status != 0:  # the node refused a parameter: the process ends like a single run would
            return status
        if not requests.wait_for_end():
            return 0
        requests.ack(status=status)


class EpisodeRequests:
    """The stdin side of serve mode: a reader thread turns JSON lines into requests.

    ``None`` in the queue means EOF. A line that is not a JSON object is reported on stderr and
    ignored.
    """

    def __init__(self, stop: threading.Event, stream=None, out=None) -> None:
        self.stop = stop
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._pending_end = False
        self._eof = False
        self._stream = sys.stdin if stream is None else stream
        self._out = _take_over_stdout() if out is None else out
        self.episode_index = 0
        """Episodes served so far (0 during the first)."""
        threading.Thread(target=self._read, name='serve-stdin', daemon=True).start()

    def _read(self) -> None:
        for line in self._stream:
            line = line.strip()
            if not line:
                continue
            try:
                request = json.loads(line)
            except json.JSONDecodeError as exc:
                request = exc
            if not isinstance(request, dict):
                print(f'[serve] ignoring a request that is not a JSON object: {line!r}',
                      file=sys.stderr, flush=True)
                continue
            self._queue.put(request)
        self._queue.put(None)

    def _get(self, timeout_s: float | None) -> dict[str, Any] | None | bool:
        """The next request, ``None`` at EOF, ``False`` if none within ``timeout_s``."""
        if self._eof:
            return None
        try:
            request = self._queue.get(timeout=timeout_s) if timeout_s else self._queue.get_nowait()
        except queue.Empty:
            return False
        if request is None:
            self._eof = True
        return request

    def next_episode(self) -> dict[str, Any] | None:
        """Block until an episode request (``params``/``output``); ``None`` at EOF or on a signal."""
        while not self.stop.is_set():
            request = self._get(0.1)
            if request is None:
                return None
            if request is False:
                continue
            if request.get('end'):  # no episode running: acknowledge, nothing to end
                self.ack(status=0)
                continue
            return request
        return None

    def end_requested(self) -> bool:
        """Whether the parent asked to end the running episode (or closed stdin); never blocks."""
        if not self._pending_end:
            request = self._get(0)
            if request is None or (request is not False and request.get('end')):
                self._pending_end = True
            elif request is not False:
                print(f'[serve] ignoring {request!r} while an episode runs (send "end" first)',
                      file=sys.stderr, flush=True)
        return self._pending_end

    def wait_for_end(self) -> bool:
        """Block until the end request of the episode that just ran; False at EOF / on a signal."""
        while not self._pending_end and not self.stop.is_set():
            self.end_requested()
            if not self._pending_end:
                self.stop.wait(0.02)
        self._pending_end = False
        return not self._eof and not self.stop.is_set()

    def ack(self, **fields: Any) -> None:
        """Write one acknowledgement line to the parent (the process's original stdout)."""
        self._out.write(json.dumps({'ended': True, **fields}) + '\n')
        self._out.flush()


def _take_over_stdout():
    """The process's stdout as a private line-buffered stream for the acknowledgements; file
    descriptor 1 itself (what C and C++ libraries print to: Fast DDS, CasADi, PyBullet) now goes to
    stderr, the node's log.

    Otherwise a library's output could land in the reply pipe and share a line with an
    acknowledgement, which the parent would then not recognise.
    """
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), 'w', buffering=1)
    os.dup2(2, 1)
    return out
