"""``Predictor``: the in-process surface of docs/api.md on top of the store and the core."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.data import paper_intention as intention
from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestRequest,
    InsufficientData,
    Intention,
    InvalidRequest,
    Observation,
    Overloaded,
    TooLarge,
    UnknownObstacle,
    WaypointsTrajectory,
    codec,
)
from tubecast.service import Hyper, Predictor, PredictorConfig, StoreConfig, kappa_for
from tubecast.service.core.tube import build_tube
from tubecast.service.predictor import axis_kappa


def feed(p: Predictor, name: str = "car", epoch: float = 0.0, n: int = 10) -> None:
    for t in np.linspace(0.0, 1.0, n):
        p.observe(
            Observation(
                obstacle=name,
                t=epoch + t,
                position=(10 * t, 3.5),
                velocity=(10.0, 0.0),
                position_variance=(0.25, 0.01),
                velocity_variance=(0.25, 0.01),
            )
        )


def request(**kw) -> CheckRequest:
    traj = WaypointsTrajectory(t=[1.0, 4.0], position=[[0.0, 0.0], [40.0, 0.0]], name="straight")
    return CheckRequest(trajectories=[traj], safety_distance=2.0, **kw)


def test_tube_equals_the_core_on_the_same_window() -> None:
    p = Predictor()
    feed(p)
    p.set_intention(intention())
    tube = p.tube("car", until=6.0)
    t = np.linspace(0.0, 1.0, 10)
    var = np.tile([0.25, 0.01], (10, 1))
    ref = build_tube(
        t,
        np.c_[10 * t, np.full(10, 3.5)],
        np.tile([10.0, 0.0], (10, 1)),
        var,
        var,
        intention=(
            3.0,
            np.array([30.0, 0.0]),
            np.array([10.0, 0.0]),
            np.array([1.0, 0.0625]),
            np.array([1.0, 0.0625]),
        ),
    )
    assert tube.breakpoints == [*t.tolist(), 3.0, 6.0]
    assert tube.mean_x == ref.to_wire(6.0).mean_x and tube.var_y == ref.to_wire(6.0).var_y
    assert tube.version == 11 and tube.window == 10 and tube.intention_time == 3.0


def test_window_keeps_the_last_n_and_versions_increase() -> None:
    p = Predictor(window=4)
    feed(p)
    tube = p.tube("car")
    assert tube.window == 4 and tube.breakpoints[0] == pytest.approx(6 / 9)
    v = tube.version
    p.set_intention(intention())
    assert p.tube("car").version == v + 1
    assert p.clear_intention("car") and p.tube("car").version == v + 2
    assert not p.clear_intention("car")


def test_duplicates_are_ignored_and_stale_observations_rejected() -> None:
    p = Predictor()
    feed(p)
    dup = Observation(
        obstacle="car",
        t=1.0,
        position=(10.0, 3.5),
        velocity=(10.0, 0.0),
        position_variance=(0.25, 0.01),
        velocity_variance=(0.25, 0.01),
    )
    assert p.observe(dup) == 0
    with pytest.raises(InvalidRequest, match="not after the newest"):
        p.observe(Observation(obstacle="car", t=0.5, position=(0, 0), velocity=(0, 0)))
    with pytest.raises(InvalidRequest, match="name its obstacle"):
        p.observe(Observation(t=2.0, position=(0, 0), velocity=(0, 0)))
    # a resend a float step or so off a stored time: not "stale", one time measured twice
    third = float(np.linspace(0.0, 1.0, 10)[3])
    with pytest.raises(InvalidRequest, match="differs from the stored one") as e:
        p.observe(dup.model_copy(update={"t": third + 1e-12}))
    assert repr(third) in str(e.value)


def test_ingest_reports_each_rejection_and_keeps_the_rest() -> None:
    p = Predictor()
    obs = [Observation(obstacle="a", t=t, position=(t, 0), velocity=(1, 0)) for t in (0, 1, 0.5)]
    reply = p.ingest(IngestRequest(observations=obs, intentions=[intention("a", t=0.2)]))
    assert reply.accepted == 2
    assert [(r.item, r.index, r.code) for r in reply.rejected] == [
        ("observations", 2, "invalid_request"),
        ("intentions", 0, "invalid_request"),
    ]
    assert p.tube("a").window == 2


def test_times_closer_than_the_minimum_spacing_are_refused() -> None:
    """t = 1 then nextafter(1) made the tube divide by a zero gap (after rebasing), so
    every check of that obstacle answered "internal" until the sample aged out."""
    p = Predictor()
    feed(p)
    glitch = Observation(
        obstacle="car", t=math.nextafter(1.0, 2.0), position=(9, 9), velocity=(0, 0)
    )
    with pytest.raises(InvalidRequest, match=r"less than 0\.5 µs after the newest"):
        p.observe(glitch)
    with pytest.raises(InvalidRequest, match=r"less than 0\.5 µs after the newest"):
        p.observe(Observation(obstacle="car", t=1.0 + 4e-7, position=(9, 9), velocity=(0, 0)))
    # 1 µs apart passes, also where floats step by 0.24 µs (gaps of 0.95e-6 there)
    for base in (1.0, 1000.0, 1.7e9):
        q = Predictor()
        for k in range(10):
            t = base + k * 1e-6
            q.observe(Observation(obstacle="k", t=t, position=(k * 1e-5, 0), velocity=(10, 0)))
        assert q.tube("k").window == 10 and q.tube("k").as_of == base + 9e-6
    p.observe(Observation(obstacle="car", t=1.0 + 2e-6, position=(10, 3.5), velocity=(10, 0)))
    assert p.tube("car").as_of == 1.0 + 2e-6
    with pytest.raises(InvalidRequest, match=r"less than 0\.5 µs after the newest observation"):
        p.set_intention(intention(t=1.0 + 2.3e-6))
    # an observation a float step before the intended time supersedes the intention
    p.set_intention(intention(t=1.5))
    just_before = math.nextafter(1.5, 0.0)
    p.observe(Observation(obstacle="car", t=just_before, position=(15, 3.5), velocity=(10, 0)))
    assert p.tube("car").intention_time is None
    assert np.isfinite(p.tube("car").mean_x).all()


def test_a_window_that_gives_no_tube_is_insufficient_data(monkeypatch) -> None:
    """Should bad data get past ingestion, its checks name the obstacle; never "internal"."""
    from tubecast.service.store import obstacles as store

    p = Predictor()
    feed(p)
    feed(p, "bus")

    def broken(*args, **kwargs):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(store, "build_tube", broken)
    with pytest.raises(InsufficientData, match="'bus': its data gives no tube") as e:
        p.check(request(obstacles=["bus"]))
    assert e.value.details == {"obstacle": "bus"}
    monkeypatch.undo()
    assert p.check(request(obstacles=["car", "bus"])).results[0].obstacles


def test_an_intention_for_another_obstacle_is_refused() -> None:
    p = Predictor()
    feed(p, "A")
    with pytest.raises(InvalidRequest, match="'B' does not match 'A', the obstacle it is set for"):
        p.set_intention(intention("B"), obstacle="A")
    assert p.tube("A").intention_time is None


def test_ingest_counts_outcomes_by_kind() -> None:
    p = Predictor()
    obs = [Observation(obstacle="a", t=t, position=(t, 0), velocity=(1, 0)) for t in (0, 1, 0.5)]
    counts: dict[str, int] = {}
    req = IngestRequest(observations=obs, intentions=[intention("a", t=3.0)])
    assert p.ingest(req, counts=counts).accepted == 3
    assert counts == {"observations.accepted": 2, "intentions.accepted": 1}
    retry = p.ingest(IngestRequest(observations=obs[:2]), counts=counts)
    assert counts["observations.duplicate"] == 2 and counts["observations.accepted"] == 2
    assert (retry.accepted, retry.duplicates) == (2, 2)  # not an error, and said so


def test_intention_is_dropped_once_its_time_has_passed() -> None:
    p = Predictor()
    feed(p)
    p.set_intention(intention(t=1.5))
    assert p.tube("car").intention_time == 1.5
    p.observe(Observation(obstacle="car", t=1.6, position=(16, 3.5), velocity=(10, 0)))
    assert p.tube("car").intention_time is None


def test_check_names_unknown_obstacles_never_safe() -> None:
    p = Predictor()
    feed(p)
    with pytest.raises(UnknownObstacle, match="ghost"):
        p.check(request(obstacles=["car", "ghost"]))
    p.set_intention(intention("lonely"))
    with pytest.raises(InsufficientData):
        p.check(request(obstacles=["lonely"]))


def test_check_reports_every_field() -> None:
    p = Predictor()
    feed(p, "car")
    feed(p, "far")
    p.set_intention(intention())
    res = p.check(request(obstacles=["car"], include_tubes=True))
    (tr,) = res.results
    assert tr.trajectory == "straight" and not tr.safe
    (ob,) = tr.obstacles
    assert ob.obstacle == "car" and ob.collision and ob.version == 11
    assert tr.first_collision == ob.intervals[0][0]
    assert ob.span == (1.0, 4.0)
    assert res.tubes is not None and res.tubes[0].obstacle == "car"
    everything = p.check(request())
    assert {o.obstacle for o in everything.results[0].obstacles} == {"car", "far"}


def test_wire_data_is_exactly_what_the_model_would_encode() -> None:
    """The service sends ``check_wire`` as is: no field may be missing, extra or different."""
    from tubecast.schemas import CheckResult, codec

    p = Predictor()
    feed(p, "car")
    feed(p, "far")
    p.set_intention(intention())
    for req in (request(include_tubes=True), request(kappa=0.5), request(obstacles=["far"])):
        wire = p.check_wire(req)
        model = CheckResult.model_validate(wire)
        assert codec.loads(codec.dumps(wire)) == codec.loads(codec.encode(model))


def test_a_check_of_nothing_is_an_error_not_safe() -> None:
    """An empty ``obstacles``, or the default list of a service that has observed nothing
    (an intention alone makes no tube), would check nothing: never a "safe" answer."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="at least 1 item"):
        request(obstacles=[])
    p = Predictor()
    with pytest.raises(InsufficientData, match="no obstacle is tracked"):
        p.check(request())
    p.set_intention(intention())  # "car", never observed
    with pytest.raises(InsufficientData, match="no obstacle is tracked"):
        p.check(request())
    with pytest.raises(InsufficientData, match="no observation"):
        p.check(request(obstacles=["car"]))
    feed(p, "far")
    result = p.check(request())  # "car" is tracked but has no tube: listed, not checked
    assert [o.obstacle for o in result.results[0].obstacles] == ["far"]
    assert result.unobserved == ["car"] and p.obstacles == ["far"]
    assert p.check_bytes(request()) == codec.dumps(p.check_wire(request()))
    assert p.check(request(obstacles=["far"])).unobserved is None
    unchecked = request().model_copy(update={"obstacles": []})  # built without validation
    for answer in (p.check, p.check_bytes):
        with pytest.raises(InvalidRequest, match="empty list would check nothing"):
            answer(unchecked)
    assert p.clear_intention("car") and p.check(request()).unobserved is None
    feed(p, "car")
    assert sorted(p.obstacles) == ["car", "far"]


