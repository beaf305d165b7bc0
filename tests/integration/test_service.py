"""The service over real zenoh on loopback, started as a subprocess (docs/protocol.md,
docs/api.md, docs/cli.md)."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from tests.conftest import stop, wait_for, wait_line
from tests.data import paper_intention as intention
from tests.integration.conftest import Service, tubecast_exe
from tubecast.client import Client
from tubecast.schemas import (
    BernsteinTrajectory,
    CheckRequest,
    CheckResult,
    Error,
    IngestReply,
    IngestRequest,
    InsufficientData,
    InvalidRequest,
    Observation,
    Tube,
    UnknownObstacle,
    WaypointsTrajectory,
    codec,
)
from tubecast.service import Predictor
from tubecast.service.commands.cpu_latency import CPU_LATENCY_DEVICE
from tubecast.service.metrics import CHECK_STAGES


def window(name: str, epoch: float = 0.0, n: int = 10, speed: float = 10.0) -> list[Observation]:
    return [
        Observation(
            obstacle=name,
            t=epoch + t,
            position=(speed * t, 3.5),
            velocity=(speed / 3, 0.0),
            position_variance=(0.25, 0.01),
            velocity_variance=(0.25, 0.01),
        )
        for t in np.linspace(0.0, 1.0, n)
    ]


def candidates() -> list:
    return [
        WaypointsTrajectory(name="constant", t=[1.0, 4.0], position=[[0.0, 0.0], [40.0, 0.0]]),
        BernsteinTrajectory(
            name="slow", t0=1.0, t1=4.0, control_points=[[0, 0], [5, 0], [10, -1], [12, -1]]
        ),
    ]


def client(svc: Service, **kw) -> Client:
    c = Client(connect=[svc.endpoint], **{"timeout": 3.0, **kw})
    wait_for(lambda: bool(c.replicas), what="the replica's liveliness token")
    return c


def feed(target, names=("car", "bus")) -> None:
    for name in names:
        target.ingest(
            IngestRequest(
                observations=window(name, speed=10 + len(name)), intentions=[intention(name)]
            )
        )


@pytest.mark.parametrize("encoding", [codec.MSGPACK, codec.JSON])
def test_wire_results_equal_in_process(service: Service, encoding: str) -> None:
    local = Predictor()
    feed(local)
    with client(service, encoding=encoding) as c:
        feed(c)
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0, include_tubes=True)
        remote = c.check(req)
        assert remote == CheckResult.model_validate(local.check(req).model_dump())
        assert c.tube("car", until=6.0) == Tube.model_validate(local.tube("car", 6.0).model_dump())
        assert not remote.results[0].safe
        # numpy scalars, as a planner has them (their numpy 2 repr was sent as the value)
        for until, kappa in ((np.float64(6.0), np.float32(2.0)), (np.int64(6), np.int64(2))):
            assert c.tube("car", until=until, kappa=kappa) == c.tube("car", until=6.0)


def test_put_ingest_and_ack_ingest_give_the_same_tubes(service: Service) -> None:
    local = Predictor()
    with client(service) as c:
        c.observe(window("put-car"))
        c.set_intention(intention("put-car"))
        c.ingest(IngestRequest(observations=window("ack-car"), intentions=[intention("ack-car")]))
        local.observe(window("ref"))
        local.set_intention(intention("ref"))
        wait_for(lambda: _version(c, "put-car") == 11, what="puts to arrive")
        ref = local.tube("ref", until=5.0)
        for name in ("put-car", "ack-car"):
            got = c.tube(name, until=5.0)
            assert (got.breakpoints, got.mean_x, got.var_y) == (
                ref.breakpoints,
                ref.mean_x,
                ref.var_y,
            )
        c.clear_intention("put-car")
        wait_for(lambda: c.tube("put-car").intention_time is None, what="the delete to arrive")


def _version(c: Client, name: str) -> int:
    try:
        return c.tube(name).version
    except UnknownObstacle:
        return -1


def test_foreign_plain_puts_work(service: Service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    key = "tubecast/@v1/obstacles/foreign/observation"
    with client(service) as c:
        for obs in window("foreign"):
            s.put(key, codec.encode(obs, codec.JSON), encoding=zenoh.Encoding.APPLICATION_JSON)
        wait_for(lambda: _version(c, "foreign") == 10, what="plain puts")
        s.put(key, b"\x00garbage")  # counted and dropped, never fatal
        stale = Observation(t=0.5, position=(1.0, 1.0), velocity=(0.0, 0.0))
        s.put(key, codec.encode(stale))  # older than the newest: rejected
        s.put(key, codec.encode(window("foreign")[-1]))  # a duplicate: ignored
        wait_for(
            lambda: c.status()[0].counters.get("observations.duplicate", 0) >= 1,
            what="the duplicate to be counted",
        )
        assert c.status()[0].counters["observations.rejected"] == 2
        assert _version(c, "foreign") == 10


@pytest.mark.parametrize("encoding", [codec.MSGPACK, codec.JSON])
def test_bad_items_of_a_batch_are_rejected_alone(
    service: Service, open_session, encoding: str
) -> None:
    """One bad item rejects itself (with its index), not the batch: the rest is stored."""
    s = open_session(connect=[service.endpoint])
    name = f"batch-{encoding.split('/')[1]}"
    items = [o.model_dump(mode="json", exclude_none=True) for o in window(name, n=6)]
    items[2]["obstacle"] = "bad id!"  # fails the schema
    del items[3]["obstacle"]  # valid alone, but names no obstacle: the store refuses it
    items[4]["position"] = [1.0]  # fails the schema
    intentions = [{"obstacle": name, "t": 9.0}, intention(name).model_dump(mode="json")]
    payload = codec.dumps({"observations": items, "intentions": intentions}, encoding)
    mime = zenoh.Encoding(encoding)
    (reply,) = s.get("tubecast/@v1/ingest", payload=payload, encoding=mime, timeout=10.0)
    got = codec.decode(IngestReply, reply.ok.payload.to_bytes(), encoding)
    assert got.accepted == 4
    assert [(r.item, r.index, r.code) for r in got.rejected] == [  # the usual order
        ("observations", 2, "invalid_request"),
        ("observations", 3, "invalid_request"),
        ("observations", 4, "invalid_request"),
        ("intentions", 0, "invalid_request"),
    ]
    assert "pattern" in got.rejected[0].message and "obstacle" in got.rejected[1].message
    with client(service) as c:
        assert c.tube(name).window == 3 and c.tube(name).intention_time is not None
    # an envelope that is wrong is still one error, and nothing of it is stored
    bad = codec.dumps({"observations": {"not": "a list"}, "intentions": intentions}, encoding)
    (reply,) = s.get("tubecast/@v1/ingest", payload=bad, encoding=mime, timeout=10.0)
    assert codec.decode(Error, reply.err.payload.to_bytes(), encoding).code == "invalid_request"
    # over the cap (10,000 a list) is one error before any item is judged: nothing stored
    many = [items[0]] * 10_000 + [{}]
    over = codec.dumps({"observations": many}, encoding)
    (reply,) = s.get("tubecast/@v1/ingest", payload=over, encoding=mime, timeout=10.0)
    error = codec.decode(Error, reply.err.payload.to_bytes(), encoding)
    assert error.code == "invalid_request" and "10000" in error.message
    # a put of a list: the bad item is dropped, its neighbours are not
    key = f"tubecast/@v1/obstacles/{name}-put/observation"
    later = [o.model_dump(mode="json", exclude_none=True) for o in window(f"{name}-put", n=6)]
    later[1]["velocity"] = "fast"
    s.put(key, codec.dumps(later, encoding), encoding=mime)
    with client(service) as c:
        wait_for(lambda: _version(c, f"{name}-put") == 5, what="the put's good items")


def test_many_agents_concurrently(service: Service) -> None:
    local = Predictor()
    feed(local)
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    expected = CheckResult.model_validate(local.check(req).model_dump())
    failures: list[BaseException] = []
    with client(service) as c:
        feed(c)

        def agent() -> None:
            try:
                for _ in range(100):
                    assert c.check(req) == expected
            except BaseException as e:  # collected for the main thread
                failures.append(e)

        threads = [threading.Thread(target=agent) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not failures, failures[:3]
        # the reply stage is timed once zenoh has the reply, so the caller may be first
        wait_for(
            lambda: c.status()[0].stages_ms.get("reply", {}).get("n") == 800,
            what="the last reply's timing",
        )
        st = c.status()[0]
    assert st.counters["checks"] == 800
    # every check timed in every stage; a check's service time covers its check stage
    assert set(st.stages_ms) == set(CHECK_STAGES)
    assert st.latency_ms["n"] == 800 and all(s["n"] == 800 for s in st.stages_ms.values())
    assert st.latency_ms["p50"] >= st.stages_ms["check"]["p50"] > 0
    for s in [st.latency_ms, *st.stages_ms.values()]:
        assert 0 <= s["p50"] <= s["p95"] <= s["p99"] <= s["max"]


def test_every_error_code_is_reachable(service: Service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        feed(c, ["car"])
        c.set_intention(intention("only-intent"))
        wait_for(lambda: _known(c, "only-intent"), what="the intention put")
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
        with pytest.raises(UnknownObstacle, match="ghost"):
            c.check(req.model_copy(update={"obstacles": ["car", "ghost"]}))
        with pytest.raises(InsufficientData):
            c.check(req.model_copy(update={"obstacles": ["only-intent"]}))
        with pytest.raises(UnknownObstacle):
            c.tube("nobody")
        with pytest.raises(InvalidRequest, match="until"):
            c.tube("car", until=0.5)
    # none of these is the tube at some κ the caller did not mean
    for params, says in [
        ("kapa=3", "'kapa'"),
        ("kappa=3;kappa=500", "'kappa' given twice"),
        ("kappa", "kappa: expected a number"),
        ("kappa=", "kappa: expected a number"),
        ("encoding=xml", "encoding: expected"),
    ]:
        (bad,) = s.get(f"tubecast/@v1/obstacles/car/tube?{params}", timeout=5.0)
        assert bad.err is not None, params
        assert says in codec.decode(Error, bad.err.payload.to_bytes()).message, params
    (good,) = s.get("tubecast/@v1/obstacles/car/tube?kappa=3;encoding=msgpack", timeout=5.0)
    assert codec.decode(Tube, good.ok.payload.to_bytes()).kappa == 3.0
    codes_seen = {}
    for key, payload in [
        ("tubecast/@v1/check", b"\xc1"),
        ("tubecast/@v1/check", codec.dumps({"trajectories": [], "safety_distance": 1})),
        ("tubecast/@v1/check", b"0" * (codec.MAX_PAYLOAD_BYTES + 10)),
        ("tubecast/@v2/check", codec.dumps({})),
        ("tubecast/@v1/ingest", None),
    ]:
        replies = list(s.get(key, payload=payload, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None, key
        err = codec.decode(Error, replies[0].err.payload.to_bytes())
        codes_seen.setdefault(err.code, err.message)
    assert set(codes_seen) == {"invalid_request", "too_large", "unsupported_version"}, codes_seen
    with client(service) as c:  # still serving after all that
        assert c.tube("car").obstacle == "car"


def test_every_query_refuses_parameters_it_does_not_take(service: Service, open_session) -> None:
    """A check's ``?kappa=3`` was ignored (a verdict at κ = 2), as was anything given to
    ingest, status or state: each is ``invalid_request`` now, nothing stored, and the
    parameters a query does take still work."""
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        feed(c, ["car"])
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0, obstacles=["car"])
        version = c.tube("car").version
    check, ingest = codec.encode(req), codec.encode(IngestRequest(observations=[]))
    for key, payload, params, says in [
        ("check", check, "kappa=3", "'kappa' unknown: check takes none"),
        ("check", check, "encoding=json", "'encoding' unknown"),
        ("ingest", ingest, "replicas=1", "'replicas' unknown: ingest takes none"),
        ("status", None, "encoding=xml", "encoding: expected"),
        ("status", None, "verbose", "'verbose' unknown: expected encoding"),
        ("state", None, "encoding=json;encoding=json", "'encoding' given twice"),
        ("obstacles/car/tube", None, "until=1_000", "until: expected a number"),
        ("obstacles/car/tube", None, "kappa= 2", "kappa: expected a number"),
    ]:
        (bad,) = s.get(f"tubecast/@v1/{key}?{params}", payload=payload, timeout=5.0)
        assert bad.err is not None, (key, params)
        err = codec.decode(Error, bad.err.payload.to_bytes(), codec.media_type(bad.err.encoding))
        assert err.code == "invalid_request" and says in err.message, (key, params, err)
    for key in ("tubecast/@v2/obstacles/car/tube?kappa=3", "tubecast/@v0/status?encoding=json"):
        (other,) = s.get(key, timeout=5.0)  # the version is what a newer client must learn
        assert other.err is not None
        err = codec.decode(
            Error, other.err.payload.to_bytes(), codec.media_type(other.err.encoding)
        )
        assert err.code == "unsupported_version", (key, err)
    for key, params in [("check", "_time=[..]"), ("status", "encoding=json"), ("state", "")]:
        payload = check if key == "check" else None
        (good,) = s.get(f"tubecast/@v1/{key}?{params}", payload=payload, timeout=5.0)
        assert good.ok is not None, (key, params, good.err and good.err.payload.to_bytes())
    with client(service) as c:
        assert c.tube("car").version == version  # the refused ingest stored nothing
        assert c.check(req).results[0].obstacles[0].kappa == 2.0


def _known(c: Client, name: str) -> bool:
    try:
        c.tube(name)
    except InsufficientData:
        return True
    except UnknownObstacle:
        return False
    return True


def test_json_error_replies_mirror_the_request(service: Service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    replies = list(
        s.get(
            "tubecast/@v1/check",
            payload=b"{not json",
            encoding=zenoh.Encoding.APPLICATION_JSON,
            timeout=5.0,
        )
    )
    err = replies[0].err
    assert str(err.encoding).startswith("application/json")
    assert codec.decode(Error, err.payload.to_bytes(), codec.JSON).code == "invalid_request"


def test_sigterm_exits_cleanly(service: Service) -> None:
    with client(service) as c:
        feed(c, ["car"])
    start = time.monotonic()
    assert service.stop(signal.SIGTERM) == 0
    assert time.monotonic() - start < 5.0
    assert "stopped replica" in service.log.read_text()


def test_two_replicas_survive_a_kill(spawn) -> None:
    a = spawn()
    b = spawn("--connect", a.endpoint)
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    with Client(connect=[a.endpoint, b.endpoint], timeout=2.0) as c:
        wait_for(lambda: len(c.replicas) == 2, what="both replicas")
        feed(c)
        wait_for(
            lambda: all(st.obstacles == 2 for st in c.status()) and len(c.status()) == 2,
            what="both replicas to hold the data",
        )
        seen = set()
        for _ in range(20):
            r = c.check(req)
            assert not r.results[0].safe
        for st in c.status():
            seen.add(st.replica)
            assert st.counters.get("checks", 0) > 0, "client-side balancing spreads checks"
        assert seen == {a.zid, b.zid}
        # SIGKILL one replica while four agent threads keep checking
        failures: list[BaseException] = []
        done = [0]
        stop = threading.Event()

        def agent() -> None:
            while not stop.is_set():
                try:
                    assert not c.check(req).results[0].safe
                    done[0] += 1
                except BaseException as e:  # collected for the main thread
                    failures.append(e)

        threads = [threading.Thread(target=agent) for _ in range(4)]
        for t in threads:
            t.start()
        wait_for(lambda: done[0] >= 20, what="load before the kill")
        a.process.kill()
        at_kill = done[0]
        wait_for(lambda: done[0] >= at_kill + 40, timeout=30.0, what="load after the kill")
        stop.set()
        for t in threads:
            t.join(30)
        assert not failures, failures[:3]
        wait_for(lambda: c.replicas == [b.zid], what="the dead replica's token to go")
        # published while a replica is down: the survivor has it
        before = c.tube("car").version
        c.observe(Observation(obstacle="car", t=1.05, position=(10.6, 3.5), velocity=(4.3, 0.0)))
        wait_for(lambda: c.tube("car").version == before + 1, what="the survivor to get it")


def test_check_and_status_commands(service: Service, tmp_path) -> None:
    import json
    import subprocess

    from tests.integration.conftest import tubecast_exe

    with client(service) as c:
        feed(c, ["car"])
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    path = tmp_path / "req.json"
    path.write_text(req.model_dump_json())
    done = subprocess.run(
        [*tubecast_exe(), "check", str(path), "--connect", service.endpoint],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    result = CheckResult.model_validate_json(done.stdout)
    assert [r.safe for r in result.results] == [False, True]
    done = subprocess.run(
        [*tubecast_exe(), "check", "-", "--connect", service.endpoint],
        input=req.model_copy(update={"obstacles": ["ghost"]}).model_dump_json(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1 and "unknown_obstacle" in done.stderr
    done = subprocess.run(
        [*tubecast_exe(), "status", "--wait", "--connect", service.endpoint],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    (st,) = json.loads(done.stdout)
    assert st["replica"] == service.zid and st["obstacles"] == 1


def test_the_example_files_through_the_command_line(service: Service) -> None:
    """README: ``tubecast ingest docs/examples/ingest.json`` then ``tubecast check
    docs/examples/check.json``: going straight collides, waiting aside is safe."""
    import json

    examples = Path(__file__).parents[2] / "docs" / "examples"

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        cmd = [*tubecast_exe(), *args, "--connect", service.endpoint]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    done = run("ingest", str(examples / "ingest.json"))
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == {"accepted": 11, "duplicates": 0, "rejected": []}
    again = run("ingest", str(examples / "ingest.json"))  # a retry: duplicates are no-ops
    assert again.returncode == 0
    assert json.loads(again.stdout) == {"accepted": 11, "duplicates": 10, "rejected": []}
    stale = {"obstacle": "car-7", "t": 0.05, "position": [1, 1], "velocity": [0, 0]}
    cmd = [*tubecast_exe(), "ingest", "-", "--connect", service.endpoint]
    late = subprocess.run(
        cmd,
        input=json.dumps({"observations": [stale]}),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert late.returncode == 1 and json.loads(late.stdout)["rejected"][0]["index"] == 0
    with client(service) as c:  # counted by kind: 10 observations, twice, and the intention
        counters = c.status()[0].counters
    assert counters["observations.accepted"] == 10
    assert counters["observations.duplicate"] == 10
    assert counters["observations.rejected"] == 1
    assert counters["intentions.accepted"] == 2
    done = run("check", str(examples / "check.json"))
    assert done.returncode == 0, done.stderr
    result = CheckResult.model_validate_json(done.stdout)
    assert [(r.trajectory, r.safe) for r in result.results] == [
        ("straight", False),
        ("wait-aside", True),
    ]


def test_commands_fail_with_a_message_not_a_traceback(service: Service) -> None:
    """A busy port, a service nobody runs, a bad obstacle id: each is one line and an exit code."""
    from tests.conftest import free_port

    busy = subprocess.run(
        [*tubecast_exe(), "serve", "--listen", service.endpoint],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert busy.returncode == 1, busy.stderr
    assert "tubecast serve: zenoh:" in busy.stderr and "Traceback" not in busy.stderr
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    nobody = subprocess.run(
        [*tubecast_exe(), "check", "-", "--connect", nowhere],
        input=CheckRequest(trajectories=candidates(), safety_distance=2.0).model_dump_json(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert nobody.returncode == 1
    assert "tubecast check: NoReplica:" in nobody.stderr or "Timeout:" in nobody.stderr
    assert "internal" not in nobody.stderr  # nothing was decided by any service
    assert nowhere in nobody.stderr  # where it looked, not just the key
    with client(service) as c, pytest.raises(InvalidRequest, match="obstacle id"):
        c.tube("no such")
    assert service.process.poll() is None


def test_status_self_finds_this_replica_from_the_serve_environment(
    spawn, tmp_path, monkeypatch
) -> None:
    """The container health check: ``status --self`` with serve's environment only."""
    import json

    zid_file = tmp_path / "zid"
    monkeypatch.setenv("TUBECAST_ZID_FILE", str(zid_file))
    monkeypatch.setenv("TUBECAST_NAMESPACE", "fleet-b")
    svc = spawn()
    assert zid_file.read_text().strip() == svc.zid
    monkeypatch.setenv("TUBECAST_LISTEN", svc.endpoint)

    def status(*args: str) -> subprocess.CompletedProcess[str]:
        cmd = [*tubecast_exe(), "status", "--self", "--timeout", "5", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)

    done = status()
    assert done.returncode == 0, done.stderr
    assert [s["replica"] for s in json.loads(done.stdout)] == [svc.zid]
    elsewhere = status("--namespace", "tubecast", "--timeout", "1")
    assert elsewhere.returncode == 1 and "no service answered" in elsewhere.stderr
    assert svc.stop() == 0
    assert not zid_file.exists()  # a stale id would vouch for whatever replica comes next


