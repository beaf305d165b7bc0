"""κ, the tube's half-width in σ, from what a request asks (docs/model.md#tube)."""

from __future__ import annotations

import math
from statistics import NormalDist

DEFAULT_KAPPA = 2.0
"""The paper's 2σ tube."""


def kappa_for(kappa: float | None, confidence: float | None) -> float:
    """κ of a check: given, or from a joint-box confidence ``p``: ``Φ⁻¹((1 + √p)/2)``."""
    if kappa is not None:
        return float(kappa)
    if confidence is not None:
        # Φ⁻¹((1 + √p)/2) = −Φ⁻¹((1 − √p)/2), with 1 − √p = (1 − p)/(1 + √p): for p a float
        # step below 1, √p and (1 + √p)/2 round to 1, where Φ⁻¹ is infinite
        # (abs: the lower quantile is ≤ 0, and −0.0 would be echoed as such)
        return abs(NormalDist().inv_cdf((1.0 - confidence) / (2.0 * (1.0 + math.sqrt(confidence)))))
    return DEFAULT_KAPPA


def axis_kappa(confidence: float) -> float:
    """Per-axis κ for a confidence ``p``: ``Φ⁻¹((1 + p)/2)`` (docs/model.md#tube), as
    ``−Φ⁻¹((1 − p)/2)`` (exact for every p < 1: ``(1 + p)/2`` rounds to 1 a float step below it)."""
    return abs(NormalDist().inv_cdf((1.0 - confidence) / 2.0))
