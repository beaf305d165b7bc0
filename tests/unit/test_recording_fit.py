"""Offline class-level fitting (`tubecast fit`) and the online ``fitted`` mode."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.integration.conftest import tubecast_exe
from tests.unit.test_fit import sample_windows
from tubecast.schemas import Observation
from tubecast.service import Predictor, PredictorConfig
from tubecast.service.core.hyper import AxisHyper, Hyper
from tubecast.service.recording_fit import load_hyper, load_seed, read_recording, save_hyper

TRUTH = Hyper(AxisHyper(4.0, 2.0, 3.0), AxisHyper(1.5, 6.0, 2.0))


def record(path: Path, tracks: int = 60, seed: int = 4) -> Path:
    """A recording of obstacles that really move like the kernel with ``TRUTH``."""
    rng = np.random.default_rng(seed)
    xs, ys = sample_windows(rng, TRUTH.x, tracks), sample_windows(rng, TRUTH.y, tracks)
    with path.open("w") as f:
        for k, (wx, wy) in enumerate(zip(xs, ys, strict=True)):
            epoch = 1.7e9 + 10.0 * k
            for i, s in enumerate(wx[0]):
                obs = Observation(
                    obstacle=f"car-{k}",
                    t=epoch + s,
                    position=(wx[1][i], wy[1][i]),
                    velocity=(wx[2][i], wy[2][i]),
                    position_variance=(0.01, 0.01),
                    velocity_variance=(0.01, 0.01),
                )
                f.write(obs.model_dump_json() + "\n")
                if i == 3:  # recordings repeat themselves; a duplicate is not new data
                    f.write(obs.model_dump_json() + "\n")
    return path


def test_tubecast_fit_recovers_the_class_and_serve_can_load_it(tmp_path: Path) -> None:
    rec = record(tmp_path / "cars.jsonl")
    out = tmp_path / "cars-hyper.json"
    done = subprocess.run(
        [*tubecast_exe(), "fit", str(rec), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "60 tracks, 60 windows" in done.stderr
    assert "axis x: iteration 5, log likelihood" in done.stderr, "long fits show progress"
    printed = json.loads(done.stdout)
    hyper = load_hyper(out)
    assert printed["x"] == vars(hyper.x) and printed["fit"]["windows"] == 60
    assert "noise scale on the declared variances" in done.stderr
    _, noise = load_seed(out)
    assert noise is not None and noise == tuple(printed["noise_scale"])
    assert all(0.2 < c < 5.0 for c in noise), noise  # the declared variances are the truth
    for got, want in ((hyper.x, TRUTH.x), (hyper.y, TRUTH.y)):
        np.testing.assert_allclose(
            [got.theta_f, got.theta_v], [want.theta_f, want.theta_v], rtol=0.25
        )


def test_recordings_are_validated_line_by_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.jsonl"
    ok = Observation(obstacle="a", t=0.0, position=(0, 0), velocity=(0, 0)).model_dump_json()
    bad.write_text(ok + "\n\n" + '{"obstacle": "a", "t": 1.0}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:3: .*position"):
        read_recording(bad)
    done = subprocess.run(
        [*tubecast_exe(), "fit", str(bad)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1 and "bad.jsonl:3" in done.stderr
    short = tmp_path / "short.jsonl"
    short.write_text(ok + "\n")
    done = subprocess.run(
        [*tubecast_exe(), "fit", str(short)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1 and "nothing to fit" in done.stderr


def test_hyper_files_round_trip_and_bad_ones_are_named(tmp_path: Path) -> None:
    path = tmp_path / "h.json"
    save_hyper(TRUTH, path, {"windows": 1})
    assert load_hyper(path) == TRUTH
    path.write_text('{"x": {"theta_f": 1}}')
    with pytest.raises(ValueError, match=r"h\.json: expected"):
        load_hyper(path)


@pytest.mark.parametrize("bad", [[1.0], [0.0, 1.0], [1.0, "nan"], [1.0, -2.0], "2", None])
def test_a_seed_file_noise_scale_is_two_positive_factors(tmp_path: Path, bad) -> None:
    path = tmp_path / "seed.json"
    save_hyper(TRUTH, path, {"noise_scale": [3.0, 0.5]})
    assert load_seed(path) == (TRUTH, (3.0, 0.5))
    save_hyper(TRUTH, path)
    assert load_seed(path) == (TRUTH, None)
    data = json.loads(path.read_text())
    data["noise_scale"] = bad
    path.write_text(json.dumps(data))
    if bad is None:
        assert load_seed(path) == (TRUTH, None)
        return
    with pytest.raises(ValueError, match=r"seed\.json: noise_scale: expected two positive"):
        load_seed(path)


def observe(p: Predictor, name: str, times) -> None:
    for t in times:
        p.observe(Observation(obstacle=name, t=t, position=(3 * t, 0.5 * t), velocity=(3, 0.5)))


def test_fitted_mode_refits_after_enough_new_observations() -> None:
    p = Predictor(PredictorConfig(hyper_mode="fitted", refit_every=5))
    observe(p, "car", np.linspace(0, 0.9, 10))
    before = p.model("car")
    assert p.refit() == 1 and p.refit() == 0
    snap = p.store.snapshot("car")
    assert snap is not None and snap.hyper is not None and snap.hyper != Hyper()
    assert p.model("car").version > before.version
    observe(p, "car", [1.0, 1.1, 1.2, 1.3])
    assert p.refit() == 0, "4 new observations are fewer than refit_every"
    observe(p, "car", [1.4])
    assert p.refit() == 1
    fixed = Predictor()
    observe(fixed, "car", np.linspace(0, 0.9, 10))
    assert fixed.refit() == 0 and fixed.store.snapshot("car").hyper is None  # type: ignore[union-attr]


def test_the_mode_is_selectable_per_obstacle() -> None:
    fixed_service = Predictor()
    for name in ("car", "bus"):
        observe(fixed_service, name, np.linspace(0, 0.9, 10))
    fixed_service.set_hyper_mode("car", "fitted")
    assert fixed_service.refit() == 1
    assert fixed_service.store.snapshot("car").hyper is not None  # type: ignore[union-attr]
    assert fixed_service.store.snapshot("bus").hyper is None  # type: ignore[union-attr]

    fitted_service = Predictor(PredictorConfig(hyper_mode="fitted"))
    for name in ("car", "bus"):
        observe(fitted_service, name, np.linspace(0, 0.9, 10))
    fitted_service.set_hyper_mode("bus", "fixed")
    assert fitted_service.refit() == 1
    assert fitted_service.store.snapshot("bus").hyper is None  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="expected mode"):
        fitted_service.set_hyper_mode("bus", "sometimes")  # type: ignore[arg-type]


def test_a_fit_under_the_window_prior_mean_does_not_depend_on_the_origin(tmp_path) -> None:
    """``tubecast fit --prior-mean window`` fits the data as a ``window`` service sees it:
    the same θ for a recording moved 5·10⁶ m away; under ``zero`` the move changes them."""
    from tubecast.service.recording_fit import fit_recording, windows

    near = record(tmp_path / "near.jsonl", tracks=12)
    far = tmp_path / "far.jsonl"
    with near.open() as src, far.open("w") as dst:
        for line in src:
            obs = Observation.model_validate_json(line)
            x, y = obs.position
            dst.write(obs.model_copy(update={"position": (x + 4.5e5, y + 5.2e6)}).model_dump_json())
            dst.write("\n")
    track = read_recording(far)["car-0"]
    (wx, wy), *_ = windows(track, 5, prior_mean="window")
    assert wx[1][0] == 0.0 and wy[1][0] == 0.0 and abs(wy[1]).max() < 1e3
    fits = {
        (name, mode): fit_recording(path, window=5, prior_mean=mode)[0]
        for name, path in (("near", near), ("far", far))
        for mode in ("window", "zero")
    }
    a, b = fits["near", "window"], fits["far", "window"]
    for got, want in ((b.x, a.x), (b.y, a.y)):
        np.testing.assert_allclose(
            [got.theta_f, got.theta_v, got.tau], [want.theta_f, want.theta_v, want.tau], rtol=1e-4
        )
    assert not np.isclose(fits["far", "zero"].y.theta_f, fits["near", "zero"].y.theta_f, rtol=0.1)
