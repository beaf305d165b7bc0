"""``Window`` holds what a ``deque`` of rows with the same ``maxlen`` would."""

from __future__ import annotations

from collections import deque

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubecast.service.store.window import ROW_BYTES, Window, rows_of

value = st.floats(allow_nan=False, allow_infinity=False, width=64)
row = st.tuples(*[value] * 9)


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(row, max_size=30), maxlen=st.integers(1, 12))
def test_a_window_is_a_bounded_deque_of_rows(rows: list, maxlen: int) -> None:
    window, expected = Window(maxlen=maxlen), deque(maxlen=maxlen)
    for r in rows:
        window.append(r)
        expected.append(r)
        assert list(window) == list(expected)
        assert len(window) == len(expected) and bool(window) == bool(expected)
        assert window[-1] == expected[-1] and window[0] == expected[0]
        assert r in window and window == Window(expected, maxlen=maxlen)
    assert len(window._buf) == len(expected) * ROW_BYTES  # packed: nothing else held
    for i in range(-len(expected), len(expected)):
        assert window[i] == expected[i]


def test_indexing_and_membership_follow_a_deque() -> None:
    window = Window([(float(i),) * 9 for i in range(5)], maxlen=3)
    assert [r[0] for r in window] == [2.0, 3.0, 4.0]
    assert (1.0,) * 9 not in window and (3.0,) * 9 in window
    assert (-0.0,) * 9 in Window([(0.0,) * 9])  # rows compare as floats, not as bytes
    for bad in (3, -4):
        with pytest.raises(IndexError):
            window[bad]
    with pytest.raises(ValueError, match="maxlen"):
        Window(maxlen=0)
    assert not Window(maxlen=2) and Window(maxlen=2) != Window(maxlen=3)


def test_packed_rows_read_back_as_the_window() -> None:
    window = Window([(float(i),) * 9 for i in range(4)], maxlen=3)
    packed = window.packed()
    window.append((9.0,) * 9)  # the copy is the window of the moment it was made
    assert list(rows_of(packed)) == [(float(i),) * 9 for i in (1, 2, 3)]
