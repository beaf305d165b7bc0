"""Wire models, codec, key expressions and the committed JSON Schemas."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubecast.schemas import (
    ERROR_CODES,
    MESSAGES,
    AxisIntervals,
    BernsteinTrajectory,
    CheckRequest,
    CheckResult,
    Error,
    IngestRequest,
    Intention,
    InvalidRequest,
    Keys,
    Observation,
    ObstacleResult,
    PPolyTrajectory,
    TooLarge,
    TrajectoryResult,
    Tube,
    WaypointsTrajectory,
    codec,
    errors,
    models,
)
from tubecast.schemas.jsonschema import render, schemas

ROOT = Path(__file__).resolve().parents[2]
OBS = {"obstacle": "car-1", "t": 1.7e9, "position": [1.0, 2.0], "velocity": [0.5, -0.5]}
TRAJ = {"kind": "waypoints", "t": [0.0, 1.0], "position": [[0, 0], [1, 1]]}


def check(**kw):
    return {"trajectories": [TRAJ], "safety_distance": 2.0, **kw}


@pytest.mark.parametrize("encoding", [codec.MSGPACK, codec.JSON])
def test_round_trips(encoding: str) -> None:
    req = CheckRequest.model_validate(
        check(
            obstacles=["a", "b.c"],
            horizon=[0.0, 5.0],
            kappa=2.5,
            trajectories=[
                TRAJ,
                {
                    "kind": "bernstein",
                    "t0": 0,
                    "t1": 2,
                    "control_points": [[0, 0], [1, 2], [3, 3]],
                    "name": "b",
                },
                {
                    "kind": "ppoly",
                    "breakpoints": [0, 1, 2],
                    "x": [[1, 2], [0, 1]],
                    "y": [[0, 0], [1, 1]],
                },
            ],
        )
    )
    back = codec.decode(CheckRequest, codec.encode(req, encoding), encoding)
    assert back == req
    assert [type(t) for t in back.trajectories] == [
        WaypointsTrajectory,
        BernsteinTrajectory,
        PPolyTrajectory,
    ]
    obs = Observation.model_validate(OBS)
    assert codec.decode(Observation, codec.encode(obs, encoding), encoding) == obs


@pytest.mark.parametrize(
    ("model", "data", "field", "reason"),
    [
        (Observation, {**OBS, "t": float("nan")}, "t", "finite"),
        (Observation, {**OBS, "position": [1.0]}, "position.1", "Field required"),
        (
            Observation,
            {**OBS, "position_variance": [-1.0, 0.0]},
            "position_variance.0",
            "greater than or equal to 0",
        ),
        (Observation, {**OBS, "obstacle": "car/*"}, "obstacle", "pattern"),
        (Observation, {**OBS, "obstacle": ".."}, "obstacle", "pattern"),
        (Observation, {**OBS, "obstacle": "$x"}, "obstacle", "pattern"),
        (
            Intention,
            {**OBS, "position_variance": [0.0, 1.0], "velocity_variance": [1.0, 1.0]},
            "position_variance.0",
            "greater than 0",
        ),
        (CheckRequest, check(safety_distance=0.0), "safety_distance", "greater than 0"),
        (CheckRequest, check(trajectories=[]), "trajectories", "at least 1"),
        (CheckRequest, check(trajectories=[TRAJ] * 65), "trajectories", "at most 64"),
        (CheckRequest, check(kappa=2.0, confidence=0.9), "(root)", "not both"),
        (CheckRequest, check(confidence=1.0), "confidence", "less than 1"),
        (CheckRequest, check(horizon=[2.0, 1.0]), "(root)", "t1 > t0"),
        (
            CheckRequest,
            check(trajectories=[{**TRAJ, "t": [1.0, 1.0]}]),
            "trajectories.0.waypoints",
            "strictly increasing",
        ),
        (
            CheckRequest,
            check(trajectories=[{**TRAJ, "kind": "spline"}]),
            "trajectories.0",
            "does not match any of the expected tags",
        ),
        (
            CheckRequest,
            check(
                trajectories=[
                    {"kind": "ppoly", "breakpoints": [0, 1, 2], "x": [[1, 2], [0]], "y": [[0, 0]]}
                ]
            ),
            "trajectories.0.ppoly",
            "one per piece",
        ),
        (
            CheckRequest,
            check(
                trajectories=[{"kind": "ppoly", "breakpoints": [0, 1], "x": [[0]] * 9, "y": [[0]]}]
            ),
            "trajectories.0.ppoly.x",
            "at most 8",
        ),
        (
            CheckRequest,
            check(
                trajectories=[{"kind": "bernstein", "t0": 1, "t1": 1, "control_points": [[0, 0]]}]
            ),
            "trajectories.0.bernstein",
            "t1 > t0",
        ),
        (CheckRequest, check(obstacles=["ok", "no*"]), "obstacles.1", "pattern"),
        (IngestRequest, {"observations": [OBS] * 10_001}, "observations", "at most 10000"),
        (
            Tube,
            {
                "obstacle": "a",
                "version": 1,
                "as_of": 0,
                "window": 1,
                "kappa": 2,
                "breakpoints": [0, 1],
                "mean_x": [[0]] * 4,
                "mean_y": [[0]] * 4,
                "var_x": [[0]] * 6,
                "var_y": [[0]] * 7,
            },
            "(root)",
            "var_x of shape (7, 1)",
        ),
    ],
)
def test_every_rule_names_its_field(model, data, field: str, reason: str) -> None:
    with pytest.raises(InvalidRequest) as info:
        codec.validate(model, data)
    message = info.value.message
    assert f"{field}:" in message and reason in message, message
    assert info.value.code == errors.INVALID_REQUEST


def test_bad_bytes_and_big_payloads_are_coded() -> None:
    with pytest.raises(InvalidRequest, match=r"not valid msgpack: FormatError$"):
        codec.decode(CheckRequest, b"\xc1\xc1", codec.MSGPACK)
    with pytest.raises(InvalidRequest, match="not valid JSON"):
        codec.decode(CheckRequest, b"{nope", codec.JSON)
    with pytest.raises(TooLarge) as info:
        codec.loads(b"0" * (codec.MAX_PAYLOAD_BYTES + 1))
    assert info.value.code == "too_large"


def test_a_reply_decodes_as_the_request_path_does_and_refuses_the_same_bytes() -> None:
    """``decode_reply`` (msgspec's parser, no cap) gives the results ``decode`` gives, and
    refuses what msgpack refuses: a bad byte, trailing bytes, a truncated payload."""
    result = CheckResult(
        results=[
            TrajectoryResult(
                trajectory="a",
                safe=False,
                first_collision=1.5,
                min_distance=0.25,
                min_distance_time=1.75,
                obstacles=[
                    ObstacleResult(
                        obstacle="o1",
                        version=3,
                        as_of=1.0,
                        kappa=2.0,
                        collision=True,
                        intervals=[(1.5, 2.0)],
                        box_intervals=[(1.4, 2.1)],
                        axis_intervals=AxisIntervals(x=[(1.0, 2.5)], y=[(1.4, 2.1)]),
                        min_distance=0.25,
                        min_distance_time=1.75,
                        span=(1.0, 4.0),
                    )
                ],
            )
        ],
        ignored=["kapa"],
    )
    for enc in (codec.MSGPACK, codec.JSON):
        data = codec.encode(result, enc)
        assert codec.decode_reply(CheckResult, data, enc) == result
        assert codec.decode(CheckResult, data, enc) == result
        # the pydantic model reads the same bytes as the same fields
        assert models.CheckResult.model_validate(codec.loads(data, enc)).model_dump(
            mode="json", exclude_none=True
        ) == result.model_dump(mode="json", exclude_none=True)
    data = codec.encode(result)
    for bad in (b"\xc1", data + b"\x00", data[:-3]):
        with pytest.raises(InvalidRequest, match="not valid msgpack"):
            codec.decode_reply(CheckResult, bad)
        with pytest.raises(InvalidRequest, match="not valid msgpack"):
            codec.decode(models.CheckResult, bad)
    with pytest.raises(InvalidRequest, match="nested too deeply"):
        codec.decode_reply(models.CheckResult, b"\x91" * 100_000 + b"\x90")
    with pytest.raises(InvalidRequest, match="invalid CheckResult"):
        codec.decode_reply(CheckResult, b"\x91" * 100_000 + b"\x90")
    with pytest.raises(InvalidRequest, match=r"results\[0\]\.safe"):
        codec.decode_reply(CheckResult, codec.dumps({"results": [{"trajectory": 0, "safe": 2}]}))
    with pytest.raises(TooLarge):
        codec.decode(CheckResult, data, cap=len(data) - 1)
    # a key that is not a string: a result refuses it, a pydantic model judges it
    import msgpack

    odd = msgpack.packb({"results": [], 1: 2})
    with pytest.raises(InvalidRequest, match="key"):
        codec.decode_reply(CheckResult, odd)
    with pytest.raises(InvalidRequest, match="map key"):
        codec.decode(models.CheckResult, odd)
    assert codec.decode_reply(models.CheckResult, odd) == models.CheckResult(results=[])
    typed = msgpack.packb({"code": "internal", "message": "m", "details": {1: 2}})
    with pytest.raises(InvalidRequest, match=r"details\.1"):
        codec.decode_reply(Error, typed)


def test_encoding_is_chosen_by_zenoh_encoding_string() -> None:
    assert codec.media_type("application/json") == codec.JSON
    assert codec.media_type("application/json;charset=utf-8") == codec.JSON
    assert codec.media_type("application/msgpack") == codec.MSGPACK
    assert codec.media_type(None) == codec.MSGPACK


def test_keys_build_and_parse() -> None:
    k = Keys("fleet/a")
    assert k.observation("car-1") == "fleet/a/@v1/obstacles/car-1/observation"
    assert k.check == "fleet/a/@v1/check" and k.replica_check("z") == "fleet/a/@v1/replicas/z/check"
    assert k.parse_obstacle(k.tube("x.y")) == ("x.y", "tube")
    assert k.parse_replica(k.replica_check("abc")) == "abc"
    assert k.tube("a..b") == "fleet/a/@v1/obstacles/a..b/tube"  # the id pattern allows it
    for bad in ("a*", "a/b", "$x", "..", ".a", "", "abc\n", "a\nb", "x" * 65):
        with pytest.raises(ValueError, match="expected"):
            k.tube(bad)
    with pytest.raises(ValueError):
        k.parse_obstacle("other/@v1/obstacles/a/tube")
    with pytest.raises(ValueError):
        Keys("bad*ns")
    with pytest.raises(ValueError):
        Keys("ns\n")
    with pytest.raises(ValueError):  # a key's id is held to the pattern exactly, as payloads are
        k.parse_obstacle("fleet/a/@v1/obstacles/abc\n/observation")


finite = st.floats(-1e6, 1e6, allow_nan=False)
point = st.tuples(finite, finite)
ids = st.from_regex(r"\A[A-Za-z0-9][A-Za-z0-9_-]{0,20}\Z")
observations = st.builds(
    Observation,
    obstacle=ids,
    t=finite,
    position=point,
    velocity=point,
    position_variance=st.none() | st.tuples(st.floats(0, 1e3), st.floats(0, 1e3)),
)


@settings(max_examples=200, deadline=None)
@given(
    obs=st.lists(observations, max_size=20), encoding=st.sampled_from([codec.MSGPACK, codec.JSON])
)
def test_random_valid_messages_survive(obs, encoding) -> None:
    req = IngestRequest(observations=obs)
    assert codec.decode(IngestRequest, codec.encode(req, encoding), encoding) == req


def test_committed_json_schemas_match_the_models() -> None:
    folder = ROOT / "schemas" / "json"
    current = schemas()
    assert sorted(p.name for p in folder.glob("*.schema.json")) == sorted(
        f"{n}.schema.json" for n in current
    )
    for name, schema in current.items():
        committed = (folder / f"{name}.schema.json").read_text(encoding="utf-8")
        assert committed == render(schema), f"{name}: run `tubecast schema --out schemas/json`"
    assert len(current) == len(MESSAGES)


def test_json_schemas_validate_example_messages() -> None:
    folder = ROOT / "schemas" / "json"
    load = lambda n: json.loads((folder / f"{n}.schema.json").read_text())  # noqa: E731
    jsonschema.validate(OBS, load("Observation"))
    jsonschema.validate(check(horizon=[0, 1]), load("CheckRequest"))
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**OBS, "obstacle": "a/b"}, load("Observation"))
    # a validator picked by the schema's own dialect checks pairs (a draft-07 one ignored
    # prefixItems and passed this)
    obs = load("Observation")
    assert obs["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validators.validator_for(obs)(obs).validate({**OBS, "position": ["x", None]})
    # an ingest item names its obstacle (a put on its own key need not)
    unnamed = {k: v for k, v in OBS.items() if k != "obstacle"}
    jsonschema.validate(unnamed, obs)
    jsonschema.validate({"observations": [OBS]}, load("IngestRequest"))
    intent = {**OBS, "position_variance": [1.0, 1.0], "velocity_variance": [1.0, 1.0]}
    for field, item in (("observations", OBS), ("intentions", intent)):
        jsonschema.validate({field: [item]}, load("IngestRequest"))
        without = {k: v for k, v in item.items() if k != "obstacle"}
        with pytest.raises(jsonschema.ValidationError, match="'obstacle' is a required"):
            jsonschema.validate({field: [without]}, load("IngestRequest"))
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(check(trajectories=[]), load("CheckRequest"))
    # without kind the service cannot pick the union's member
    kindless = check(trajectories=[{k: v for k, v in TRAJ.items() if k != "kind"}])
    with pytest.raises(jsonschema.ValidationError, match="not valid under any"):
        jsonschema.validate(kindless, load("CheckRequest"))
    with pytest.raises(InvalidRequest, match="kind"):
        codec.decode(CheckRequest, json.dumps(kindless).encode(), codec.JSON)
    result = CheckResult.model_validate(
        {
            "results": [
                {
                    "trajectory": 0,
                    "safe": True,
                    "min_distance": 3.0,
                    "min_distance_time": 1.0,
                    "obstacles": [
                        {
                            "obstacle": "a",
                            "version": 3,
                            "collision": False,
                            "intervals": [],
                            "box_intervals": [],
                            "axis_intervals": {"x": [[1.0, 2.0]], "y": []},
                            "min_distance": 3.0,
                            "min_distance_time": 1.0,
                        }
                    ],
                }
            ]
        }
    )
    jsonschema.validate(json.loads(codec.encode(result, codec.JSON)), load("CheckResult"))


KEYWORDS_2020_12 = {
    # core, applicator, unevaluated, validation, meta-data, format, content vocabularies
    *"$schema $id $ref $anchor $dynamicRef $dynamicAnchor $vocabulary $comment $defs".split(),
    *"allOf anyOf oneOf not if then else dependentSchemas prefixItems items contains".split(),
    *"properties patternProperties additionalProperties propertyNames".split(),
    *"unevaluatedItems unevaluatedProperties type enum const multipleOf maximum".split(),
    *"exclusiveMaximum minimum exclusiveMinimum maxLength minLength pattern maxItems".split(),
    *"minItems uniqueItems maxContains minContains maxProperties minProperties required".split(),
    *"dependentRequired title description default deprecated readOnly writeOnly".split(),
    *"examples format contentEncoding contentMediaType contentSchema".split(),
}


def _keywords(node: object, found: set[str]) -> set[str]:
    """Every keyword used in a schema (names under ``properties`` and ``$defs`` are not)."""
    if isinstance(node, list):
        for v in node:
            _keywords(v, found)
    elif isinstance(node, dict):
        for k, v in node.items():
            found.add(k)
            if k in ("properties", "patternProperties", "$defs"):
                for sub in v.values():
                    _keywords(sub, found)
            elif k not in ("enum", "const", "default", "examples", "required"):
                _keywords(v, found)
    return found


def test_json_schemas_use_only_standard_keywords() -> None:
    """A strict validator (Ajv's default) refused CheckRequest: pydantic writes OpenAPI's
    ``discriminator`` beside the union. Every keyword is 2020-12's now; an ingest item's
    ``obstacle`` may not be null (the service refuses it), and error codes are the protocol's."""
    for name, schema in schemas().items():
        assert _keywords(schema, set()) <= KEYWORDS_2020_12, name
    ingest, error = schemas()["IngestRequest"], schemas()["Error"]
    validator = jsonschema.validators.validator_for(ingest)
    with pytest.raises(jsonschema.ValidationError):
        validator(ingest).validate({"observations": [{**OBS, "obstacle": None}]})
    assert error["properties"]["code"]["enum"] == list(ERROR_CODES)
    with pytest.raises(jsonschema.ValidationError):
        validator(error).validate({"code": "oops", "message": "m"})


def test_schema_command_writes_the_same_files(tmp_path: Path) -> None:
    from tubecast.service.cli import main

    assert main(["schema", "--out", str(tmp_path)]) == 0
    for path in (ROOT / "schemas" / "json").glob("*.schema.json"):
        assert (tmp_path / path.name).read_text() == path.read_text()


def test_json_dumps_is_plain_json_and_refuses_non_finite_floats() -> None:
    """``codec.dumps`` to JSON (pydantic's serializer) parses back to the same data as the
    json module's output; a string that merely says NaN is fine, a NaN float is not."""
    import math

    data = {
        "results": [
            {"t": (1.7e9 + 0.1, 1e-7), "v": -0.0, "n": 2**40, "ok": True, "none": None},
            {"name": "ünï-é \\" + '"quoted"', "list": [[1.5, 2.25]] * 3},
        ],
    }
    out = codec.dumps(data, codec.JSON)  # pydantic's serializer (no NaN text to fall back on)
    assert out != json.dumps(data, separators=(",", ":")).encode()  # raw UTF-8, no ASCII escapes
    assert json.loads(out) == json.loads(json.dumps(data))
    assert math.copysign(1.0, json.loads(out)["results"][0]["v"]) == -1.0
    named = {"ids": ["NaN", "Infinity", "-Infinity"], "x": 1.25}  # text, not numbers
    assert json.loads(codec.dumps(named, codec.JSON)) == named
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            codec.dumps({"nested": [{"d": bad}]}, codec.JSON)


def test_a_model_changed_after_it_was_built_is_refused_by_the_engine() -> None:
    """A planner reusing one request assigned 3 times to 2 positions: the engine's compiled
    loop then read past the positions, and the check answered. Assignments are not
    validated (linked fields, t then position, could not be changed one at a time), so
    the engine holds what it relies on itself."""
    from tubecast.client import trajectories as tr
    from tubecast.schemas import CheckRequest, InvalidRequest
    from tubecast.service import Predictor

    p = Predictor()
    p.observe(Observation(obstacle="car", t=0.0, position=(50, 50), velocity=(0, 0)))
    for field, value in (("safety_distance", -1.0), ("confidence", 1.5), ("kappa", math.nan)):
        r = CheckRequest(trajectories=[tr.straight(1, 4, (0, 0), (30, 0))], safety_distance=2)
        setattr(r, field, value)
        with pytest.raises(InvalidRequest, match=f"{field}: expected"):
            p.check(r)
    r = CheckRequest(trajectories=[tr.straight(1, 4, (0, 0), (30, 0))], safety_distance=2)
    r.trajectories[0].t = [1.0, 2.0, 4.0]
    with pytest.raises(InvalidRequest, match=r"trajectories\.0: expected one position"):
        p.check(r)
    assert p.check(r.model_copy(update={"trajectories": [tr.straight(1, 4, (0, 0), (30, 0))]}))


def test_a_request_that_cannot_be_encoded_is_the_callers_invalid_request() -> None:
    """Fields no message defines are kept and sent, so one nested past the serializers'
    depth limits must fail as the caller's request, not as a bare ``ValueError``."""
    deep: Any = 1
    for _ in range(400):
        deep = [deep]
    request = CheckRequest.model_validate({**check(), "meta": deep})
    for encoding in (codec.MSGPACK, codec.JSON):
        with pytest.raises(InvalidRequest, match="CheckRequest cannot be encoded"):
            codec.encode(request, encoding)


@pytest.mark.parametrize("value", ["yes", "no", 1, 0, "true"])
def test_include_tubes_is_a_strict_boolean(value: object) -> None:
    """Lax pydantic read ``"no"`` as False and ``1`` as True; the schema says boolean."""
    with pytest.raises(InvalidRequest, match="include_tubes"):
        codec.decode(CheckRequest, json.dumps(check(include_tubes=value)).encode(), codec.JSON)
    assert codec.decode(CheckRequest, json.dumps(check(include_tubes=True)).encode(), codec.JSON)
    mask = np.array([False, True])
    assert CheckRequest.model_validate(check(include_tubes=mask.any())).include_tubes is True