def test_past_trajectory_is_an_error_not_safe() -> None:
    p = Predictor()
    feed(p)
    past = WaypointsTrajectory(t=[0.0, 0.5], position=[[0, 0], [1, 1]])
    with pytest.raises(InvalidRequest, match="nothing to check"):
        p.check(CheckRequest(trajectories=[past], safety_distance=1.0))
    # the message names the cause that applies (the newest observation is at t = 1)
    line = request().trajectories  # [1, 4]
    long = WaypointsTrajectory(t=[0.0, 4.0], position=[[0, 0], [1, 1]])
    cases = [
        (None, [past], r"\[0.0, 0.5\] ends at 0.5, before its newest observation 1.0"),
        ((5.0, 6.0), line, r"\[1.0, 4.0\] lies outside the horizon \[5.0, 6.0\]"),
        ((0.2, 0.8), [long], r"\[0.0, 4.0\] within the horizon ends at 0.8, before its newest"),
    ]
    for horizon, trajectories, message in cases:
        req = CheckRequest(trajectories=trajectories, safety_distance=1.0, horizon=horizon)
        for answer in (p.check, p.check_bytes):
            with pytest.raises(InvalidRequest, match=message):
                answer(req)


def test_confidence_sets_the_joint_box_kappa() -> None:
    assert kappa_for(None, 0.9545**2) == pytest.approx(2.0, abs=1e-3)
    assert kappa_for(3.0, None) == 3.0 and kappa_for(None, None) == 2.0
    p = Predictor()
    feed(p)
    res = p.check(request(confidence=0.9))
    assert res.results[0].obstacles[0].kappa == pytest.approx(kappa_for(None, 0.9))


@pytest.mark.parametrize("p", [0.5, 0.99, 1 - 1e-9, 1 - 2**-52, 1 - 2**-53, 1e-300])
def test_confidence_gives_a_finite_kappa_up_to_a_float_step_below_one(p: float) -> None:
    """(1 + √p)/2 and (1 + p)/2 round to 1 a step below p = 1, where Φ⁻¹ is infinite: the
    schema's largest confidences were ``internal`` errors. Against mpmath's quantiles."""
    import mpmath

    mpmath.mp.dps = 40
    q = mpmath.mpf(p)
    joint = -mpmath.sqrt(2) * mpmath.erfinv(-mpmath.sqrt(q))  # Φ⁻¹((1 + √p)/2)
    axis = mpmath.sqrt(2) * mpmath.erfinv(q)  # Φ⁻¹((1 + p)/2)
    assert kappa_for(None, p) == pytest.approx(float(abs(joint)), rel=1e-12, abs=1e-15)
    assert axis_kappa(p) == pytest.approx(float(axis), rel=1e-12, abs=1e-15)
    assert math.copysign(1.0, kappa_for(None, p)) == 1.0  # never −0.0
    predictor = Predictor()
    feed(predictor)
    result = predictor.check(request(confidence=p))
    assert result.results[0].obstacles[0].kappa == kappa_for(None, p)


