"""Online calibration (docs/calibration.md): ``pools`` holds the scored samples of each
category, ``calibrator`` scores the service's predictions and learns from them."""

from .calibrator import CalibrationConfig, Calibrator
from .pools import BINS, DEFAULT_POOL, NOMINAL, REACH, PoolParams

__all__ = [
    "BINS",
    "DEFAULT_POOL",
    "NOMINAL",
    "REACH",
    "CalibrationConfig",
    "Calibrator",
    "PoolParams",
]
