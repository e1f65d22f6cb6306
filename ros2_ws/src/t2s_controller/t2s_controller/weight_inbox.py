"""How many received weight messages a realtime controller checks per control period (ROS-free).

Every weight message the controller takes costs a safety-gate check (a forward pass of the network
over the gate's window). One learner sends a set every few periods, but anything that can publish
on a weights topic can send hundreds per period: checked one by one as they arrive, they take the
control loop's CPU and the commands come late. :class:`WeightInbox` lets the controller check at
most one message of each set per period: the first one of a period at once, and the newest of
those that follow after the period's command is out (each newer one supersedes the one waiting,
counted). In lockstep every message is checked as it arrives (the episode waits for its updates).
"""
from __future__ import annotations

from typing import Generic, TypeVar

M = TypeVar('M')


class WeightInbox(Generic[M]):
    """At most one check per weight set and control period (see the module docstring)."""

    def __init__(self) -> None:
        self._waiting: dict[str, M] = {}
        self._checked_in: dict[str, int] = {}
        self.superseded = 0
        """Messages replaced by a newer one of their set before they were checked."""

    def arrive(self, set_name: str, msg: M, period: int) -> M | None:
        """A message of ``set_name`` arrived during control ``period`` (the step of the newest
        answered state, -1 before the first): the message to check now, or None (it waits for
        :meth:`due`).
        """
        if self._checked_in.get(set_name) != period:
            self._checked_in[set_name] = period
            return msg
        if set_name in self._waiting:
            self.superseded += 1
        self._waiting[set_name] = msg
        return None

    def due(self, period: int) -> list[tuple[str, M]]:
        """The messages waiting, once the command of control ``period`` is out: check them now
        (each counts as that period's check of its set).
        """
        out = list(self._waiting.items())
        self._waiting.clear()
        for set_name, _ in out:
            self._checked_in[set_name] = period
        return out

    def __len__(self) -> int:
        return len(self._waiting)
