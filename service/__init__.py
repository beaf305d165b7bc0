"""The tubecast predictor: GP tube, collision engine, obstacle store, zenoh server and CLI."""

from .core.hyper import AxisHyper, Hyper
from .predictor import Predictor, PredictorConfig, kappa_for
from .store import StoreConfig

__all__ = ["AxisHyper", "Hyper", "Predictor", "PredictorConfig", "StoreConfig", "kappa_for"]
