"""The load's processes: the feeder (the sensor fleet), the agents, and how the parent
starts, watches and ends them; and the embedded service.

Agents are separate processes started with ``spawn`` (never ``fork`` after zenoh is
open), each with its own zenoh session. The parent shares no lock with its children: a
child killed while it held one (a ``Value``'s lock, an ``Event``'s condition, a
``Queue``'s writer) would leave the others, or the parent's ``set()``, blocked for
good. Flags and counters are lock-free shared memory with one writer each, and every
child talks to the parent over a pipe of its own, so a dead child is an end of file
there and an exit code, both seen while the parent waits.
"""

from __future__ import annotations

import math
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from multiprocessing.connection import wait as wait_any
from typing import Any, NoReturn

import numpy as np

from .. import settings
from ..settings import NETWORK, SETTINGS

MAX_DURATION = 600.0
"""Upper bound on --duration, s."""
MAX_CHECKS_PER_AGENT = 1_000_000
"""Upper bound on the checks one agent sends."""
REPLICA_GRACE_S = 10.0
"""How long the run waits to see a replica's token before it gives up (a service starting)."""
READY_S = 60.0
"""How long the feeder, and then the agents, may take to start (spawned interpreters take
seconds each on a small machine)."""
SETUP_S = 180.0
"""Bound on a child's life before the go signal (the parent's set-up is bounded by less)."""
AFTER_S = 60.0
"""How long after the load's end the parent waits for the agents' results (a check's
timeouts and retries fit in it); also the feeder's bound past the end."""
GO, STOP, READY = 0, 1, 2
"""Slots of the shared control array: the go time (Unix s, 0 before), stop and feeder-ready."""


def free_endpoint() -> str:
    """A ``tcp/127.0.0.1:PORT`` endpoint that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _names(m: int) -> list[str]:
    return [f"load-{i:05d}" for i in range(m)]


def _observation(name: str, i: int, t: float) -> Any:
    from tubecast.schemas import Observation

    phase = 0.37 * i
    speed = 5.0 + (i % 7)
    x0, y0 = 30.0 * math.cos(phase), 30.0 * math.sin(phase)
    vx, vy = -speed * math.cos(phase), -speed * math.sin(phase)
    tt = t % 600.0
    return Observation(
        obstacle=name,
        t=t,
        position=(x0 + vx * (tt % 6.0), y0 + vy * (tt % 6.0)),
        velocity=(vx, vy),
        position_variance=(0.25, 0.25),
        velocity_variance=(0.25, 0.25),
    )


# --- the children ---------------------------------------------------------------------------


def _first_window(client: Any, names: list[str], rate: float) -> None:
    """A full window of every obstacle, so checks have data from the first one on."""
    start = time.time()
    for k in range(10):
        t = start - (10 - k) / max(rate, 1.0)
        client.observe([_observation(n, i, t) for i, n in enumerate(names)])


def _feed(
    client: Any, names: list[str], rate: float, running: Callable[[], bool], count: Any
) -> None:
    """Every obstacle's observation at ``rate`` Hz on a fixed schedule while ``running()``.

    A tick missed by a whole period is skipped, as a sensor would skip it: a feeder
    that cannot keep up shows as observations sent short of those requested.
    """
    period = 1.0 / rate if rate > 0 else None
    p0, k = time.perf_counter(), 0
    while running():
        if period is None:  # only the first window: idle until the parent's stop
            time.sleep(0.1)
            continue
        wait = p0 + k * period - time.perf_counter()
        if wait > 0:
            time.sleep(min(wait, 0.1))  # slices: a slow rate must not delay the stop
            continue
        t = time.time()
        client.observe([_observation(n, i, t) for i, n in enumerate(names)])
        count.value += len(names)
        k += 1
        behind = time.perf_counter() - (p0 + k * period)
        if behind > period:
            k += int(behind / period)


def feeder(
    conn: Any, net: dict[str, Any], m: int, rate: float, duration: float, ctl: Any, sent: Any
) -> None:
    """The run's sensor fleet: M obstacles at ``rate`` Hz each until the parent's stop.

    Bounded for safety (a parent killed outright cannot stop it): ``SETUP_S`` before the
    go signal, the load's ``duration`` + 2 × ``AFTER_S`` after it (past the parent's own).
    """
    from tubecast.client import Client

    names = _names(m)
    with Client(**net) as client:
        _first_window(client, names, rate)
        sent.value += 10 * m
        ctl[READY] = 1.0
        started = time.time()

        def running() -> bool:
            go = ctl[GO]
            bound = go + duration + 2 * AFTER_S if go else started + SETUP_S
            return not ctl[STOP] and time.time() < bound

        _feed(client, names, rate, running, sent)
    conn.send(("result", {"stopped_by": "parent" if ctl[STOP] else "bound"}))


@contextmanager
def _agent_client(net: dict[str, Any]) -> Iterator[Any]:
    """An agent's client, once it has seen a replica (or waited 10 s for one)."""
    from tubecast.client import Client

    with Client(**net, timeout=5.0) as client:
        deadline = time.monotonic() + 10.0
        while not client.replicas and time.monotonic() < deadline:
            time.sleep(0.02)
        yield client


