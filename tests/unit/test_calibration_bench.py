"""The calibration harness runs, and observes its simulated vehicles with the noise it
declares (it once fed the tube the truth while telling it of noise)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "calibration.py"


def _module():
    spec = importlib.util.spec_from_file_location("calibration_bench", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_simulated_observations_carry_the_declared_noise() -> None:
    pytest.importorskip("scipy")
    tracks = _module().simulate(6)
    err = np.concatenate([seen - true for _, seen, _, _, _, true in tracks])
    declared = tracks[0][3]  # position variance, m²
    assert err.shape[1] == 2 and len(err) > 1000
    assert np.var(err) == pytest.approx(declared, rel=0.1)


@pytest.mark.parametrize("prior", ["zero", "window"])
def test_the_harness_prints_every_method_and_the_class_fits(prior: str) -> None:
    pytest.importorskip("scipy")
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--tracks", "4", "--prior-mean", prior],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout
    assert f"prior mean: {prior}" in out
    assert out.count("class θ, fold") == 2
    for method in ("GP paper", "GP fitted", "GP class", "GP online", "KF (fitted q)"):
        assert sum(line.startswith(f"| {method} |") for line in out.splitlines()) == 4, method
    assert out.count("* online pool, fold") == 2
    assert "| ratio x / y |" in out