def test_store_is_bounded_by_cap_and_ttl() -> None:
    """At the cap a new obstacle is refused, never a tracked one evicted: the cap evicted the
    least recently updated, so an acknowledged write was lost and a check of every known
    obstacle said "safe" with the colliding one gone. The TTL frees idle ones."""
    now = [0.0]
    p = Predictor(
        PredictorConfig(store=StoreConfig(max_obstacles=3, ttl=10.0)), clock=lambda: now[0]
    )
    obs = lambda name, t=0.0: Observation(  # noqa: E731
        obstacle=name, t=t, position=(t, 0), velocity=(1, 0)
    )
    for i in range(3):
        now[0] += 1.0
        p.observe(obs(f"o{i}"))
    with pytest.raises(Overloaded, match="cap of 3 obstacles") as e:
        p.observe(obs("o3"))
    assert e.value.code == "overloaded" and e.value.details == {"obstacle": "o3", "cap": 3}
    reply = p.ingest(IngestRequest(observations=[obs("o4"), obs("o0", 1.0)]))
    assert reply.accepted == 1 and [(r.index, r.code) for r in reply.rejected] == [
        (0, "overloaded")
    ]
    with pytest.raises(Overloaded, match="cap of 3"):
        p.set_intention(intention().model_copy(update={"obstacle": "o5"}))
    assert p.obstacles == ["o1", "o2", "o0"] and p.store.evictions == 0
    assert p.store.refusals == 3
    assert len(p.tube("o0").breakpoints) > 1  # both of its observations kept
    # a check of every known obstacle would miss the refused ones, until the TTL after
    # their last refusal (a tracked one is kept that long) or until they are taken in
    assert p.store.refused() == ["o3", "o4", "o5"]
    with pytest.raises(Overloaded, match=r"refused 3 that may still be live \('o3', 'o4'"):
        p.check(request())
    assert p.check(request(obstacles=["o0"])).results[0].obstacles[0].obstacle == "o0"
    with pytest.raises(UnknownObstacle, match="refused at the cap here") as e:
        p.check(request(obstacles=["o3"]))  # another replica may hold it: the client asks on
    assert e.value.details == {"obstacles": ["o3"], "retry_elsewhere": True}
    now[0] = 12.5
    assert p.store.evict_expired() == 1 and p.obstacles == ["o2", "o0"]  # o1 idle for 10.5 s
    p.observe(obs("o3"))  # room again: taken in, no longer missed
    assert p.obstacles == ["o2", "o0", "o3"] and p.store.refused() == ["o4", "o5"]
    with pytest.raises(Overloaded, match="refused 2"):
        p.check(request())
    now[0] = 13.5  # the TTL since o4's and o5's refusal: presumed gone, as o2 and o0 are
    assert p.store.refused() == []
    assert [r.obstacle for r in p.check(request()).results[0].obstacles] == ["o3"]


def test_a_check_of_every_observed_obstacle_has_the_named_lists_bound() -> None:
    """Without ``obstacles`` a check had no bound on its width: 10,000 known obstacles and
    64 candidates answered 127 MB, which took the client 25 s and 2.5 GB to decode."""
    from tubecast.schemas.limits import MAX_OBSTACLES_PER_CHECK as cap

    p = Predictor()
    rows = [
        Observation(obstacle=f"o{i}", t=0.0, position=(i, 0), velocity=(0, 0))
        for i in range(cap + 1)
    ]
    p.observe(rows[:cap])
    assert len(p.check(request()).results[0].obstacles) == cap
    p.observe(rows[cap])
    with pytest.raises(TooLarge, match="covers 4,097 obstacles, more than the 4,096") as e:
        p.check(request())
    assert e.value.details == {"obstacles": cap + 1, "cap": cap}
    assert len(p.check(request(obstacles=["o0", f"o{cap}"])).results[0].obstacles) == 2


def test_per_obstacle_hyperparameters_change_the_tube() -> None:
    p = Predictor()
    feed(p)
    base = p.tube("car").var_x
    p.set_hyper("car", Hyper.same(theta_f=5.0, theta_v=5.0, tau=3.0))
    assert p.tube("car").var_x != base


def test_epoch_times_are_as_accurate_as_zero() -> None:
    """Times k/8 are exact at 1.7e9 s too, so the pieces must agree to rounding."""
    a, b = Predictor(), Predictor()
    for p, epoch in ((a, 0.0), (b, 1.7e9)):
        for k in range(9):
            p.observe(
                Observation(
                    obstacle="car", t=epoch + k / 8, position=(1.25 * k, 3.5), velocity=(10.0, 0.0)
                )
            )
    ta, tb = a.tube("car", until=3.0), b.tube("car", until=1.7e9 + 3.0)
    for name in ("mean_x", "mean_y", "var_x", "var_y"):
        np.testing.assert_allclose(
            np.array(getattr(tb, name)), np.array(getattr(ta, name)), rtol=1e-12, atol=1e-12
        )


def test_fit_hyper_is_kept_per_obstacle() -> None:
    from tubecast.service.core.fit import Bounds

    p = Predictor()
    feed(p)
    feed(p, "other")
    before = p.tube("car").var_x
    hyper = p.fit_hyper("car", Bounds.physical(max_speed=20.0, max_accel=5.0))
    assert hyper.x.theta_v <= 60.0 and hyper.x.theta_f <= 15.0
    assert p.tube("car").var_x != before
    assert p.tube("other").var_x == before, "other obstacles keep the service's"
    with pytest.raises(UnknownObstacle):
        p.fit_hyper("ghost")