def _checks(
    client: Any,
    index: int,
    m: int,
    candidates: int,
    rate: float,
    end_at: float,
    count: Callable[[], None],
    phase: float = 0.0,
) -> dict[str, Any]:
    """One agent's checks of ``candidates`` trajectories against all M obstacles until
    ``end_at`` (Unix s): back to back, or at ``rate`` per s on a fixed schedule.

    Paced, the k-th check is due at the start + (k + ``phase``) / ``rate`` whatever the
    earlier ones took, and its latency runs from that due time: a stalled service, or
    an agent slow to build requests, shows in it instead of only slowing the schedule
    down. One check is in flight at a time, so checks due while one waits are sent
    late, back to back, and those still due at ``end_at`` are ``missed``, not sent
    after it (a backlog would otherwise run well past the load's end). ``phase`` spreads
    agents over a period. ``sent_latencies`` run from sending, ``failed`` are the
    failures' (from sending), in s.
    """
    from tubecast.schemas import (
        CheckRequest,
        NoReplica,
        Timeout,
        TubecastError,
        WaypointsTrajectory,
    )

    rng = np.random.default_rng(index)
    names = _names(m)
    latencies: list[float] = []
    sent_latencies: list[float] = []
    failed: list[float] = []
    errors: Counter[str] = Counter()
    examples: dict[str, str] = {}
    started = time.time()
    cpu0 = time.process_time()  # this agent's CPU, all its threads (zenoh's too)
    p0 = time.perf_counter()
    end = p0 + (end_at - started)
    period = 1.0 / rate if rate > 0 else 0.0
    n = missed = 0
    while n < MAX_CHECKS_PER_AGENT:
        due = p0 + (n + phase) * period if period else time.perf_counter()
        if due >= end:
            break
        if time.perf_counter() >= end:  # behind schedule at the end: the rest never went
            missed = math.ceil((end - due) / period)
            break
        while (pause := due - time.perf_counter()) > 0:
            time.sleep(pause)
        now = time.time()
        trajs: list[Any] = []
        for _ in range(candidates):
            a, b = rng.uniform(-30, 30, 2), rng.uniform(-30, 30, 2)
            trajs.append(
                WaypointsTrajectory(
                    t=[now, now + 3.0],
                    position=[(float(a[0]), float(a[1])), (float(b[0]), float(b[1]))],
                )
            )
        req = CheckRequest(trajectories=trajs, safety_distance=1.0, obstacles=names)
        sent = time.perf_counter()
        try:
            client.check(req)
            back = time.perf_counter()
            latencies.append(back - (due if period else sent))
            sent_latencies.append(back - sent)
        except TubecastError as e:
            failed.append(time.perf_counter() - sent)
            code = e.code if not isinstance(e, (Timeout, NoReplica)) else type(e).__name__
            errors[code] += 1
            examples.setdefault(code, f"{e.message} (after {time.perf_counter() - sent:.2f} s)")
        n += 1
        count()
    return {
        "agent": index,
        "latencies": latencies,
        "sent_latencies": sent_latencies,
        "failed_latencies": failed,
        "errors": dict(errors),
        "examples": examples,
        "missed": missed,
        "started": started,
        "finished": time.time(),
        "cpu_s": time.process_time() - cpu0,
    }


def agent(
    conn: Any,
    index: int,
    net: dict[str, Any],
    m: int,
    candidates: int,
    rate: float,
    duration: float,
    ctl: Any,
    joined: Any,
    done: Any,
) -> None:
    """An agent of the run: joins, waits for the go signal, checks until go + ``duration``."""

    def count() -> None:
        done[index] += 1

    with _agent_client(net) as client:
        joined[index] = 1
        bound = time.monotonic() + SETUP_S
        while not ctl[GO]:
            if ctl[STOP]:
                return
            if time.monotonic() > bound:
                raise RuntimeError(f"no go signal within {SETUP_S:g} s")
            time.sleep(0.005)
        phase = index / len(joined)  # the agents' checks spread over a period, not at once
        result = _checks(client, index, m, candidates, rate, ctl[GO] + duration, count, phase)
    conn.send(("result", result))


