"""The tubecast predictor: GP tube, collision engine, obstacle store, zenoh server and CLI."""

from .calibration import CalibrationConfig
from .core.hyper import AxisHyper, Hyper
from .predictor import Predictor, PredictorConfig, kappa_for
from .store import StoreConfig

__all__ = [
    "AxisHyper",
    "CalibrationConfig",
    "Hyper",
    "Predictor",
    "PredictorConfig",
    "StoreConfig",
    "kappa_for",
]
