"""The strict write decoders against the pydantic models: the same values, or the model's
own answer."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import msgpack
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubecast.schemas import (
    CheckRequest,
    IngestRequest,
    Intention,
    InvalidRequest,
    Observation,
    TooLarge,
    codec,
    strict,
)
from tubecast.schemas.limits import MAX_COORDINATE, MAX_INGEST_ITEMS, MAX_TIME


@pytest.mark.parametrize("model", list(strict.MIRRORS), ids=lambda m: m.__name__)
def test_each_mirror_has_its_models_fields(model: type[Any]) -> None:
    mirror = strict.MIRRORS[model]
    assert mirror.__name__ == model.__name__
    tag = mirror.__struct_config__.tag_field  # a trajectory's kind: its tag, not a field
    assert set(mirror.__struct_fields__) | ({tag} if tag else set()) == set(model.model_fields)
    if tag:
        assert mirror.__struct_config__.tag == model.model_fields[tag].default == mirror.kind
    for field in msgspec.structs.fields(mirror):
        assert field.required == model.model_fields[field.name].is_required(), field.name


def plain(value: Any) -> Any:
    """A mirror or a model as plain data, tuples as lists, floats kept apart from ints."""
    if hasattr(value, "model_dump"):
        value = value.model_dump(mode="json")
    return msgspec.json.decode(msgspec.json.encode(value))


def both(model: type[Any], data: Any, encoding: str = codec.MSGPACK) -> tuple[Any, Any]:
    """What the strict path and the model's path make of ``data``: a value or an error."""
    payload = codec.dumps(data, encoding) if not isinstance(data, bytes) else data
    out = []
    for decode in (strict.decode, codec.decode):
        try:
            out.append(plain(decode(model, payload, encoding)))
        except (InvalidRequest, TooLarge) as e:
            out.append((type(e).__name__, e.message))
    return out[0], out[1]


finite = st.floats(-1e6, 1e6, allow_nan=False) | st.integers(-(10**6), 10**6)
pair = st.lists(finite, min_size=2, max_size=2)
ids = st.from_regex(r"\A[A-Za-z0-9][A-Za-z0-9_.-]{0,63}\Z")
observation = st.fixed_dictionaries(
    {"t": finite, "position": pair, "velocity": pair},
    optional={
        "obstacle": ids | st.none(),
        "position_variance": st.lists(st.floats(0, 1e6), min_size=2, max_size=2) | st.none(),
        "velocity_variance": st.lists(st.floats(0, 1e6), min_size=2, max_size=2) | st.none(),
        "category": ids | st.none(),
    },
)
positive = st.lists(st.floats(1e-9, 1e6), min_size=2, max_size=2)
intention = st.fixed_dictionaries(
    {
        "obstacle": ids,
        "t": finite,
        "position": pair,
        "velocity": pair,
        "position_variance": positive,
        "velocity_variance": positive,
    }
)


@settings(max_examples=150, deadline=None)
@given(
    observations=st.lists(observation, max_size=12),
    intentions=st.lists(intention, max_size=3),
    encoding=st.sampled_from([codec.MSGPACK, codec.JSON]),
)
def test_valid_requests_read_the_same_either_way(observations, intentions, encoding) -> None:
    data = {"observations": observations, "intentions": intentions}
    payload = codec.dumps(data, encoding)
    fast = strict.decode(IngestRequest, payload, encoding)
    assert isinstance(fast, strict.IngestRequest)  # valid as sent: the mirror read it
    assert plain(fast) == plain(codec.decode(IngestRequest, payload, encoding))


OBS = {"obstacle": "car", "t": 1.0, "position": [1.0, 2.0], "velocity": [0.5, 0.0]}


def obs(**change: Any) -> dict[str, Any]:
    return {**OBS, **change}


CASES = [
    obs(t=math.nan),
    obs(t=math.inf),
    obs(t=MAX_TIME * 1.01),
    obs(position=[MAX_COORDINATE * 2, 0.0]),
    obs(position=[1.0, 2.0, 3.0]),
    obs(position=[1.0]),
    obs(velocity=[1e7, 0.0]),
    obs(position_variance=[-1.0, 0.0]),
    obs(obstacle="a/b"),
    obs(obstacle="x" * 65),
    obs(obstacle=""),
    obs(category="*"),
    obs(t="1.5"),  # lax pydantic reads it as 1.5: the model decides
    obs(t=True),
    obs(position=["1", 2.0]),
    obs(kapa=2),  # an unknown field: the model keeps it, and the reply lists it
    {k: v for k, v in OBS.items() if k != "t"},
    obs(t=None),
]


