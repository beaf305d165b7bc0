"""The obstacle store: what a replica holds of each obstacle (docs/reliability.md).

``rows`` defines what is held (rows, tracks, bounds), ``obstacles`` the store
itself, ``exchange`` how replicas export and absorb each other's state.
"""

from .obstacles import ObstacleStore
from .rows import (
    MIN_SPACING_S,
    IntentionRow,
    Row,
    Snapshot,
    StaleObservation,
    StoreConfig,
    Track,
    as_pair,
)

__all__ = [
    "MIN_SPACING_S",
    "IntentionRow",
    "ObstacleStore",
    "Row",
    "Snapshot",
    "StaleObservation",
    "StoreConfig",
    "Track",
    "as_pair",
]
