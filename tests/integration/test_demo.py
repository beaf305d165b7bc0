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


def test_demo_view_draws_the_scenarios_until_ctrl_c(tmp_path: Path) -> None:
    """``demo --view``: the view serves the demo's obstacles and both checked candidates,
    the paper's verdicts among them, and Ctrl-C ends the demo with its own exit code."""
    import signal
    import urllib.request

    from tests.conftest import free_port, stop, wait_for, wait_line, with_default_sigint

    port = free_port()
    argv = [*tubecast_exe(), "demo", "merging", "--no-plot", "--view", "--view-port", str(port)]
    demo = subprocess.Popen(
        with_default_sigint(argv),
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "demo.log").open("w"),
        text=True,
        cwd=tmp_path,
    )
    try:
        url = wait_line(demo, r"tubecast view: (http://\S+)", 120.0).group(1)

        def snapshot() -> dict:
            with urllib.request.urlopen(url + "state.json", timeout=5.0) as r:
                return json.loads(r.read())

        wait_for(lambda: snapshot()["checks"], timeout=60.0, what="the demo's check")
        snap = snapshot()
        assert [o["id"] for o in snap["obstacles"]] == ["merging"]
        (check,) = snap["checks"]
        verdicts = {c["trajectory"]: c["safe"] for c in check["candidates"]}
        assert verdicts == {"constant speed": False, "slow down": True}
        assert demo.poll() is None, "the demo waits for Ctrl-C while the view serves"
    finally:
        assert stop(demo, signal.SIGINT) == 0, (tmp_path / "demo.log").read_text()