@pytest.mark.parametrize("item", CASES, ids=lambda c: str(c)[:60])
def test_what_the_mirror_refuses_the_model_decides(item: dict[str, Any]) -> None:
    for data in ({"observations": [item]}, {"observations": [OBS], "extra": 1}):
        fast, model = both(IngestRequest, data)
        assert fast == model
    try:
        expected: Any = plain(codec.validate(Observation, item))
    except InvalidRequest as e:
        expected = e.message
    try:
        assert plain(strict.validate(Observation, item)) == expected
    except InvalidRequest as e:
        assert e.message == expected


def test_the_mirror_reads_what_it_can_and_the_models_the_rest() -> None:
    """Which path answered: the mirror for a valid request, the model for the others (an
    unknown field must reach the model, which lists it as ignored)."""
    good = codec.dumps({"observations": [OBS]})
    assert isinstance(strict.decode(IngestRequest, good), strict.IngestRequest)
    odd = codec.dumps({"observations": [obs(kapa=2)]})
    model = strict.decode(IngestRequest, odd)
    assert isinstance(model, IngestRequest)
    assert model.observations[0].__pydantic_extra__ == {"kapa": 2}
    lax = strict.validate(
        Intention, {**OBS, "position_variance": ["1", 1], "velocity_variance": [1, 1]}
    )
    assert isinstance(lax, Intention) and lax.position_variance == (1.0, 1.0)


def test_caps_hold_on_the_strict_path() -> None:
    many = {"observations": [OBS] * (MAX_INGEST_ITEMS + 1)}
    fast, model = both(IngestRequest, many)
    assert fast == model and isinstance(fast, tuple) and "10000" in fast[1]
    with pytest.raises(TooLarge):
        strict.decode(IngestRequest, b"\x90" * (codec.MAX_PAYLOAD_BYTES + 1))
    for bad in (b"\xc1", codec.dumps({"observations": [OBS]})[:-2], msgpack.packb([1, 2])):
        fast, model = both(IngestRequest, bad)
        assert fast == model and fast[0] == "InvalidRequest"


times = st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=6, unique=True).map(sorted)


@st.composite
def trajectory(draw: st.DrawFn) -> dict[str, Any]:
    kind = draw(st.sampled_from(["waypoints", "ppoly", "bernstein"]))
    name = draw(st.none() | st.text(max_size=8))
    out: dict[str, Any] = {"kind": kind} if name is None else {"kind": kind, "name": name}
    if kind == "waypoints":
        t = draw(times)
        out |= {"t": t, "position": [draw(pair) for _ in t]}
        if draw(st.booleans()):
            out["velocity"] = [draw(pair) for _ in t]
    elif kind == "ppoly":
        bp = draw(times)
        rows = draw(st.integers(1, 8))
        out |= {
            "breakpoints": bp,
            "x": [[draw(finite) for _ in bp[1:]] for _ in range(rows)],
            "y": [[draw(finite) for _ in bp[1:]] for _ in range(rows)],
        }
    else:
        t0, t1 = draw(times.filter(lambda t: len(t) == 2))
        out |= {"t0": t0, "t1": t1, "control_points": draw(st.lists(pair, min_size=1, max_size=8))}
    return out


@st.composite
def check_request(draw: st.DrawFn) -> dict[str, Any]:
    out: dict[str, Any] = {
        "trajectories": draw(st.lists(trajectory(), min_size=1, max_size=3)),
        "safety_distance": draw(st.floats(1e-3, 1e3)),
    }
    choice = draw(st.sampled_from(["kappa", "confidence", None]))
    if choice == "kappa":
        out["kappa"] = draw(st.floats(1e-3, 1e3))
    elif choice == "confidence":
        out["confidence"] = draw(st.floats(1e-3, 0.999))
    if draw(st.booleans()):
        out["obstacles"] = draw(st.lists(ids, min_size=1, max_size=5))
    if draw(st.booleans()):
        out["horizon"] = draw(times.filter(lambda t: len(t) == 2))
    if draw(st.booleans()):
        out["include_tubes"] = draw(st.booleans())
    return out


