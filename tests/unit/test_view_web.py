"""``view.web``: a viewer receives the obstacles its screen can show, at most ``LIMIT``."""

from __future__ import annotations

from tubecast.service.view.page import LIMIT
from tubecast.service.view.web import parse_bbox, visible


def obstacle(name: str, x: float, y: float, sigma: float = 1.0) -> dict:
    # [t, μx, μy, σx, σy] now and a second later, a metre on
    return {"id": name, "samples": [[0.0, x, y, sigma, sigma], [1.0, x + 1, y, sigma, sigma]]}


def test_only_tubes_that_reach_the_screen_are_sent() -> None:
    near, far, edge = obstacle("near", 0, 0), obstacle("far", 500, 0), obstacle("edge", -13, 0)
    snap = {"obstacles": [near, far, edge]}
    shown = visible(snap, (-10.0, -10.0, 10.0, 10.0))
    # "edge" starts 13 m out, but a second later its 2σ box (±2 m) around x = -12 reaches -10
    assert [o["id"] for o in shown["obstacles"]] == ["near", "edge"]
    assert shown["hidden"] == 1
    assert [o["id"] for o in visible(snap, None)["obstacles"]] == ["near", "far", "edge"]


def test_past_the_limit_the_rest_are_counted_not_sent() -> None:
    snap = {"obstacles": [obstacle(f"o{i}", 0, 0) for i in range(LIMIT + 5)]}
    shown = visible(snap, None)
    assert len(shown["obstacles"]) == LIMIT and shown["hidden"] == 5


def test_a_bbox_is_read_strictly() -> None:
    assert parse_bbox("bbox=1,2,3,4") == (1.0, 2.0, 3.0, 4.0)
    assert parse_bbox("x=1&bbox=3,4,1,2") == (1.0, 2.0, 3.0, 4.0)  # corners in any order
    for bad in ("", "bbox=1,2,3", "bbox=a,b,c,d", "bbox=1,2,3,inf", "bbox=nan,0,1,1"):
        assert parse_bbox(bad) is None, bad
