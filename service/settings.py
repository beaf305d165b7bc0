"""The service's settings, in one table: the source of their defaults, ``serve``'s flags and
help, their environment variables and docs/configuration.md.

The config dataclasses (``StoreConfig``, ``ServerConfig``, ``PredictorConfig``) take their
defaults from here, ``tubecast serve`` builds its options from here, and
``python -m tubecast.service.settings`` prints the table of docs/configuration.md (a test
holds the page to it). This module imports nothing heavy: the CLI reads it to build its
parser.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

NETWORK = "network"
"""Settings every command that opens a session shares (``--connect`` and its kin)."""
SERVE = "serve"
"""Settings of ``tubecast serve`` alone."""


@dataclass(frozen=True)
class Setting:
    """One setting: its name (``--max-age``, ``TUBECAST_MAX_AGE``), default and meaning."""

    name: str
    """The option's name with underscores: the argparse dest and the config field."""
    default: Any
    """The default a config dataclass and ``serve`` use; None: unset."""
    help: str
    """One line for ``--help``."""
    doc: str
    """What it means, for docs/configuration.md (markdown)."""
    kind: type = str
    least: float | None = None
    """The least value ``serve`` takes, for a number."""
    most: float | None = None
    """The largest, for a number that has one."""
    choices: tuple[str, ...] | None = None
    metavar: str | None = None
    shown: str | None = None
    """How the docs and the help show the default (when not the value itself)."""
    env: str | None = None
    """Its environment variable; by default ``TUBECAST_`` and the name in capitals."""
    flag: bool = True
    """Whether it has a command-line option (``TUBECAST_ZID_FILE`` has none)."""
    group: str = SERVE

    @property
    def variable(self) -> str:
        """The environment variable that sets it."""
        return self.env or "TUBECAST_" + self.name.upper()

    @property
    def option(self) -> str:
        """The command-line option, ``--max-age``."""
        return "--" + self.name.replace("_", "-")

    @property
    def default_text(self) -> str:
        """The default as the docs and the help show it."""
        if self.shown is not None:
            return self.shown
        if self.default is None:
            return "—"
        return str(self.default)


