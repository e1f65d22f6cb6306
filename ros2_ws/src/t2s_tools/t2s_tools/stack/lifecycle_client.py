"""A client of one managed node's standard services: ``set_parameters``, ``change_state`` and
``get_state``, with one resend of a request that got no answer in time.

The client spins through its host (:class:`LifecycleHost`: the process that drives the nodes, which
also watches them), reports each resend to it and asks it for a node's log when a transition fails.
"""
from __future__ import annotations

import time
from typing import Protocol

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter

#: A request without an answer after this long (wall s) is sent once more (and reported).
RESEND_S = 5.0
#: A readiness probe without an answer after this long (wall s) is sent again.
PROBE_S = 0.5
#: Wall time a transition other than configure may take (s); configure gets ``--timeout``
#: (a cold compile cache builds the MPC library first).
TRANSITION_TIMEOUT_S = 60.0
#: The state a transition starts from and the one it ends in.
START = {'configure': 'unconfigured', 'activate': 'inactive', 'deactivate': 'active',
         'cleanup': 'inactive'}
GOAL = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
        'cleanup': 'unconfigured'}


class TransitionFailed(RuntimeError):
    """A lifecycle transition or a parameter change was refused by a node."""


class LifecycleHost(Protocol):
    """What a :class:`LifecycleClient` needs of the process that drives the nodes."""

    def spin(self, timeout_s: float = 0.05) -> None:
        """Spin the clients' node once (and raise if a node died)."""

    def resent(self, node: str, what: str, sent: bool = True) -> None:
        """Report a request that got no answer in time (``sent``: sent once more)."""

    def probed(self, node: str, what: str, unanswered: int) -> None:
        """Report readiness probes of ``what`` that went unanswered before one was answered."""

    def log_tail(self, node_name: str) -> str:
        """The last lines of the log of the process that runs ``node_name``."""

