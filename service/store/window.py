"""``Window``: an obstacle's last observations, packed as float64 in one buffer.

A window of ten rows held as Python tuples costs ≈ 3.3 kB (a tuple and nine float
objects a row, and a deque block); packed it is 72 bytes a row and one buffer
(docs/performance.md#hot-paths). Rows go in and come out as ``Row`` tuples.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from typing import Final

from .rows import Row

_ROW: Final = struct.Struct("9d")
_PACK: Final = _ROW.pack
ROW_BYTES: Final = _ROW.size
"""Bytes a row takes: nine float64."""


def rows_of(packed: bytes | bytearray) -> Iterator[Row]:
    """The rows of ``Window.packed``, oldest first."""
    return _ROW.iter_unpack(packed)


class Window:
    """The newest ``maxlen`` rows of one obstacle, oldest first, as a ``deque`` of rows
    with a ``maxlen`` would hold them: appending past ``maxlen`` drops the oldest.

    Mutated only under the store's lock, like the track that holds it.
    """

    __slots__ = ("_buf", "_cap", "maxlen")

    def __init__(self, rows: Iterable[Row] = (), maxlen: int = 10) -> None:
        if maxlen < 1:
            raise ValueError(f"expected maxlen ≥ 1, got {maxlen}")
        self.maxlen = maxlen
        self._cap = maxlen * ROW_BYTES
        self._buf = bytearray()
        for row in rows:
            self.append(row)

    def append(self, row: Row) -> None:
        """Add ``row`` as the newest (the oldest leaves when the window is full)."""
        buf = self._buf
        buf += _PACK(*row)
        if len(buf) > self._cap:
            del buf[:ROW_BYTES]  # CPython moves the buffer's start: no copy

    def packed(self) -> bytes:
        """The rows as they are held (``rows_of`` reads them): a copy made in one step, so
        a store's lock is held for a memory copy, not for unpacking."""
        return bytes(self._buf)

    def __len__(self) -> int:
        return len(self._buf) // ROW_BYTES

    def __bool__(self) -> bool:
        return bool(self._buf)

    def __getitem__(self, i: int) -> Row:
        buf = self._buf
        if i == -1 and buf:  # every write compares with the newest row
            return _ROW.unpack_from(buf, len(buf) - ROW_BYTES)
        n = len(self)
        if not -n <= i < n:
            raise IndexError("window index out of range")
        return _ROW.unpack_from(self._buf, (i % n) * ROW_BYTES)

    def __iter__(self) -> Iterator[Row]:
        return rows_of(self._buf)

    def __contains__(self, row: object) -> bool:
        return any(r == row for r in self)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Window):
            return NotImplemented
        return self.maxlen == other.maxlen and list(self) == list(other)

    def __repr__(self) -> str:
        return f"Window({list(self)!r}, maxlen={self.maxlen})"
