"""Replicas and clients over their lifetime: restarts, resyncs, exits, bounded resources."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import free_port, signal_a_zenoh_thread, stop, wait_for, wait_line
from tests.integration.conftest import tubecast_exe
from tests.integration.test_service import candidates, feed
from tubecast.client import Client, zenoh_config
from tubecast.client.publishers import DeclarationBudget, PublisherLimits
from tubecast.schemas import (
    CheckRequest,
    IngestRequest,
    Observation,
    TransportError,
)


def test_a_replica_restarted_alone_syncs_once_a_peer_comes_back(spawn) -> None:
    """A restarted with nobody to sync from (B connects to A, not A to B) came back empty,
    said it was synced, and answered "safe" about obstacles it had never heard of."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = spawn(listen=ep)
    b = spawn("--connect", ep)
    with Client(connect=[b.endpoint], timeout=3.0) as c:
        wait_for(lambda: len(c.replicas) == 2, what="both replicas")
        feed(c)
        wait_for(lambda: [st.obstacles for st in c.status()] == [2, 2], what="both to hold it")
        a.process.kill()
        a.process.wait(10)
        wait_for(lambda: c.replicas == [b.zid], what="A's token to go")
        a2 = spawn(listen=ep)  # same port: B's session reconnects to it
        wait_for(lambda: len(c.replicas) == 2, timeout=30.0, what="B to reconnect to A")

        def restarted():
            return next(st for st in c.status() if st.replica == a2.zid)

        wait_for(lambda: restarted().obstacles == 2, timeout=20.0, what="A to resync from B")
        st = restarted()
        # from B, whether B reconnected in time for A's first sync or only for a later round
        assert st.synced and st.counters["sync.peers"] >= 1
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
        for _ in range(6):  # round-robin: A answers some of these
            assert not c.check(req).results[0].safe


EXIT = textwrap.dedent(
    """
    import sys
    from tubecast.client import Client
    from tubecast.schemas import Observation
    c = Client(connect=[sys.argv[1]])
    c.observe(Observation(obstacle="car", t=0.0, position=(0, 0), velocity=(1, 0)))
    raise RuntimeError("an agent's bug")
    """
)


def test_a_process_that_never_closes_its_client_still_exits() -> None:
    """An uncaught exception left zenoh's teardown waiting on the client's callbacks: the
    agent never exited, so no supervisor restarted it."""
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody there: the client keeps trying
    done = subprocess.run(
        [sys.executable, "-c", EXIT, ep], capture_output=True, text=True, timeout=30
    )
    assert done.returncode == 1 and "an agent's bug" in done.stderr


def test_more_obstacles_than_publishers_declare_no_publisher_per_put(service, caplog) -> None:
    """A client streaming more obstacles than it keeps publishers for declares none per put
    (``PublisherLimits``, ``DeclarationBudget``: ``tests/integration/test_publishers.py``)
    and past its session's budget none at all, yet every sample arrives, with a
    publisher or through the session; a second client on the session shares its budget."""
    budget = DeclarationBudget(limit=6)
    limits = PublisherLimits(most=4, budget=budget)
    obs = lambda i, t: Observation(  # noqa: E731
        obstacle=f"o{i}", t=float(t), position=(t, 0.0), velocity=(1.0, 0.0)
    )
    with Client(connect=[service.endpoint], timeout=3.0, publisher_limits=limits) as c:
        zid = str(c.session.info.zid())
        wait_for(lambda: bool(c.replicas), what="the replica")
        for t in range(3):
            for i in range(10):  # ten obstacles in turn, as a tracker streams them
                c.observe(obs(i, t))
        assert budget.spent(zid) == 4  # the first four, kept: none idle for 10 s
        limits.idle_s = 0.0
        with caplog.at_level("WARNING", logger="tubecast.client"):
            for i in range(10, 20):  # idle ones give way, until the declarations are spent
                c.observe(obs(i, 0))
        assert budget.spent(zid) == 7  # six declared, then counted past them (so said once)
        spent = [r for r in caplog.records if "declared 6 publishers" in r.getMessage()]
        assert len(spent) == 1
        # the limit is the session's: a second client on it declares none
        with Client(session=c.session, timeout=3.0, publisher_limits=limits) as other:
            other.observe(obs(20, 0))
            assert budget.spent(zid) == 7
        wait_for(  # every sample arrived, with a publisher or without
            lambda: c.status()[0].counters["observations.accepted"] == 41,
            what="the 41 observations",
        )
        assert c.tube("o19").window == 1 and c.tube("o9").window == 3


def test_a_closed_client_raises_transport_error(service) -> None:
    c = Client(connect=[service.endpoint], timeout=3.0, retries=0)
    wait_for(lambda: bool(c.replicas), what="the replica")
    c.close()
    assert c.replicas == []  # it no longer hears of them: the list it had went stale
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    for call in (lambda: c.check(req), c.status, lambda: c.tube("car")):
        with pytest.raises(TransportError, match="closed"):
            call()


