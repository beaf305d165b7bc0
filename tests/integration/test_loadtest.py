"""``tubecast loadtest`` end to end: the CI load (8 agents × 20 obstacles for 20 s, zero
errors), and how it reports what goes wrong: dead children, no service, bad arguments,
SIGTERM, several replicas, paced agents. Real services on loopback; no timing asserts
(the timeouts are hang guards)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import free_port, wait_for
from tests.integration.conftest import Service, tubecast_exe
from tubecast.client import Client
from tubecast.schemas import (
    CheckRequest,
    IngestRequest,
    Observation,
    Status,
    WaypointsTrajectory,
)
from tubecast.service.metrics import CHECK_STAGES

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def strict_json(text: str) -> Any:
    """``json.loads`` that refuses NaN and Infinity (Python's own parser takes them)."""

    def refuse(name: str) -> None:
        raise AssertionError(f"{name} in the report: not JSON")

    return json.loads(text, parse_constant=refuse)


def launch(
    tmp_path: Path, *args: str, name: str = "loadtest", exe: list[str] | None = None
) -> tuple[subprocess.Popen[str], Path]:
    """``tubecast loadtest ARGS`` running in a session of its own (see ``end_group``), its
    stderr going to a file read as it grows."""
    err = tmp_path / f"{name}.err"
    proc = subprocess.Popen(
        [*(exe or tubecast_exe()), "loadtest", *args],
        stdout=subprocess.PIPE,
        stderr=err.open("w"),
        text=True,
        cwd=tmp_path,
        start_new_session=True,
    )
    return proc, err


def end_group(proc: subprocess.Popen[str]) -> None:
    """A test's cleanup: the parent stopped (SIGTERM, then SIGKILL), and whatever is left
    of its process group killed, so a failing test leaves no agent or service behind."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):  # nothing left
        pass
    proc.wait(10)


def run_loadtest(tmp_path: Path, *args: str, timeout: float = 120) -> tuple[int, str, str]:
    """``tubecast loadtest ARGS`` to its end: exit code, stdout, stderr."""
    proc, err = launch(tmp_path, *args)
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        end_group(proc)
    return proc.returncode, out, err.read_text()


def wait_started(proc: subprocess.Popen[str], err: Path) -> None:
    """Until the parent has given the go signal (its "started" line)."""
    wait_for(
        lambda: "started for" in err.read_text() or proc.poll() is not None,
        timeout=120,
        what="the load to start",
    )
    assert proc.poll() is None, err.read_text()


def children(pid: int) -> list[int]:
    """Live child processes of ``pid``, oldest first (Linux ``/proc``)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # gone meanwhile
            continue
        if int(fields[1]) == pid and fields[0] not in "ZX":
            found.append((int(fields[19]), int(entry)))  # start time, then pid
    return [p for _, p in sorted(found)]


def spawned(pid: int) -> list[int]:
    """The loadtest's feeder and agents (``multiprocessing`` spawn children), oldest first."""
    out = []
    for child in children(pid):
        try:
            with open(f"/proc/{child}/cmdline") as f:
                if "spawn_main" in f.read():
                    out.append(child)
        except OSError:
            pass
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in "ZX"
    except OSError:
        return False


def test_small_load_has_no_errors(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_loadtest(
        tmp_path, "--agents", "8", "--obstacles", "20", "--candidates", "2",
        "--duration", "20", "--json", timeout=180,
    )  # fmt: skip
    assert code == 0, out + err
    report = strict_json(out)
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
    assert report["agents_lost"] == [] and report["feeder_died"] is None
    assert report["checks"] > 0
    assert report["checks_attempted"] >= report["checks"]
    assert report["requested"] == {
        "duration_s": 20.0,
        "rate_per_agent": 0.0,
        "checks_per_s": None,
        "feed_rate": 10.0,
        "observations_per_s": 200.0,
    }
    assert report["latency_from"] == "sent" and report["pacing"] == "closed loop"
    # the feeder ran until the parent's stop, not to a deadline of its own that the set-up
    # (spawning 8 agents on 2 cores) used up before or during the load
    assert report["feeder_stopped_by"] == "parent"
    assert report["observations_sent_per_s"] > 0
    assert report["observations_accepted_per_s"] > 0
    (svc,) = report["service"]
    assert list(report["observations_accepted_per_s_by_replica"]) == [svc["replica"]]
    assert list(svc["stages_ms"]) == list(CHECK_STAGES)
    assert 0 < svc["stages_ms"]["check"]["n"] <= 4096
    # an embedded service served this run's checks only
    assert svc["window_checks"] == svc["stages_ms"]["wait"]["n"] and svc["window_this_run"]
    cpu = report["cpu_per_check_ms"]  # each side's CPU, a check costing 0.1 ms to a few
    assert 0.05 < cpu["service"] < 20 and 0.05 < cpu["agents"] < 50, cpu


def ingest_and_check(endpoints: list[str], replicas: int, n: int) -> None:
    """``n`` checks against a fresh obstacle, spread round-robin over ``replicas`` replicas."""
    t0 = time.time() - 1.0
    window = [
        Observation(obstacle="prior", t=t0 + 0.1 * k, position=(k, 0.0), velocity=(10.0, 0.0))
        for k in range(10)
    ]
    path = WaypointsTrajectory(t=[t0 + 1.0, t0 + 3.0], position=[(50.0, 20.0), (60.0, 20.0)])
    with Client(connect=endpoints, timeout=5.0) as c:
        wait_for(lambda: len(c.replicas) == replicas, what="the replicas")
        c.ingest(IngestRequest(observations=window))
        for _ in range(n):
            c.check(CheckRequest(trajectories=[path], safety_distance=1.0, obstacles=["prior"]))


def test_two_replicas_paced_agents_and_earlier_checks(
    spawn: Callable[..., Service], tmp_path
) -> None:
    a, b = spawn(), spawn()
    endpoints = [a.endpoint, b.endpoint]
    ingest_and_check(endpoints, 2, 40)  # before the load: in the service's stage window
    code, out, err = run_loadtest(
        tmp_path, "--connect", a.endpoint, "--connect", b.endpoint,
        "--agents", "1", "--obstacles", "5", "--rate", "10", "--duration", "2", "--json",
    )  # fmt: skip
    assert code == 0, out + err
    report = strict_json(out)
    assert report["errors"] == {} and report["checks"] > 0
    # each replica takes every observation: its own rate, not the sum over replicas (2×)
    sent = report["observations_sent_per_s"]
    assert 0 < report["observations_accepted_per_s"] <= 1.5 * sent
    by_replica = report["observations_accepted_per_s_by_replica"]
    assert set(by_replica) == {a.zid, b.zid}
    assert all(0 < rate <= 1.5 * sent for rate in by_replica.values())
    # paced: asked for next to what was done, on a fixed schedule (never more than it)
    assert report["requested"]["checks_per_s"] == 10.0
    assert report["requested"]["rate_per_agent"] == 10.0
    assert report["pacing"] == "paced" and report["latency_from"] == "scheduled"
    assert report["checks_attempted"] <= math.ceil(10 * 2)
    # latency from the scheduled time holds the time from sending, check by check
    for q in ("p50", "p95", "p99", "max"):
        assert report["latency_ms"][q] >= report["latency_sent_ms"][q]
    assert report["latency_sent_ms"]["n"] == report["checks"]
    # the stage figures cover the 40 earlier checks too, and say so
    assert {s["replica"] for s in report["service"]} == {a.zid, b.zid}
    for s in report["service"]:
        assert s["window_this_run"] is False
        assert s["window_checks"] == s["stages_ms"]["check"]["n"]


def test_a_paced_agent_behind_schedule_stops_at_the_end() -> None:
    """A paced agent whose service is slower than its rate sent every check due, after
    the load had ended: a 2 s load ran 10 s, and a longer one past the parent's grace
    (its agents then counted as lost). Now the checks still due at the end are missed."""
    from tubecast.service.loadtest.fleet import _checks

    class Slow:  # a service answering 20 checks/s
        def check(self, request: CheckRequest) -> None:
            time.sleep(0.05)

    r = _checks(Slow(), 0, 3, 1, rate=100.0, end_at=time.time() + 1.0, count=lambda: None)
    sent = len(r["latencies"])
    assert 0 < sent < 40 and sent + r["missed"] == 100  # 100 due in 1 s, one in flight


def test_observations_accepted_per_replica() -> None:
    from tubecast.service.loadtest.report import _accepted

    def status(replica: str, accepted: int) -> Status:
        return Status(
            version="0",
            replica=replica,
            obstacles=0,
            uptime_s=1.0,
            counters={"observations.accepted": accepted},
        )

    before = [status("a", 100), status("b", 100)]
    assert _accepted(before, [status("a", 300), status("b", 300)], 10.0) == {"a": 20, "b": 20}
    # a replica gone by the end (or new since the start) has no figure: not a negative one
    assert _accepted(before, [status("a", 300), status("c", 5)], 10.0) == {"a": 20}
    assert _accepted(before, [], 10.0) == {}
    assert _accepted([status("a", 300)], [status("a", 5)], 10.0) == {}  # counter went back


def test_cpu_per_check_is_over_the_checks_of_replicas_seen_twice() -> None:
    from tubecast.service.loadtest.report import _cpu_per_check

    def status(replica: str, cpu_ms: int, checks: int) -> Status:
        counters = {"process.cpu_ms": cpu_ms, "checks": checks}
        return Status(version="0", replica=replica, obstacles=0, uptime_s=1.0, counters=counters)

    agents = [
        {"latencies": [0.001] * 100, "cpu_s": 0.05},
        {"latencies": [0.001] * 100, "cpu_s": 0.03},
    ]
    before = [status("a", 1000, 10), status("b", 500, 0)]
    after = [status("a", 1400, 210), status("b", 700, 200), status("c", 9000, 5)]
    assert _cpu_per_check(before, after, agents) == {"service": 1.5, "agents": 0.4}
    # an agent that did not say its CPU leaves the agents' figure unknown, not low
    assert _cpu_per_check([], after, [*agents, {"latencies": [1.0]}]) == {
        "service": None,
        "agents": None,
    }


@linux_only
def test_dead_agent_and_feeder_are_reported(spawn: Callable[..., Service], tmp_path) -> None:
    svc = spawn("--max-check-work", "1")  # every check fails (too_large): no latency at all
    proc, err = launch(
        tmp_path, "--connect", svc.endpoint, "--agents", "2", "--obstacles", "3",
        "--duration", "4", "--json",
    )  # fmt: skip
    try:
        wait_started(proc, err)
        feeder, *agents = spawned(proc.pid)
        assert len(agents) == 2, err.read_text()
        os.kill(agents[-1], signal.SIGKILL)  # agent 1, the last started
        os.kill(feeder, signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)  # waited 60 s more per lost agent
    finally:
        end_group(proc)
    assert proc.returncode == 1, err.read_text()
    report = strict_json(out)
    assert report["agents_reported"] == 1
    assert report["agents_lost"] == [{"agent": 1, "why": "killed by SIGKILL", "exitcode": -9}]
    assert report["feeder_died"] == "killed by SIGKILL"
    text = err.read_text()
    assert "agent 1 ended at" in text and "the feeder ended at" in text
    # the surviving agent's failures are counted, with their latency, not as NaN
    assert report["checks"] == 0 and report["errors"]["too_large"] > 0
    assert report["checks_failed"] == report["errors"]["too_large"]
    assert report["failed_latency_ms"]["n"] == report["checks_failed"]
    assert report["failed_latency_ms"]["p50"] > 0
    assert report["latency_ms"] == {"p50": None, "p95": None, "p99": None, "max": None}
    assert report["checks_attempted"] >= report["checks_failed"]


def test_bad_arguments_fail_before_the_load(tmp_path) -> None:
    no_plot = (
        "import sys; sys.modules['matplotlib'] = None; from tubecast.service.cli import main; "
        "sys.exit(main(sys.argv[1:]))"
    )
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    cases = {
        "--connect foo": (["--connect", "foo"], "--connect foo: Endpoints must be"),
        "--connect no port": (["--connect", "tcp/127.0.0.1"], "host and port"),
        "--config": (["--config", str(tmp_path / "nope.json5")], "nope.json5: No such file"),
        "--namespace": (["--namespace", "a//b"], "--namespace: expected a namespace"),
        "--plot dir": (
            ["--connect", nowhere, "--plot", str(tmp_path / "no" / "x.png")],
            "--plot: cannot write",
        ),
        "--plot matplotlib": (
            ["--connect", nowhere, "--plot", str(tmp_path / "x.png")],
            "--plot needs matplotlib",
        ),
    }
    running = {}
    for i, (name, (args, _)) in enumerate(cases.items()):
        exe = [sys.executable, "-c", no_plot] if "matplotlib" in name else None
        running[name] = launch(tmp_path, "--duration", "1", *args, name=f"bad-{i}", exe=exe)
    try:
        for name, (_, message) in cases.items():
            proc, err = running[name]
            out, _ = proc.communicate(timeout=60)
            text = err.read_text()
            assert proc.returncode == 2, f"{name}: {out}{text}"
            assert message in text, f"{name}: {text}"
            assert "feeder" not in text and out == "", name
    finally:
        for proc, _ in running.values():
            end_group(proc)
    assert not (tmp_path / "x.png").exists()


def test_no_replica_fails_fast(service: Service, tmp_path) -> None:
    runs = {
        "no service": launch(tmp_path, "--connect", f"tcp/127.0.0.1:{free_port()}", name="nothing"),
        "another namespace": launch(
            tmp_path, "--connect", service.endpoint, "--namespace", "elsewhere", name="ns"
        ),
    }
    try:
        for name, (proc, err) in runs.items():
            out, _ = proc.communicate(timeout=60)  # it waited ≈ 65 s, silently
            text = err.read_text()
            assert proc.returncode == 1, f"{name}: {out}{text}"
            assert "no tubecast replica seen at" in text, f"{name}: {text}"
            assert "waiting for a replica at" in text, f"{name}: {text}"
            assert "started for" not in text, name
    finally:
        for proc, _ in runs.values():
            end_group(proc)


@linux_only
def test_sigterm_stops_the_embedded_service_and_children(tmp_path) -> None:
    proc, err = launch(tmp_path, "--agents", "1", "--obstacles", "2", "--duration", "60")
    try:
        wait_started(proc, err)
        family = children(proc.pid)  # the embedded service, feeder, agent (and mp's tracker)
        assert len(spawned(proc.pid)) == 2 and len(family) >= 3, family
        proc.send_signal(signal.SIGTERM)  # the parent only, as `kill PID` does
        proc.wait(30)
        wait_for(lambda: not any(alive(p) for p in family), timeout=20, what="the children")
        assert proc.returncode == 128 + signal.SIGTERM, err.read_text()
    finally:
        end_group(proc)  # the embedded service and the agents share the parent's group
    assert "terminated" in err.read_text()


def test_await_line_is_bounded_by_its_timeout_not_by_a_silent_process() -> None:
    """The wait for a started service's ready line: a process that then says nothing,
    or ends a line only later, or exits, never blocks the caller past its timeout."""
    from tubecast.service.loadtest.fleet import await_line

    def child(code: str) -> subprocess.Popen[str]:
        return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)

    cases = {
        "silent": ("import time; time.sleep(30)", False),
        "no newline yet": (
            "import sys, time; sys.stdout.write('ready replica=x'); sys.stdout.flush(); "
            "time.sleep(30)",
            False,
        ),
        "exits": ("print('starting'); raise SystemExit(3)", False),
        "ready after noise": (
            "import time; print('a', flush=True); time.sleep(0.3); "
            "print('tubecast serve: ready replica=abc', flush=True); time.sleep(30)",
            True,
        ),
    }
    for name, (code, expected) in cases.items():
        proc = child(code)
        try:
            t0 = time.monotonic()
            assert await_line(proc, rb"ready replica=", 2.0) is expected, name
            assert time.monotonic() - t0 < 10.0, name  # a hang guard, not a timing claim
        finally:
            proc.kill()
            proc.wait(10)
            assert proc.stdout is not None
            proc.stdout.close()


def test_a_process_that_ends_its_output_before_it_exits_reports_its_exit_code() -> None:
    """A service refusing its settings closes stdout a moment before it exits: its code
    was read with ``poll()`` at that moment, so the loadtest said "not ready in 120 s"
    for a service that had exited with 2 (seen in a full test run)."""
    from tubecast.service.loadtest.fleet import await_line, exit_code

    code = "import os, sys, time; os.close(1); time.sleep(0.3); sys.exit(3)"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    try:
        assert await_line(proc, rb"ready replica=", 10.0) is False
        assert exit_code(proc) == 3
    finally:
        proc.kill()
        proc.wait(10)
        assert proc.stdout is not None
        proc.stdout.close()
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert exit_code(running, grace=0.2) is None
    finally:
        running.kill()
        running.wait(10)


def test_embedded_service_is_in_the_loadtests_namespace_whatever_the_shell_says(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--namespace`` reaches the embedded service, and the shell's ``TUBECAST_*``
    network settings do not (before, either one left the agents waiting 10 s for a
    replica in another namespace, and the run failed)."""
    monkeypatch.setenv("TUBECAST_NAMESPACE", "not-the-loadtests")
    monkeypatch.setenv("TUBECAST_CONNECT", f"tcp/127.0.0.1:{free_port()}")
    monkeypatch.setenv("TUBECAST_WINDOW", "7")  # a tuning setting: still read (below)
    code, out, err = run_loadtest(
        tmp_path, "--agents", "1", "--obstacles", "2", "--duration", "2", "--rate", "5",
        "--namespace", "lt-ns", "--json",
    )  # fmt: skip
    assert code == 0, err
    report = strict_json(out)
    assert report["checks"] > 0 and report["errors"] == {}, report
    monkeypatch.setenv("TUBECAST_WINDOW", "0")  # read, refused: the service does not start
    code, out, err = run_loadtest(tmp_path, "--agents", "1", "--obstacles", "1", "--duration", "1")
    assert code != 0 and "did not start (it exited with" in err, err
