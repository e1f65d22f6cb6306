"""What the stack's managed (lifecycle) nodes share: parameters, transitions, the episode topic.

Every node (simulator, controller, learner) is an ``rclpy.lifecycle.Node`` with the standard
services ``/<node>/change_state``, ``/<node>/get_state`` (lifecycle_msgs) and one episode per
configure/activate/deactivate/cleanup cycle (docs/interfaces.md, "Lifecycle"):

* construction declares the parameter table; a value of the wrong type on the command line
  raises :class:`~t2s_common.ros.params.ParameterError`. Parameters change through the standard
  parameter services while the node is unconfigured and are refused otherwise;
* ``configure`` reads and validates them (a bad one: an error line naming it, the transition
  fails, the node stays unconfigured), applies the scheduling parameters, calls
  :meth:`ManagedNode.configure` (build what is slow) and freezes the Python heap (``gc_freeze``);
* ``activate`` calls :meth:`ManagedNode.activate` (the episode starts);
* ``deactivate`` calls :meth:`ManagedNode.deactivate` (the episode ends: by default the node
  stops taking its inputs), then waits until every reliable subscriber has what the node published
  (:func:`flush_publishers`);
* ``cleanup`` calls :meth:`ManagedNode.cleanup` (free the episode's state: by default the node's
  publishers and :attr:`ManagedNode.episode_state`), thaws the heap.

An exception in a hook is logged with its traceback; the node then frees its state and ends up
unconfigured. With ``autostart`` (default true) :func:`t2s_common.ros.node_main.run_node`
configures and activates the node at once: a node started alone flies as before.
"""
from __future__ import annotations

import json
import math
import time
import traceback
from typing import Any, Sequence

from rcl_interfaces.msg import SetParametersResult
from rclpy.duration import Duration
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State, TransitionCallbackReturn
from std_msgs.msg import String

from t2s_common.core import topics
from t2s_common.ros import gc_control
from t2s_common.ros.params import ParameterError, ParamSpec, declare, read
from t2s_common.ros.scheduling import apply_node_scheduling, hand_over, raise_middleware_threads

SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE
ERROR = TransitionCallbackReturn.ERROR

AUTOSTART = ParamSpec('autostart', True, 'configure and activate at start-up (false: wait for '
                      'lifecycle transitions, e.g. from run_stack.py)')

#: How long a deactivating node waits for its reliable subscribers to acknowledge what it
#: published (s). A reader that was not scheduled for a while catches up only after the writer's
#: next DDS heartbeat (Fast DDS: every 3 s), so a few seconds are not enough.
FLUSH_TIMEOUT_S = 10.0

#: The episode's keys in the announcement on ``/t2s/episode`` (std_msgs/String, JSON object).
EPISODE_KEYS = ('mode', 'seed', 'duration_s', 'control_rate_hz', 'task', 'disturbance',
                'protocol', 'amplitude', 'period_s', 'slope', 'noise_std', 'plant',
                'measurement_delay_steps', 'motor_gains')
#: Values of the keys an announcement may lack (one recorded before they were announced).
#: ``motor_gains`` (quad3d: the per-rotor gains, for the oracle) is null where the plant has none.
EPISODE_DEFAULTS = {'plant': 'planar', 'measurement_delay_steps': 0, 'motor_gains': None}


def episode_to_msg(episode: dict[str, Any]) -> String:
    """The episode announcement: a JSON object of :data:`EPISODE_KEYS` (NaN as null; a key of
    :data:`EPISODE_DEFAULTS` missing: its default).
    """
    episode = {**EPISODE_DEFAULTS, **episode}
    return String(data=json.dumps({k: _json_value(episode[k]) for k in EPISODE_KEYS}))


def msg_to_episode(msg: String) -> dict[str, Any]:
    """The announcement's episode (null back to NaN; a key of :data:`EPISODE_DEFAULTS` missing:
    its default); raises ValueError if another key is missing.
    """
    data = json.loads(msg.data)
    if not isinstance(data, dict):
        raise ValueError(f'episode announcement is not a JSON object: {msg.data[:80]!r}')
    data = {**EPISODE_DEFAULTS, **data}
    if not set(EPISODE_KEYS) <= set(data):
        raise ValueError(f'episode announcement without {sorted(set(EPISODE_KEYS) - set(data))}')
    return {k: (math.nan if data[k] is None else data[k]) for k in EPISODE_KEYS}


def _json_value(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def follows(value: Any) -> bool:
    """Whether a node parameter's value means "as the episode says" ('' , NaN or -1)."""
    return value == '' or value == -1 or (isinstance(value, float) and math.isnan(value))


def flush_publishers(node, timeout_s: float = FLUSH_TIMEOUT_S) -> list[str]:
    """Wait (at most ``timeout_s`` in all) until every reliable subscriber has acknowledged every
    message ``node`` published on its data topics (not the log, parameter events or transition
    events); returns the topics still unacknowledged (logged as a warning).
    """
    deadline = time.monotonic() + timeout_s
    pending = []
    for pub in [p for p in node.publishers if p.topic_name not in ('/rosout', '/parameter_events')
                and not p.topic_name.endswith('/transition_event')]:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            acked = pub.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9)))
        except Exception:  # noqa: BLE001 - a publisher in a broken state must not block the end
            acked = False
        if not acked:
            pending.append(pub.topic_name)
    if pending:
        node.get_logger().warning(f'unacknowledged messages after {timeout_s:.1f} s on '
                                  f'{", ".join(pending)}: a subscriber did not receive them')
    return pending


