"""``DeclarationBudget`` and ``PublisherLimits``: what a session may still declare."""

from __future__ import annotations

import logging

import pytest

from tubecast.client.publishers import (
    MAX_DECLARATIONS,
    MAX_PUBLISHERS,
    PUBLISHER_IDLE_S,
    SESSION_BUDGETS,
    DeclarationBudget,
    PublisherLimits,
)


def test_a_budget_is_charged_per_session_until_spent_and_says_so_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    budget = DeclarationBudget(limit=3)
    with caplog.at_level(logging.WARNING, logger="tubecast.client"):
        assert [budget.charge("s1") for _ in range(6)] == [True, True, True, False, False, False]
        assert budget.charge("s2")  # another session's own
    assert budget.spent("s1") == 4 and budget.spent("s2") == 1 and budget.spent("s3") == 0
    said = [r.getMessage() for r in caplog.records if "declared 3 publishers" in r.getMessage()]
    assert len(said) == 1 and "s1" in said[0]


def test_a_lowered_limit_applies_to_the_next_charge() -> None:
    budget = DeclarationBudget()
    assert budget.limit == MAX_DECLARATIONS
    assert all(budget.charge("s") for _ in range(4))
    budget.limit = 5
    assert budget.charge("s") and not budget.charge("s")


def test_clients_share_one_budget_unless_given_their_own() -> None:
    """zenoh's limit is the session's, and clients may share a session."""
    a, b = PublisherLimits(), PublisherLimits()
    assert a.budget is b.budget is SESSION_BUDGETS
    assert (a.most, a.idle_s) == (MAX_PUBLISHERS, PUBLISHER_IDLE_S)
    own = DeclarationBudget(limit=1)
    assert PublisherLimits(budget=own).budget is own
