"""``tubecast demo``: the paper's outcomes, its figures, and its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.integration.conftest import tubecast_exe
from tubecast.schemas import CheckResult

FIGURES = ("xy", "xt-yt", "distance", "snapshots")


def test_demo_reproduces_the_paper_and_draws_its_figures(tmp_path: Path) -> None:
    plt = pytest.importorskip("matplotlib.pyplot")
    done = subprocess.run(
        [*tubecast_exe(), "demo", "--out", str(tmp_path / "figs")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    verdicts = {
        line.split()[0] + " " + line.split()[1]: line
        for line in lines
        if line.startswith("  ") and ("safe" in line or "COLLIDES" in line)
    }
    assert "COLLIDES" in verdicts["constant speed"] and "safe" in verdicts["slow down"]
    assert "COLLIDES" in verdicts["hold course"]
    assert any(line.strip().startswith("re-plan") and " safe " in line for line in lines)
    for scenario in ("merging", "crossing"):
        for fig in FIGURES:
            png = tmp_path / "figs" / f"{scenario}-{fig}.png"
            assert png.stat().st_size > 20_000, png
            pixels = plt.imread(png)
            assert pixels.shape[0] > 300 and pixels.shape[1] > 600
            assert np.std(pixels[..., :3]) > 0.05, f"{png} looks blank"


def test_demo_json_is_check_results(tmp_path: Path) -> None:
    done = subprocess.run(
        [*tubecast_exe(), "demo", "--json", "--no-plot"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    assert set(data) == {"merging", "crossing"}
    merging, crossing = (CheckResult.model_validate(data[k]) for k in ("merging", "crossing"))
    assert [r.safe for r in merging.results] == [False, True]
    assert [r.safe for r in crossing.results] == [False, True]
    hold = crossing.results[0].obstacles[0]
    assert hold.axis_intervals.x == [hold.span], "holding course stays in the x band throughout"
    assert not list(tmp_path.iterdir()), "--no-plot writes nothing"


def test_demo_without_matplotlib_says_how_to_get_figures(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from tubecast.service.cli import main\n"
        "sys.exit(main(['demo', 'merging']))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert "pip install 'tubecast[plot]'" in done.stderr
    assert "COLLIDES" in done.stdout