class ManagedNode(LifecycleNode):
    """A lifecycle node with a parameter table; subclasses implement the hooks (:meth:`configure`,
    :meth:`activate`; :meth:`deactivate` and :meth:`cleanup` where the defaults do not free all).
    """

    episode_state: tuple[str, ...] = ()
    """Attributes that hold one episode's objects (the core, the episode, ...): :meth:`cleanup`
    sets them to None."""

    def __init__(self, name: str, specs: Sequence[ParamSpec]) -> None:
        super().__init__(name)
        self.specs = tuple(specs)
        declare(self, self.specs)
        self.p: dict[str, Any] = {}
        self.configure_error = ''
        """Why the last configure failed ('' if it did not)."""
        self.configured = False
        self.scheduling: dict[str, Any] = {}
        """What :func:`~t2s_common.ros.scheduling.apply_scheduling` put in force at configure."""
        self.active = False
        self.inputs: list = []
        """The active episode's subscriptions and timers (:meth:`drop_inputs` ends them)."""
        self._owns_pauses = False
        self.add_on_set_parameters_callback(self._guard_parameters)

    # ------------------------------------------------------------------------------ hooks
    def configure(self, p: dict[str, Any]) -> None:
        """Build the episode's objects from the validated parameters ``p``."""

    def activate(self) -> None:
        """Start the episode."""

    def deactivate(self) -> None:
        """End the episode: stop taking inputs (:meth:`drop_inputs`)."""
        self.drop_inputs()

    def cleanup(self) -> None:
        """Free the episode's objects (must work after a partial :meth:`configure`): the stack's
        publishers (:meth:`drop_outputs`), then the attributes of :attr:`episode_state`.
        """
        self.drop_outputs()
        for name in self.episode_state:
            setattr(self, name, None)

    def drop_inputs(self) -> None:
        """Destroy every subscription and timer in :attr:`inputs` (a node's deactivate)."""
        for entity in self.inputs:
            if entity in self.timers:
                self.destroy_timer(entity)
            else:
                self.destroy_subscription(entity)
        self.inputs = []

    def drop_outputs(self) -> None:
        """Destroy every publisher on the stack's topics (under ``topics.NAMESPACE``: not the log,
        the parameter events or the transition events), as a node's cleanup does.
        """
        for pub in list(self.publishers):
            if pub.topic_name.startswith(topics.NAMESPACE):
                self.destroy_publisher(pub)

    def hand_over(self) -> None:
        """Call right after publishing what a realtime peer waits for
        (:func:`t2s_common.ros.scheduling.hand_over`).
        """
        hand_over(self.scheduling)

    # ------------------------------------------------------------------------------ transitions
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        self.configure_error = ''
        try:
            p = read(self, self.specs)
            self.scheduling = apply_node_scheduling(self, p)
            self.p = p
            self.configure(p)
        except ParameterError as exc:
            self.configure_error = str(exc)
            self.get_logger().error(f'configure refused: {exc}; staying unconfigured')
            self._release()
            return FAILURE
        except Exception as exc:  # noqa: BLE001 - reported, the node stays usable
            self.configure_error = repr(exc)
            self.get_logger().error(f'configure failed:\n{traceback.format_exc()}staying '
                                    'unconfigured')
            self._release()
            return FAILURE
        if p.get('gc_freeze', True):
            # What was built lives for the episode: out of the collector's sight (gc_control).
            gc_control.freeze_heap()
        if gc_control.process_pauses() is None:   # times the collections from here on
            gc_control.set_process_pauses(gc_control.GcPauses(self.get_logger().warning).install())
            self._owns_pauses = True
        self.configured = True
        return SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        # realtime: the middleware's threads run under SCHED_FIFO too (scheduling.py)
        logger = self.get_logger()
        raise_middleware_threads(self.p, lambda level, text: getattr(logger, level)(text))
        return self._hook(self.activate, 'activate', active=True)

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        result = self._hook(self.deactivate, 'deactivate', active=False)
        flush_publishers(self)
        return result

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        if self.active:
            self._hook(self.deactivate, 'deactivate', active=False)
        self._release()
        return SUCCESS

    def on_error(self, state: State) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS   # -> unconfigured

    def _hook(self, hook, what: str, active: bool) -> TransitionCallbackReturn:
        try:
            hook()
        except Exception:  # noqa: BLE001 - reported; on_error frees the state
            self.get_logger().error(f'{what} failed:\n{traceback.format_exc()}')
            return ERROR
        self.active = active
        return SUCCESS

    def _release(self) -> None:
        """:meth:`cleanup` (errors logged), then the heap is thawed: the node is unconfigured."""
        self.active = False
        try:
            self.cleanup()
        except Exception:  # noqa: BLE001
            self.get_logger().error(f'cleanup failed:\n{traceback.format_exc()}')
        if self.configured and self.p.get('gc_freeze', True):
            gc_control.thaw_heap()   # this episode's objects become collectable again
        if self._owns_pauses:
            pauses = gc_control.process_pauses()
            if pauses is not None:
                self.get_logger().info(f'garbage collection over the episode: {pauses.summary()}')
                pauses.remove()
            gc_control.set_process_pauses(None)
            self._owns_pauses = False
        self.configured = False

    def _guard_parameters(self, params) -> SetParametersResult:
        names = ', '.join(p.name for p in params if p.name != 'use_sim_time')
        if self.configured and names:
            return SetParametersResult(successful=False, reason=(
                f'{names}: parameters change only while the node is unconfigured (cleanup first)'))
        return SetParametersResult(successful=True)
