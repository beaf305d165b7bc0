"""``server.sync``: when a sync round leaves nothing to wait for."""

from __future__ import annotations

import pytest

from tubecast.service.server.sync import complete


def report(**counts: int) -> dict[str, int]:
    base = dict.fromkeys(("expected", "peers", "unsynced_peers", "failed"), 0)
    return {**base, **counts}


@pytest.mark.parametrize(
    ("counts", "done"),
    [
        ({}, True),  # alone: nothing to wait for
        ({"expected": 2, "peers": 1}, True),  # a synced peer sent all its state
        ({"expected": 2, "unsynced_peers": 2}, True),  # every live peer did, none synced
        ({"expected": 1}, False),  # a live peer that sent nothing
        ({"failed": 1}, False),  # a reply that was an error, or malformed
    ],
)
def test_a_sync_round_is_complete_only_when_nothing_is_left_to_wait_for(counts, done) -> None:
    assert complete(report(**counts)) is done