SETTINGS: tuple[Setting, ...] = (
    Setting(
        "listen",
        None,
        "zenoh endpoint to listen on (repeatable)",
        "zenoh endpoints to listen on (the environment's comma-separated). Given only "
        "`--connect` in peer or router mode, a replica listens on a free loopback port "
        "(`tcp/127.0.0.1:0`), never zenoh's every-interface default",
        shown="`tcp/127.0.0.1:7447`",
        metavar="ENDPOINT",
        group=NETWORK,
    ),
    Setting(
        "connect",
        None,
        "zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
        "zenoh endpoints to connect to (the environment's comma-separated)",
        metavar="ENDPOINT",
        group=NETWORK,
    ),
    Setting(
        "mode",
        "peer",
        "zenoh session mode",
        "zenoh mode: `peer`, `client` or `router`",
        choices=("peer", "client", "router"),
        group=NETWORK,
    ),
    Setting(
        "config",
        None,
        "zenoh JSON5 config file (TLS, ACL, ... pass through)",
        "a zenoh JSON5 file, passed through (TLS, authentication, ACL); its own endpoints "
        "win over the environment's",
        metavar="FILE",
        group=NETWORK,
    ),
    Setting(
        "namespace",
        "tubecast",
        "key-expression namespace",
        "the first chunk of every key",
        group=NETWORK,
    ),
    Setting(
        "workers",
        1,
        "check worker threads (two more answer the other queries)",
        "threads answering checks; two more answer the other queries (one ingest and "
        "tubes, one status and state). On two cores one is fastest "
        "([performance.md](performance.md))",
        kind=int,
        least=1,
    ),
    Setting(
        "window",
        10,
        "observations kept per obstacle",
        "observations kept per obstacle (the paper's n)",
        kind=int,
        least=1,
    ),
    Setting(
        "max_age",
        None,
        "also drop observations older than the newest one by more than S seconds",
        "also bound the window by age: observations older than the newest one by more "
        "than this many seconds leave it",
        kind=float,
        least=0.0,
        metavar="S",
    ),
    Setting(
        "max_obstacles",
        10_000,
        "tracked obstacles cap",
        "obstacles tracked at most. Past them a new obstacle's writes are refused "
        "(`overloaded`, counted in `obstacles.refused`) and no tracked one is evicted to "
        "make room (that would lose acknowledged writes); `--ttl` frees idle ones. While "
        "a refused obstacle may still be live, a check without `obstacles` is `overloaded` "
        "too, naming it, since it would miss it; a named check of it is `unknown_obstacle` "
        "with `retry_elsewhere`. A sync takes the peers' least idle obstacles first and "
        "counts the rest in `sync.refused`",
        kind=int,
        least=1,
    ),
    Setting(
        "max_check_work",
        2**22,
        "largest check, candidate pieces × obstacles (0: no limit), else too_large",
        "the largest check, in candidate pieces × obstacles; a larger one is `too_large` "
        "(details `work`, `cap`) rather than holding a worker for minutes, and so is a "
        "check whose search costs far more than its size (details `budget`, "
        "[collisions.md](collisions.md#exactness)). Every piece counts against every "
        "checked obstacle whatever the horizon, and a check without `obstacles` counts "
        "every observed one. 0: no limit",
        kind=int,
        least=0,
        metavar="N",
    ),
    Setting(
        "ttl",
        300.0,
        "evict obstacles idle this long, s (0: never)",
        "obstacles not updated for this many seconds are evicted, within a tenth of it "
        "(at most 5 s); 0: never. A `Predictor` in process sweeps as its calls come",
        kind=float,
        least=0,
        shown="300 s",
    ),
    Setting(
        "sync_timeout",
        2.0,
        "how long a state sync waits for a peer's next part before it gives up, s",
        "how long a sync round waits for the next part of the peers' `state` (sent in "
        "parts of about 4,000 rows): a large state syncs as long as its parts keep coming "
        "(up to 120 s), a silent peer costs this much",
        kind=float,
        least=0.01,
        metavar="S",
        shown="2 s",
    ),
    Setting(
        "sync_wait",
        15.0,
        "retry a state sync no live peer completed for up to S s before serving",
        "a starting replica whose live peers sent no complete `state` retries for this "
        "long, then serves with `synced: false`, refusing every check "
        "(`insufficient_data`, `retry_elsewhere`) until a sync succeeds",
        kind=float,
        least=0.0,
        metavar="S",
        shown="15 s",
    ),
    Setting(
        "max_wait",
        5.0,
        "answer a query queued longer than S s overloaded, without computing it (0: never)",
        "a query that waited longer than this in its lane is answered `overloaded` without "
        "being computed (its caller's default timeout is 5 s); 0: never",
        kind=float,
        least=0.0,
        metavar="S",
        shown="5 s",
    ),
    Setting(
        "hyper",
        None,
        "the service's θ, a JSON file as `tubecast fit` writes it",
        "a JSON file of the service's θ per axis (and the noise scale that seeds "
        "calibration), as `tubecast fit` writes it",
        metavar="FILE",
        shown="the paper's θ",
    ),
    Setting(
        "hyper_mode",
        "fixed",
        "fixed θ, or refit each obstacle's θ to its window in the background",
        "`fixed`: the service's θ (or an obstacle's own `set_hyper`); `fitted`: a "
        "background thread refits each obstacle's θ to its window after every 5 new "
        "observations, warm-started from its last fit, so checks never wait for a fit "
        "(`fits` in Status counts them)",
        choices=("fixed", "fitted"),
    ),
    Setting(
        "prior_mean",
        "window",
        "the GP's prior mean of position: the window's oldest position, or zero (the paper's)",
        "the GP's prior mean of position. `window`: the oldest observation's position in "
        "each window, so a tube moves with its data wherever the frame's origin is. `zero`, "
        "the paper's, pulls a tube towards the origin, by about 10⁻⁶ of the distance with "
        "one observation (the service warns at the first obstacle beyond 10 km). Give every "
        "replica the same, and fit θ under it ([model.md](model.md#prior-mean))",
        choices=("zero", "window"),
    ),
    Setting(
        "calibration",
        "online",
        "learn θ, a noise scale and per-horizon widths per category, or use θ as configured",
        "`online`: the service scores its own predictions against the observations that "
        "follow and learns, per `category`, θ, a noise scale and a per-horizon variance "
        "correction; a pool uses the configured θ until it has scored enough "
        "([calibration.md](calibration.md)). `off`: the configured θ as they are",
        choices=("online", "off"),
    ),
    Setting(
        "cpu_latency",
        None,
        "hold the CPUs' wake-up latency at ≤ US µs while serving (0: idle cores poll)",
        "hold the CPUs' wake-up latency at ≤ this many µs while serving (Linux PM QoS, "
        "`/dev/cpu_dma_latency`, released when the service exits). `0` keeps idle cores "
        "polling instead of halting, which shortens round trips on a virtual machine "
        "([performance.md](performance.md)) at the idle cores' power. Without the device "
        "(a container needs `--device /dev/cpu_dma_latency`) it logs a warning and serves "
        "without it",
        kind=int,
        least=0,
        metavar="US",
    ),
    Setting(
        "publish_checks",
        0.0,
        "publish up to N checks a second, with their results, for tubecast view (0: none)",
        "publish up to this many checks a second, each request with its result, on "
        "`ns/@v1/checks`, where `tubecast view` draws them ([cli.md](cli.md#view)); the rest "
        "are not published, and 0 publishes none. The put follows the reply",
        kind=float,
        least=0.0,
        metavar="N",
    ),
    Setting(
        "tiling",
        None,
        "the service-wide quadtree shards own parts of: X0,Y0,EXTENT,DEPTH (m)",
        "the quadtree over the square `[X0, X0+EXTENT] × [Y0, Y0+EXTENT]` (m) with `DEPTH` "
        "levels, the same for every replica of a sharded service "
        "([protocol.md](protocol.md#shards)); unset: not sharded",
        metavar="X0,Y0,EXTENT,DEPTH",
    ),
    Setting(
        "shards",
        None,
        "the quadkey prefixes this replica owns (with --tiling; unset: all of it)",
        "the quadkey prefixes of `--tiling` this replica owns, comma-separated (`0`, `1`, "
        "`2`, `3` on four replicas cover the square once; a digit per level, 0 = low x / "
        "high y, 1 = high x / high y, 2 = low x / low y, 3 = high x / low y); unset with "
        "`--tiling`: the whole square",
        metavar="PREFIX[,PREFIX…]",
    ),
    Setting(
        "halo",
        100.0,
        "also hold obstacles this close (m) to the shards, so one crossing keeps its window",
        "how far (m) beyond its shards a sharded replica also holds obstacles, unowned: one "
        "that crosses into a shard then arrives with its whole window. At least the "
        "fastest obstacle's speed times the window's duration",
        kind=float,
        least=0.0,
        metavar="M",
    ),
    Setting(
        "metrics_port",
        None,
        "serve Prometheus metrics at http://HOST:PORT/metrics (0: a free port)",
        "serve the replica's metrics in Prometheus text format at "
        "`http://HOST:PORT/metrics` (0: a free port, printed in the ready line); unset: no "
        "metrics endpoint ([reliability.md](reliability.md#metrics))",
        kind=int,
        least=0,
        most=65535,
        metavar="PORT",
    ),
    Setting(
        "metrics_host",
        "127.0.0.1",
        "the address the metrics endpoint listens on",
        "the address the metrics endpoint listens on (the image sets `0.0.0.0`)",
        metavar="HOST",
    ),
    Setting(
        "log_level",
        "INFO",
        "python log level",
        "the service's own log level",
        env="TUBECAST_LOG",
    ),
    Setting(
        "zenoh_log",
        None,
        "also enable zenoh's own log at this level (info, debug, ...)",
        "zenoh's own log (`warn`, `zenoh=debug`, …); `RUST_LOG` wins over the flag",
        env="RUST_LOG",
        shown="off",
    ),
    Setting(
        "zid_file",
        None,
        "",
        "a file where `serve` writes its replica id, for the health check `tubecast status --self`",
        flag=False,
    ),
)

BY_NAME: dict[str, Setting] = {s.name: s for s in SETTINGS}


def default(name: str) -> Any:
    """The default of setting ``name``."""
    return BY_NAME[name].default


def env(name: str) -> str:
    """The environment variable of setting ``name``."""
    return BY_NAME[name].variable


def markdown() -> str:
    """The settings table of docs/configuration.md."""
    lines = ["| option | environment | default | meaning |", "|---|---|---|---|"]
    for s in SETTINGS:
        option = f"`{s.option}`" if s.flag else "—"
        shown = s.default_text
        if s.default is not None and s.shown is None and s.kind is str:
            shown = f"`{shown}`"
        lines.append(f"| {option} | `{s.variable}` | {shown} | {s.doc} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover - docs/configuration.md's table
    print(markdown(), end="")
