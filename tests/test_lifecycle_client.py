"""The runner's lifecycle client waits for a round trip of each service before the handshake
(t2s_tools.stack.lifecycle_client): a dropped answer to a readiness probe is probed again and
reported as a probe, never as a resend of a handshake request."""
from __future__ import annotations

import pytest

from t2s_tools.stack import lifecycle_client
from t2s_tools.stack.lifecycle_client import LifecycleClient


class Future:
    def __init__(self, result=None):
        self._result = result

    def done(self) -> bool:
        return self._result is not None

    def result(self):
        return self._result


class Service:
    """A service whose server drops the answers to its first ``drop`` requests."""

    def __init__(self, answer, drop: int = 0) -> None:
        self.answer, self.drop = answer, drop
        self.requests: list = []
        self.removed: list[Future] = []

    def service_is_ready(self) -> bool:
        return True

    def call_async(self, request) -> Future:
        self.requests.append(request)
        return Future(None if len(self.requests) <= self.drop else self.answer)

    def remove_pending_request(self, future: Future) -> None:
        self.removed.append(future)


class State:
    class current_state:   # noqa: N801 (the message's field)
        label = 'unconfigured'


class Params:
    results: list = []


class Node:
    def __init__(self, services: dict) -> None:
        self.services = services

    def create_client(self, srv_type, name: str):
        return self.services[name.rsplit('/', 1)[1]]


class Host:
    def __init__(self) -> None:
        self.resends: list = []
        self.probes: list = []
        self.spins = 0

    def spin(self, timeout_s: float = 0.05) -> None:
        self.spins += 1

    def resent(self, node, what, sent=True) -> None:
        self.resends.append((node, what))

    def probed(self, node, what, unanswered) -> None:
        self.probes.append((node, what, unanswered))

    def log_tail(self, node_name) -> str:
        return ''


def make(state_drops: int, params_drops: int):
    services = {'change_state': Service(None), 'get_state': Service(State, state_drops),
                'set_parameters': Service(Params, params_drops)}
    host = Host()
    return LifecycleClient(Node(services), 'learner_node', host), services, host


@pytest.fixture(autouse=True)
def short_probes(monkeypatch):
    monkeypatch.setattr(lifecycle_client, 'PROBE_S', 0.001)


def test_answered_probes_are_not_reported():
    client, services, host = make(0, 0)
    client.wait_ready(5.0)
    assert host.probes == [] and host.resends == []
    assert len(services['set_parameters'].requests) == 1
    assert services['set_parameters'].requests[0].parameters == []   # a probe changes nothing
    assert services['change_state'].requests == []                   # nor is a transition sent


def test_a_dropped_answer_is_probed_again_and_reported_as_a_probe():
    client, services, host = make(2, 1)
    client.wait_ready(5.0)
    assert sorted(host.probes) == [('learner_node', 'get_state', 2),
                                   ('learner_node', 'set_parameters', 1)]
    assert host.resends == []
    # the unanswered probes are withdrawn, so a late answer finds no pending request
    assert len(services['get_state'].removed) == 2 and len(services['set_parameters'].removed) == 1


def test_a_service_that_never_answers_names_itself(monkeypatch):
    client, services, host = make(10 ** 9, 0)
    with pytest.raises(TimeoutError, match='learner_node: no answer to a probe of get_state'):
        client.wait_ready(0.05)
    assert all(not f.done() for f in services['get_state'].removed)