def test_serve_loads_a_fitted_class_and_refits_online(spawn, tmp_path) -> None:
    """``--hyper FILE`` sets the service's θ and the calibration's starting noise scale;
    ``--hyper-mode fitted`` refits in the background."""
    from tubecast.service import CalibrationConfig, PredictorConfig, StoreConfig
    from tubecast.service.core.hyper import Hyper
    from tubecast.service.recording_fit import load_hyper, save_hyper

    path = tmp_path / "class.json"
    save_hyper(Hyper.same(2.0, 2.0, 3.0), path, {"noise_scale": [4.0, 0.5]})
    fixed = spawn("--hyper", str(path))
    fitted = spawn("--hyper", str(path), "--hyper-mode", "fitted")
    local = Predictor(
        PredictorConfig(
            store=StoreConfig(hyper=load_hyper(path)),
            calibration_settings=CalibrationConfig(seed_noise=(4.0, 0.5)),
        )
    )
    local.observe(window("car"))
    unseeded = Predictor(PredictorConfig(store=StoreConfig(hyper=load_hyper(path))))
    unseeded.observe(window("car"))
    with client(fixed) as a, client(fitted) as b:
        a.ingest(IngestRequest(observations=window("car")))
        b.ingest(IngestRequest(observations=window("car")))
        want = local.tube("car", until=3.0)
        np.testing.assert_allclose(a.tube("car", until=3.0).var_x, want.var_x, rtol=1e-12)
        assert not np.allclose(unseeded.tube("car", until=3.0).var_x, want.var_x, rtol=1e-3)
        wait_for(lambda: b.status()[0].counters.get("fits", 0) >= 1, what="a background fit")
        local.fit_hyper("car")
        refit = b.tube("car", until=3.0)
        np.testing.assert_allclose(refit.var_x, local.tube("car", until=3.0).var_x, rtol=1e-6)
        assert not np.allclose(refit.var_x, want.var_x, rtol=1e-3)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    done = subprocess.run(
        [*tubecast_exe(), "serve", "--hyper", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode != 0 and "--hyper" in done.stderr


def test_fields_no_message_defines_are_named_not_silently_defaulted(
    service: Service, open_session
) -> None:
    """A client in any language that misspells an optional field is told which fields the
    service ignored: in the check's and the ingest's replies, and, for puts (no reply), in
    the counters; the Python client warns before it sends."""
    s = open_session(connect=[service.endpoint])
    obs = window("car")[0].model_dump(mode="json", exclude_none=True)
    good = window("car")[1].model_dump(mode="json", exclude_none=True)
    typo = {**good, "position_varience": [25, 25]}
    bad = {**good, "t": "soon"}
    (reply,) = s.get(
        "tubecast/@v1/ingest",
        payload=codec.dumps({"observations": [obs, bad, typo], "source": "lidar"}),
        timeout=5.0,
    )
    ingested = codec.decode(IngestReply, reply.ok.payload.to_bytes())
    # the index is the request's own, past the rejected item (the item-by-item path)
    assert ingested.ignored == ["source", "observations.2.position_varience"]
    assert [r.index for r in ingested.rejected] == [1]
    wire = CheckRequest(trajectories=candidates(), safety_distance=2.0).model_dump(
        mode="json", exclude_none=True
    )
    for enc in (codec.MSGPACK, codec.JSON):
        (reply,) = s.get(
            "tubecast/@v1/check",
            payload=codec.dumps({**wire, "kapa": 3}, enc),
            encoding=enc,
            timeout=5.0,
        )
        result = codec.decode(CheckResult, reply.ok.payload.to_bytes(), enc)
        assert result.ignored == ["kapa"], enc
        assert {o.kappa for r in result.results for o in r.obstacles} == {2.0}
    later = {**good, "t": 0.5, "headding": 0.3}
    s.put("tubecast/@v1/obstacles/car/observation", codec.dumps(later))
    with client(service) as c:
        wait_for(
            lambda: c.status()[0].counters.get("observations.ignored_fields") == 1,
            what="the put's ignored field counted",
        )
        with pytest.warns(UserWarning, match="kapa not part of the message"):
            c.check(CheckRequest.model_validate({**wire, "kapa": 3}))


def test_serve_prior_mean_window_tracks_far_obstacles(spawn, tmp_path) -> None:
    """``--prior-mean window``: the tube of an obstacle seen at a UTM northing is where it
    was seen (the service's Status says which prior it uses); a bad value stops ``serve``."""
    from tubecast.service import PredictorConfig, StoreConfig

    svc = spawn("--prior-mean", "window")
    far = [
        Observation(
            obstacle="car", t=1.7e9 + 0.1 * k, position=(4.5e5 + k, 5.2e6), velocity=(10, 0)
        )
        for k in range(2)
    ]
    local = Predictor(PredictorConfig(store=StoreConfig(prior_mean="window")))
    local.observe(far)
    with client(svc) as c:
        assert c.status()[0].prior_mean == "window"
        c.ingest(IngestRequest(observations=far))
        got, want = c.tube("car"), local.tube("car")
        np.testing.assert_allclose(got.mean_y, want.mean_y, rtol=1e-12)
        assert abs(got.mean_y[-1][1] - 5.2e6) < 1e-3  # at t_b, where the car was seen
    done = _serve_with(tmp_path, TUBECAST_PRIOR_MEAN="first")
    assert done.returncode != 0 and "prior mean" in done.stderr


def test_serve_calibrates_online_by_default_and_says_so(spawn, tmp_path) -> None:
    """A default replica reports online calibration, the window prior mean and, once a
    category has been observed, its pool (cold until it has scored enough); a tube says
    which pool made it. ``--calibration off`` reports no pools; a bad value stops serve."""
    svc, off = spawn(), spawn("--calibration", "off", "--prior-mean", "zero")
    track = [
        Observation(
            obstacle="ped", t=0.1 * k, position=(k * 0.1, 0.0), velocity=(1.0, 0.0),
            category="pedestrian",
        )
        for k in range(50)
    ]  # fmt: skip
    with client(svc) as c, client(off) as d:
        c.ingest(IngestRequest(observations=track))
        d.ingest(IngestRequest(observations=track))
        (st,) = c.status()
        assert (st.calibration, st.prior_mean) == ("online", "window")
        wait_for(lambda: bool(c.status()[0].pools), what="the pedestrian pool")
        (pool,) = c.status()[0].pools
        assert pool.pool == "pedestrian" and not pool.calibrated and pool.version == 0
        assert pool.theta["x"]["theta_f"] == 10.0  # the configured θ: a cold start
        tube = c.tube("ped")
        assert tube.calibration is not None
        assert (tube.calibration.pool, tube.calibration.calibrated) == ("pedestrian", False)
        (st,) = d.status()
        assert (st.calibration, st.prior_mean, st.pools) == ("off", "zero", [])
        assert d.tube("ped").calibration is None
    done = _serve_with(tmp_path, TUBECAST_CALIBRATION="sometimes")
    assert done.returncode != 0 and "calibration must be online or off" in done.stderr


def _serve_with(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    """``tubecast serve`` with these environment settings (for ones that stop it at once)."""
    return subprocess.run(
        [*tubecast_exe(), "serve"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env={**os.environ, **env},
    )


def _cpu_latency_now() -> int:
    with open(CPU_LATENCY_DEVICE, "rb") as f:  # reads the limit in force, µs
        return struct.unpack("=i", f.read(4))[0]


@pytest.mark.skipif(
    not os.access(CPU_LATENCY_DEVICE, os.R_OK | os.W_OK), reason="no PM QoS device to hold"
)
def test_cpu_latency_is_held_while_serving_and_released_after(spawn) -> None:
    """(Sets the machine's wake-up limit to 7 µs for the service's few seconds.)"""
    before = _cpu_latency_now()
    if before <= 7:
        pytest.skip(f"something else holds the CPU latency at {before} µs")
    svc = spawn("--cpu-latency", "7")
    assert _cpu_latency_now() == 7
    assert "holding the CPUs' wake-up latency at ≤ 7 µs" in svc.log.read_text()
    assert svc.stop(signal.SIGTERM) == 0
    assert _cpu_latency_now() == before


@pytest.mark.parametrize("value", ["-1", str(2**31), "fast"])
def test_cpu_latency_rejects_a_bad_limit_before_starting(tmp_path, value: str) -> None:
    done = _serve_with(tmp_path, TUBECAST_CPU_LATENCY=value)
    assert done.returncode != 0
    assert "tubecast serve: TUBECAST_CPU_LATENCY: expected" in done.stderr
    assert repr(value) in done.stderr or value in done.stderr


def test_cpu_latency_opens_only_an_existing_character_device(tmp_path) -> None:
    from tubecast.service.commands.cpu_latency import hold_cpu_latency

    missing = tmp_path / "cpu_dma_latency"
    with pytest.raises(FileNotFoundError):
        hold_cpu_latency(0, device=str(missing))
    assert not missing.exists()  # not created
    missing.write_bytes(b"")
    with pytest.raises(OSError, match="not a character device"):
        hold_cpu_latency(0, device=str(missing))
    assert missing.read_bytes() == b""


def test_the_readme_python_example_runs_as_written(service: Service) -> None:
    """The README's Client example, verbatim but for the port, and its in-process twin."""
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    start = readme.index("```python\nfrom tubecast.client import Client") + len("```python\n")
    code = readme[start : readme.index("```", start)]
    assert 'connect=["tcp/127.0.0.1:7447"]' in code
    code = code.replace("tcp/127.0.0.1:7447", service.endpoint)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    safe, first = done.stdout.split()
    assert safe == "False" and 1.0 < float(first) < 4.0
    # the README's "same in process" line gives the same answer
    scope: dict[str, object] = {}
    exec(code.split("with Client(")[0], scope)  # the track and the request
    from tubecast.service import Predictor

    p = Predictor()
    p.observe(scope["track"])
    local = p.check(scope["request"]).results[0]
    assert (str(local.safe), repr(local.first_collision)) == (safe, first)


def test_only_tubes_answer_wildcard_queries(service: Service, open_session) -> None:
    """A wildcard query is answered only where the queryable's key includes it: tubes by
    ``obstacles/*/tube`` (docs/protocol.md#keys), nothing by ``tubecast/@v1/**``, so an ACL
    written for the key expressions cannot be walked around."""
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        feed(c, ["car"])
    payload = codec.encode(CheckRequest(trajectories=candidates(), safety_distance=2.0))
    expected = {
        "tubecast/@v1/obstacles/*/tube": ["tubecast/@v1/obstacles/car/tube"],
        "tubecast/@v1/obstacles/c$*/tube": ["tubecast/@v1/obstacles/car/tube"],
        "tubecast/@v1/**": [],
        "tubecast/@v1/obstacles/**": [],
        "tubecast/@v1/*": [],
        "tubecast/@v1/replicas/**": [],
        "tubecast/@v1/*/check": [],
    }
    for key, tubes in expected.items():
        replies = list(s.get(key, payload=payload, timeout=5.0))
        assert sorted(str(r.ok.key_expr) for r in replies if r.ok is not None) == tubes, key
        errors = [codec.decode(Error, r.err.payload.to_bytes()) for r in replies if r.err]
        assert all(e.code == "invalid_request" for e in errors), (key, errors)
        assert len(errors) == (key in ("tubecast/@v1/**", "tubecast/@v1/obstacles/**")), key
    with client(service) as c:
        assert c.status()[0].counters["queries.wildcard_ignored"] >= 5


def test_a_wildcard_tube_query_has_the_bound_of_a_check(service: Service, open_session) -> None:
    """A wildcard tube query had no bound: 10,000 obstacles took 2.3 s and 22 MB of the
    ingest lane; and the ``tubes`` counter missed its replies."""
    from tubecast.schemas.limits import MAX_OBSTACLES_PER_CHECK as cap

    s = open_session(connect=[service.endpoint])
    rows = [
        Observation(obstacle=f"o{i}", t=0.0, position=(float(i), 0.0), velocity=(1.0, 0.0))
        for i in range(cap + 1)
    ]
    with client(service) as c:
        assert c.ingest(IngestRequest(observations=rows)).accepted == cap + 1
        replies = list(s.get("tubecast/@v1/obstacles/*/tube", timeout=10.0))
        assert len(replies) == 1 and replies[0].err is not None
        error = codec.decode(Error, replies[0].err.payload.to_bytes())
        assert error.code == "too_large" and error.details == {"obstacles": cap + 1, "cap": cap}
        replies = list(s.get("tubecast/@v1/obstacles/o1$*/tube", timeout=10.0))
        assert len([r for r in replies if r.ok is not None]) == 1 + 10 + 100 + 1000  # o1, o1x…
        assert c.status()[0].counters["tubes"] == 1111


def test_a_wildcard_tube_query_says_why_a_match_has_no_tube(service: Service, open_session) -> None:
    """Each match gets its tube or its coded error, naming it: a match whose tube failed
    got no reply at all ("no such obstacle" looked like "until too early"), and when
    every match failed the one reply was ``unknown_obstacle`` for tracked obstacles."""
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        c.ingest(
            IngestRequest(
                observations=[
                    *window("w-early"),
                    *(o.model_copy(update={"t": o.t + 10}) for o in window("w-late")),
                ],
                intentions=[intention("w-intent")],
            )
        )

    def ask(selector: str) -> tuple[list[str], dict[str, Error]]:
        replies = list(s.get(selector, timeout=5.0))
        tubes = sorted(str(r.ok.key_expr).split("/")[-2] for r in replies if r.ok is not None)
        errs = [codec.decode(Error, r.err.payload.to_bytes()) for r in replies if r.err]
        return tubes, {e.details["obstacle"]: e for e in errs}

    tubes, errs = ask("tubecast/@v1/obstacles/w-$*/tube")
    assert tubes == ["w-early", "w-late"]
    assert set(errs) == {"w-intent"} and errs["w-intent"].code == "insufficient_data"
    assert errs["w-intent"].message.startswith("w-intent: ")
    tubes, errs = ask("tubecast/@v1/obstacles/w-$*/tube?until=2")  # before w-late's t_b
    assert tubes == ["w-early"] and set(errs) == {"w-intent", "w-late"}
    assert errs["w-late"].code == "invalid_request" and "until" in errs["w-late"].message
    tubes, errs = ask("tubecast/@v1/obstacles/w-l$*/tube?until=2")  # its one match fails
    assert tubes == [] and set(errs) == {"w-late"} and errs["w-late"].code == "invalid_request"
    (none,) = s.get("tubecast/@v1/obstacles/nobody-$*/tube", timeout=5.0)  # no match
    assert none.err is not None
    assert codec.decode(Error, none.err.payload.to_bytes()).code == "unknown_obstacle"


def test_an_intention_put_stamped_far_ahead_is_dropped_and_said(
    service: Service, open_session
) -> None:
    """A publisher's clock 10 minutes ahead: its intention put pinned the obstacle's
    intention, and an acknowledged ingest after it said "accepted" and changed nothing.
    Taken as sent on arrival (a first fix), its cache's replay to a replica starting later
    passed what had been acknowledged since. Such a put is dropped now, and said in Status
    and the log; a put a little ahead (under 1 s) still counts, as sent now. (From another
    session: zenoh's advanced subscriber delivers none of a source's samples stamped before
    one it delivered, so the skewed session is not heard again for its 10 minutes.)"""
    import datetime

    skewed, other = (open_session(connect=[service.endpoint]) for _ in range(2))
    key = "tubecast/@v1/obstacles/skew/intention"

    def put(t: float, lead: datetime.timedelta) -> None:
        s = skewed if lead > datetime.timedelta(seconds=1) else other
        now = s.new_timestamp()
        stamp = zenoh.Timestamp(now.get_time() + lead, now.get_id())
        s.put(key, codec.encode(intention("skew", t=t)), encoding=codec.MSGPACK, timestamp=stamp)

    with client(service) as c:
        c.ingest(IngestRequest(observations=window("skew")))
        (before,) = c.status()
        put(3.0, datetime.timedelta(minutes=10))
        put(3.5, datetime.timedelta(milliseconds=300))
        wait_for(lambda: c.tube("skew").intention_time == 3.5, what="the put 0.3 s ahead")
        reply = c.ingest(IngestRequest(intentions=[intention("skew", t=4.0)]))
        assert (reply.accepted, reply.rejected) == (1, [])
        assert c.tube("skew").intention_time == 4.0
        (after,) = c.status()
    for name, more in [
        ("intentions.clock_ahead", 1),
        ("intentions.rejected", 1),
        ("intentions.superseded", 0),
    ]:
        assert after.counters[name] - before.counters[name] == more, name
    assert "stamped 600.0 s ahead of this replica's clock" in service.log.read_text()


def test_a_config_files_endpoints_win_over_the_environment(tmp_path) -> None:
    """The image sets TUBECAST_LISTEN; a mounted config that listens elsewhere (tls/, say)
    must keep its endpoint, not be turned into the image's plain tcp one."""
    import json

    from tests.conftest import free_port

    mine, env_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    conf = tmp_path / "svc.json5"
    conf.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [mine]}}))
    log = tmp_path / "serve.log"
    proc = subprocess.Popen(
        [*tubecast_exe(), "serve", "--config", str(conf)],
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
        env={**os.environ, "TUBECAST_LISTEN": env_ep, "PYTHONUNBUFFERED": "1"},
    )
    try:
        wait_line(proc, "ready")
        text = log.read_text()
        assert f"TUBECAST_LISTEN ignored: {conf} sets listen/endpoints ['{mine}']" in text, text
        assert mine in text.split("ready:")[1], "the ready line names the endpoint in use"
        with Client(connect=[mine], timeout=3.0) as c:
            wait_for(lambda: bool(c.status()), what="the service on the config's endpoint")
        with Client(connect=[env_ep], timeout=0.5, retries=0) as c:
            assert c.status() == []
    finally:
        stop(proc)


def test_idle_obstacles_leave_soon_after_the_ttl(spawn) -> None:
    """The sweep runs every tenth of the TTL (at most 5 s): with --ttl 1 an idle obstacle is
    gone within about 1.1 s, not after the 5 s the sweep used to wait."""
    svc = spawn("--ttl", "1")
    with client(svc) as c:
        c.ingest(IngestRequest(observations=window("idle")))
        assert c.status()[0].obstacles == 1
        start = time.monotonic()
        wait_for(lambda: c.status()[0].obstacles == 0, timeout=3.0, what="the TTL eviction")
        assert time.monotonic() - start >= 0.5  # not at once: after about the TTL
        assert c.status()[0].counters["evictions.ttl"] == 1
