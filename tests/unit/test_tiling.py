"""The quadtree shards own parts of: quadkeys in the web-map order with y up, the squares
prefixes cover, distances to them, and shard sets that do or do not cover the square."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tubecast.schemas.tiling import Tiling, covers, missing, owns, parse_shards


def _dense_tile(tiling: Tiling, x: float, y: float) -> str:
    """The quadkey by descending the tree one comparison at a time."""
    xmin, ymin, size, out = tiling.x0, tiling.y0, tiling.extent, ""
    x = min(max(x, xmin), xmin + size * (1 - 1e-12))
    y = min(max(y, ymin), ymin + size * (1 - 1e-12))
    for _ in range(tiling.depth):
        size /= 2
        right, up = x >= xmin + size, y >= ymin + size
        out += "0123"[(0 if up else 2) + right]
        xmin += size * right
        ymin += size * up
    return out


def test_the_first_level_names_the_quarters_in_web_map_order_with_y_up() -> None:
    t = Tiling(0.0, 0.0, 100.0, 1)
    assert [t.tile(25, 75), t.tile(75, 75), t.tile(25, 25), t.tile(75, 25)] == list("0123")


def test_tiles_match_a_descent_and_lie_in_their_box() -> None:
    t = Tiling(-500.0, 200.0, 1000.0, 6)
    rng = np.random.default_rng(1)
    for x, y in rng.uniform([-700, 0], [700, 1400], (2000, 2)):
        q = t.tile(x, y)
        assert q == _dense_tile(t, x, y)
        xmin, ymin, xmax, ymax = t.box(q)
        if t.x0 <= x < t.x0 + t.extent and t.y0 <= y < t.y0 + t.extent:
            assert xmin <= x < xmax and ymin <= y < ymax
        assert t.distance(q, (x, y, x, y)) == 0.0  # outside: the nearest edge tile's


def test_distance_is_to_the_region_a_prefix_owns() -> None:
    t = Tiling(0.0, 0.0, 100.0, 3)
    assert t.distance("3", (0, 0, 10, 10)) == pytest.approx(40.0)  # low x of quarter 3
    assert t.distance("0", (-1e6, 60, -1e6, 60)) == 0.0  # the edge tile owns what is outside
    assert t.distance("", (5e9, 5e9, 5e9, 5e9)) == 0.0
    assert t.distance("00", (30, 70, 40, 80)) == pytest.approx(5.0)
    assert t.distance("30", (0, 0, 1, 1)) == pytest.approx(math.hypot(49, 24))


def test_shards_parse_and_cover_or_say_what_is_missing() -> None:
    assert parse_shards("0, 1,2", 4) == ("0", "1", "2")
    assert not covers(["0", "1", "2"]) and missing(["0", "1", "2"]) == ["3"]
    assert covers(["0", "1", "2", "30", "31", "32", "33"])
    assert missing(["0", "1", "2", "30", "32"]) == ["31", "33"]
    assert covers([""]) and owns([""], "0123") and owns(["01"], "0123")
    assert not owns(["02"], "0123")
    for bad in ("4", "0,01", "", "0000000000000000000000000", "a"):
        with pytest.raises(ValueError, match="expected"):
            parse_shards(bad, 24)


def test_a_tiling_parses_from_its_flag_and_refuses_nonsense() -> None:
    t = Tiling.parse("-100, 50.5, 1e4, 8")
    assert t == Tiling(-100.0, 50.5, 1e4, 8) and Tiling.parse(str(t)) == t
    for bad in ("1,2,3", "0,0,-1,3", "0,0,10,0", "0,0,10,99", "a,0,10,2", "0,0,nan,2"):
        with pytest.raises(ValueError, match="expected"):
            Tiling.parse(bad)


def test_under_agrees_with_the_tiles_quadkeys() -> None:
    t = Tiling(0.0, 0.0, 1000.0, 5)
    rng = np.random.default_rng(2)
    xy = rng.uniform(-200, 1200, (3000, 2))
    xy[:50] = np.round(xy[:50] / 125) * 125  # on tile edges
    keys = [t.tile(x, y) for x, y in xy]
    for prefix in ("", "0", "3", "21", "0312", "33333"):
        np.testing.assert_array_equal(t.under(prefix, xy), [k.startswith(prefix) for k in keys])
