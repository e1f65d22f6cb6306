"""A realtime controller checks at most one weight message of each set per control period
(t2s_controller.weight_inbox): a flood on a weights topic costs one gate check a period."""
from __future__ import annotations

from t2s_controller.weight_inbox import WeightInbox


def test_the_first_message_of_a_period_is_checked_at_once():
    inbox = WeightInbox()
    assert inbox.arrive('fast', 'f1', 7) == 'f1'
    assert inbox.arrive('slow', 's1', 7) == 's1'   # each set has its own check
    assert inbox.arrive('fast', 'f2', 8) == 'f2'   # a new period: checked at once again
    assert len(inbox) == 0 and inbox.due(8) == []


def test_a_flood_within_a_period_waits_and_only_its_newest_is_checked_after_the_command():
    inbox = WeightInbox()
    assert inbox.arrive('fast', 0, 3) == 0
    for k in range(1, 200):
        assert inbox.arrive('fast', k, 3) is None
    assert len(inbox) == 1 and inbox.superseded == 198
    assert inbox.due(3) == [('fast', 199)]
    # the deferred check counts as the period's: the next message of the same period waits too
    assert inbox.arrive('fast', 'late', 3) is None
    assert inbox.due(3) == [('fast', 'late')]
    assert inbox.arrive('fast', 'next', 4) == 'next'


def test_a_deferred_check_counts_for_the_period_of_the_command_it_follows():
    inbox = WeightInbox()
    assert inbox.arrive('fast', 'a', -1) == 'a'      # before the first answered state
    assert inbox.arrive('fast', 'b', -1) is None
    assert inbox.due(0) == [('fast', 'b')]           # checked after the command of step 0
    assert inbox.arrive('fast', 'c', 0) is None      # so step 0's period has had its check
    assert inbox.due(1) == [('fast', 'c')]
    assert inbox.superseded == 0