def _child(target: Callable[..., None], conn: Any, *args: Any) -> None:
    """A spawned child's entry: ``target(conn, *args)``; its failure goes to the parent as
    one line over ``conn`` (and the traceback of an unexpected one to stderr)."""
    from tubecast.schemas import TubecastError

    try:
        target(conn, *args)
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the parent says it
        raise SystemExit(130) from None
    except Exception as e:
        if not isinstance(e, (TubecastError, ValueError)):
            traceback.print_exc()
        conn.send(("error", f"{type(e).__name__}: {e}"))
        raise SystemExit(1) from None


# --- the parent ------------------------------------------------------------------------------


@dataclass
class Child:
    """A child process as the parent sees it: its pipe's messages and its fate."""

    name: str
    process: Any
    conn: Any
    result: dict[str, Any] | None = None
    error: str | None = None
    eof: bool = False
    overdue: bool = False
    said: bool = field(default=False, repr=False)

    def poll(self) -> None:
        """Take what the child has sent so far, without blocking."""
        while not self.eof:
            try:
                if not self.conn.poll():
                    return
                kind, body = self.conn.recv()
            except (EOFError, OSError):  # it exited (or was killed mid-message)
                self.eof = True
                return
            if kind == "result":
                self.result = body
            else:
                self.error = body

    def lost(self) -> bool:
        """Exited (or overdue) without its result."""
        if self.result is not None:
            return False
        if self.overdue:
            return True
        if self.process.exitcode is None:
            return False
        self.poll()  # what it sent before it exited is still in the pipe
        return self.result is None

    def why(self) -> str:
        if self.error:
            return self.error
        if self.overdue:
            return f"sent no result {AFTER_S:g} s after the load's end"
        code = self.process.exitcode
        if code is None:
            return "still running"
        if code < 0:
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exited with code {code}"

    def end(self) -> None:
        """Stop it if it still runs (SIGTERM, then SIGKILL): by now it has no more to say."""
        end_process(self.process)
        self.conn.close()


def end_process(p: Any, timeout: float = 3.0) -> None:
    """Stop a ``multiprocessing`` process if it still runs (one never started does not):
    SIGTERM, then SIGKILL after ``timeout``."""
    if p.is_alive():
        p.terminate()
        p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join(timeout)


def start(ctx: Any, name: str, target: Callable[..., None], *args: Any) -> Child:
    read, write = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(target, write, *args), daemon=True, name=name)
    p.start()
    write.close()  # the child holds the only write end: its death is an end of file here
    return Child(name, p, read)


def fail(message: str, code: int = 1) -> NoReturn:
    print(f"tubecast loadtest: {message}", file=sys.stderr)
    raise SystemExit(code)


def fail_if_dead(children: list[Child], when: str) -> None:
    """End the run, with the child's own error, when one of ``children`` has exited."""
    for c in children:
        if c.lost():
            fail(f"{c.name} ended {when}: {c.why()}")


def wait_ready(feed: Child, ctl: Any) -> None:
    """Until the feeder has sent its first window; its death ends the run with its error."""
    deadline = time.monotonic() + READY_S
    while not ctl[READY]:
        fail_if_dead([feed], "before it was ready")
        if time.monotonic() > deadline:
            fail(f"the feeder was not ready within {READY_S:g} s")
        time.sleep(0.05)


def wait_joined(joined: Any, agents: list[Child], feed: Child) -> None:
    """Until every agent has imported, connected and found a replica; an agent (or the
    feeder) that dies meanwhile ends the run with its error. The clock starts after this."""
    deadline = time.monotonic() + READY_S
    while sum(joined) < len(agents):
        fail_if_dead([*agents, feed], "before the load started")
        if time.monotonic() > deadline:
            print(
                f"tubecast loadtest: {len(agents) - sum(joined)} agent(s) not ready after "
                f"{READY_S:g} s; starting without waiting for them",
                file=sys.stderr,
            )
            return
        time.sleep(0.05)


NETWORK_ENV = frozenset(
    [s.variable for s in SETTINGS if s.group == NETWORK] + [settings.env("zid_file")]
)
"""``tubecast serve`` settings a started service does not inherit: it is reached on its
``--listen`` endpoint, in the namespace its caller names (a shell's ``TUBECAST_NAMESPACE``
would put it where the loadtest's agents never look)."""


