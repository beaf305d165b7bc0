"""TLS, mutual TLS, user/password and ACL through the zenoh config (docker/config/*.json5)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
import zenoh

from tests.conftest import free_port, stop, wait_for, wait_line
from tests.integration.conftest import tubecast_exe
from tests.integration.test_service import candidates, window
from tubecast.client import Client
from tubecast.schemas import (
    CheckRequest,
    IngestRequest,
    NoReplica,
    Observation,
    TubecastError,
    codec,
)

CONFIG = Path(__file__).resolve().parents[2] / "docker" / "config"


def json5(path: Path) -> dict:
    """Our example configs are JSON5 with // comments and trailing commas only."""
    text = re.sub(r"//[^\n]*", "", path.read_text())
    text = re.sub(r",(\s*[}\]])", r"\1", text)
    text = re.sub(r"([{,]\s*)([A-Za-z_][A-Za-z0-9_]*)\s*:", r'\1"\2":', text)
    return json.loads(text)


def write(tmp: Path, name: str, conf: dict) -> Path:
    path = tmp / name
    path.write_text(json.dumps(conf))
    return path


def cert(tmp: Path, name: str) -> None:
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost",
            "-addext",
            "basicConstraints=critical,CA:FALSE",
            "-keyout",
            str(tmp / f"{name}.key"),
            "-out",
            str(tmp / f"{name}.pem"),
        ],
        check=True,
        capture_output=True,
    )


