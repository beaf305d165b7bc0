"""``serve --metrics-port``: a replica's metrics, scraped as Prometheus would."""

from __future__ import annotations

import re
import socket
import subprocess
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

from tests.conftest import free_port
from tests.integration.conftest import tubecast_exe
from tubecast.client import Client
from tubecast.client import trajectories as tr
from tubecast.schemas import CheckRequest, IngestRequest, InvalidRequest, Observation


def scrape(url: str) -> dict[str, list]:
    with urllib.request.urlopen(url, timeout=5.0) as r:
        assert r.headers["Content-Type"].startswith("text/plain")
        text = r.read().decode()
    return {f.name: f.samples for f in text_string_to_metric_families(text)}


def value(families: dict[str, list], name: str, **labels: str) -> float:
    """The one sample of ``name`` whose labels include ``labels``."""
    found = [
        s.value
        for fam in families.values()
        for s in fam
        if s.name == name and all(s.labels.get(k) == v for k, v in labels.items())
    ]
    assert len(found) == 1, (name, labels, found)
    return found[0]


def test_a_replica_counts_what_it_answered_in_prometheus_text(spawn) -> None:
    svc = spawn("--metrics-port", "0")
    url = re.search(r"metrics at (http://\S+)", svc.log.read_text()).group(1)
    assert url.startswith("http://127.0.0.1:"), "loopback unless told otherwise"
    obs = [
        Observation(obstacle=f"car-{i}", t=k / 10, position=(30.0 - k, 3.0 * i), velocity=(-10, 0))
        for i in range(3)
        for k in range(10)
    ]
    # one obstacle followed for 5 s: its first scored predictions make a calibration pool
    obs += [
        Observation(obstacle="bus", t=k / 10, position=(k / 2, 50.0), velocity=(5.0, 0.0))
        for k in range(50)
    ]
    path = tr.straight(1.0, 6.0, (0, 0), (50, 0))
    with Client(connect=[svc.endpoint], timeout=5.0) as c:
        c.ingest(IngestRequest(observations=obs))
        result = c.check(CheckRequest(trajectories=[path], safety_distance=2.0))
        assert not result.results[0].safe
        try:
            c.check(CheckRequest(trajectories=[path], safety_distance=2.0, obstacles=["tram"]))
        except Exception as e:  # unknown_obstacle: counted as an error reply
            assert type(e).__name__ == "UnknownObstacle"
        try:
            c.tube("car-0", until=-5.0)
        except InvalidRequest:
            pass
    m = scrape(url)
    me = {"replica": svc.zid}
    assert value(m, "tubecast_up") == 1
    assert value(m, "tubecast_checks_total", **me) == 1
    assert value(m, "tubecast_check_pairs_total", **me) == 4
    assert value(m, "tubecast_observations_total", outcome="accepted", **me) == 80
    assert value(m, "tubecast_observations_total", outcome="rejected", **me) == 0
    assert value(m, "tubecast_errors_total", code="unknown_obstacle", **me) == 1
    assert value(m, "tubecast_errors_total", code="invalid_request", **me) == 1
    assert value(m, "tubecast_errors_total", code="internal", **me) == 0
    assert value(m, "tubecast_obstacles", **me) == 4
    assert value(m, "tubecast_synced", **me) == 1
    for lane in ("check", "data", "admin"):
        assert value(m, "tubecast_lane_depth", lane=lane, **me) == 0
    # both checks waited in the lane; the one answered went through every other stage
    for stage, n in (("wait", 2), ("decode", 1), ("check", 1), ("encode", 1), ("reply", 1)):
        assert value(m, "tubecast_check_stage_seconds_count", stage=stage, **me) == n, stage
        inf = value(m, "tubecast_check_stage_seconds_bucket", stage=stage, le="+Inf", **me)
        assert inf == n
    assert value(m, "tubecast_check_stage_seconds_sum", stage="check", **me) > 0
    assert value(m, "tubecast_pool_calibrated", pool="default", **me) == 0  # a cold start
    assert value(m, "tubecast_pool_samples", pool="default", **me) >= 1
    assert value(m, "tubecast_pool_noise_scale", pool="default", axis="x", **me) == 1.0
    assert svc.stop() == 0
    try:
        urllib.request.urlopen(url, timeout=2.0)
    except OSError:
        pass
    else:
        raise AssertionError("the endpoint outlived its replica")


def test_a_taken_metrics_port_stops_serve_before_it_starts(tmp_path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [
                *tubecast_exe(),
                *("serve", "--listen", f"tcp/127.0.0.1:{free_port()}"),
                *("--metrics-port", str(port)),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert done.returncode != 0
    assert f"tubecast serve: metrics on 127.0.0.1:{port}:" in done.stderr
    assert "ready" not in done.stdout
