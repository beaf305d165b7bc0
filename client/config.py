"""Zenoh configuration from the few options tubecast exposes (CLI, env, or keywords)."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``tubecast serve`` listens, and where clients connect, by default."""


def zenoh_config(
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config: str | Path | zenoh.Config | None = None,
    multicast_scouting: bool = False,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config``.

    A JSON5 file (or a ready ``Config``) is the base, so TLS, authentication and
    ACL sections pass through untouched; the keyword options override it.
    Multicast scouting is off unless asked for: tubecast talks to explicit
    endpoints, which keeps tests and deployments on the addresses they name.
    """
    if isinstance(config, zenoh.Config):  # a copy: the caller's may serve another client
        conf = zenoh.Config.from_json5(str(config))
    elif config is not None:
        conf = zenoh.Config.from_file(str(config))
    else:
        conf = zenoh.Config()
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def file_endpoints(path: str | Path | zenoh.Config | None) -> dict[str, list[str] | None]:
    """The ``listen`` and ``connect`` endpoints a zenoh JSON5 file (or a ready ``Config``)
    sets itself: a list (empty when it sets none on purpose), or None where it leaves
    zenoh's default (no file: both None); a bad file raises ``zenoh.ZError``."""
    out: dict[str, list[str] | None] = {"listen": None, "connect": None}
    if path:
        conf = path if isinstance(path, zenoh.Config) else zenoh.Config.from_file(str(path))
        for kind in out:
            value = json.loads(conf.get_json(f"{kind}/endpoints"))
            # zenoh's defaults: a per-mode table to listen on, nothing to connect to (so an
            # empty connect list cannot be told from none)
            if isinstance(value, list) and (value or kind == "listen"):
                out[kind] = [str(e) for e in value]
    return out


_RUST_PLACE = re.compile(r"\s+at\s+/\S+?\.rs:\d+(?::\d+)?\.?")


def zenoh_message(error: BaseException) -> str:
    """A ``zenoh.ZError``'s text without the Rust source paths it carries (``at /...rs:86``)."""
    return _RUST_PLACE.sub("", str(error)).strip()