def test_msgpack_reply_is_the_wire_dicts_packed_byte_for_byte() -> None:
    """``check_bytes`` (the service's msgpack reply, written without dicts) equals
    ``codec.dumps(check_wire(r))`` for small and large counts (1-, 2- and 3-byte
    msgpack headers), names of every kind, collisions, κ, horizons and no obstacles."""
    from tubecast.schemas import BernsteinTrajectory, codec

    p = Predictor()
    names = [f"o{i}" for i in range(20)] + ["x" * 64]
    for i, name in enumerate(names):
        for t in np.linspace(0.0, 1.0, 10):
            lane = 2.0 * i - 20.0 if i < 20 else 0.0
            p.observe(Observation(obstacle=name, t=t, position=(3 * i + 10 * t, lane),
                                  velocity=(10 / 3, 0.0)))  # fmt: skip
    rng = np.random.default_rng(11)

    def line(j: int, name: str | None = None) -> WaypointsTrajectory:
        a, b = rng.uniform(-25, 25, 2), rng.uniform(-25, 25, 2)
        return WaypointsTrajectory(name=name, t=[1.0, 4.0], position=[a.tolist(), b.tolist()])

    # 60 waypoints across the lane of the 64-character obstacle: many short crossings
    zigzag = WaypointsTrajectory(
        name="zigzag",
        t=np.linspace(1.0, 4.0, 60).tolist(),
        position=[[20.0 + 0.2 * k, 10.0 * (-1) ** k] for k in range(60)],
    )
    bezier = BernsteinTrajectory(t0=1.0, t1=4.0, control_points=[[0, -20], [30, 20], [60, -20]])
    requests = [
        CheckRequest(trajectories=[line(0), line(1)], safety_distance=2.0),
        CheckRequest(
            trajectories=[line(j, f"c{j}" if j % 3 else "ünï-é") for j in range(20)],
            safety_distance=3.0,
        ),
        CheckRequest(trajectories=[zigzag, bezier], safety_distance=1.0, kappa=0.5),
        CheckRequest(
            trajectories=[zigzag], safety_distance=2.0, confidence=0.9, horizon=(1.5, 3.0)
        ),
        CheckRequest(
            trajectories=[bezier, line(2)],
            safety_distance=2.0,
            obstacles=[names[-1], "o3", "o3", "o0"],
        ),
        CheckRequest(trajectories=[line(3)], safety_distance=2.0, obstacles=["o1"]),
        CheckRequest(trajectories=[line(4)], safety_distance=2.0, include_tubes=True),
    ]
    longest, collided = 0, 0
    for req in requests:
        wire = p.check_wire(req)
        assert p.check_bytes(req) == codec.dumps(wire)
        for r in wire["results"]:
            for o in r["obstacles"]:
                collided += o["collision"]
                longest = max(longest, len(o["axis_intervals"]["y"]), len(o["intervals"]))
    assert collided >= 5 and longest >= 16  # the cases above happened
    past = CheckRequest(
        trajectories=[WaypointsTrajectory(t=[0.0, 0.5], position=[[0, 0], [1, 1]])],
        safety_distance=2.0,
    )
    with pytest.raises(InvalidRequest) as wire_error:
        p.check_wire(past)
    with pytest.raises(InvalidRequest) as bytes_error:
        p.check_bytes(past)
    assert bytes_error.value.message == wire_error.value.message


def test_warm_up_compiles_the_writer_live_checks_use() -> None:
    """After ``warm_up`` no check compiles the msgpack writer or the waypoint builder
    again (a live query would wait seconds)."""
    from tubecast.service import check_reply
    from tubecast.service.core import trajectory
    from tubecast.service.core.trajectory import from_waypoints
    from tubecast.service.predictor import warm_up

    if not hasattr(check_reply.write, "signatures"):
        pytest.skip("numba is not installed")
    warm_up()
    p = Predictor()
    feed(p, "car")
    feed(p, "bus")
    hermite = WaypointsTrajectory(t=[1.0, 2.0, 4.0], position=[(0, 0), (9, 1), (30, 0)],
                                  velocity=[(9, 0), (9, 1), (9, 0)])  # fmt: skip
    for req in (request(), request(kappa=1.0), request(obstacles=["bus"])):
        p.check_bytes(req)
    p.check_bytes(CheckRequest(trajectories=[hermite], safety_distance=2.0))
    from_waypoints([0, 1, 2], [[0, 0], [1, 1], [2, 0]], np.ones((3, 2))[:, ::-1])  # a view
    assert len(check_reply.write.signatures) == 1, check_reply.write.signatures
    assert len(trajectory._pieces.signatures) == 1, trajectory._pieces.signatures


def test_msgpack_reply_keeps_the_sign_of_a_zero_time() -> None:
    """Obstacle heads are cached by value, and 0.0 == -0.0: the sign must still come out."""
    from tubecast.schemas import codec

    req = CheckRequest(
        trajectories=[WaypointsTrajectory(t=[0.5, 2.0], position=[(0, 5), (2, 5)])],
        safety_distance=1.0,
    )
    for last in (0.0, -0.0, 0.0):  # the same obstacle, version and as_of == 0 each time
        p = Predictor()
        for t in (-2.0, -1.0, last):
            p.observe(Observation(obstacle="car", t=t, position=(t, 0.0), velocity=(1.0, 0.0)))
        assert p.check_bytes(req) == codec.dumps(p.check_wire(req))


def test_msgpack_reply_equals_the_dicts_on_random_worlds() -> None:
    """A seeded differential run: random fleets and requests of every trajectory kind give
    the same bytes, or the same error, both ways (26,000 such cases pass)."""
    from tubecast.schemas import BernsteinTrajectory, PPolyTrajectory, TubecastError, codec

    rng = np.random.default_rng(2026)

    def point(scale: float = 30.0) -> tuple[float, float]:
        return (float(rng.uniform(-scale, scale)), float(rng.uniform(-scale, scale)))

    def trajectory(i: int, t0: float, t1: float):
        name = [None, f"t{i}", "ü" * int(rng.integers(1, 40))][int(rng.integers(3))]
        kind = int(rng.integers(4))
        if kind < 2:  # waypoints, linear or Hermite
            t = np.linspace(t0, t1, int(rng.choice([2, 3, 7, 20]))).tolist()
            vel = [point(10) for _ in t] if kind else None
            return WaypointsTrajectory(name=name, t=t, position=[point() for _ in t], velocity=vel)
        if kind == 2:
            cps = [point() for _ in range(int(rng.integers(1, 9)))]
            return BernsteinTrajectory(name=name, t0=t0, t1=t1, control_points=cps)
        m, k = int(rng.integers(1, 5)), int(rng.integers(1, 9))
        bps = np.linspace(t0, t1, m + 1).tolist()
        rows = lambda: rng.uniform(-3, 3, (k, m)).tolist()  # noqa: E731
        return PPolyTrajectory(name=name, breakpoints=bps, x=rows(), y=rows())

    cases = errors = 0
    for _ in range(60):
        p = Predictor()
        names = [f"o{i}" for i in range(int(rng.choice([0, 1, 3, 17])))]
        for name in names:
            x, y, vx, vy = *point(), *point(10)
            for t in np.linspace(0.0, 1.0, int(rng.integers(3, 12))):
                p.observe(Observation(obstacle=name, t=t, position=(x + vx * t, y + vy * t),
                                      velocity=(vx, vy)))  # fmt: skip
            if rng.random() < 0.3:
                p.set_intention(intention(name, t=float(rng.uniform(1.5, 4.0))))
        for _ in range(10):
            t0 = float(rng.choice([-3.0, 0.5, 1.0, 1.0, 2.0]))  # -3: ends before the data
            kw: dict = {"safety_distance": float(rng.uniform(0.2, 6.0))}
            if rng.random() < 0.3:
                kw["kappa"] = float(rng.uniform(0.1, 3.0))
            if rng.random() < 0.3 and names:
                kw["obstacles"] = [str(rng.choice(names)) for _ in range(3)]
                if rng.random() < 0.3:
                    kw["obstacles"].append("ghost")  # unknown: an error, never safe
            if rng.random() < 0.2:
                kw["horizon"] = (t0 + 0.5, t0 + 2.0)
            n = int(rng.choice([1, 2, 5, 17]))
            req = CheckRequest(trajectories=[trajectory(j, t0, t0 + 3.0) for j in range(n)], **kw)
            try:
                expected: bytes | str = codec.dumps(p.check_wire(req))
            except TubecastError as e:
                expected, errors = f"{e.code}: {e.message}", errors + 1
            try:
                got: bytes | str = p.check_bytes(req)
            except TubecastError as e:
                got = f"{e.code}: {e.message}"
            assert got == expected, req
            cases += 1
    assert cases == 600 and 0 < errors < cases  # both outcomes were compared


