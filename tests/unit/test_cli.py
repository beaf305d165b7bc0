"""The console script's surface: every subcommand has --help; unbuilt ones fail clearly."""

from __future__ import annotations

import subprocess
import sys

import pytest

COMMANDS = ("serve", "demo", "check", "ingest", "status", "loadtest", "schema", "router", "fit")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tubecast.service.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,  # a command that should fail at once but serves instead must not hang CI
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command: str) -> None:
    done = run(command, "--help")
    assert done.returncode == 0, done.stderr
    assert f"tubecast {command}" in done.stdout


def test_service_commands_without_the_extra_say_what_to_install() -> None:
    code = (
        "import sys; sys.modules['scipy'] = None\n"
        "from tubecast.service.cli import main\n"
        "sys.exit(main(['serve']))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode != 0
    assert "pip install 'tubecast[service]'" in done.stderr


def test_unknown_subcommand_fails_clearly() -> None:
    done = run("frobnicate")
    assert done.returncode == 2 and "invalid choice" in done.stderr


def run_env(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    import os

    return subprocess.run(
        [sys.executable, "-m", "tubecast.service.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=120,
    )


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        (["--window", "0"], {}, "--window: expected at least 1, got 0"),
        (["--workers", "0"], {}, "--workers: expected at least 1, got 0"),
        (["--max-obstacles", "-5"], {}, "--max-obstacles: expected at least 1"),
        (["--ttl", "-1"], {}, "--ttl: expected at least 0 (0: never), got -1"),
        (["--max-age", "-2"], {}, "--max-age: expected at least 0.0, got -2"),
        ([], {"TUBECAST_WINDOW": "0"}, "TUBECAST_WINDOW: expected at least 1, got '0'"),
        ([], {"TUBECAST_TTL": "soon"}, "TUBECAST_TTL: expected a number, got 'soon'"),
        ([], {"TUBECAST_WORKERS": "2.5"}, "TUBECAST_WORKERS: expected an integer, got '2.5'"),
        (["--sync-timeout", "0"], {}, "--sync-timeout: expected at least 0.01, got 0"),
        (["--sync-wait", "-1"], {}, "--sync-wait: expected at least 0.0, got -1"),
        ([], {"TUBECAST_MAX_WAIT": "later"}, "TUBECAST_MAX_WAIT: expected a number, got 'later'"),
    ],
)
def test_serve_refuses_bad_settings_before_starting(args, env, message) -> None:
    """A setting out of range stops ``serve`` at once, naming it (never a silent default)."""
    done = run_env("serve", "--listen", "tcp/127.0.0.1:9", *args, **env)
    assert done.returncode != 0
    assert message in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_check_names_an_unreadable_file() -> None:
    for path in ("/nonexistent/request.json", "/"):
        done = run("check", path)
        assert done.returncode == 2, done.stderr
        assert f"cannot read {path}" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "request.json is not JSON: Expecting value"),
        ("trajectories: []", "request.json is not JSON"),
        ("[" * 100_000, "request.json is nested too deeply"),
        ('{"safety_distance": 2}', "request.json: invalid CheckRequest: trajectories"),
        (
            '{"trajectories": [{"kind": "waypoints", "t": [0, 1], "position": [[0, 0], [1, 1]]}],'
            ' "safety_distance": 1, "meta": ' + "[" * 400 + "]" * 400 + "}",
            "request.json: CheckRequest cannot be encoded",
        ),
    ],
)
def test_check_says_why_a_file_is_not_a_request(tmp_path, text: str, message: str) -> None:
    (tmp_path / "request.json").write_text(text)
    done = run("check", str(tmp_path / "request.json"))
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_schema_out_somewhere_unwritable_is_a_usage_error(tmp_path) -> None:
    (tmp_path / "file").write_text("")
    for out in (tmp_path / "file", tmp_path / "file" / "below"):
        done = run("schema", "--out", str(out))
        assert done.returncode == 2 and f"cannot write to {out}" in done.stderr, done.stderr
        assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["loadtest", "--agents", "0"], "--agents: expected at least 1, got '0'"),
        (["loadtest", "--candidates", "65"], "--candidates: expected from 1 to 64, got '65'"),
        (["loadtest", "--duration", "900"], "--duration: expected from 0.1 to 600.0"),
        (["loadtest", "--rate", "-1"], "--rate: expected at least 0.0"),
        (["status", "--timeout", "0"], "--timeout: expected from 0.01 to 3600.0, got '0'"),
        (["ingest", "-", "--timeout", "inf"], "--timeout: expected from 0.01 to 3600.0"),
        (["loadtest", "--obstacles", "5000"], "--obstacles: expected from 1 to 4096"),
        (["check", "-", "--timeout", "x"], "--timeout: expected a number, got 'x'"),
    ],
)
def test_out_of_range_options_are_usage_errors(args, message) -> None:
    done = run(*args)
    assert done.returncode == 2 and message in done.stderr, done.stderr


