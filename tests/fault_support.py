"""Shared by the fault tests (test_faults_input.py, test_faults_nodes.py): a private ROS domain with
the real nodes as child processes and an in-test rclpy node that stands in for, watches or attacks
them.

Every :class:`Harness` reserves its own domain (localhost-only discovery), owns its rclpy
:class:`~rclpy.context.Context` and stops every process it started in :meth:`Harness.close` - the
``harness`` fixtures call it in ``finally``. Waiting is always for a condition with a deadline.
"""
from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node, NodeNameNonExistentError
from rclpy.signals import SignalHandlerOptions

from t2s_common.core import topics
from t2s_common.core.config import config_dir
from t2s_common.ros import conversions as conv
from t2s_common.ros.qos import BUFFERED, LATCHED
from t2s_tools.stack.processes import Child, Stack, private_domain, ros_args

#: node script -> (package, node name) of its parameter file.
NODE_FILES = {'sim_node.py': ('t2s_sim', 'sim_node'),
              'controller_node.py': ('t2s_controller', 'controller_node'),
              'learner_node.py': ('t2s_learner', 'learner_node'),
              'estimator_node.py': ('t2s_controller', 'estimator_node')}
PERIOD_NS = 20_000_000
#: The scheduling of realtime nodes in tests where nodes die and restart mid-episode: favoured over
#: every normal process, so that a busy machine does not starve the control loop for longer than
#: the simulator's hold, yet under the time-sharing policy (``nice`` in
#: :mod:`t2s_common.ros.scheduling`), where no thread can starve another of the same process.
FAVOURED = {'nice': -15}
#: The same as ``run_stack.py`` arguments, for the simulator and the controller.
FAVOURED_ARGS = ('--node-param', 'sim.nice=-15', '--node-param', 'controller.nice=-15')


def params_file(script: str) -> Path:
    package, node = NODE_FILES[script]
    return config_dir(package, importlib.import_module(package).__file__) / f'{node}.yaml'


