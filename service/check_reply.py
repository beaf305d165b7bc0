"""A ``CheckResult``'s msgpack bytes written straight from the search's arrays.

``Predictor.check_wire`` builds plain dicts that msgpack then walks, a large
share of the service's time per check (docs/performance.md). This writes the
same bytes in one compiled pass; the test suite holds them equal to ``codec.dumps(check_wire(r))``
byte for byte. Keys, obstacle heads and names are packed by msgpack itself
(once per key, tube version and name), so only floats, booleans and container
headers are written here.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from functools import lru_cache
from itertools import accumulate
from typing import Any, Final

import msgpack
import numpy as np

from .core.statespace import njit

KEYS: Final = (
    "kappa",
    "collision",
    "intervals",
    "box_intervals",
    "axis_intervals",
    "x",
    "y",
    "min_distance",
    "min_distance_time",
    "span",
    "trajectory",
    "safe",
    "first_collision",
    "obstacles",
)
(K_KAPPA, K_COLLISION, K_INTERVALS, K_BOX, K_AXIS, K_X, K_Y, K_MIN_D, K_MIN_T, K_SPAN) = range(10)
K_TRAJECTORY, K_SAFE, K_FIRST, K_OBSTACLES = range(10, 14)
_PACKED_KEYS = [msgpack.packb(k) for k in KEYS]
KEY_BYTES = np.frombuffer(b"".join(_PACKED_KEYS), np.uint8)
KEY_OFFSETS = np.cumsum([0, *map(len, _PACKED_KEYS)]).astype(np.int64)
PREFIX: Final = msgpack.packb({"results": []})[:-1]
"""``{"results": `` with the array's header left to the writer."""
SUPPORTED: Final = sys.byteorder == "little"
"""Floats are copied byte by byte, reversed into msgpack's big-endian order."""


def head(obstacle: str, version: int, as_of: float | None) -> bytes:
    """An ``ObstacleResult`` map's header and its first three entries, as ``check_wire``
    orders them (11 entries in all); kept per tube version, as fleets ask again."""
    # 0.0 == -0.0 for the cache, not for the bytes: the sign is part of the key
    return _head(obstacle, version, as_of, as_of is not None and math.copysign(1.0, as_of) < 0)


@lru_cache(maxsize=8192, typed=True)  # typed: an int 0 and 0.0 pack differently
def _head(obstacle: str, version: int, as_of: float | None, negative: bool) -> bytes:
    three = msgpack.packb({"obstacle": obstacle, "version": version, "as_of": as_of})
    return b"\x8b" + three[1:]


def joined(parts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """``parts`` as one uint8 array and their (len + 1,) offsets, for the writer."""
    offsets = np.fromiter(accumulate(map(len, parts), initial=0), np.int64, len(parts) + 1)
    return np.frombuffer(b"".join(parts), np.uint8), offsets


def pack(
    tubes: Sequence[Any], paths: Sequence[Any], kappa: float,
    res: Any, ends: Any, count: int, cuts: Any,
) -> bytes:  # fmt: skip
    """The msgpack ``CheckResult`` of a search (``collision.search``'s arrays) of every
    path against every tube, path-major, with no touched pair and no empty span."""
    heads, hoff = joined([head(t.obstacle, t.version, t.as_of) for t in tubes])
    labels, loff = joined([msgpack.packb(p.name) for p in paths])
    out = np.empty(bound(len(paths), len(tubes), len(heads), len(labels), count), np.uint8)
    size = write(
        res, ends, cuts, len(paths), len(tubes), heads, hoff, labels, loff, float(kappa), out
    )
    return PREFIX + out[:size].tobytes()


def bound(n_paths: int, width: int, heads: int, names: int, count: int) -> int:
    """Bytes enough for the writer: ``heads`` and ``names`` are their packed lengths and
    ``count`` the intervals."""
    return n_paths * (heads + 200 * width + 160) + names + 19 * count + 16


def _copy(out: Any, p: int, src: Any, a: int, b: int) -> int:
    for i in range(a, b):
        out[p] = src[i]
        p += 1
    return p


def _key(out: Any, p: int, k: int) -> int:
    return _copy(out, p, KEY_BYTES, KEY_OFFSETS[k], KEY_OFFSETS[k + 1])


def _float(out: Any, p: int, x: float, box: Any, raw: Any) -> int:
    out[p] = 0xCB
    box[0] = x
    for i in range(8):
        out[p + 1 + i] = raw[7 - i]
    return p + 9


def _array(out: Any, p: int, n: int) -> int:
    if n < 16:
        out[p] = 0x90 | n
        return p + 1
    if n < 65536:
        out[p], out[p + 1], out[p + 2] = 0xDC, n >> 8, n & 0xFF
        return p + 3
    out[p] = 0xDD
    for i in range(4):
        out[p + 1 + i] = (n >> (24 - 8 * i)) & 0xFF
    return p + 5


def _intervals(out: Any, p: int, ends: Any, a: int, b: int, box: Any, raw: Any) -> int:
    p = _array(out, p, b - a)
    for i in range(a, b):
        out[p] = 0x92
        p = _float(out, p + 1, ends[i, 0], box, raw)
        p = _float(out, p, ends[i, 1], box, raw)
    return p


def _write(
    res: Any, ends: Any, cuts: Any, n_paths: int, width: int, heads: Any, hoff: Any,
    names: Any, noff: Any, kappa: float, out: Any,
) -> int:  # fmt: skip
    """The ``results`` array into ``out``; returns its length (see ``pair_search.check`` for the
    inputs: pair ``j · width + i`` is tube i against path j)."""
    box = np.empty(1)
    raw = box.view(np.uint8)
    p = _array(out, 0, n_paths)
    for j in range(n_paths):
        first = np.inf
        least, at = np.inf, -1
        for i in range(width):
            k = j * width + i
            a, b = cuts[4 * k + 3], cuts[4 * k + 4]
            if b > a and ends[a, 0] < first:
                first = ends[a, 0]
            if at < 0 or res[2, k] < least:
                least, at = res[2, k], k
        out[p] = 0x80 | (3 + (first < np.inf) + 2 * (width > 0))
        p = _key(out, p + 1, K_TRAJECTORY)
        p = _copy(out, p, names, noff[j], noff[j + 1])
        p = _key(out, p, K_SAFE)
        out[p] = 0xC3 if first == np.inf else 0xC2
        p += 1
        if first < np.inf:
            p = _float(out, _key(out, p, K_FIRST), first, box, raw)
        if width > 0:
            p = _float(out, _key(out, p, K_MIN_D), res[2, at], box, raw)
            p = _float(out, _key(out, p, K_MIN_T), res[3, at], box, raw)
        p = _array(out, _key(out, p, K_OBSTACLES), width)
        for i in range(width):
            k = j * width + i
            c = 4 * k
            p = _copy(out, p, heads, hoff[i], hoff[i + 1])
            p = _float(out, _key(out, p, K_KAPPA), kappa, box, raw)
            p = _key(out, p, K_COLLISION)
            out[p] = 0xC3 if cuts[c + 4] > cuts[c + 3] else 0xC2
            p = _intervals(
                out, _key(out, p + 1, K_INTERVALS), ends, cuts[c + 3], cuts[c + 4], box, raw
            )
            p = _intervals(out, _key(out, p, K_BOX), ends, cuts[c + 2], cuts[c + 3], box, raw)
            p = _key(out, p, K_AXIS)
            out[p] = 0x82
            p = _intervals(out, _key(out, p + 1, K_X), ends, cuts[c], cuts[c + 1], box, raw)
            p = _intervals(out, _key(out, p, K_Y), ends, cuts[c + 1], cuts[c + 2], box, raw)
            p = _float(out, _key(out, p, K_MIN_D), res[2, k], box, raw)
            p = _float(out, _key(out, p, K_MIN_T), res[3, k], box, raw)
            p = _key(out, p, K_SPAN)
            out[p] = 0x92
            p = _float(out, p + 1, res[0, k], box, raw)
            p = _float(out, p, res[1, k], box, raw)
    return p


if njit is not None:
    for _name in ("_copy", "_key", "_float", "_array", "_intervals"):
        globals()[_name] = njit(cache=True, inline="always")(globals()[_name])
    write: Any = njit(cache=True, nogil=True)(_write)
else:  # pragma: no cover - interpreted: the same bytes, slower
    write = _write
