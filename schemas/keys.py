"""Key expressions of the wire protocol (docs/protocol.md#keys), built and parsed in one place."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final

VERSION: Final = "@v1"
"""Protocol version chunk, verbatim in every key."""
DEFAULT_NAMESPACE: Final = "tubecast"

OBSTACLE_ID_PATTERN: Final = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Obstacle ids: no ``*``, ``$``, ``/`` or ``?``, so they cannot inject key-expression syntax."""
_OBSTACLE_ID = re.compile(OBSTACLE_ID_PATTERN)
_NAMESPACE = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")


def is_obstacle_id(value: str) -> bool:
    """True when ``value`` is a valid obstacle id (and therefore a safe key chunk)."""
    # fullmatch: with ``match``, ``$`` also matches before a final newline ("abc\n")
    return _OBSTACLE_ID.fullmatch(value) is not None


_ID: Final = OBSTACLE_ID_PATTERN.removeprefix("^").removesuffix("$")
_JOINED_IDS: Final = re.compile(f"(?:{_ID}\n)*{_ID}")
"""``OBSTACLE_ID_PATTERN`` over ids joined by newlines, which no id holds."""


def all_obstacle_ids(values: list[str]) -> bool:
    """True when every one of ``values`` (strings) is an obstacle id: one match over them
    joined, where msgspec's ``pattern`` runs Python's ``re`` per string (≈ 0.5 µs an id,
    more than the rest of an observation's decode)."""
    return not values or _JOINED_IDS.fullmatch("\n".join(values)) is not None


def check_obstacle_id(value: object) -> str:
    """``value`` when it is an obstacle id; else ``ValueError`` saying what one is."""
    if not isinstance(value, str) or not is_obstacle_id(value):
        raise ValueError(f"expected an obstacle id matching {OBSTACLE_ID_PATTERN}, got {value!r}")
    return value


@dataclass(frozen=True)
class Keys:
    """Every key expression of one namespace.

    >>> Keys("tubecast").tube("car-7")
    'tubecast/@v1/obstacles/car-7/tube'
    """

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        if not _NAMESPACE.fullmatch(self.namespace):
            raise ValueError(
                f"expected a namespace of plain key chunks separated by '/', got {self.namespace!r}"
            )

    @property
    def root(self) -> str:
        return f"{self.namespace}/{VERSION}"

    def _obstacle(self, obstacle: str, leaf: str) -> str:
        return f"{self.root}/obstacles/{check_obstacle_id(obstacle)}/{leaf}"

    def observation(self, obstacle: str) -> str:
        return self._obstacle(obstacle, "observation")

    def intention(self, obstacle: str) -> str:
        return self._obstacle(obstacle, "intention")

    def tube(self, obstacle: str) -> str:
        return self._obstacle(obstacle, "tube")

    @property
    def all_observations(self) -> str:
        return f"{self.root}/obstacles/*/observation"

    @property
    def all_intentions(self) -> str:
        return f"{self.root}/obstacles/*/intention"

    @property
    def all_tubes(self) -> str:
        return f"{self.root}/obstacles/*/tube"

    @property
    def ingest(self) -> str:
        return f"{self.root}/ingest"

    @property
    def check(self) -> str:
        return f"{self.root}/check"

    @property
    def status(self) -> str:
        return f"{self.root}/status"

    @property
    def checks(self) -> str:
        """Where a replica publishes some of its checks, for ``tubecast view``."""
        return f"{self.root}/checks"

    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def all_replicas(self) -> str:
        return f"{self.root}/replicas/*"

    def replica(self, zid: str) -> str:
        return f"{self.root}/replicas/{zid}"

    def replica_check(self, zid: str) -> str:
        return f"{self.root}/replicas/{zid}/check"

    # --- shards (docs/protocol.md#shards) ---------------------------------------------

    def _shard(self, prefix: str) -> str:
        # "q" + the quadkey: the whole square's prefix is empty, and a key chunk may not be
        if not isinstance(prefix, str) or not re.fullmatch(r"[0-3]*", prefix):
            raise ValueError(f"expected a quadkey prefix of digits 0-3, got {prefix!r}")
        return f"{self.root}/shards/q{prefix}"

    def shard_check(self, prefix: str) -> str:
        """Where the replicas of shard ``prefix`` answer checks of the obstacles it owns."""
        return f"{self._shard(prefix)}/check"

    def shard_ingest(self, prefix: str) -> str:
        """Where the replicas of shard ``prefix`` take acknowledged writes."""
        return f"{self._shard(prefix)}/ingest"

    def shard_token(self, prefix: str, zid: str, tiling: str, halo: float) -> str:
        """The liveliness token of a replica of shard ``prefix``: it carries the tiling
        (``X0,Y0,EXTENT,DEPTH``) and the halo, so a client needs no configuration."""
        return f"{self._shard(prefix)}/replicas/{zid}/{tiling}/{halo!r}"

    @property
    def all_shard_tokens(self) -> str:
        return f"{self.root}/shards/*/replicas/**"

    def parse_shard_token(self, key: str) -> tuple[str, str, str, float]:
        """``(prefix, zid, tiling, halo)`` of a shard token; ``ValueError`` for another key."""
        prefix = f"{self.root}/shards/"
        parts = key[len(prefix) :].split("/") if key.startswith(prefix) else []
        if len(parts) != 5 or parts[1] != "replicas" or not re.fullmatch(r"q[0-3]*", parts[0]):
            raise ValueError(
                f"expected {prefix}q<prefix>/replicas/<zid>/<tiling>/<halo>, got {key!r}"
            )
        try:
            halo = float(parts[4])
        except ValueError:
            raise ValueError(f"expected a halo in metres, got {parts[4]!r}") from None
        return parts[0][1:], parts[2], parts[3], halo

    def parse_obstacle(self, key: str) -> tuple[str, str]:
        """Split ``ns/@v1/obstacles/{id}/{leaf}`` into ``(id, leaf)``.

        Raises ``ValueError`` when the key is not an obstacle key of this namespace.
        """
        prefix = f"{self.root}/obstacles/"
        if not key.startswith(prefix):
            raise ValueError(f"expected a key under {prefix!r}, got {key!r}")
        parts = key[len(prefix) :].split("/")
        if len(parts) != 2 or not is_obstacle_id(parts[0]):
            raise ValueError(f"expected {prefix}<id>/<leaf>, got {key!r}")
        return parts[0], parts[1]

    def parse_replica(self, key: str) -> str:
        """The zenoh id in ``ns/@v1/replicas/{zid}`` (or a key below it)."""
        prefix = f"{self.root}/replicas/"
        if not key.startswith(prefix):
            raise ValueError(f"expected a key under {prefix!r}, got {key!r}")
        return key[len(prefix) :].split("/")[0]
