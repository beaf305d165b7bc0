"""Encode + decode + validate cost of the two hot messages, msgpack vs JSON.

    python benchmarks/codec.py

Compares the paths in one run: msgpack (packb/unpackb + pydantic validation
from Python objects; a client parses replies with msgspec instead), JSON
through the json module (the same), and JSON through pydantic's own parser
(``model_validate_json`` / ``model_dump_json``), which is the fast path
``tubecast.schemas.codec`` uses for JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import msgpack

from tubecast.schemas import CheckRequest, CheckResult, codec


def request() -> CheckRequest:
    return CheckRequest.model_validate(
        {
            "trajectories": [
                {
                    "kind": "bernstein",
                    "t0": 1.7e9,
                    "t1": 1.7e9 + 3,
                    "control_points": [[0, 0], [5, 1], [10, 0], [15, -1]],
                },
                {
                    "kind": "waypoints",
                    "t": [1.7e9 + i * 0.5 for i in range(7)],
                    "position": [[i * 2.0, 0.5 * i] for i in range(7)],
                },
            ],
            "safety_distance": 2.0,
            "obstacles": [f"car-{i}" for i in range(10)],
        }
    )


def result() -> CheckResult:
    ob = {
        "obstacle": "car-1",
        "version": 12,
        "as_of": 1.7e9,
        "kappa": 2.0,
        "collision": True,
        "intervals": [[1.7e9 + 1.1, 1.7e9 + 1.4]],
        "box_intervals": [[1.7e9 + 1.0, 1.7e9 + 1.5]],
        "axis_intervals": {"x": [[1.7e9, 1.7e9 + 2]], "y": [[1.7e9 + 1, 1.7e9 + 3]]},
        "min_distance": 0.0,
        "min_distance_time": 1.7e9 + 1.2,
        "span": [1.7e9, 1.7e9 + 3],
    }
    tr = {
        "trajectory": 0,
        "safe": False,
        "first_collision": 1.7e9 + 1.1,
        "min_distance": 0.0,
        "min_distance_time": 1.7e9 + 1.2,
        "obstacles": [ob] * 10,
    }
    return CheckResult.model_validate({"results": [tr, tr]})


def per_call(fn, budget: float = 0.5) -> float:
    fn()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < budget:
        fn()
        n += 1
    return (time.perf_counter() - start) / n


def main() -> None:
    print(f"{'message':<28} {'path':<26} {'bytes':>6} {'µs':>8} {'× msgpack':>10}")
    for name, model in (
        ("CheckRequest (2 candidates)", request()),
        ("CheckResult (10 obstacles)", result()),
    ):
        cls = type(model)
        paths = {
            "msgpack": lambda m=model, c=cls: codec.decode(c, codec.encode(m)),
            "msgpack, reply (msgspec)": lambda m=model, c=cls: codec.decode_reply(
                c, codec.encode(m)
            ),
            "json module": lambda m=model, c=cls: c.model_validate(
                json.loads(json.dumps(m.model_dump(mode="json", exclude_none=True)))
            ),
            "pydantic JSON (codec)": lambda m=model, c=cls: codec.decode(
                c, codec.encode(m, codec.JSON), codec.JSON
            ),
            "validation only": lambda m=model, c=cls: c.model_validate(
                m.model_dump(mode="json", exclude_none=True)
            ),
        }
        sizes = {
            "msgpack": len(codec.encode(model)),
            "msgpack, reply (msgspec)": len(codec.encode(model)),
            "json module": len(codec.encode(model, codec.JSON)),
            "pydantic JSON (codec)": len(codec.encode(model, codec.JSON)),
            "validation only": 0,
        }
        base = per_call(paths["msgpack"])
        for path, fn in paths.items():
            cost = per_call(fn)
            print(f"{name:<28} {path:<26} {sizes[path]:>6} {cost * 1e6:>8.1f} {cost / base:>10.2f}")
    wire = result().model_dump(mode="json", exclude_none=True)  # what the service encodes
    base = per_call(lambda: codec.dumps(wire))
    print("\nCheckResult (10 obstacles) from plain data, encoding only (µs, × msgpack):")
    for path, fn in (
        ("msgpack", lambda: codec.dumps(wire)),
        ("JSON, codec (pydantic)", lambda: codec.dumps(wire, codec.JSON)),
        ("JSON, json module", lambda: json.dumps(wire, separators=(",", ":")).encode()),
    ):
        cost = per_call(fn)
        print(f"  {path:<26} {cost * 1e6:8.1f} {cost / base:8.2f}")
    raw = msgpack.packb(request().model_dump(mode="json"))
    parse = per_call(lambda: msgpack.unpackb(raw))
    print(f"\nmsgpack parsing alone: {parse * 1e6:.1f} µs of the request's msgpack path")


if __name__ == "__main__":
    # no options: --help says what it measures instead of running it
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    main()
