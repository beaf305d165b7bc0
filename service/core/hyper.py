"""Hyperparameters of the shifted cubic-spline kernel (docs/model.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AxisHyper:
    """Kernel hyperparameters of one axis.

    ``theta_f`` scales position, ``theta_v`` velocity, ``tau`` shifts the kernel
    argument ``u = s + tau`` (``s`` is local time from the oldest observation).
    """

    theta_f: float = 10.0
    theta_v: float = 30.0
    tau: float = 11.0

    def __post_init__(self) -> None:
        for name in ("theta_f", "theta_v", "tau"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"expected a finite {name} > 0, got {value!r}")


@dataclass(frozen=True)
class Hyper:
    """Hyperparameters of both axes; the paper's values (its section V) by default."""

    x: AxisHyper = AxisHyper()
    y: AxisHyper = AxisHyper()

    @classmethod
    def same(cls, theta_f: float = 10.0, theta_v: float = 30.0, tau: float = 11.0) -> Hyper:
        """The same hyperparameters on both axes."""
        axis = AxisHyper(theta_f, theta_v, tau)
        return cls(axis, axis)


PAPER = Hyper()
"""θ_f = 10, θ_v = 30, τ = 11 on both axes (the paper's section V)."""