def test_the_health_check_reaches_a_wildcard_listener_by_a_name_its_certificate_has() -> None:
    from tubecast.service.commands.queries import _loopback

    assert _loopback("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert _loopback("tcp/[::]:7447") == "tcp/127.0.0.1:7447"
    assert _loopback("tls/0.0.0.0:7447") == "tls/localhost:7447"  # the README's certificate
    assert _loopback("quic/[::]:7447") == "quic/localhost:7447"
    assert _loopback("tls/localhost:7447") == "tls/localhost:7447"
    assert _loopback("tcp/10.0.0.5:7447") == "tcp/10.0.0.5:7447"


def test_a_config_file_that_empties_its_endpoints_sets_them(tmp_path) -> None:
    """``listen: {endpoints: []}`` is a choice (connect only), not zenoh's default: the
    image's TUBECAST_LISTEN must not add a plain listener beside it."""
    import json

    from tubecast.client.config import file_endpoints

    (tmp_path / "a.json5").write_text(json.dumps({"listen": {"endpoints": []}}))
    (tmp_path / "b.json5").write_text(json.dumps({"connect": {"endpoints": ["tls/r:7447"]}}))
    assert file_endpoints(tmp_path / "a.json5") == {"listen": [], "connect": None}
    assert file_endpoints(tmp_path / "b.json5") == {"listen": None, "connect": ["tls/r:7447"]}
    assert file_endpoints(None) == {"listen": None, "connect": None}


def test_ctrl_c_and_a_closed_pipe_end_without_a_traceback() -> None:
    import signal

    from tests.conftest import free_port, with_default_sigint

    nobody = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        with_default_sigint([sys.executable, "-m", "tubecast.service.cli", "status",
                             "--connect", nobody, "--wait", "--timeout", "60"]),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # imported, session open, and waiting
        assert "waiting up to 60 s for a replica" in line, line
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "interrupted" in err
    # `tubecast schema | head -1`: the reader leaves after one line
    proc = subprocess.Popen(
        [sys.executable, "-m", "tubecast.service.cli", "schema"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0,
    )  # fmt: skip
    assert proc.stdout is not None
    proc.stdout.close()  # before it writes: its first write fails
    err_bytes = proc.stderr.read() if proc.stderr else b""
    assert proc.wait(30) == 141 and b"Traceback" not in err_bytes, err_bytes


def test_the_router_listens_where_its_config_says(tmp_path) -> None:
    """Its own default (loopback 7447) used to override the config file's endpoints."""
    import json

    from tests.conftest import free_port, stop, wait_line

    assert "a router runs in router mode" in run("router", "--mode", "peer").stderr
    ep = f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "r.json5").write_text(json.dumps({"listen": {"endpoints": [ep]}}))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tubecast.service.cli", "router", "--config", tmp_path / "r.json5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = wait_line(proc, "ready").string
        assert ep in line, line
    finally:
        stop(proc)


def test_the_router_stops_when_sigterm_lands_on_a_zenoh_thread() -> None:
    """The kernel gives a process's signal to any thread. When it picked one of zenoh's,
    the main thread slept on in ``done.wait()`` and the router ran until SIGKILL (the
    suite's slow-exit flake)."""
    import signal

    from tests.conftest import free_port, signal_a_zenoh_thread, wait_line

    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tubecast.service.cli", "router", "--listen", ep],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        wait_line(proc, "ready")
        signal_a_zenoh_thread(proc.pid, signal.SIGTERM)
        assert proc.wait(5) == 0
    finally:
        proc.kill()
        proc.wait(10)


STOPS = """
import os, random, signal, sys, threading, time
from tubecast.service.commands import signals

signals.POLL = 0.0005
current = [threading.Event()]
signals.on_stop_signals(lambda: current[0].set())
signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM])  # threads from here on block it
target = {}

def sleeper():  # stands in for a zenoh thread: the signal lands there
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGTERM])
    target["id"] = threading.get_ident()
    while True:
        time.sleep(100)

def sender():
    while True:
        time.sleep(random.uniform(0, 0.0015))
        signal.pthread_kill(target["id"], signal.SIGTERM)

threading.Thread(target=sleeper, daemon=True).start()
while "id" not in target:
    time.sleep(0.01)
threading.Thread(target=sender, daemon=True).start()
for n in range(int(sys.argv[1])):
    current[0] = threading.Event()
    signals.wait(current[0])
print("stopped", n + 1, "times", flush=True)
os._exit(0)
"""


def test_a_stop_signal_never_deadlocks_the_waiting_main_thread() -> None:
    """The handler ran on the main thread, possibly inside ``Event.wait`` holding the
    event's lock, and set that event: the main thread waited for itself (≈ 1 stop in 100
    with a 1 ms poll, 1 in 20,000 at 0.2 s). It now only enqueues for a relay thread."""
    proc = subprocess.run(
        [sys.executable, "-c", STOPS, "3000"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "stopped 3000 times" in proc.stdout, proc.stderr


def test_a_client_refuses_an_unusable_timeout_and_keeps_its_callers_config() -> None:
    """``timeout=inf`` passed, then every query failed inside zenoh; a ``zenoh.Config``
    handed to ``zenoh_config`` was edited in place, so a second client reused the first
    one's endpoints."""
    import json
    import math

    import pytest
    import zenoh

    from tubecast.client import Client, zenoh_config

    for bad in (math.inf, 1e300, 0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="expected a timeout in"):
            Client(timeout=bad)
    mine = zenoh.Config()
    zenoh_config(mode="client", connect=["tcp/127.0.0.1:7999"], config=mine)
    assert json.loads(mine.get_json("connect/endpoints")) == []


def test_a_client_with_no_service_says_no_replica_within_its_budget() -> None:
    """It slept its backoff after the last try too, past its deadline, and then called the
    silence a ``Timeout``."""
    import pytest

    from tests.conftest import free_port
    from tubecast.client import Client
    from tubecast.client import trajectories as tr
    from tubecast.schemas import CheckRequest, NoReplica

    request = CheckRequest(trajectories=[tr.straight(0, 1, (0, 0), (1, 0))], safety_distance=1)
    with Client(listen=[f"tcp/127.0.0.1:{free_port()}"], timeout=0.05, retries=0) as c:
        with pytest.raises(NoReplica):
            c.check(request)


def test_status_shows_each_pool_calibrated_or_cold_with_its_coverage() -> None:
    import numpy as np

    from tests.unit.test_calibration import _fleet, _observe
    from tubecast.schemas import Observation, PoolStatus, Status
    from tubecast.service import Predictor
    from tubecast.service.commands.queries import pools_table

    pred = Predictor()
    _observe(
        pred, _fleet(np.random.default_rng(5), 12, 30.0), noise=0.09, rng=np.random.default_rng(6)
    )
    for i in range(40):  # a second pool, seen too briefly to calibrate
        t = i * 0.1
        pred.observe(
            Observation(obstacle="p", t=t, position=(t, 0), velocity=(1, 0), category="walker")
        )
    pred.calibrate()
    pools = [PoolStatus.model_validate(p) for p in pred.pools()]
    st = Status(
        version="x", replica="r1", obstacles=13, uptime_s=1.0, calibration="online", pools=pools
    )
    table = pools_table(st).splitlines()
    assert table[0] == "calibration pools of replica r1 (online):"
    assert table[1].split()[:3] == ["pool", "calibrated", "samples"]
    default, walker = table[2].split(), table[3].split()
    warm = pools[0]
    assert default[:3] == ["default", "yes", str(warm.samples)]
    cx, cy = warm.coverage["1"]
    assert f"{100 * cx:.1f}/{100 * cy:.1f}" in default
    assert f"{warm.noise_scale[0]:.3g}/{warm.noise_scale[1]:.3g}" == default[-1]
    assert walker[:3] == ["walker", "no", "(cold)"] and walker.count("-") == 4