def test_the_window_can_also_be_bounded_by_age() -> None:
    """``max_age`` (``serve --max-age``): only observations within it of the newest are used."""
    aged = Predictor(PredictorConfig(store=StoreConfig(max_age=0.35)))
    full = Predictor()
    for p in (aged, full):
        feed(p, n=11)  # t = 0, 0.1, …, 1
    assert full.tube("car").window == 10 and aged.tube("car").window == 4
    recent = Predictor()
    for t in np.linspace(0.0, 1.0, 11)[7:]:  # the same four times, bit for bit
        recent.observe(
            Observation(
                obstacle="car",
                t=t,
                position=(10 * t, 3.5),
                velocity=(10.0, 0.0),
                position_variance=(0.25, 0.01),
                velocity_variance=(0.25, 0.01),
            )
        )
    assert aged.tube("car").mean_x == recent.tube("car").mean_x
    assert aged.fit_hyper("car") == recent.fit_hyper("car")  # a fit sees what the tube sees


def test_tube_parameters_keep_the_request_bounds() -> None:
    from tubecast.schemas.limits import MAX_COORDINATE
    from tubecast.service.core.trajectory import MAX_REACH

    assert MAX_REACH == MAX_COORDINATE  # the core's copy of the schema's bound
    p = Predictor()
    feed(p)
    for until, kappa, field in ((1e300, 2.0, "until"), (5.0, 1e300, "kappa"), (5.0, -1.0, "kappa")):
        with pytest.raises(InvalidRequest, match=field):
            p.tube("car", until=until, kappa=kappa)
    assert p.tube("car", until=1e10, kappa=1000.0).breakpoints[-1] == 1e10
    feed(p, "late", epoch=1e10 - 2.0)  # the default until is ours: not held to the bound
    assert p.tube("late").breakpoints[-1] == pytest.approx(1e10 - 1.0 + 5.0)


def test_a_check_past_the_work_cap_is_too_large() -> None:
    from tubecast.schemas import TooLarge

    p = Predictor(PredictorConfig(max_check_work=1))
    feed(p)
    feed(p, "bus")
    with pytest.raises(TooLarge, match="2 candidate pieces × obstacles exceeds the cap of 1"):
        p.check(request(obstacles=["car", "bus"]))  # one piece against two obstacles
    assert len(p.check(request(obstacles=["car"])).results[0].obstacles) == 1
    p.config.max_check_work = None
    assert len(p.check(request(obstacles=["car", "bus"])).results[0].obstacles) == 2


def test_a_synced_state_keeps_the_bounds_of_a_put() -> None:
    """A peer's state is merged row by row; rows a put would refuse are skipped."""
    src = Predictor()
    feed(src)
    src.set_intention(intention(t=3.0))
    state = src.store.export()
    good = state["car"]["window"]
    bad = [list(good[-1]) for _ in range(4)]
    for k, (col, value) in enumerate(((3, 1e300), (1, 1e160), (0, 1e300), (5, -1.0))):
        bad[k][0] += 0.1 * (k + 1)
        bad[k][col] = value
    state["car"]["window"] = [*good, *bad]
    state["far"] = {"window": good, "intention": [3.0, [1e200, 0], [0, 0], [1, 1], [1, 1]]}
    dst = Predictor()
    assert dst.store.absorb(state) == (20, 1)  # car's 10 and far's 10; car's intention
    assert dst.tube("car").as_of == 1.0 and dst.tube("far").intention_time is None


def test_a_sync_fills_a_gap_inside_the_window_and_takes_the_peers_version() -> None:
    """A restarted replica misses the writes its peers acknowledged while its writers
    relinked; a later sync must put those rows in the middle of its window, where a put
    (not after the newest) would refuse them."""
    src = Predictor()
    feed(src)
    src.set_intention(intention(t=3.0))
    state = src.store.export()
    rows = state["car"]["window"]
    dst = Predictor()
    gap = {"car": {**state["car"], "window": rows[:3] + rows[6:], "intention": None}}
    assert dst.store.absorb(gap) == (7, 0)
    first = dst.tube("car")
    assert first.window == 7
    assert dst.store.absorb(state) == (3, 1)  # the three middle rows, and the intention
    mine, theirs = dst.tube("car"), src.tube("car")
    assert (mine.window, mine.intention_time) == (10, 3.0)
    assert mine.mean_x == theirs.mean_x and mine.var_y == theirs.var_y
    # new data, a new version here (never one a client saw with other data), at least the peer's
    assert mine.version > first.version >= theirs.version
    fresh = Predictor()  # a replica that restarted takes the whole state: the same number
    fresh.store.absorb(state)
    assert fresh.tube("car").version == theirs.version


def test_a_sync_carries_the_category_that_picks_the_calibration_pool() -> None:
    src = Predictor()
    for t in np.linspace(0.0, 1.0, 10):
        src.observe(
            Observation(obstacle="car", t=t, position=(t, 0), velocity=(1, 0), category="truck")
        )
    state = src.store.export()
    assert state["car"]["category"] == "truck"
    dst = Predictor()
    dst.store.absorb(state)
    assert dst.tube("car").calibration.pool == "truck"
    same = Predictor()  # the same rows already, without the category: it is taken still
    same.store.absorb({"car": {**state["car"], "category": None}})
    assert same.tube("car").calibration.pool == "default"
    same.store.absorb(state)
    assert same.tube("car").calibration.pool == "truck"
    for bad in (3, "", "a b", "x" * 1000):
        other = Predictor()
        other.store.absorb({"car": {**state["car"], "category": bad}})
        assert other.tube("car").calibration.pool == "default"


def test_the_ttl_holds_in_process_too() -> None:
    """Only the service's sweeper evicted: a planner checking in process kept checking
    against obstacles dead for hours."""
    import time

    p = Predictor(PredictorConfig(store=StoreConfig(ttl=0.2)))
    feed(p, "gone")
    assert p.obstacles == ["gone"]
    time.sleep(0.3)
    assert p.obstacles == [] and p.store.names() == []
    with pytest.raises(InsufficientData, match="no obstacle is tracked"):
        p.check(request())
    assert p.store.evictions == 1


