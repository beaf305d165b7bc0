"""``tubecast serve``: run one replica until SIGTERM/SIGINT, then exit 0."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import threading
from typing import Any, Literal

import zenoh

from tubecast.client.config import DEFAULT_ENDPOINT, file_endpoints, zenoh_config
from tubecast.schemas.tiling import Tiling, parse_shards

from ..core import numba_cache
from ..core.tube import PRIOR_MEANS
from ..predictor import Predictor, PredictorConfig
from ..server import Server, ServerConfig
from ..settings import BY_NAME, SETTINGS, default
from ..shards import ShardRegion
from ..store import StoreConfig
from . import signals
from .cpu_latency import check_latency, hold_cpu_latency

log = logging.getLogger("tubecast.serve")


ENV = {s.name: s.variable for s in SETTINGS}
"""Environment equivalents of the options; a command-line value wins."""


JOINED_ENDPOINT = "tcp/127.0.0.1:0"
"""Where a peer (or router) replica listens when it is given ``--connect`` but no ``--listen``:
a free loopback port, so peers on this host can still reach it directly; other hosts only
through the endpoints named."""

ZID_FILE = ENV["zid_file"]
"""Where ``serve`` writes its replica id (for ``tubecast status --self``); unset: nowhere."""


def _write_zid(zid: str) -> str | None:
    """Write the replica id where ``ZID_FILE`` says; the path written, or None."""
    path = os.environ.get(ZID_FILE)
    if path:
        with open(path, "w", encoding="utf-8") as f:
            f.write(zid + "\n")
    return path


def _cpu_latency_us(args: argparse.Namespace) -> int | None:
    """``--cpu-latency`` (or its environment variable), checked; None when not asked."""
    raw, where = args.cpu_latency, "--cpu-latency"
    if raw is None:
        raw, where = os.environ.get(ENV["cpu_latency"]), ENV["cpu_latency"]
    if raw is None or raw == "":
        return None
    try:
        us = int(raw)
    except ValueError:
        raise SystemExit(f"tubecast serve: {where}: expected µs, got {raw!r}") from None
    try:
        check_latency(us)
    except ValueError as e:
        raise SystemExit(f"tubecast serve: {where}: {e}") from None
    return us


def _cpu_latency(us: int | None) -> contextlib.AbstractContextManager[object]:
    """The limit held (or a warning when the device is missing or not ours)."""
    if us is None:
        return contextlib.nullcontext()
    try:
        held = hold_cpu_latency(us)
    except OSError as e:  # not Linux, a container without the device, or no right to it
        log.warning("--cpu-latency: %s; serving without it", e)
        return contextlib.nullcontext()
    log.info("holding the CPUs' wake-up latency at ≤ %s µs", us)
    return held


def _exporter(args: argparse.Namespace) -> Any:
    """The metrics endpoint, bound now when ``--metrics-port`` (or its variable) asks for
    one: a taken port stops the service before the kernels' warm-up, naming it."""
    port = _number(args, "metrics_port")
    if port is None:
        return None
    host = args.metrics_host or os.environ.get(ENV["metrics_host"]) or default("metrics_host")
    from ..server.exporter import Exporter

    try:
        exporter = Exporter(port, host)
    except OSError as e:
        raise SystemExit(f"tubecast serve: metrics on {host}:{port}: {e}") from None
    log.info("metrics at %s", exporter.url)
    return exporter


def _number(args: argparse.Namespace, name: str) -> Any:
    """``--name`` or its environment variable as the setting's kind, within its bounds;
    None when neither is set. Anything else stops the service before it starts, naming
    the setting."""
    kind, least, most = BY_NAME[name].kind, BY_NAME[name].least, BY_NAME[name].most
    raw: str | int | float | None = getattr(args, name)
    where = "--" + name.replace("_", "-")
    if raw is None:
        raw, where = os.environ.get(ENV[name]) or None, ENV[name]
        if raw is None:
            return None
    try:
        value = kind(raw)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise SystemExit(f"tubecast serve: {where}: expected {what}, got {raw!r}") from None
    if not value >= least:  # also refuses NaN
        hint = " (0: never)" if name == "ttl" else ""
        raise SystemExit(f"tubecast serve: {where}: expected at least {least}{hint}, got {raw!r}")
    if most is not None and value > most:
        raise SystemExit(f"tubecast serve: {where}: expected at most {most}, got {raw!r}")
    return value


