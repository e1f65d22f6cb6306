"""Fixtures shared by the test modules."""
from __future__ import annotations

import pytest


@pytest.fixture
def harness(tmp_path):
    """A fault-test :class:`fault_support.Harness` whose nodes are always stopped afterwards."""
    from fault_support import Harness

    h = Harness(tmp_path / 'logs')
    try:
        yield h
    finally:
        h.close()