def test_mutual_tls(spawn, tmp_path: Path, monkeypatch) -> None:
    for name in ("service", "client", "stranger"):
        cert(tmp_path, name)
    (tmp_path / "trusted.pem").write_text(
        (tmp_path / "service.pem").read_text() + (tmp_path / "client.pem").read_text()
    )
    port = free_port()
    ep = f"tls/localhost:{port}"
    conf = json5(CONFIG / "tls-service.json5")
    conf["listen"]["endpoints"] = [ep]
    tls = conf["transport"]["link"]["tls"]
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        tls[key] = str(tmp_path / tls[key])
    for key in ("connect_certificate", "connect_private_key"):
        tls[key] = str(tmp_path / tls[key])
    svc_conf = write(tmp_path, "svc.json5", conf)
    monkeypatch.setenv("TUBECAST_ZID_FILE", str(tmp_path / "zid"))
    monkeypatch.setenv("TUBECAST_CONFIG", str(svc_conf))  # as a container would run it
    svc = spawn("--config", str(svc_conf), listen=ep)
    # the health check finds this replica over TLS, with the replica's own certificate
    done = subprocess.run(
        [*tubecast_exe(), "status", "--self", "--timeout", "5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert [s["replica"] for s in json.loads(done.stdout)] == [svc.zid]
    monkeypatch.delenv("TUBECAST_CONFIG")

    def client_conf(pem: str | None) -> Path:
        c = json5(CONFIG / "tls-client.json5")
        c["connect"]["endpoints"] = [ep]
        t = c["transport"]["link"]["tls"]
        t["root_ca_certificate"] = str(tmp_path / "trusted.pem")
        if pem is None:
            del t["connect_certificate"], t["connect_private_key"], t["enable_mtls"]
        else:
            t["connect_certificate"] = str(tmp_path / f"{pem}.pem")
            t["connect_private_key"] = str(tmp_path / f"{pem}.key")
        return write(tmp_path, f"client-{pem}.json5", c)

    with Client(config=client_conf("client"), timeout=3.0) as c:
        wait_for(lambda: bool(c.replicas), what="the TLS service")
        c.ingest(IngestRequest(observations=window("car")))
        assert (
            not c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
            .results[0]
            .safe
        )
    for who in (None, "stranger"):  # no client certificate, or one the service does not trust
        with Client(config=client_conf(who), timeout=1.0, retries=0) as c:
            with pytest.raises(NoReplica):
                c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
    with Client(connect=[f"tcp/127.0.0.1:{port}"], timeout=1.0, retries=0) as c:  # no TLS
        with pytest.raises(TubecastError):
            c.status() or c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
    # a load test over TLS: its agents, feeder and probes take the config too (they ignored it)
    done = subprocess.run(
        [*tubecast_exe(), "loadtest", "--connect", ep, "--config", str(client_conf("client")),
         "--agents", "1", "--obstacles", "2", "--duration", "2", "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert report["errors"] == {} and report["checks"] > 0


def test_passwords_and_acl_roles(spawn, tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "users.txt").write_text("sensor:s3nsor\nagent:ag3nt\nreplica:change-me\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    conf = json5(CONFIG / "acl-service.json5")
    conf["listen"]["endpoints"] = [ep]
    conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(tmp_path / "users.txt")
    svc_conf = write(tmp_path, "svc.json5", conf)
    monkeypatch.setenv("TUBECAST_ZID_FILE", str(tmp_path / "zid"))
    monkeypatch.setenv("TUBECAST_CONFIG", str(svc_conf))
    svc = spawn("--config", str(svc_conf), listen=ep)
    done = subprocess.run(  # the health check logs in with the replica's own credentials
        [*tubecast_exe(), "status", "--self", "--timeout", "5"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0 and svc.zid in done.stdout, done.stderr
    monkeypatch.delenv("TUBECAST_CONFIG")
    monkeypatch.delenv("TUBECAST_ZID_FILE")

    def peer(user: str | None, password: str = "", at: str = ep) -> Path:
        return login(tmp_path, user, password, at)

    req = CheckRequest(trajectories=candidates(), safety_distance=2.0, obstacles=["car"])
    with (
        Client(config=peer("sensor", "s3nsor"), timeout=1.5, retries=0) as sensor,
        Client(config=peer("agent", "ag3nt"), timeout=3.0) as agent,
    ):
        wait_for(lambda: bool(agent.replicas), what="the service")
        _roles(sensor, agent, req)
        with pytest.raises(NoReplica):  # not even with a wildcard
            sensor.tube("car")
        wild = [r for r in sensor.session.get("tubecast/@v1/**", payload=b"", timeout=1.0)]
        assert not [r for r in wild if r.ok is not None], "a wildcard query read nothing"
        assert _version(agent, "car") == 10, "the agent's write was denied"
        more = IngestRequest(observations=window("car-2"))
        assert sensor.ingest(more).accepted == 10  # sensors may write, acknowledged too
        with Client(config=peer("agent", "ag3nt"), timeout=1.0, retries=0) as writer:
            with pytest.raises(NoReplica):  # agents may not, by ingest either
                writer.ingest(IngestRequest(observations=window("car-3")))
        assert _version(agent, "car-3") == -1
    # a second replica logs in to the first with its own credentials and syncs from it, while
    # an agent poses as a replica with a forged state: the ACL drops its replies
    ep2 = f"tcp/127.0.0.1:{free_port()}"
    conf["listen"]["endpoints"] = [ep2]
    conf["connect"] = {"endpoints": [ep]}
    with zenoh.open(zenoh.Config.from_file(str(peer("agent", "ag3nt")))) as impostor:
        (real,) = [r.ok for r in impostor.get("tubecast/@v1/state", timeout=5.0) if r.ok]
        forged = codec.loads(real.payload.to_bytes())
        forged["replica"], forged["obstacles"] = "impostor", {"ghost": forged["obstacles"]["car"]}

        def answer(query: zenoh.Query) -> None:
            with query:
                query.reply("tubecast/@v1/state", codec.dumps(forged))

        with impostor.declare_queryable("tubecast/@v1/state", answer):
            spawn("--config", str(write(tmp_path, "svc2.json5", conf)), listen=ep2)
            with Client(config=peer("agent", "ag3nt", at=ep2), timeout=3.0) as agent2:
                wait_for(lambda: bool(agent2.status()), what="the second replica")
                second = [s for s in agent2.status() if s.counters.get("sync.peers", 0) >= 1]
                assert second and second[0].counters["sync.peers"] == 1, agent2.status()
                assert second[0].obstacles == 2, "the forged state was not absorbed"
    for creds in ((None, ""), ("agent", "wrong")):
        with Client(config=peer(*creds), timeout=1.0, retries=0) as stranger:
            with pytest.raises(NoReplica):
                stranger.check(req)
            assert stranger.status() == []


def login(tmp: Path, user: str | None, password: str, at: str, mode: str = "peer") -> Path:
    """A config like ``acl-sensor.json5`` connecting to ``at`` as ``user`` (None: no login)."""
    c = json5(CONFIG / "acl-sensor.json5")
    c["mode"], c["connect"]["endpoints"] = mode, [at]
    if user is None:
        del c["transport"]
    else:
        c["transport"]["auth"]["usrpwd"] = {"user": user, "password": password}
    return write(tmp, f"{mode}-{user}-{password}-{at.rsplit(':', 1)[-1]}.json5", c)


def _roles(sensor: Client, agent: Client, req: CheckRequest) -> None:
    """Sensors write and may not query; agents query, and their write of "car" is dropped
    (the callers check it after their own steps: a dropped put has no reply)."""
    sensor.observe(window("car"))
    wait_for(lambda: _version(agent, "car") == 10, what="the sensor's observations")
    assert not agent.check(req).results[0].safe
    agent.observe(Observation(obstacle="car", t=2.0, position=(0, 0), velocity=(0, 0)))
    with pytest.raises(NoReplica):
        sensor.check(req)


def _version(c: Client, name: str) -> int:
    try:
        return c.tube(name).version
    except TubecastError:
        return -1


def test_the_router_and_the_replica_configs_carry_the_same_roles() -> None:
    """JSON5 has no includes: ``router-acl.json5`` repeats ``acl-service.json5``'s ACL, and
    a rule changed in one must change in the other."""
    router, replica = json5(CONFIG / "router-acl.json5"), json5(CONFIG / "acl-service.json5")
    assert router["access_control"] == replica["access_control"]


def test_a_router_applies_the_roles_to_the_replicas_behind_it(
    spawn, tmp_path: Path, monkeypatch
) -> None:
    """The compose layout (replicas in client mode behind a router) with
    ``router-acl.json5``: the router logs every session in and applies the roles, so the
    replicas' own ACL is not needed (behind a plain router it could not work)."""
    import os

    (tmp_path / "users.txt").write_text("sensor:s3nsor\nagent:ag3nt\nreplica:change-me\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    conf = json5(CONFIG / "router-acl.json5")
    conf["listen"]["endpoints"] = [ep]
    conf["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(tmp_path / "users.txt")
    router = subprocess.Popen(
        [*tubecast_exe(), "router", "--config", str(write(tmp_path, "router.json5", conf))],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        wait_line(router, "ready")
        own = write(tmp_path, "login.json5", json5(CONFIG / "replica-login.json5"))
        svc = spawn("--config", str(own), "--connect", ep, "--mode", "client")
        env = {  # the container's health check: the replica's login, where serve connects
            **os.environ,
            "TUBECAST_CONFIG": str(own),
            "TUBECAST_CONNECT": ep,
            "TUBECAST_MODE": "client",
            "TUBECAST_ZID_FILE": str(tmp_path / "zid"),
        }
        (tmp_path / "zid").write_text(svc.zid)
        done = subprocess.run(
            [*tubecast_exe(), "status", "--self", "--timeout", "5"],
            capture_output=True, text=True, timeout=60, env=env,
        )  # fmt: skip
        assert done.returncode == 0 and svc.zid in done.stdout, done.stderr

        def who(user: str | None, password: str = "") -> Path:
            return login(tmp_path, user, password, ep, mode="client")

        req = CheckRequest(trajectories=candidates(), safety_distance=2.0, obstacles=["car"])
        with (
            Client(config=who("sensor", "s3nsor"), timeout=1.5, retries=0) as sensor,
            Client(config=who("agent", "ag3nt"), timeout=3.0) as agent,
        ):
            wait_for(lambda: agent.replicas == [svc.zid], what="the replica behind the router")
            _roles(sensor, agent, req)
            with Client(config=who("agent", "ag3nt"), timeout=1.0, retries=0) as writer:
                with pytest.raises(NoReplica):  # nor agents write, by ingest either
                    writer.ingest(IngestRequest(observations=window("car-3")))
            assert _version(agent, "car") == 10, "the agent's write was denied"
        for creds in ((None, ""), ("agent", "wrong")):
            with Client(config=who(*creds), timeout=1.0, retries=0) as stranger:
                with pytest.raises(NoReplica):
                    stranger.check(req)
    finally:
        stop(router)
        if router.stdout is not None:
            router.stdout.close()