@settings(max_examples=150, deadline=None)
@given(data=check_request(), encoding=st.sampled_from([codec.MSGPACK, codec.JSON]))
def test_valid_checks_read_the_same_either_way(data: dict[str, Any], encoding: str) -> None:
    payload = codec.dumps(data, encoding)
    fast = strict.decode(CheckRequest, payload, encoding)
    assert isinstance(fast, strict.CheckRequest)
    model = codec.decode(CheckRequest, payload, encoding)
    assert plain(fast) == plain(model)  # a mirror's tag is its kind: written as the model's
    assert [t.kind for t in fast.trajectories] == [t.kind for t in model.trajectories]


WAY = {"kind": "waypoints", "t": [1.0, 2.0], "position": [[0.0, 0.0], [1.0, 0.0]]}


def req(**change: Any) -> dict[str, Any]:
    return {"trajectories": [WAY], "safety_distance": 2.0, **change}


def way(**change: Any) -> dict[str, Any]:
    return req(trajectories=[{**WAY, **change}])


PP = {"kind": "ppoly", "breakpoints": [0.0, 1.0], "x": [[1.0], [0.0]], "y": [[0.0], [0.0]]}
CHECK_CASES = [
    way(t=[2.0, 1.0]),
    way(t=[1.0, 1.0]),
    way(position=[[0.0, 0.0]]),
    way(velocity=[[0.0, 0.0]]),
    way(velocity=[[0.0, 0.0], [math.nan, 0.0]]),
    way(kind="spline"),
    {"trajectories": [{k: v for k, v in WAY.items() if k != "kind"}], "safety_distance": 2.0},
    way(name="n" * 129),
    way(speed=3),
    req(trajectories=[{**PP, "x": [[1.0, 2.0], [0.0]]}]),
    req(trajectories=[{**PP, "breakpoints": [1.0, 0.0]}]),
    req(trajectories=[{**PP, "x": [[math.inf], [0.0]]}]),
    req(trajectories=[{**PP, "x": [[0.0]] * 9}]),
    req(trajectories=[{"kind": "bernstein", "t0": 2.0, "t1": 2.0, "control_points": [[0, 0]]}]),
    req(trajectories=[{"kind": "bernstein", "t0": 1.0, "t1": 2.0, "control_points": []}]),
    req(trajectories=[]),
    req(trajectories=[WAY] * 65),
    req(safety_distance=0.0),
    req(safety_distance=-1.0),
    req(kappa=2.0, confidence=0.9),
    req(kappa=0.0),
    req(confidence=1.0),
    req(horizon=[3.0, 1.0]),
    req(horizon=[1.0, 1.0]),
    req(include_tubes="yes"),
    req(include_tubes=1),
    req(obstacles=[]),
    req(obstacles=["ok", "a/b"]),
    req(obstacles=["ok", "car\n"]),
    req(obstacles=["x" * 65]),
    req(kapa=2.0),
    req(safety_distance="2"),
]


@pytest.mark.parametrize("data", CHECK_CASES, ids=lambda c: str(c)[:70])
def test_what_the_check_mirror_refuses_the_model_decides(data: dict[str, Any]) -> None:
    encodings = (
        [codec.MSGPACK]
        if "nan" in str(data) or "inf" in str(data)
        else [
            codec.MSGPACK,
            codec.JSON,  # which cannot carry NaN or infinities
        ]
    )
    for encoding in encodings:
        fast, model = both(CheckRequest, data, encoding)
        assert fast == model
        payload = codec.dumps(data, encoding)
        with contextlib.suppress(InvalidRequest):  # every case is the model's to decide
            assert not isinstance(strict.decode(CheckRequest, payload, encoding), strict.Mirror)


def test_replace_changes_a_mirror_or_a_model_alike() -> None:
    payload = codec.dumps(req(obstacles=["a", "b"]))
    for request in (strict.decode(CheckRequest, payload), codec.decode(CheckRequest, payload)):
        changed = strict.replace(request, obstacles=["b"])
        assert changed.obstacles == ["b"] and request.obstacles == ["a", "b"]
        assert type(changed) is type(request)