class Harness:
    """A private domain, the node processes started on it and one in-test node (``self.node``)."""

    def __init__(self, log_dir: Path) -> None:
        self._domain_cm = private_domain()
        self.domain = self._domain_cm.__enter__()
        self._env = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')}
        os.environ['ROS_DOMAIN_ID'] = str(self.domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.stack = Stack(self.domain, log_dir)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node('fault_test', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.expected_dead: set[str] = set()

    # ------------------------------------------------------------------------------ processes
    def start(self, name: str, script: str, params: dict) -> Child:
        """Start ``scripts/<script>`` with its YAML and ``params`` as child ``name``."""
        return self.stack.start(name, script, ros_args(params, params_file(script)))

    def child(self, name: str) -> Child:
        return next(c for c in self.stack.children if c.name == name)

    def kill(self, name: str) -> None:
        """SIGKILL child ``name`` (by its pid) and reap it."""
        child = self.child(name)
        self.expected_dead.add(name)
        child.proc.kill()
        child.proc.wait(timeout=10)
        self.stack.dead_ports.reserve()   # as the runner does for a node that crashed

    def log(self, name: str) -> str:
        path = self.child(name).log_path
        return path.read_text(errors='replace') if path.exists() else ''

    # ------------------------------------------------------------------------------ waiting
    def spin_once(self, timeout_s: float = 0.02) -> None:
        self.executor.spin_once(timeout_sec=timeout_s)

    def wait_for(self, condition: Callable[[], bool], timeout_s: float, what) -> None:
        """Spin until ``condition()``; fail after ``timeout_s`` or if a node dies unexpectedly."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            self.spin_once()
            dead = [c for c in self.stack.dead() if c.name not in self.expected_dead]
            if dead:
                pytest.fail(f'while waiting for {_text(what)}: node(s) exited: ' + '; '.join(
                    f'{c.name} ({c.proc.returncode}):\n{self.stack.tail(c.name, 40)}' for c in dead))
            if time.monotonic() > deadline:
                tails = '\n'.join(f'--- {c.name}:\n{self.stack.tail(c.name, 15)}'
                                  for c in self.stack.children)
                pytest.fail(f'timed out after {timeout_s} s waiting for {_text(what)}\n{tails}')

    def wait_for_log(self, name: str, text: str, timeout_s: float = 20.0) -> None:
        self.wait_for(lambda: text in self.log(name), timeout_s, f'{text!r} in the {name} log')

    def subscriptions_of(self, node_name: str, among: set[str], timeout_s: float = 60.0) -> dict:
        """The topics node ``node_name`` subscribes to (topic -> types), as this process's graph
        has them once ``among`` are in it. The graph learns a node's name from the node's own
        announcement, which may come after its endpoints matched this process's: reading it at
        once can find no such node.
        """
        names: dict = {}

        def known() -> bool:
            nonlocal names
            try:
                names = dict(self.node.get_subscriber_names_and_types_by_node(node_name, '/'))
            except NodeNameNonExistentError:
                return False
            return among <= set(names)

        self.wait_for(known, timeout_s, f'the subscriptions {sorted(among)} of {node_name} in the graph')
        return names

    def wait_matched(self, entity, timeout_s: float = 60.0, count: int = 1) -> None:
        """Wait until a publisher has ``count`` subscriptions, or a subscription ``count``
        publishers."""
        get = getattr(entity, 'get_subscription_count', None) or entity.get_publisher_count
        self.wait_for(lambda: get() >= count, timeout_s,
                      f'{count} match(es) on {entity.topic_name}')

    # ------------------------------------------------------------------------------ end
    def close(self) -> dict[str, int]:
        try:
            return self.stack.stop()
        finally:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self.context.try_shutdown()
            for key, value in self._env.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
            self._domain_cm.__exit__(None, None, None)


def _text(what) -> str:
    return what() if callable(what) else str(what)


@dataclass
class Watch:
    """What an in-test node sees of a running stack: sim status, controller and learner
    diagnostics (as key/value dicts, in arrival order)."""

    status: dict = field(default_factory=dict)
    statuses: list = field(default_factory=list)
    mpc: list = field(default_factory=list)
    learner: list = field(default_factory=list)

    @classmethod
    def on(cls, node: Node) -> 'Watch':
        w = cls()

        def on_status(msg):
            w.status = conv.diagnostics_to_dict(msg)
            w.statuses.append(w.status)

        node.create_subscription(DiagnosticArray, topics.SIM_STATUS, on_status, LATCHED)
        node.create_subscription(DiagnosticArray, topics.MPC_DIAGNOSTICS,
                                 lambda m: w.mpc.append(conv.diagnostics_to_dict(m)), BUFFERED)
        node.create_subscription(DiagnosticArray, topics.LEARNER_DIAGNOSTICS,
                                 lambda m: w.learner.append(conv.diagnostics_to_dict(m)), BUFFERED)
        return w

    @property
    def done(self) -> bool:
        return self.status.get('done') == 'true'

    def mpc_step(self) -> int:
        return int(self.mpc[-1]['step']) if self.mpc else -1

    def count(self, key: str) -> int:
        """Latest value of a sim status counter."""
        return int(self.status.get(key, 0))


def pid_of(pattern: str, deadline_s: float, parent: int) -> int:
    """The pid of the first child of ``parent`` whose command line matches ``pattern`` (``pgrep
    -P parent -f``): never a process of another stack on the machine.
    """
    import subprocess

    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        out = subprocess.run(['pgrep', '-P', str(parent), '-f', pattern], capture_output=True,
                             text=True)
        if out.stdout.split():
            return int(out.stdout.split()[0])
        time.sleep(0.05)
    raise AssertionError(f'no child of {parent} matches {pattern!r} within {deadline_s} s')


def wait_episode_started(log_dir: Path, deadline_s: float) -> None:
    """Wait until the simulator of a ``run_stack.py --log-dir log_dir`` run started its episode."""
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        sim_log = log_dir / 'sim.log'
        if sim_log.exists() and 'starting the episode' in sim_log.read_text():
            return
        time.sleep(0.02)
    raise AssertionError('the episode did not start')
