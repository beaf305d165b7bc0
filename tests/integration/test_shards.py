"""A sharded service: four replicas, one per quarter of the tiling, answer as one replica
holding everything would, for obstacles that cross between shards too, and a quarter
with no live replica is an error, never "safe" (docs/protocol.md#shards)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import wait_for
from tubecast.client import Client
from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestRequest,
    NoReplica,
    Observation,
    Tube,
    WaypointsTrajectory,
    codec,
)
from tubecast.schemas.tiling import Tiling
from tubecast.service import Predictor

TILING = "0,0,1000,3"
QUARTERS = ("0", "1", "2", "3")


def _fleet(rng: np.random.Generator, n: int) -> list[Observation]:
    """``n`` obstacles, 10 observations each at 10 Hz; a fifth of them cross x = 500 or
    y = 500 (a shard boundary) while observed."""
    out = []
    for k in range(n):
        v = rng.uniform(-30, 30, 2)
        p0 = rng.uniform(50, 950, 2)
        if k % 5 == 0:  # start just short of a boundary, heading across it
            axis = k % 2
            p0[axis] = 500 - 15 * np.sign(v[axis]) + rng.uniform(-3, 3)
            v[axis] = np.sign(v[axis]) * rng.uniform(25, 30)
        for i in range(10):
            t = 0.1 * i
            out.append(
                Observation(
                    obstacle=f"o{k:03d}", t=t, position=tuple(p0 + v * t), velocity=tuple(v),
                    position_variance=(0.25, 0.25), velocity_variance=(0.25, 0.25),
                )
            )  # fmt: skip
    return out


def _checks(rng: np.random.Generator, names: list[str], n: int) -> list[CheckRequest]:
    """Straight candidates, most of them across a boundary; some name obstacles."""
    out = []
    for i in range(n):
        a = rng.uniform(300, 700, 2)
        b = a + rng.uniform(-150, 150, 2)
        if i % 3 == 0:  # straddle both boundaries
            a, b = np.array([480.0, 480.0]) + rng.uniform(-20, 0, 2), np.array([520.0, 520.0])
        traj = [
            WaypointsTrajectory(name="c", t=[0.9, 3.0], position=[a.tolist(), b.tolist()]),
            WaypointsTrajectory(t=[1.0, 2.5], position=[b.tolist(), a.tolist()]),
        ]
        named = list(rng.choice(names, 12, replace=False)) if i % 4 == 1 else None
        out.append(
            CheckRequest(
                trajectories=traj, safety_distance=float(rng.uniform(2, 40)), obstacles=named,
                include_tubes=i % 5 == 2,
            )
        )  # fmt: skip
    return out


def _same(remote: CheckResult, local: CheckResult) -> None:
    """Field by field, obstacle by obstacle (a sharded answer lists obstacles by id; the
    ids sort as they were first observed, so a tie of distances breaks the same way)."""
    assert len(remote.results) == len(local.results)
    for r, lo in zip(remote.results, local.results, strict=True):
        assert (r.trajectory, r.safe, r.first_collision) == (
            lo.trajectory,
            lo.safe,
            lo.first_collision,
        )
        assert r.min_distance == lo.min_distance and r.min_distance_time == lo.min_distance_time
        assert {o.obstacle: o for o in r.obstacles} == {o.obstacle: o for o in lo.obstacles}
    assert {t.obstacle: t for t in remote.tubes or []} == {t.obstacle: t for t in local.tubes or []}


def _has(c: Client, name: str) -> bool:
    try:
        c.tube(name)
    except Exception:
        return False
    return True


@pytest.fixture
def quarters(spawn):
    first = spawn("--tiling", TILING, "--shards", "0", "--calibration", "off")
    rest = [
        spawn(
            "--tiling", TILING, "--shards", q, "--calibration", "off", "--connect", first.endpoint
        )
        for q in QUARTERS[1:]
    ]
    return [first, *rest]


def test_four_shards_answer_as_one_replica_holding_everything(quarters, spawn) -> None:
    rng = np.random.default_rng(5)
    fleet = _fleet(rng, 240)
    local = Predictor(calibration="off")
    local.ingest(IngestRequest(observations=fleet))
    with Client(connect=[s.endpoint for s in quarters], timeout=5.0) as c:
        wait_for(lambda: len(c.replicas) == 4, what="four replicas")
        for i in range(0, len(fleet), 400):
            reply = c.ingest(IngestRequest(observations=fleet[i : i + 400]))
            assert reply.accepted == len(fleet[i : i + 400]) and not reply.rejected
        statuses = c.status()
        held = sum(s.obstacles for s in statuses)
        assert 240 < held < 2 * 240  # each held by its owner, some by a halo too
        names = sorted({o.obstacle for o in fleet})
        checks = _checks(rng, names, 45)
        collided = 0
        for req in checks:
            remote = c.check(req)
            _same(remote, local.check(req))
            collided += not remote.results[0].safe
        assert 0 < collided < len(checks)  # both verdicts were compared
        tiling = Tiling.parse(TILING)
        crossed = [
            f"o{k:03d}"
            for k in range(0, 240, 5)
            if tiling.tile(*fleet[10 * k].position)[0]
            != tiling.tile(*fleet[10 * k + 9].position)[0]
        ]
        assert len(crossed) > 20
        for name in crossed[:10]:  # its new owner has the whole window
            assert c.tube(name, until=3.0) == Tube.model_validate(
                local.tube(name, until=3.0).model_dump()
            )
        # a put reaches every replica: the owner keeps it, the far shards count it
        put = Observation(obstacle="putter", t=0.5, position=(120.0, 130.0), velocity=(1.0, 0.0))
        c.observe(put)
        local.observe(put)
        wait_for(lambda: _has(c, "putter"), what="the put's obstacle at its owner")
        assert c.tube("putter", until=2.0) == Tube.model_validate(
            local.tube("putter", until=2.0).model_dump()
        )
        counted = {s.replica: s.counters["observations.elsewhere"] for s in c.status()}
        assert counted[quarters[1].zid] >= 1 and counted[quarters[2].zid] == 0  # owner: 2
        with pytest.raises(Exception, match="not tracked") as e:
            c.check(CheckRequest(trajectories=checks[0].trajectories, safety_distance=1.0,
                                 obstacles=["o001", "nobody"]))  # fmt: skip
        assert e.value.code == "unknown_obstacle"
        # a client that knows nothing of shards asks the shared key: told, not answered
        body = codec.encode(checks[1], codec.MSGPACK)
        answers = list(c.session.get(c.keys.check, payload=body, timeout=3.0))
        assert answers and all(a.err is not None for a in answers)
        error = codec.loads(answers[0].err.payload.to_bytes(), codec.MSGPACK)
        assert error["code"] == "invalid_request" and error["details"]["sharded"] is True
        # a second replica of shard 1 syncs only that shard's part, then takes over from
        # the first; the answers stay those of one replica holding everything
        twin = spawn(
            "--tiling", TILING, "--shards", "1", "--calibration", "off",
            "--connect", quarters[0].endpoint,
        )  # fmt: skip
        wait_for(lambda: len(c.replicas) == 5, what="the second replica of shard 1")
        held = {s.replica: s.obstacles for s in c.status()}
        assert held[twin.zid] == held[quarters[1].zid] < 240
        quarters[1].stop()
        wait_for(lambda: len(c.replicas) == 4, what="the first replica of shard 1 to go")
        for req in checks[:10]:
            _same(c.check(req), local.check(req))
        quarters[3].stop()
        wait_for(lambda: len(c.replicas) == 3, what="the stopped replica's token to go")
        with pytest.raises(NoReplica, match="'3'") as gone:
            c.check(checks[1])
        assert gone.value.details["shards"] == ["3"]