def _region(args: argparse.Namespace) -> ShardRegion | None:
    """``--tiling``, ``--shards`` and ``--halo`` (or their variables) as the replica's
    region; None when not sharded. A bad one stops the service before it starts."""
    halo = _number(args, "halo")  # checked whether sharded or not: a typo is not silent
    tiling_text = args.tiling or os.environ.get(ENV["tiling"]) or None
    shards_text = args.shards or os.environ.get(ENV["shards"]) or None
    if tiling_text is None:
        if shards_text is not None:
            raise SystemExit("tubecast serve: --shards: expected --tiling X0,Y0,EXTENT,DEPTH too")
        return None
    try:
        tiling = Tiling.parse(tiling_text)
        prefixes = ("",) if shards_text is None else parse_shards(shards_text, tiling.depth)
        return ShardRegion(tiling, prefixes, default("halo") if halo is None else halo)
    except ValueError as e:
        flag = "--tiling" if shards_text is None or "X0" in str(e) else "--shards"
        raise SystemExit(f"tubecast serve: {flag}: {e}") from None


def _env_list(name: str) -> list[str]:
    raw = os.environ.get(name, "")
    return [s.strip() for s in raw.split(",") if s.strip()]


def _open(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` on a helper thread while the main thread waits in Python: a client
    waiting for its router sits in zenoh's open, and a signal's handler, which runs only
    on the main thread between bytecodes, would otherwise wait until the open returns."""
    out: list[zenoh.Session | BaseException] = []
    opened = threading.Event()

    def work() -> None:
        try:
            out.append(zenoh.open(conf))
        except BaseException as e:  # raised on the main thread, below
            out.append(e)
        finally:
            opened.set()

    threading.Thread(target=work, name="tubecast-open", daemon=True).start()
    signals.wait(opened)
    if isinstance(out[0], BaseException):
        raise out[0]
    return out[0]


def run(args: argparse.Namespace) -> int:
    level = args.log_level or os.environ.get(ENV["log_level"]) or default("log_level")
    logging.basicConfig(
        level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if args.zenoh_log or os.environ.get("RUST_LOG"):  # zenoh reads RUST_LOG first
        zenoh.init_log_from_env_or(args.zenoh_log or "warn")
    config_file = args.config or os.environ.get(ENV["config"])
    # flags win, then the config file, then the environment: an image's default
    # TUBECAST_LISTEN must not turn a mounted config's tls/ endpoint into plain tcp
    sets = file_endpoints(config_file)
    listen = args.listen or ([] if sets["listen"] is not None else _env_list(ENV["listen"]))
    connect = args.connect or ([] if sets["connect"] is not None else _env_list(ENV["connect"]))
    for kind in ("listen", "connect"):
        if sets[kind] is not None and not getattr(args, kind) and _env_list(ENV[kind]):
            log.warning(
                "%s ignored: %s sets %s/endpoints %s", ENV[kind], config_file, kind, sets[kind]
            )
    mode = args.mode or os.environ.get(ENV["mode"]) or default("mode")
    if not listen and not connect and not config_file:
        listen = [DEFAULT_ENDPOINT]
    elif not listen and sets["listen"] is None and mode != "client":
        listen = [JOINED_ENDPOINT]  # zenoh's own default is every interface
    store = StoreConfig()
    window = _number(args, "window")
    if window is not None:
        store.window = window
    max_age = _number(args, "max_age")
    if max_age is not None:
        store.max_age = max_age
    cap = _number(args, "max_obstacles")
    if cap is not None:
        store.max_obstacles = cap
    ttl = _number(args, "ttl")
    if ttl is not None:
        store.ttl = ttl if ttl > 0 else None
    workers = _number(args, "workers")
    check_work = _number(args, "max_check_work")
    hyper_file = args.hyper or os.environ.get(ENV["hyper"])
    seed_noise = None
    if hyper_file:
        from ..recording_fit import load_seed

        try:
            store.hyper, seed_noise = load_seed(hyper_file)
        except ValueError as e:
            raise SystemExit(f"tubecast serve: --hyper: {e}") from None
    choice = args.hyper_mode or os.environ.get(ENV["hyper_mode"]) or default("hyper_mode")
    if choice not in ("fixed", "fitted"):
        raise SystemExit(f"tubecast serve: hyper mode must be fixed or fitted, got {choice!r}")
    hyper_mode: Literal["fixed", "fitted"] = "fitted" if choice == "fitted" else "fixed"
    prior = args.prior_mean or os.environ.get(ENV["prior_mean"]) or default("prior_mean")
    if prior not in PRIOR_MEANS:
        raise SystemExit(f"tubecast serve: prior mean must be zero or window, got {prior!r}")
    store.prior_mean = "window" if prior == "window" else "zero"
    sync_timeout = _number(args, "sync_timeout")
    sync_wait = _number(args, "sync_wait")
    max_wait = _number(args, "max_wait")
    publish_checks = _number(args, "publish_checks")
    server_config = ServerConfig(
        namespace=args.namespace or os.environ.get(ENV["namespace"]) or default("namespace"),
        workers=ServerConfig.workers if workers is None else workers,
        sync_timeout=ServerConfig.sync_timeout if sync_timeout is None else sync_timeout,
        sync_wait=ServerConfig.sync_wait if sync_wait is None else sync_wait,
        max_wait=ServerConfig.max_wait if max_wait is None else (max_wait or None),
        publish_checks=ServerConfig.publish_checks if publish_checks is None else publish_checks,
        history=store.window,
        # idle obstacles leave within ttl + ttl/10 (the sweep's period), not ttl + 5 s
        evict_every=min(5.0, max(0.05, store.ttl / 10)) if store.ttl else 5.0,
    )
    calibration = args.calibration or os.environ.get(ENV["calibration"]) or default("calibration")
    if calibration not in ("online", "off"):
        raise SystemExit(f"tubecast serve: calibration must be online or off, got {calibration!r}")
    predictor_config = PredictorConfig(
        store=store,
        hyper_mode=hyper_mode,
        calibration="online" if calibration == "online" else "off",
    )
    if seed_noise is not None:
        predictor_config.calibration_settings.seed_noise = seed_noise
    if check_work is not None:
        predictor_config.max_check_work = check_work or None
    region = _region(args)
    latency_us = _cpu_latency_us(args)  # before the kernels' warm-up: a bad value fails at once
    exporter = _exporter(args)
    from ..predictor import warm_up

    done, opened = threading.Event(), threading.Event()
    servers: list[Server] = []

    def on_signal() -> None:
        done.set()
        if not opened.is_set():
            # compiling (slow on a first start), or opening the session (a client waiting
            # for its router): nothing accepted yet. As PID 1 in a container the default
            # action is ignored, so without this `docker stop` would wait out its grace
            # period and kill; numba writes its cache files atomically
            log.info("stopped before serving")
            logging.shutdown()
            os._exit(0)
        for server in servers:  # also while start() still syncs (up to --sync-wait)
            server.request_stop()

    signals.on_stop_signals(on_signal)
    if numba_cache.COPY:  # made at import, before logging was set up
        log.info(
            "NUMBA_CACHE_DIR cannot be written: the kernels load from a copy in %s",
            numba_cache.COPY,
        )
    log.info("loading the compiled kernels (a first start compiles them, ≈ 25–60 s)")
    warm_up()  # compile (or load) the numba kernels before taking queries
    conf = zenoh_config(mode=mode, listen=listen, connect=connect, config=config_file)
    log.info("opening the zenoh session")
    with _cpu_latency(latency_us), _open(conf) as session:
        opened.set()
        predictor = Predictor(predictor_config)
        predictor.region = region
        server = Server(predictor, session, server_config)
        servers.append(server)
        if exporter is not None:  # a syncing replica is seen too
            exporter.attach(server)
        if done.is_set():  # a signal while the session opened
            log.info("shutting down before serving")
            return 0
        with server:
            if done.is_set():
                log.info("shutting down before serving")
                return 0
            log.info(
                "tubecast %s ready: mode=%s listen=%s connect=%s",
                server.zid,
                *(
                    json.loads(conf.get_json(k))
                    for k in ("mode", "listen/endpoints", "connect/endpoints")
                ),
            )
            zid_file = _write_zid(server.zid)
            metrics = f" metrics={exporter.url}" if exporter is not None else ""
            shards = (
                f" tiling={region.tiling} shards={','.join(region.prefixes) or '(all)'}"
                if region is not None
                else ""
            )
            print(f"tubecast serve: ready replica={server.zid}{metrics}{shards}", flush=True)
            try:
                signals.wait(done)
                log.info("shutting down")
            finally:  # a stale id would let the next replica's health check pass for this one
                if zid_file:
                    with contextlib.suppress(OSError):
                        os.remove(zid_file)
                if exporter is not None:
                    exporter.stop()
    return 0