def listening(pid: int) -> list[str]:
    """Local addresses of the TCP sockets process ``pid`` listens on (from /proc, Linux)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # state LISTEN
                host, port = f[1].split(":")
                out.append(f"{host}:{int(port, 16)}")
    return out


LOOPBACK = ("0100007F:", "00000000000000000000000001000000:")  # 127.0.0.1 and ::1, as /proc


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads /proc (Linux)")
def test_clients_listen_nowhere_and_a_joined_replica_on_loopback_only(spawn, tmp_path) -> None:
    """A client, and ``serve --connect`` without ``--listen``, took zenoh's peer default and
    listened on every interface."""
    a = spawn()
    b = subprocess.Popen(
        [*tubecast_exe(), "serve", "--connect", a.endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        wait_line(b, "ready")
        joined = listening(b.pid)
        assert joined and all(addr.startswith(LOOPBACK) for addr in joined), joined
        with Client(connect=[a.endpoint]) as c:
            wait_for(lambda: len(c.replicas) == 2, timeout=20)
            assert listening(os.getpid()) == []
        # listening where told, a ready zenoh.Config included (it was overwritten with none)
        port = free_port()
        with Client(config=zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as c:
            assert listening(os.getpid()) == [f"0100007F:{port}"]
    finally:
        stop(b)


def test_a_fresh_clients_ingest_reaches_every_replica(spawn) -> None:
    """A short-lived client (``tubecast ingest``) sent its query before it had heard of the
    second replica: acknowledged, and missing on that replica for good (1 in 15 here)."""
    a = spawn()
    b = spawn("--connect", a.endpoint)
    with Client(connect=[b.endpoint]) as watcher:
        wait_for(lambda: len(watcher.replicas) == 2, timeout=20)
        n = 20
        for i in range(n):
            with Client(connect=[a.endpoint]) as c:
                obs = [
                    Observation(obstacle=f"fresh{i}", t=t, position=(t, 0), velocity=(1, 0))
                    for t in (0.0, 0.5, 1.0)
                ]
                c.ingest(IngestRequest(observations=obs))
        counts: dict[str, int] = {}

        def both() -> bool:
            counts.update({s.replica: s.obstacles for s in watcher.status()})
            return len(counts) == 2

        wait_for(both, timeout=10)
    assert counts == {a.zid: n, b.zid: n}
    for _ in range(5):  # read at once, Client.replicas listed one of the two, or none
        with Client(connect=[a.endpoint]) as c:
            assert sorted(c.replicas) == sorted([a.zid, b.zid])


@pytest.mark.parametrize("with_config", [False, True])
def test_a_service_hung_before_the_client_connects_costs_the_timeout_not_10_s(
    spawn, tmp_path, with_config: bool
) -> None:
    """zenoh's handshake waited 10 s for a peer that accepted the connection but never
    answered: `tubecast check --timeout 1` took 10.6 s, and Client.close() 8 s; and still
    did with a config file (one that sets no handshake timeout of its own)."""
    import signal
    import time

    from tubecast.schemas import NoReplica

    conf = tmp_path / "client.json5"
    conf.write_text('{mode: "peer"}')
    # a namespace of its own: a peer of another test that reaches this client (a port it
    # retries, reused here) must not answer, or hang, in its place
    ns = f"hung{tmp_path.name[-8:].replace('-', '')}{os.getpid()}"
    svc = spawn("--namespace", ns)
    svc.process.send_signal(signal.SIGSTOP)
    try:
        start = time.monotonic()
        kw = {"config": conf} if with_config else {}
        c = Client(connect=[svc.endpoint], timeout=1.0, retries=0, namespace=ns, **kw)
        with pytest.raises(NoReplica):
            c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
        c.close()
        assert time.monotonic() - start < 6.0  # 1 s handshake + 1 s discovery + 1 s query
    finally:
        svc.process.send_signal(signal.SIGCONT)


def test_a_client_that_cannot_open_says_why_in_tubecast_terms(tmp_path) -> None:
    with pytest.raises(TransportError, match="Endpoints must be of the form") as bad:
        Client(connect=["127.0.0.1:7447"])  # no protocol
    assert ".rs:" not in str(bad.value)  # zenoh's Rust source paths are not the user's business
    with pytest.raises(TransportError, match=r"nowhere\.json5"):
        Client(config=tmp_path / "nowhere.json5")
    with pytest.raises(ValueError, match="a list of connect endpoints"):
        Client(connect="tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    for endpoint in ("tcp/127.0.0.1", "tcp/localhost:notaport", "tls/[::1]"):
        # zenoh opened these, and the first query said "no replica" 2.2 s later
        with pytest.raises(ValueError, match="host and port"):
            Client(connect=[endpoint])


def test_an_ingested_item_without_its_obstacle_is_rejected_as_in_process(service) -> None:
    """docs/api.md: code moves between Predictor and Client unchanged. The client refused the
    whole request before sending; the service (and Predictor) store the good items and
    reject the nameless one by index."""
    from tubecast.service import Predictor

    anon = Observation(t=0.0, position=(0, 0), velocity=(1, 0))
    named = anon.model_copy(update={"obstacle": "car"})
    request = IngestRequest(observations=[named, anon])
    with Client(connect=[service.endpoint], timeout=3.0) as c:
        remote = c.ingest(request)
    local = Predictor().ingest(request)
    assert remote == local
    assert remote.accepted == 1 and [r.index for r in remote.rejected] == [1]
    assert "name its obstacle" in remote.rejected[0].message


def test_a_client_left_unclosed_is_collected_with_its_session(service) -> None:
    """zenoh held the client's bound liveliness callback, so a client that was never closed
    lived (session, sockets, threads) until the process ended: 40 of them held 130 fds."""
    import gc
    import os
    import time
    import weakref

    def fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    def once() -> weakref.ref[Client]:
        c = Client(connect=[service.endpoint], timeout=3.0)
        assert c.status()
        return weakref.ref(c)

    once()
    gc.collect()
    time.sleep(0.3)
    base = fds()
    refs = [once() for _ in range(10)]
    gc.collect()
    wait_for(lambda: all(r() is None for r in refs), timeout=5.0, what="the clients to go")
    wait_for(lambda: fds() <= base + 2, timeout=5.0, what="their sessions' sockets to close")


def test_sigterm_while_the_first_sync_retries_ends_serve_at_once(tmp_path, open_session) -> None:
    """``serve`` ignored SIGTERM until its first sync gave up (up to ``--sync-wait``), then
    said "ready" and exited; it now stops at once, without ever declaring its routes."""
    import os
    import signal
    import subprocess
    import time

    from tests.integration.conftest import tubecast_exe
    from tubecast.schemas import Error, Keys, codec

    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(listen=[ep])

    def busy(query) -> None:
        with query:
            query.reply_err(codec.encode(Error(code="overloaded", message="busy")))

    token = s.liveliness().declare_token(Keys("tubecast").replica("fakepeer"))
    state = s.declare_queryable("tubecast/@v1/state", busy)
    log = tmp_path / "serve.log"
    proc = subprocess.Popen(
        [*tubecast_exe(), "serve", "--connect", ep, "--sync-wait", "60"],
        stdout=subprocess.PIPE, stderr=log.open("w"), text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        wait_for(lambda: "retrying" in log.read_text(), timeout=60.0, what="the sync to retry")
        began = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
        assert time.monotonic() - began < 5.0
        assert "ready" not in (proc.stdout.read() if proc.stdout else "")
    finally:
        if proc.poll() is None:
            proc.kill()
        state.undeclare()
        token.undeclare()


def _sigterm_before_serving(tmp_path: Path, args: list[str], marker: str, **env: str) -> None:
    """Start ``serve ARGS``, SIGTERM it once its log says ``marker``; it must exit 0 within
    5 s, saying it stopped before serving and without its ready line."""
    import signal
    import time

    log = tmp_path / "serve.log"
    proc = subprocess.Popen(
        [*tubecast_exe(), "serve", *args],
        stdout=subprocess.PIPE, stderr=log.open("w"), text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
    )  # fmt: skip
    try:
        wait_for(lambda: marker in log.read_text(), timeout=60.0, what=marker)
        time.sleep(0.5)  # inside the step the marker announces
        began = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0, log.read_text()[-2000:]  # not -15: it was handled
        assert time.monotonic() - began < 5.0  # a hang guard
        assert "stopped before serving" in log.read_text()
        assert "ready" not in (proc.stdout.read() if proc.stdout else "")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_sigterm_while_the_kernels_compile_ends_serve_at_once(tmp_path) -> None:
    """Signals were handled only once the kernels were compiled and the session open: as
    PID 1 in a container, where the default action is ignored, a ``docker stop`` during a
    first start's compile (25-60 s: a fresh cache folder) waited out its grace and ended
    in SIGKILL (exit 137)."""
    listen = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    fresh = str(tmp_path / "nc")
    _sigterm_before_serving(tmp_path, listen, "loading the compiled", NUMBA_CACHE_DIR=fresh)


def test_sigterm_while_the_session_opens_ends_serve_at_once(tmp_path) -> None:
    """A client-mode replica waiting for its router (``connect/timeout_ms: -1``) sat in
    zenoh's open: a SIGTERM then only set a flag, and the process ran on until SIGKILL."""
    conf = tmp_path / "wait.json5"
    conf.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:1"], timeout_ms: -1}}')
    args = ["--mode", "client", "--config", str(conf)]
    _sigterm_before_serving(tmp_path, args, "opening the zenoh")


def test_serve_stops_when_sigterm_lands_on_a_zenoh_thread(spawn) -> None:
    """``docker stop`` signals the process, and the kernel may hand that to one of zenoh's
    threads: serve then slept on until SIGKILL, 10 s later, dropping its clean exit."""
    import signal

    svc = spawn()
    name = signal_a_zenoh_thread(svc.process.pid, signal.SIGTERM)
    assert svc.process.wait(5) == 0, name