def test_an_id_that_is_none_is_invalid_as_over_the_wire() -> None:
    """Predictor and Client answer the same: no such key can exist, so it is the request's
    fault (Predictor said unknown_obstacle for tube and False for clear_intention)."""
    p = Predictor()
    obs = Observation(t=0.0, position=(0.0, 0.0), velocity=(0.0, 0.0))
    named = Observation(obstacle="car", t=0.0, position=(0.0, 0.0), velocity=(0.0, 0.0))
    named.obstacle = "abc\n"  # assignment is not validated
    aim = Intention(
        t=3.0, position=(0, 0), velocity=(0, 0), position_variance=(1, 1), velocity_variance=(1, 1)
    )
    calls = (
        lambda: p.tube("bad id"),
        lambda: p.clear_intention("a/b"),
        lambda: p.tube("abc\n"),  # Python's $ matches before a final newline
        lambda: p.observe(obs, obstacle="abc\n"),
        lambda: p.observe(named),
        lambda: p.set_intention(aim, obstacle="a*"),
        lambda: p.set_hyper("abc\n", Hyper()),  # a track, holding a slot of max_obstacles
        lambda: p.set_hyper_mode("bad id*", "fixed"),
    )
    for call in calls:
        with pytest.raises(InvalidRequest, match="expected an obstacle id"):
            call()
    assert p.obstacles == [] and p.store.names() == []


def test_keywords_do_not_change_the_config_they_came_with() -> None:
    """``Predictor(cfg, window=3)`` wrote into ``cfg``: a predictor built from it earlier (or
    later) kept 3 observations too."""
    cfg = PredictorConfig()
    first = Predictor(cfg)
    Predictor(cfg, window=3, hyper=Hyper.same(0.5, 0.5, 2.0))
    assert cfg.store.window == 10 and cfg.store.hyper == Hyper()
    feed(first)
    assert first.tube("car").window == 10


def test_a_sync_of_what_is_held_changes_nothing() -> None:
    """Each peer that appeared made every replica absorb (and re-apply) the same state, and
    every version moved: fleet-wide tube caches were thrown away for nothing."""
    p = Predictor()
    feed(p)
    p.set_intention(intention(t=3.0))
    before = p.tube("car").version
    state = p.store.export()
    assert p.store.absorb(state) == (0, 0)
    p.set_intention(intention(t=3.0))  # a resend of the same intention
    assert p.tube("car").version == before
    older = {"car": {**state["car"], "version": 0}}
    assert p.store.absorb(older) == (0, 0) and p.tube("car").version == before


def test_syncs_and_resends_keep_the_ttl_honest() -> None:
    """A resent identical intention is a sign of life (it renewed nothing after the no-op
    rule); a gap filled from a peer that reports the obstacle idle renews it no further."""
    from tubecast.service.store import ObstacleStore

    now = [1000.0]
    store = ObstacleStore(StoreConfig(ttl=10.0), clock=lambda: now[0])
    src = Predictor()
    src.store = store
    src.set_intention(intention("lonely", t=3.0))
    now[0] += 8.0
    src.set_intention(intention("lonely", t=3.0))  # the same again: renews, no new version
    version = store.snapshot("lonely").version
    now[0] += 5.0
    store.evict_expired()
    assert "lonely" in store and store.snapshot("lonely").version == version
    feed(src, "car")
    state = store.export()
    rows = state["car"]["window"]
    dst = ObstacleStore(StoreConfig(ttl=10.0), clock=lambda: now[0])
    dst.absorb({"car": {**state["car"], "window": rows[:5]}})
    now[0] += 6.0
    dst.absorb({"car": {**state["car"], "idle_s": 6.0}})  # a gap filled, the peer idle 6 s
    now[0] += 4.5
    dst.evict_expired()
    assert "car" not in dst, "renewed only to the peer's idle time, so gone at 10.5 s"


def test_the_same_data_under_a_newer_number_takes_it() -> None:
    """History from the publishers' caches came before the sync: the rows were all there,
    the merge changed nothing, and the replica kept reporting version 10 against 1,000."""
    src = Predictor()
    feed(src)
    state = src.store.export()
    dst = Predictor()
    feed(dst)
    state["car"]["version"] = 1000
    assert dst.store.absorb(state) == (0, 0)
    assert dst.tube("car").version == 1000
    state["car"]["version"] = 5  # an older number never goes back
    dst.store.absorb(state)
    assert dst.tube("car").version == 1000


def test_a_synced_row_a_hair_from_one_held_loses_to_it() -> None:
    """One time, two measurements: the row held here stays (as a put of it would be refused),
    and rows older than a full window fall off instead of pushing newer ones out."""
    p = Predictor(PredictorConfig(store=StoreConfig(window=4)))
    feed(p, n=4)
    state = p.store.export()
    held = [list(r) for r in state["car"]["window"]]
    twin = [held[1][0] + 1e-7, *held[1][1:]]
    twin[1] += 0.5
    old = [held[0][0] - 1.0, *held[0][1:]]
    assert p.store.absorb({"car": {"window": [twin, old], "version": 99}}) == (0, 0)
    assert [list(r) for r in p.store.export()["car"]["window"]] == held


def test_a_check_that_overflowed_is_internal_never_sent(monkeypatch) -> None:
    """The schema's bounds keep distances finite; should one not be, no reply carries it."""
    from tubecast.schemas import Internal
    from tubecast.service import checks

    p = Predictor()
    feed(p)
    real = checks.search

    def overflowing(*args, **kwargs):
        res, *rest = real(*args, **kwargs)
        res[2, 0] = np.inf
        return (res, *rest)

    monkeypatch.setattr(checks, "search", overflowing)
    for answer in (p.check, p.check_bytes, p.check_wire):
        with pytest.raises(Internal, match="not finite"):
            answer(request())


def test_a_synced_obstacle_stays_as_idle_as_it_was() -> None:
    """Sync renewed every obstacle's TTL, so a rolling restart kept dead obstacles (with
    their ever wider tubes) in every default check."""
    from tubecast.service.store import ObstacleStore

    now = [1000.0]
    src = Predictor(PredictorConfig(store=StoreConfig(ttl=10.0)))
    src.store = ObstacleStore(src.config.store, clock=lambda: now[0])
    feed(src, "old")
    now[0] += 8.0
    feed(src, "new")
    now[0] += 1.0
    state = src.store.export()
    assert state["old"]["idle_s"] == 9.0 and state["new"]["idle_s"] == 1.0
    state["gone"] = {**state["old"], "idle_s": 10.0}  # its peer evicts it at the next sweep
    dst = ObstacleStore(src.config.store, clock=lambda: now[0])
    dst.absorb(state)
    assert sorted(dst.observed()) == ["new", "old"]
    now[0] += 1.5  # old has been idle 10.5 s, new 2.5 s
    dst.evict_expired()
    assert dst.observed() == ["new"]