class LifecycleClient:
    """The standard services of one managed node: parameters, ``change_state``, ``get_state``.

    ``node``: the node the service clients are made on; ``host`` spins it.
    """

    def __init__(self, node: Node, node_name: str, host: LifecycleHost) -> None:
        self.host = host
        self.name = node_name
        self._last_state = 'not asked'
        self.change_client = node.create_client(ChangeState, f'/{node_name}/change_state')
        self.state_client = node.create_client(GetState, f'/{node_name}/get_state')
        self.params_client = node.create_client(SetParameters, f'/{node_name}/set_parameters')

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the node's services are there and have answered a request.

        A client sees only its own side of a service's match (``service_is_ready``); the server's
        response writer can match the client's response reader later, and rmw_fastrtps drops a
        response it cannot send within 100 ms. So readiness is a round trip: idempotent probes
        (``get_state``, an empty ``set_parameters``) are sent every :data:`PROBE_S` until each
        service has answered one. A probe that went unanswered is reported to the host
        (:meth:`LifecycleHost.probed`); no request of the handshake is sent before that.
        """
        deadline = time.monotonic() + timeout_s
        clients = (self.change_client, self.state_client, self.params_client)
        while not all(c.service_is_ready() for c in clients):
            self.host.spin()
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.name}: its lifecycle services did not appear within '
                                   f'{timeout_s} s')
        probes = {'get_state': (self.state_client, GetState.Request()),
                  'set_parameters': (self.params_client, SetParameters.Request(parameters=[]))}
        sent = {what: [client.call_async(request)] for what, (client, request) in probes.items()}
        last = time.monotonic()
        while not all(any(f.done() for f in futures) for futures in sent.values()):
            self.host.spin(0.02)
            now = time.monotonic()
            if now > deadline:
                for what, futures in sent.items():
                    for future in futures:
                        probes[what][0].remove_pending_request(future)
                raise TimeoutError(f'{self.name}: no answer to a probe of '
                                   f'{", ".join(w for w, f in sent.items() if not any(x.done() for x in f))} '
                                   f'within {timeout_s} s ({sum(map(len, sent.values()))} sent)')
            if now - last >= PROBE_S:
                last = now
                for what, futures in sent.items():
                    if not any(f.done() for f in futures):
                        client, request = probes[what]
                        futures.append(client.call_async(request))
        for what, futures in sent.items():
            for future in futures:
                if not future.done():
                    probes[what][0].remove_pending_request(future)
            if len(futures) > 1:
                self.host.probed(self.name, what, len(futures) - 1)
        if self.state() != 'unconfigured':
            raise TransitionFailed(f'{self.name} is {self.state()}, not unconfigured (autostart?)')

    def _call(self, client, request, timeout_s: float, what: str):
        """An idempotent request; without an answer after :data:`RESEND_S` it is sent once more
        and the resend reported (rmw_fastrtps drops a response when the server has not matched
        the client's response reader within 100 ms: seen under load). Raises TimeoutError.
        """
        deadline = time.monotonic() + timeout_s
        futures = [client.call_async(request)]
        if not self._wait(futures, min(deadline, time.monotonic() + RESEND_S)):
            if time.monotonic() < deadline:
                self.host.resent(self.name, what)
                futures.append(client.call_async(request))
            if not self._wait(futures, deadline):
                for future in futures:
                    client.remove_pending_request(future)
                raise TimeoutError(f'{self.name}: no answer to {what} within {timeout_s} s '
                                   f'({len(futures)} request(s) sent)')
        return next(f for f in futures if f.done()).result()

    def _wait(self, futures, until: float) -> bool:
        """Spin until one of ``futures`` (or the one future) is done; False at ``until``."""
        futures = futures if isinstance(futures, list) else [futures]
        while not any(f.done() for f in futures):
            self.host.spin(0.02)
            if time.monotonic() > until:
                return False
        return True

    def set_parameters(self, values: dict) -> None:
        """Set parameters (the node must be unconfigured); raises :class:`TransitionFailed`."""
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                    for k, v in values.items()])
        response = self._call(self.params_client, request, TRANSITION_TIMEOUT_S, 'set_parameters')
        refused = [f'{k}: {r.reason}' for k, r in zip(values, response.results) if not r.successful]
        if refused:
            raise TransitionFailed(f'{self.name} refused parameters: {"; ".join(refused)}')

    def change_async(self, transition: str):
        """Request a transition by label (configure, activate, deactivate, cleanup)."""
        tid = getattr(Transition, f'TRANSITION_{transition.upper()}')
        return self, self.change_client.call_async(
            ChangeState.Request(transition=Transition(id=tid)))

    def finish(self, future, transition: str, timeout_s: float) -> None:
        """Wait for a requested transition; raises :class:`TransitionFailed` if it failed.

        Without an answer for :data:`RESEND_S`, the node's state says whether the transition
        happened (its answer was lost), is still running, or must be requested again: that is
        done once, and reported.
        """
        deadline = time.monotonic() + timeout_s
        futures = [future]
        while not self._wait(futures, min(deadline, time.monotonic() + RESEND_S)):
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.name}: {transition} did not end within {timeout_s} s '
                                   f'({len(futures)} request(s) sent; state {self._last_state})')
            try:
                state = self.state(RESEND_S)
            except TimeoutError:   # busy in the transition (a long configure): wait on
                continue
            self._last_state = state
            if any(f.done() for f in futures):   # answered while the state was asked
                break
            if state == GOAL[transition]:
                self.host.resent(self.name, f'{transition} (done, its answer lost)', sent=False)
                return
            if state == START[transition] and len(futures) == 1:   # the request was lost
                self.host.resent(self.name, transition)
                futures.append(self.change_async(transition)[1])
        if not any(f.result().success for f in futures if f.done()):
            state = self.state()
            raise TransitionFailed(f'{self.name}: {transition} failed (now {state}); its log:\n'
                                   f'{self.host.log_tail(self.name)}')

    def change(self, transition: str, timeout_s: float) -> None:
        """Run a transition and wait for it."""
        _, future = self.change_async(transition)
        self.finish(future, transition, timeout_s)

    def state(self, timeout_s: float = TRANSITION_TIMEOUT_S) -> str:
        """The node's lifecycle state label (``unconfigured``, ``inactive``, ``active``...)."""
        return self._call(self.state_client, GetState.Request(), timeout_s,
                          'get_state').current_state.label
