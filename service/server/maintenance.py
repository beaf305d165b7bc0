"""Background loops that keep a replica's store current, off the query path."""

from __future__ import annotations

import logging
import threading

from ..metrics import Metrics
from ..predictor import Predictor

log = logging.getLogger("tubecast.server")


def evict(stop: threading.Event, predictor: Predictor, every: float) -> None:
    """Sweep obstacles past their TTL every ``every`` seconds until ``stop``."""
    while not stop.wait(every):
        predictor.store.evict_expired()


def refit(stop: threading.Event, predictor: Predictor, metrics: Metrics) -> None:
    """``fitted`` mode: refit obstacles with new data (cheap when none is in that mode)."""
    while not stop.is_set():
        try:
            done = predictor.refit(limit=32)
        except Exception:  # a fit failing must not stop the others
            log.exception("refit failed")
            done = 0
        if done:
            metrics.inc("fits", done)
        else:
            stop.wait(0.2)


def calibrate(stop: threading.Event, predictor: Predictor, metrics: Metrics) -> None:
    """Online calibration's passes, when due (docs/calibration.md#online-calibration)."""
    calibrator = predictor.calibrator
    assert calibrator is not None
    while not stop.wait(1.0):
        if not calibrator.due():
            continue
        try:
            done = predictor.calibrate()
        except Exception:  # a bad pass must not end the loop
            log.exception("calibration pass failed")
            done = 0
        metrics.inc("calibration.passes")
        metrics.inc("calibration.cpu_ms", round(calibrator.last_cost * 1e3))
        if done:
            metrics.inc("calibrations", done)
