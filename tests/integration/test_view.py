"""``tubecast view``: the page, its snapshot and its stream, against a real replica."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import urllib.request

from tests.conftest import free_port, stop, wait_for, wait_line
from tests.integration.conftest import tubecast_exe
from tubecast.client import Client
from tubecast.client import trajectories as tr
from tubecast.schemas import CheckRequest, IngestRequest, Observation

HEADLESS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--timeout=5000",
    "--window-size=1200,640",
)
"""Chromium without a display; ``--timeout`` ends the load (the event stream stays open)."""


def get(url: str) -> tuple[str, bytes]:
    with urllib.request.urlopen(url, timeout=5.0) as r:
        return r.headers["Content-Type"], r.read()


def test_the_view_shows_what_the_replica_holds(spawn, tmp_path) -> None:
    service = spawn("--publish-checks", "100")
    obs = [
        Observation(obstacle=f"car-{i}", t=k / 10, position=(k, 4.0 * i), velocity=(10, 0))
        for i in range(3)
        for k in range(10)
    ] + [
        Observation(
            obstacle="walker", t=k / 10, position=(0, k / 10), velocity=(0, 1), category="ped"
        )
        for k in range(10)
    ]
    with Client(connect=[service.endpoint]) as c:
        c.ingest(IngestRequest(observations=obs))
        truth = {name: c.tube(name) for name in ("car-0", "car-1", "car-2", "walker")}
        request = CheckRequest(
            trajectories=[
                tr.straight(1.0, 3.0, (40, 0), (0, 0), name="head-on"),
                tr.straight(1.0, 3.0, (0, 300), (20, 300), name="aside"),
            ],
            safety_distance=2.0,
        )
    port = free_port()
    view = subprocess.Popen(
        [
            *tubecast_exe(),
            *("view", "--connect", service.endpoint, "--port", str(port)),
            *("--horizon", "2", "--interval", "0.1"),
        ],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "view.log").open("w"),
        text=True,
    )
    try:
        m = wait_line(view, r"tubecast view: (http://\S+)", 60.0)
        url = m.group(1)
        assert url == f"http://127.0.0.1:{port}/"
        kind, page = get(url)
        assert kind.startswith("text/html") and b"<canvas" in page and b"EventSource" in page

        def snapshot() -> dict:
            return json.loads(get(url + "state.json")[1])

        wait_for(lambda: len(snapshot()["obstacles"]) == 4, what="the four obstacles")
        with Client(connect=[service.endpoint]) as c:  # checked once the view listens
            result = c.check(request)
        assert [r.safe for r in result.results] == [False, True]
        wait_for(lambda: snapshot()["checks"], what="the published check")
        snap = snapshot()
        assert snap["replicas"] == 1 and snap["horizon"] == 2.0
        by_id = {o["id"]: o for o in snap["obstacles"]}
        assert by_id["walker"]["category"] == "ped"
        for name, tube in truth.items():
            first, last = by_id[name]["samples"][0], by_id[name]["samples"][-1]
            assert first[0] == round(tube.as_of, 4) and abs(last[0] - (tube.as_of + 2)) < 1e-3
            # μ at the newest observation is near it (the window's prior mean, calibrated σ)
            assert abs(first[1] - obs[[o.obstacle for o in obs].index(name) + 9].position[0]) < 1
            assert first[3] > 0 and last[3] > first[3], "σ grows over the horizon"
        assert {p["pool"] for p in snap["pools"]} <= {"default", "ped"}
        (check,) = snap["checks"]
        assert check["replica"] == service.zid
        head_on, aside = check["candidates"]
        assert (head_on["trajectory"], head_on["safe"]) == ("head-on", False)
        assert head_on["first_collision"] == result.results[0].first_collision
        hit = sorted(tuple(i) for o in result.results[0].obstacles for i in o.intervals)
        assert [tuple(i) for i in head_on["intervals"]] == hit
        assert head_on["points"][0] == [1.0, 40.0, 0.0] and head_on["points"][-1] == [3.0, 0, 0]
        assert aside["safe"] and aside["intervals"] == []
        browser = shutil.which("chromium") or shutil.which("chromium-browser")
        if browser is None:
            print("chromium is not installed: the page is not drawn by a browser here")
        else:  # the page as a browser runs it: its script draws the snapshot
            dom = subprocess.run(  # the page draws the snapshot it is served with
                [browser, *HEADLESS, "--timeout=20000", "--dump-dom", url],
                capture_output=True,
                text=True,
                timeout=120,
            ).stdout
            body = re.search(r"<body[^>]*>", dom)
            assert body is not None and 'data-obstacles="4"' in body.group(0), body
            rows = re.findall(r'<tr data-id="([\w.-]+)"', dom)  # not the script's template
            assert sorted(rows) == sorted(truth)
            assert 'data-checks="1"' in body.group(0)
            assert re.findall(r'<tr data-check="(\w+)"', dom) == ["collides", "safe"]
        with urllib.request.urlopen(url + "events", timeout=5.0) as r:
            assert r.headers["Content-Type"] == "text/event-stream"
            line = r.readline().decode()
            assert line.startswith("data: ")
            event = json.loads(line[len("data: ") :])
            assert len(event["obstacles"]) == 4
    finally:
        assert stop(view) == 0


def test_a_taken_port_stops_the_view_naming_it(service) -> None:
    port = free_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        done = subprocess.run(
            [*tubecast_exe(), "view", "--connect", service.endpoint, "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert done.returncode != 0 and f"127.0.0.1:{port}" in done.stderr