def _kink_graze(depth: float, delta: float = 1.0, kappa: float = 2.0):
    """A path whose d_x grazes Δ − ``depth`` at t* = 1.744 while d_y leaves zero right there
    (a kink at the closest point, where the minimum search cannot use its convex shortcut)."""
    from numpy.polynomial import polynomial as P

    from tubecast.schemas import PPolyTrajectory

    pred = Predictor()
    for k in range(10):
        t = k / 9
        pred.observe(Observation(obstacle="ob", t=t, position=[2 * t, 0.5 * t], velocity=[2, 0.5]))
    tube = pred.model("ob")
    t_star, t0, t1 = 1.744022, 1.744022 - 0.0317, 1.744022 + 0.0523
    i = len(tube.knots) - 1
    knot = tube.knots[i]

    def shift(c, o):  # ascending coefficients of c(s + o)
        r = np.array([0.0])
        for ck in c[::-1]:
            r = P.polyadd(P.polymul(r, [o, 1.0]), [ck])
        return np.r_[r, np.zeros(8)][:4]

    coef = []
    for axis in (0, 1):
        mu, var = tube.mean[axis][::-1, i], tube.var[axis][::-1, i]
        x = t_star - knot
        s2, s1, s0 = (P.polyval(x, P.polyder(var, m)) for m in (2, 1, 0))
        sd = math.sqrt(s0)
        sd1, sd2 = s1 / (2 * sd), s2 / (2 * sd) - s1**2 / (4 * sd**3)
        if axis == 0:  # d_x = Δ − depth + 500 s²
            off = [kappa * sd + delta - depth, kappa * sd1, kappa * sd2 / 2 + 500.0]
        else:  # d_y = max(0, s): zero before t*, growing after
            off = [kappa * sd, kappa * sd1 + 1.0, kappa * sd2 / 2]
        c = shift(mu, t0 - knot) + shift(np.array(off), t0 - t_star)
        coef.append(c[::-1].reshape(-1, 1).tolist())
    traj = PPolyTrajectory(breakpoints=[t0, t1], x=coef[0], y=coef[1])
    req = CheckRequest(trajectories=[traj], safety_distance=delta, kappa=kappa)
    return pred, req, t_star


@pytest.mark.parametrize("depth", [1e-9, 3e-9, 1e-8, 0.0])
def test_a_collision_never_reports_a_minimum_above_delta(depth) -> None:
    # the minimum search stops within 1e-7 (1 + d): on a graze of depth 1e-9 it stopped
    # 1.2e-8 above Δ, outside the interval it had found, so min_distance said "clear"
    pred, req, t_star = _kink_graze(depth)
    res = pred.check(req).results[0]
    (o,) = res.obstacles
    assert o.collision and not res.safe
    assert o.min_distance <= req.safety_distance
    assert any(a <= o.min_distance_time <= b for a, b in o.intervals), o
    assert any(a <= t_star <= b for a, b in o.intervals)  # the graze itself is in the set
    assert codec.decode(type(pred.check(req)), pred.check_bytes(req)) == pred.check(req)


def test_an_obstacle_seen_again_after_its_eviction_never_reuses_a_version() -> None:
    """Versions began at 1 again after an eviction (cap or TTL): the same (obstacle, version)
    then named two different tubes, and a consumer caching by it kept the old one."""
    now = [0.0]
    p = Predictor(PredictorConfig(store=StoreConfig(ttl=10.0)), clock=lambda: now[0])
    obs = lambda name, t, y=0.0: Observation(  # noqa: E731
        obstacle=name, t=t, position=(t, y), velocity=(1.0, 0.0)
    )
    for t in (0.0, 1.0, 2.0):
        p.observe(obs("car", t))
    seen = {p.tube("car").version}
    now[0] += 20.0
    assert p.store.evict_expired() == 1  # the TTL evicts car
    for t in (100.0, 101.0, 102.0):
        p.observe(obs("car", t, 50.0))  # another car under the same id
    v = p.tube("car").version
    assert v > max(seen)
    seen.add(v)
    now[0] += 20.0
    assert p.store.evict_expired() == 1  # the TTL evicts car
    p.observe(obs("car", 200.0))
    assert p.tube("car").version > max(seen)


def test_the_ttl_evicts_a_synced_obstacle_behind_a_fresh_one() -> None:
    """A synced obstacle goes last with its peer's idle time, so the sweep, which stopped at
    the first live entry, kept it up to twice the TTL."""
    from tubecast.service.store import ObstacleStore

    now = [1000.0]
    store = ObstacleStore(StoreConfig(ttl=300.0), clock=lambda: now[0])
    row = [0.0, 5.0, 5.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.01]
    store.add("live", (0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.01))
    store.absorb({"dead": {"window": [row], "intention": None, "version": 3, "idle_s": 290.0}})
    now[0] += 60.0  # dead idle 350 s, live 60 s
    assert store.evict_expired() == 1
    assert "dead" not in store and "live" in store


def test_a_sync_past_the_cap_takes_what_fits_and_refuses_the_rest() -> None:
    """The cap evicted a held obstacle for each one a sync brought in past it. A refusal
    is remembered (a sync is not repeated every few seconds, as a writer's puts are: a
    replica that refused an obstacle of its peer answered "safe" for all 11 s later), and
    the least idle obstacles are taken first."""
    from tubecast.service.store import ObstacleStore

    row = (0.0, 5.0, 5.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.01)
    store = ObstacleStore(StoreConfig(max_obstacles=2))
    store.add("mine", row)
    peer = ObstacleStore()
    for name in ("a", "b", "mine"):
        peer.add(name, (1.0, *row[1:]))
    state = peer.export()
    state["a"]["idle_s"], state["b"]["idle_s"] = 250.0, 0.0  # a about to leave, b live
    assert store.absorb(state) == (2, 0)  # b (least idle first), and mine's newer row
    assert sorted(store.names()) == ["b", "mine"]
    assert store.refusals == 1 and store.refused() == ["a"]  # a check of all says so
    assert len(store.snapshot("mine").rows) == 2


