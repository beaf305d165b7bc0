"""Shards in process: four predictors holding a quarter each (and their halo), their
shard checks merged by the client's rule, against one predictor holding everything."""

from __future__ import annotations

import numpy as np
import pytest

from tubecast.client.shards import Layout, merge_checks, route
from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestRequest,
    NoReplica,
    Observation,
    UnknownObstacle,
    WaypointsTrajectory,
)
from tubecast.schemas.tiling import Tiling
from tubecast.service import Predictor
from tubecast.service.shards import OutsideShard, ShardRegion, check_shard

TILING = Tiling(0.0, 0.0, 1000.0, 2)


def _fleet(rng: np.random.Generator, n: int) -> list[Observation]:
    out = []
    for k in range(n):
        v = rng.uniform(-30, 30, 2)
        p0 = rng.uniform(0, 1000, 2)
        if k % 4 == 0:  # across x = 500 while observed
            p0[0], v[0] = 490.0 - 5 * np.sign(v[0]), np.sign(v[0]) * 28.0
        out += [
            Observation(
                obstacle=f"o{k:03d}",
                t=0.1 * i,
                position=tuple(p0 + v * 0.1 * i),
                velocity=tuple(v),
            )
            for i in range(10)
        ]
    return out


def _shards(fleet: list[Observation]) -> dict[str, Predictor]:
    out = {}
    for q in "0123":
        p = Predictor(calibration="off")
        p.region = ShardRegion(TILING, (q,), halo=100.0)
        reply = p.ingest(IngestRequest(observations=fleet))
        assert {r.code for r in reply.rejected} <= {"invalid_request"}
        out[q] = p
    return out


def test_merged_shard_checks_equal_one_predictor_holding_everything() -> None:
    rng = np.random.default_rng(3)
    fleet = _fleet(rng, 120)
    whole = Predictor(calibration="off")
    whole.ingest(IngestRequest(observations=fleet))
    shards = _shards(fleet)
    assert sum(len(p.store) for p in shards.values()) > 120  # halos hold some twice
    names = sorted({o.obstacle for o in fleet})
    compared = collided = 0
    for i in range(80):
        a = rng.uniform(350, 650, 2)
        b = a + rng.uniform(-200, 200, 2)
        req = CheckRequest(
            trajectories=[WaypointsTrajectory(t=[0.9, 3.0], position=[a.tolist(), b.tolist()])],
            safety_distance=float(rng.uniform(1, 30)),
            obstacles=list(rng.choice(names, 9, replace=False)) if i % 3 == 0 else None,
            include_tubes=i % 4 == 1,
        )
        parts = [CheckResult.model_validate(check_shard(p, q, req)) for q, p in shards.items()]
        assert merge_checks(req, parts) == whole.check(req)
        compared += 1
        collided += not whole.check(req).results[0].safe
    assert compared == 80 and 0 < collided < 80


def test_an_observation_far_from_the_shards_is_refused_and_the_halo_admits() -> None:
    region = ShardRegion(TILING, ("0",), halo=50.0)  # [0, 500] × [500, 1000]
    assert region.admits(540.0, 700.0) and region.admits(-1e6, 1e6)  # halo; outside: edge
    assert not region.admits(560.0, 700.0) and not region.admits(100.0, 440.0)
    p = Predictor(calibration="off")
    p.region = region
    with pytest.raises(OutsideShard, match="another shard"):
        p.observe(Observation(obstacle="far", t=0.0, position=(900.0, 100.0), velocity=(0, 0)))


def test_writes_go_to_the_owner_and_the_halos_and_a_missing_shard_is_an_error() -> None:
    layout = Layout(TILING, 100.0, {q: ("z" + q,) for q in "0123"})
    obs = [
        Observation(obstacle="a", t=0.0, position=(100.0, 900.0), velocity=(0, 0)),  # 0 only
        Observation(obstacle="b", t=0.0, position=(450.0, 900.0), velocity=(0, 0)),  # 0, halo 1
        Observation(obstacle="c", t=0.0, position=(520.0, 480.0), velocity=(0, 0)),  # 3, halos
    ]
    sent = route(layout, obs, [])
    assert sent["0"][:2] == ([0, 1], [2]) and sent["1"][:2] == ([], [1, 2])
    assert sent["3"][:2] == ([2], []) and sent["2"][:2] == ([], [2])
    partial = Layout(TILING, 100.0, {q: ("z" + q,) for q in "012"})
    with pytest.raises(NoReplica, match="'3'"):
        partial.require("check")
    with pytest.raises(NoReplica):
        route(partial, obs, [])


def test_a_named_obstacle_no_shard_owns_is_unknown() -> None:
    fleet = _fleet(np.random.default_rng(4), 8)
    shards = _shards(fleet)
    req = CheckRequest(
        trajectories=[WaypointsTrajectory(t=[1.0, 2.0], position=[[0, 0], [1, 1]])],
        safety_distance=1.0,
        obstacles=["o001", "ghost"],
    )
    parts = [CheckResult.model_validate(check_shard(p, q, req)) for q, p in shards.items()]
    with pytest.raises(UnknownObstacle, match="ghost"):
        merge_checks(req, parts)


def test_a_put_on_its_way_to_one_shard_neither_hides_the_obstacle_nor_goes_stale() -> None:
    """An obstacle crossing from quarter 0 into quarter 1; the newest observation (in 1)
    has reached shard 0's replica but not yet shard 1's. By owners alone neither would
    answer for it (each sees its newest position under the other): each answers for what
    it holds, and the freshest copy is what one replica holding everything says."""
    obs = [
        Observation(obstacle="x", t=0.1 * i, position=(455.0 + 5.0 * i, 700.0), velocity=(50, 0))
        for i in range(10)
    ]  # x = 455 … 500: the last one is the first in quarter 1
    whole = Predictor(calibration="off")
    whole.observe(obs)
    shards = {}
    for q, seen in (("0", obs), ("1", obs[:-1])):
        p = Predictor(calibration="off")
        p.region = ShardRegion(TILING, (q,), halo=100.0)
        p.observe(seen)
        shards[q] = p
    req = CheckRequest(
        trajectories=[WaypointsTrajectory(t=[1.0, 2.0], position=[[540, 700], [560, 700]])],
        safety_distance=3.0,
    )
    for named in (None, ["x"]):
        ask = req.model_copy(update={"obstacles": named})
        parts = [CheckResult.model_validate(check_shard(p, q, ask)) for q, p in shards.items()]
        assert parts[0].halo == ["x"]  # shard 0 holds it in its halo only
        assert merge_checks(ask, parts) == whole.check(ask)
