"""Shared test data: the paper's merging-like intention (variances of
docs/model.md#paper-scenarios)."""

from __future__ import annotations

from tubecast.schemas import Intention


def paper_intention(name: str = "car", t: float = 3.0) -> Intention:
    """At ``t``: x = 30 m, moving at 10 m/s along x, the merging scenario's variances."""
    return Intention(
        obstacle=name,
        t=t,
        position=(30.0, 0.0),
        velocity=(10.0, 0.0),
        position_variance=(1.0, 0.0625),
        velocity_variance=(1.0, 0.0625),
    )