def test_a_sync_keeps_the_newer_intention_and_the_newer_clearing() -> None:
    """A sync took the peer's intention whenever it differed: a peer that missed the newer
    put turned the car back to its old goal, a cleared intention came back, and a mutual
    sync swapped two replicas' intentions (still disagreeing)."""
    clock = iter(range(1, 1000))

    def replica() -> Predictor:
        p = Predictor(wall=lambda: float(next(clock)))
        for t in (0.0, 0.5, 1.0):
            p.observe(Observation(obstacle="car", t=t, position=(10 * t, 0), velocity=(10, 0)))
        return p

    def goal(p: Predictor) -> object:
        held = p.store.snapshot("car").intention
        return None if held is None else held[1]

    old, new = intention("car", t=3.0), intention("car", t=3.0)
    new = new.model_copy(update={"position": (10.0, 20.0)})  # it turns left
    a, b = replica(), replica()
    a.set_intention(old)
    b.set_intention(old)
    b.set_intention(new)  # a missed it
    b.store.absorb(a.store.export())
    assert goal(b) == (10.0, 20.0)
    a.store.absorb(b.store.export())
    assert goal(a) == (10.0, 20.0)  # and a catches up
    b.clear_intention("car")
    b.store.absorb(a.store.export())
    assert goal(b) is None  # the clearing is newer than a's intention
    a.store.absorb(b.store.export())
    assert goal(a) is None  # and reaches a
    a.set_intention(old, at=0.5)  # sent before the clearing (a cache's replay): ignored
    assert goal(a) is None
    a.set_intention(new, at=1e6)  # sent after it
    assert goal(a) == (10.0, 20.0)
    a.clear_intention("car", at=0.5)
    assert goal(a) == (10.0, 20.0)
    legacy = a.store.export()  # a peer of an older version sends no stamps
    for entry in legacy.values():
        entry.pop("intention_at")
        entry["intention"] = [3.0, [30.0, 0.0], [10.0, 0.0], [1.0, 1.0], [1.0, 1.0]]
    fresh = Predictor()
    assert fresh.store.absorb(legacy)[1] == 1  # taken, as before, by one with no stamp either


def test_a_stamp_ahead_of_the_clock_does_not_pin_an_intention() -> None:
    """A put stamped 10 minutes ahead (its publisher's clock) held its intention that long:
    newer puts, clears and acknowledged ingests (stamped now) lost to it, the ingest
    saying "accepted". Such a stamp now counts as now; and an ingest that still loses
    (this clock stepped back) is rejected, not acknowledged."""
    now = [100.0]
    p = Predictor(wall=lambda: now[0])
    for t in (0.0, 0.5, 1.0):
        p.observe(Observation(obstacle="car", t=t, position=(10 * t, 0), velocity=(10, 0)))

    def goal() -> object:
        held = p.store.snapshot("car").intention
        return None if held is None else held[1]

    first = intention("car", t=3.0)
    turned = first.model_copy(update={"position": (10.0, 20.0)})
    p.set_intention(first, at=now[0] + 600.0)
    assert goal() == (30.0, 0.0)
    now[0] += 1.0
    reply = p.ingest(IngestRequest(intentions=[turned]))
    assert (reply.accepted, reply.rejected) == (1, []) and goal() == (10.0, 20.0)
    now[0] += 1.0
    assert p.clear_intention("car", at=now[0] - 0.5) is True and goal() is None
    assert p.set_intention(first, at=now[0] - 1.0) is False  # a replay from before: ignored
    assert goal() is None
    p.set_intention(first)
    now[0] -= 5.0  # the wall clock steps back
    reply = p.ingest(IngestRequest(intentions=[turned]))
    assert reply.accepted == 0 and goal() == (30.0, 0.0)
    (why,) = reply.rejected
    assert (why.item, why.index, why.code) == ("intentions", 0, "invalid_request")
    assert "not applied" in why.message, why.message


@pytest.mark.parametrize("y", [200.0, 5.2e6])
def test_window_prior_mean_checks_far_obstacles_where_they_were_seen(y, caplog) -> None:
    """One observation of a car at a UTM northing, an agent standing on that point: under
    the window prior mean it collides, as at 200 m; the zero prior mean (docs/model.md) pulls the
    tube metres towards the origin, and the store says so in the log."""
    stand = CheckRequest(
        trajectories=[WaypointsTrajectory(t=[1.7e9, 1.7e9 + 0.05], position=[(450.0, y)] * 2)],
        safety_distance=2.0,
    )
    seen = Observation(obstacle="car", t=1.7e9, position=(450.0, y), velocity=(10.0, 0.0))
    window = Predictor(PredictorConfig(store=StoreConfig(prior_mean="window")))
    window.observe(seen)
    result = window.check(stand).results[0]
    assert not result.safe and result.min_distance == 0.0
    zero = Predictor(prior_mean="zero")
    with caplog.at_level("WARNING", logger="tubecast.store"):
        zero.observe(seen)
        zero.check(stand)
    assert ("window prior mean" in caplog.text) == (y > 1e4)
    with pytest.raises(ValueError, match="prior_mean"):
        Predictor(PredictorConfig(store=StoreConfig(prior_mean="first")))  # type: ignore[arg-type]


def test_fields_no_message_defines_are_listed_in_the_reply() -> None:
    """The protocol lets messages carry extra fields, but a misspelt optional one takes its
    default unseen (``kapa`` checked at κ = 2): the reply lists every one it ignored."""
    p = Predictor()
    typo = Observation.model_validate(
        {"obstacle": "car", "t": 0.0, "position": [0, 3.5], "velocity": [10, 0],
         "position_varience": [25, 25]}
    )  # fmt: skip
    reply = p.ingest(IngestRequest(observations=[typo]))
    assert reply.accepted == 1 and reply.ignored == ["observations.0.position_varience"]
    feed(p, epoch=0.5)
    assert p.ingest(IngestRequest(observations=[])).ignored is None
    wire = request().model_dump(mode="json", exclude_none=True)
    wire["kapa"] = 3
    wire["trajectories"][0]["velocty"] = [[1, 0], [1, 0]]
    asked = CheckRequest.model_validate(wire)
    result = p.check(asked)
    assert result.ignored == ["kapa", "trajectories.0.velocty"]
    assert result.results[0].obstacles[0].kappa == 2.0  # what the typo cost
    assert codec.decode(CheckResult, p.check_bytes(asked)) == result  # the service's bytes
    assert p.check(request()).ignored is None
    wide = {**wire, **{f"x{i}": i for i in range(40)}}
    assert len(p.check(CheckRequest.model_validate(wide)).ignored or []) == 32


def test_a_fit_of_an_obstacle_evicted_meanwhile_does_not_bring_it_back() -> None:
    """A refit ends after its snapshot: if the obstacle was evicted in between, storing the
    fit made it a track again, empty, holding a slot of ``max_obstacles`` until the TTL."""
    now = [0.0]
    p = Predictor(PredictorConfig(store=StoreConfig(ttl=10.0)), clock=lambda: now[0])
    feed(p, "car")
    now[0] += 20.0
    feed(p, "bus")
    p.store.evict_expired()  # the TTL evicts car
    hyper = Hyper.same(theta_f=5.0, theta_v=5.0, tau=3.0)
    p.store.set_hyper("car", hyper, fitted=10)
    assert "car" not in p.store and p.obstacles == ["bus"]
    before = p.model("bus").version
    p.store.set_hyper("bus", hyper, fitted=10)  # a tracked one takes its fit
    assert p.model("bus").version == before + 1
