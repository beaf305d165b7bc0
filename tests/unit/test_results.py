"""The light result types against the pydantic models they mirror, field for field."""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np
import pytest
from pydantic import ValidationError

from tubecast.client import trajectories as tr
from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestRequest,
    InvalidRequest,
    Observation,
    Tube,
    codec,
    models,
    results,
)
from tubecast.service import Predictor


@pytest.mark.parametrize("light", results.RESULTS, ids=lambda t: t.__name__)
def test_each_result_has_its_models_fields_in_order_with_the_same_defaults(
    light: type[results.Result],
) -> None:
    model = light.model
    assert model is getattr(models, light.__name__)
    assert light.__struct_fields__ == tuple(model.model_fields)
    info = msgspec.structs.fields(light)
    for field in info:
        pyd = model.model_fields[field.name]
        assert pyd.is_required() == (field.required), field.name
        if not field.required:
            assert field.default is None and pyd.default is None, field.name


def predictor() -> Predictor:
    p = Predictor(calibration="off")
    rng = np.random.default_rng(7)
    rows = []
    for i in range(6):
        x0, y0 = rng.uniform(-20, 40, 2)
        vx, vy = rng.uniform(-6, 6, 2)
        for t in np.linspace(0, 1, 10):
            rows.append(
                Observation(
                    obstacle=f"o{i}",
                    t=t,
                    position=(x0 + vx * t, y0 + vy * t),
                    velocity=(vx, vy),
                    category="car" if i % 2 else None,
                )
            )
    p.ingest(IngestRequest(observations=rows))
    return p


def check(**extra: Any) -> CheckRequest:
    return CheckRequest(
        trajectories=[
            tr.straight(1.0, 4.0, (0, 0), (30, 0)),
            tr.straight(1.0, 4.0, (0, 5), (30, -5), name="diagonal"),
        ],
        safety_distance=4.0,
        **extra,
    )


def test_a_real_result_reads_the_same_through_either_type() -> None:
    """The service's own bytes, with tubes, decoded into the light types and into the
    pydantic models: the same data, and the light one's dump validates as the model."""
    p = predictor()
    wire = p.check_bytes(check(include_tubes=True))
    light = codec.decode_reply(CheckResult, wire)
    heavy = codec.decode_reply(models.CheckResult, wire)
    assert light.tubes and any(o.collision for r in light.results for o in r.obstacles)
    assert light.model_dump(mode="json", exclude_none=True) == heavy.model_dump(
        mode="json", exclude_none=True
    )
    assert light.model_dump() == heavy.model_dump()  # tuples as tuples, None kept
    assert p.check(check(include_tubes=True)) == light
    assert codec.encode(light) == codec.encode(heavy)
    assert codec.encode(light, codec.JSON) == codec.encode(heavy, codec.JSON)
    tube = p.tube("o1", until=3.0)
    assert isinstance(tube, Tube)
    assert tube.model_dump() == models.Tube.model_validate(tube.model_dump()).model_dump()


def test_the_pydantic_surface_works_on_results() -> None:
    result = predictor().check(check())
    again = CheckResult.model_validate(result.model_dump())
    assert again == result and CheckResult.model_validate(result) is result
    assert CheckResult.model_validate_json(result.model_dump_json()) == result
    assert CheckResult.model_validate_json(result.model_dump_json(indent=2)) == result
    assert CheckResult.model_json_schema() == models.CheckResult.model_json_schema()
    changed = result.model_copy(update={"ignored": ["kapa"]})
    assert changed.ignored == ["kapa"] and result.ignored is None
    with pytest.raises(AttributeError):
        result.ignored = ["x"]  # type: ignore[misc]
    with pytest.raises(ValidationError):  # pydantic's rules, pydantic's error
        CheckResult.model_validate({"results": [{"trajectory": 0, "safe": "maybe"}]})


def reply_with(path: tuple[Any, ...], value: Any) -> bytes:
    data = predictor().check_wire(check(include_tubes=True))
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return msgpack_packb(data)


def msgpack_packb(data: Any) -> bytes:
    import msgpack

    return msgpack.packb(data, use_bin_type=True)  # type: ignore[no-any-return]


BAD = [
    (("results", 0, "obstacles", 0, "min_distance"), math.nan),
    (("results", 0, "obstacles", 0, "intervals"), [[1.0, math.inf]]),
    (("results", 0, "min_distance_time"), -math.inf),
    (("results", 0, "obstacles", 0, "obstacle"), "a/b"),
    (("results", 0, "obstacles", 0, "obstacle"), "x" * 65),
    (("results", 1, "safe"), None),
    (("results", 0, "obstacles", 0, "version"), 1.5),
    (("results", 0, "obstacles", 0, "axis_intervals"), {"x": []}),
    (("tubes", 0, "mean_x"), [[0.0]]),
    (("tubes", 0, "breakpoints"), [2.0, 1.0, 3.0]),
    (("tubes", 0, "breakpoints"), [2.0]),
    (("tubes", 0, "var_y"), "none"),
    (("unobserved",), ["*"]),
]


@pytest.mark.parametrize(("path", "value"), BAD, ids=lambda v: str(v)[:40])
def test_a_malformed_reply_is_refused_by_both_types(path: tuple[Any, ...], value: Any) -> None:
    wire = reply_with(path, value)
    with pytest.raises(InvalidRequest):
        codec.decode_reply(models.CheckResult, wire)
    with pytest.raises(InvalidRequest, match="invalid CheckResult"):
        codec.decode_reply(CheckResult, wire)


def test_the_bad_replies_differ_from_a_good_one_only_where_they_are_bad() -> None:
    """The malformed cases above are refused for their one bad field: the same reply with
    its original value decodes."""
    data = predictor().check_wire(check(include_tubes=True))
    assert codec.decode_reply(CheckResult, msgpack_packb(data)).results
    for path, _ in BAD:
        node: Any = data
        for key in path[:-1]:
            node = node[key]
        if path[-1] in node:  # absent (an optional field): the bad case adds it
            assert codec.decode_reply(CheckResult, reply_with(path, node[path[-1]])).results


def test_results_are_no_laxer_than_the_models() -> None:
    """Where pydantic coerces (lax mode: 1 for True, "2.5" for a float) a result refuses:
    the service writes every field in its type, so a coerced one is not its reply."""
    for path, value in ((("results", 1, "safe"), 1), (("results", 0, "min_distance"), "2.5")):
        wire = reply_with(path, value)
        assert codec.decode_reply(models.CheckResult, wire)
        with pytest.raises(InvalidRequest, match="invalid CheckResult"):
            codec.decode_reply(CheckResult, wire)


def test_a_part_decoded_on_its_own_has_its_ids_checked_too() -> None:
    """Ids are matched once per decode, over every id the result holds: a tube or an
    obstacle's result read alone is held to the pattern as inside a ``CheckResult``."""
    data = predictor().check_wire(check(include_tubes=True))
    one, tube = data["results"][0]["obstacles"][0], data["tubes"][0]
    for model, good in ((results.ObstacleResult, one), (Tube, tube)):
        assert codec.decode_reply(model, msgpack_packb(good)).obstacle == good["obstacle"]
        for bad in ("a/b", "car\n", "-x"):
            with pytest.raises(InvalidRequest, match=f"invalid {model.__name__}"):
                codec.decode_reply(model, msgpack_packb({**good, "obstacle": bad}))
