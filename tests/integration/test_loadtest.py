"""A small load test in CI: 8 agents × 20 obstacles for 20 s, zero errors (no timing asserts)."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.integration.conftest import tubecast_exe
from tubecast.service.metrics import CHECK_STAGES


def test_small_load_has_no_errors(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    done = subprocess.run(
        [
            *tubecast_exe(),
            "loadtest",
            "--agents",
            "8",
            "--obstacles",
            "20",
            "--candidates",
            "2",
            "--duration",
            "20",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(done.stdout)
    with capsys.disabled():
        lm = report["latency_ms"]
        print(
            f"\n[loadtest] {report['checks']} checks in {report['duration_s']} s = "
            f"{report['checks_per_s']:.1f}/s; latency p50 {lm['p50']:.1f} ms, "
            f"p99 {lm['p99']:.1f} ms; observations {report['observations_accepted_per_s']:.0f}/s"
        )
        stages = report["service"][0]["stages_ms"]
        parts = ", ".join(f"{k} {v['p50']:.2f}" for k, v in stages.items())
        print(f"[loadtest] in the service, p50 ms: {parts}")
    assert report["errors"] == {}
    assert report["agents_reported"] == 8
    assert report["checks"] > 0
    assert report["observations_accepted_per_s"] > 0
    (svc,) = report["service"]
    assert list(svc["stages_ms"]) == list(CHECK_STAGES)
    assert 0 < svc["stages_ms"]["check"]["n"] <= 4096