def start_service(listen: str, *args: str, timeout: float = 120.0) -> subprocess.Popen[str]:
    """``tubecast serve --listen LISTEN ARGS`` as a subprocess, returned once it is ready.

    It reads the ``TUBECAST_*`` tuning settings of the environment (window, TTL, caps…),
    not ``NETWORK_ENV``."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tubecast.service.cli",
            "serve",
            "--listen",
            listen,
            "--log-level",
            "WARNING",
            *args,
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={
            **{k: v for k, v in os.environ.items() if k not in NETWORK_ENV},
            "PYTHONUNBUFFERED": "1",
        },
    )
    ready, code = False, None
    try:
        ready = await_line(proc, rb"ready replica=", timeout)
    finally:  # not ready, or Ctrl-C or SIGTERM while it starts: not left behind
        if not ready:
            code = exit_code(proc)  # its own exit, before the kill's
            proc.kill()
            proc.wait(10.0)
    if not ready:
        why = f"it exited with {code}" if code is not None else f"not ready in {timeout:g} s"
        raise SystemExit(f"tubecast: the service on {listen} did not start ({why})")
    return proc


def await_line(proc: subprocess.Popen[Any], pattern: bytes, timeout: float) -> bool:
    """Whether ``proc`` writes a line matching ``pattern`` on its stdout within ``timeout``
    (False at its end of file or the deadline). Reads the pipe's descriptor, never its
    buffered reader, so a process that starts and then says nothing does not block here."""
    assert proc.stdout is not None
    fd, seen = proc.stdout.fileno(), b""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        if not select.select([fd], [], [], min(left, 1.0))[0]:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:  # it exited (its reason is on stderr)
            return False
        seen += chunk
        *lines, seen = seen.split(b"\n")
        if any(re.search(pattern, line) for line in lines):
            return True
    return False


def exit_code(proc: subprocess.Popen[Any], grace: float = 2.0) -> int | None:
    """``proc``'s exit code, or None while it runs: waits up to ``grace`` s, because its
    stdout ends (``await_line`` returns) just before it has exited, so ``poll()`` right
    then can say "still running" for a service that has refused its settings."""
    try:
        return proc.wait(grace)
    except subprocess.TimeoutExpired:
        return None


def stop_service(proc: subprocess.Popen[Any], timeout: float = 10.0) -> None:
    """Stop a process ``start_service`` (or a benchmark) started: SIGTERM, then SIGKILL
    after ``timeout``; reaped either way, its pipes closed."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)
    for f in (proc.stdin, proc.stdout):
        if f is not None:
            with suppress(OSError):
                f.close()


def watch(
    agents: list[Child], feed: Child, go: float, duration: float, done: Any, quiet: bool
) -> None:
    """Until every agent has sent its result or is lost (or ``AFTER_S`` past the end):
    a progress bar on stderr, and each death said as it is seen."""
    hard = go + duration + AFTER_S
    bar_at = 0.0
    bar = False
    while True:
        for c in [*agents, feed]:
            c.poll()
            if not c.said and c.lost():
                c.said = True
                what = "observations stopped" if c is feed else "its checks are not counted"
                sys.stderr.write(
                    f"{chr(10) if bar else ''}tubecast loadtest: {c.name} ended at "
                    f"{time.time() - go:.1f} s: {c.why()} ({what})\n"
                )
                bar = False
        pending = [c for c in agents if c.result is None and not c.lost()]
        now = time.time()
        if not pending:
            break
        if now > hard:
            for c in pending:
                c.overdue = True
            break
        if not quiet and now - bar_at >= 0.5:
            bar_at, bar = now, True
            _bar(now - go, duration, sum(done))
        readable = [c.conn for c in pending if not c.eof]
        if readable:
            wait_any(readable, timeout=0.1)
        else:
            time.sleep(0.05)
    if bar:
        _bar(time.time() - go, duration, sum(done))
        sys.stderr.write("\n")


def _bar(elapsed: float, duration: float, n: int) -> None:
    fill = "#" * int(30 * min(elapsed / duration, 1.0))
    sys.stderr.write(
        f"\r[{fill:<30}] {elapsed:5.1f}/{duration:.0f} s  "
        f"{n:>8} checks  {n / max(elapsed, 1e-9):8.0f}/s"
    )
    sys.stderr.flush()
