"""Fixtures and markers shared by the test modules.

Two tiers: a test (or module) that starts processes or ROS nodes carries ``pytest.mark.nodes``;
every other test is marked ``unit`` here, and ``make test-fast`` runs those (``-m unit``). A long
ROS-free closed loop carries ``pytest.mark.slow``: not a unit test either. A node test that times
the wall clock (a realtime episode, a stall, a deadline it must meet) or loads the machine on
purpose carries ``pytest.mark.wallclock`` as well. ``make test`` runs everything not marked
``wallclock`` in two workers (pytest-xdist, one test file per worker at a time, each node stack on
its own private domain), then the ``wallclock`` tests one at a time on an otherwise idle machine.
"""
from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line('markers', 'nodes: starts processes or ROS nodes (run by make test and CI)')
    config.addinivalue_line('markers', 'unit: starts no process; set on every test not marked nodes '
                                       '(make test-fast)')
    config.addinivalue_line('markers', 'slow: a long closed loop that starts no process (make test)')
    config.addinivalue_line('markers', 'wallclock: a node test that times the wall clock or loads the '
                                       'machine on purpose (make test runs these one at a time)')


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker('nodes') is None and item.get_closest_marker('slow') is None:
            item.add_marker(pytest.mark.unit)


@pytest.fixture
def harness(tmp_path):
    """A fault-test :class:`fault_support.Harness` whose nodes are always stopped afterwards."""
    from fault_support import Harness

    h = Harness(tmp_path / 'logs')
    try:
        yield h
    finally:
        h.close()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Remove the shared-memory files that nodes killed by the tests left behind."""
    from t2s_tools.stack.processes import clean_stale_shm

    clean_stale_shm()
