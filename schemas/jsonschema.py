"""JSON Schema of every wire message, for non-Python clients (``tubecast schema``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from .models import MESSAGES

DIALECT = "https://json-schema.org/draft/2020-12/schema"
"""The schemas' JSON Schema version, named in each (pairs use 2020-12's ``prefixItems``,
which an older validator ignores: it would pass ``["x", null]`` as a position)."""
SCHEMA_DIR = Path(__file__).parent / "json"
"""Where the committed schemas live inside the package."""


def schemas() -> dict[str, dict[str, Any]]:
    """``{message name: JSON Schema}`` for every message of docs/protocol.md."""
    return {
        m.__name__: {"$schema": DIALECT, **_standard(m.model_json_schema(mode="validation"))}
        for m in MESSAGES
    }


def _standard(node: Any) -> Any:
    """``node`` without OpenAPI's ``discriminator``, which pydantic writes beside a tagged
    union's ``oneOf``: not a JSON Schema keyword, so a strict validator (Ajv's default)
    refuses to compile the schema. The members' ``kind`` constants already discriminate."""
    if isinstance(node, dict):
        return {k: _standard(v) for k, v in node.items() if k != "discriminator"}
    if isinstance(node, list):
        return [_standard(v) for v in node]
    return node


def render(schema: dict[str, Any]) -> str:
    return json.dumps(schema, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def write_schemas(out: str | Path | None) -> list[str]:
    """Write ``NAME.schema.json`` files into ``out`` (stdout when None); returns the paths."""
    if out is None:
        sys.stdout.write(json.dumps(schemas(), indent=2, sort_keys=True, ensure_ascii=False) + "\n")
        return []
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, schema in schemas().items():
        path = folder / f"{name}.schema.json"
        path.write_text(render(schema), encoding="utf-8")
        paths.append(str(path))
    return paths
