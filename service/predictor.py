"""``Predictor``: the in-process engine behind the service (docs/api.md).

It takes and returns ``tubecast.schemas`` models, so code moves unchanged
between a ``Predictor`` and a ``tubecast.client.Client``.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import msgspec
import numpy as np

from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestReply,
    InsufficientData,
    InvalidRequest,
    Observation,
    Rejection,
    Tube,
    TubecastError,
    UnknownObstacle,
    codec,
    ignored_fields,
)
from tubecast.schemas.keys import check_obstacle_id
from tubecast.schemas.limits import MAX_KAPPA, MAX_TIME
from tubecast.schemas.strict import (
    AnyCheckRequest,
    AnyIngestRequest,
    AnyIntention,
    AnyObservation,
)

from . import check_reply, checks
from .calibration import CalibrationConfig, Calibrator
from .confidence import DEFAULT_KAPPA, axis_kappa, kappa_for
from .core.collision import solution
from .core.fit import Bounds, fit_axis
from .core.fit import warm_up as fit_warm_up
from .core.hyper import Hyper
from .core.tube import PriorMean, TubeModel, prior_origin
from .settings import default
from .shards import ShardRegion
from .store import (
    IntentionRow,
    ObstacleStore,
    Row,
    StaleObservation,
    StoreConfig,
    as_pair,
)


@dataclass
class PredictorConfig:
    """Service-wide settings; the service-level ones are in docs/configuration.md."""

    store: StoreConfig = field(default_factory=StoreConfig)
    position_variance: tuple[float, float] = (0.01, 0.01)
    """Default measurement variance of positions when an observation omits it, m²."""
    velocity_variance: tuple[float, float] = (0.01, 0.01)
    """Default measurement variance of velocities when an observation omits it, (m/s)²."""
    horizon: float = 5.0
    """Default tube length after the last data time (newest observation or intention), s."""
    hyper_mode: Literal["fixed", "fitted"] = default("hyper_mode")
    """``fixed``: the service's (or a per-obstacle) θ, as the paper. ``fitted``: each obstacle's
    θ are refitted to its window (``refit``), warm-started from its last fit."""
    refit_every: int = 5
    """In ``fitted`` mode, refit after this many new observations of an obstacle."""
    fit_bounds: Bounds | None = None
    """Search box of fits (e.g. ``Bounds.physical(max_speed, max_accel)``); None: loose."""
    calibration: Literal["online", "off"] = default("calibration")
    """``online``: tubes use their category's learnt θ, noise scale and per-horizon
    correction once it has enough scored predictions (docs/calibration.md); ``off``: the
    configured θ as they are."""
    calibration_settings: CalibrationConfig = field(default_factory=CalibrationConfig)
    """Pool sizes and the pass interval of online calibration."""
    max_check_work: int | None = default("max_check_work")
    """Largest check, in candidate pieces × obstacles (cost per unit: docs/performance.md):
    past it a check is ``too_large`` instead of holding a worker for minutes, as 64 × 1,024
    pieces against 4,096 obstacles would. Every candidate piece counts against every
    checked obstacle, whatever the horizon; without ``obstacles``, every observed one.
    None: no limit."""


class Predictor:
    """GP tubes and exact collision checks for many obstacles, thread-safe."""

    def __init__(
        self,
        config: PredictorConfig | None = None,
        *,
        hyper: Hyper | None = None,
        window: int | None = None,
        calibration: Literal["online", "off"] | None = None,
        prior_mean: PriorMean | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        """``clock`` (monotonic seconds) times the TTL and idleness; ``wall`` (the hosts'
        shared clock) stamps intentions. Both are seams for simulations and tests."""
        # a copy: the keywords (and later changes) must not reach other predictors built from
        # the caller's config
        self.config = copy.deepcopy(config) if config is not None else PredictorConfig()
        if hyper is not None:
            self.config.store.hyper = hyper
        if window is not None:
            self.config.store.window = window
        if calibration is not None:
            self.config.calibration = calibration
        if prior_mean is not None:
            self.config.store.prior_mean = prior_mean
        if self.config.calibration not in ("online", "off"):
            raise ValueError(
                f"expected calibration 'online' or 'off', got {self.config.calibration!r}"
            )
        self.calibrator: Calibrator | None = None
        if self.config.calibration == "online":
            self.calibrator = Calibrator(
                self.config.store.hyper,
                self.config.store.prior_mean,
                self.config.calibration_settings,
            )
        self.calibrate_inline = True
        """Whether writes run a due calibration pass themselves (in process); the service
        turns it off and runs ``calibrate`` on its background thread."""
        self.store = ObstacleStore(
            self.config.store,
            clock=clock,
            wall=wall,
            pools=self.calibrator.params if self.calibrator else None,
        )
        self.region: ShardRegion | None = None
        """The tiles a sharded replica holds (``service/shards.py``): observations
        elsewhere are refused (``OutsideShard``); None holds every observation."""

    # --- writes ---------------------------------------------------------------

    def row(self, obs: AnyObservation) -> Row:
        """The stored row of an observation: (t, p, v, σ²_p, σ²_v), defaults filled in."""
        pv = obs.position_variance or self.config.position_variance
        vv = obs.velocity_variance or self.config.velocity_variance
        return (
            float(obs.t),
            *map(float, obs.position),
            *map(float, obs.velocity),
            *map(float, pv),
            *map(float, vv),
        )  # type: ignore[return-value]

    def _observe_one(self, obs: AnyObservation, obstacle: str | None = None) -> bool:
        name = obstacle or obs.obstacle
        if name is None:
            raise InvalidRequest("observation.obstacle: an observation must name its obstacle")
        _valid_id(name)  # a keyword or an assigned field is not checked by the schema
        if obstacle is not None and obs.obstacle is not None and obs.obstacle != obstacle:
            raise InvalidRequest(
                f"observation.obstacle: {obs.obstacle!r} does not match {obstacle!r}, the "
                "obstacle it is observed as (a put's key)"
            )
        row = self.row(obs)
        if self.region is not None:
            self.region.admit(row[1], row[2])
        try:
            new = self.store.add(name, row, obs.category)
        except StaleObservation as e:
            raise InvalidRequest(f"observation.t: {e}") from None
        if new and self.calibrator is not None:
            self.calibrator.observed(name, obs.category, row[0], row[1], row[2], self.store.rows)
        return new

    def observe(
        self, observation: AnyObservation | Sequence[AnyObservation], *, obstacle: str | None = None
    ) -> int:
        """Add one observation or several; returns how many were new.

        Good items are stored even when a later one fails; the first failure
        is then raised, saying how many were accepted.
        """
        self.store.sweep_if_due()
        # a sequence of observations, or one (a model, or a strict mirror from the server)
        items = list(observation) if isinstance(observation, Sequence) else [observation]
        accepted = 0
        failure: TubecastError | None = None
        for i, obs in enumerate(items):
            try:
                accepted += self._observe_one(obs, obstacle)
            except TubecastError as e:
                if failure is None:
                    failure = (
                        e
                        if len(items) == 1
                        else type(e)(
                            f"item {i}: {e.message} ({accepted} of {len(items)} stored before it)",
                            details={**(e.details or {}), "index": i, "stored": accepted},
                        )
                    )
        self._calibrate_if_due()
        if failure is not None:
            raise failure
        return accepted

    def _calibrate_if_due(self) -> None:
        if self.calibrate_inline and self.calibrator is not None and self.calibrator.due():
            self.calibrator.calibrate()

    def calibrate(self) -> int:
        """Run a calibration pass now: score the pools' closed samples and refit those with
        enough new ones; returns how many pools got new parameters (0 when off)."""
        return 0 if self.calibrator is None else self.calibrator.calibrate()

    def pools(self) -> list[dict[str, Any]]:
        """The calibration pools as ``PoolStatus`` fields ([] when calibration is off)."""
        return [] if self.calibrator is None else self.calibrator.status()

    def ingest(
        self, request: AnyIngestRequest, *, counts: dict[str, int] | None = None
    ) -> IngestReply:
        """Acknowledged write: every item is stored or rejected with its reason.

        ``accepted`` counts duplicates of stored observations too (a retried
        write is not an error); ``duplicates`` says how many of them were.
        ``counts``, when given, is incremented by
        outcome: ``observations.accepted`` (new), ``observations.duplicate``,
        ``intentions.accepted``.
        """
        self.store.sweep_if_due()
        rejected: list[Rejection] = []
        duplicates = 0
        tally = counts if counts is not None else {}
        lists: tuple[tuple[Literal["observations", "intentions"], Sequence[Any], Any], ...] = (
            ("observations", request.observations, self._observe_one),
            ("intentions", request.intentions, self._intend_one),
        )
        for item, items, apply in lists:
            for i, entry in enumerate(items):
                try:
                    new = apply(entry)
                except TubecastError as e:
                    rejected.append(Rejection(index=i, item=item, code=e.code, message=e.message))
                    continue
                key = f"{item}.accepted" if new is not False else f"{item}.duplicate"
                tally[key] = tally.get(key, 0) + 1
                duplicates += new is False
        accepted = len(request.observations) + len(request.intentions) - len(rejected)
        self._calibrate_if_due()
        return IngestReply(
            accepted=accepted,
            duplicates=duplicates,
            rejected=rejected,
            ignored=ignored_fields(request) or None,
        )

    def set_intention(
        self, intention: AnyIntention, *, obstacle: str | None = None, at: float | None = None
    ) -> bool:
        """Set (or replace) an obstacle's intention; the tube version increases.

        ``at``: when it was sent (a put's source timestamp, wall-clock seconds; one ahead
        of this clock counts as now); None: now. One older than the intention or
        clearing held is ignored (history replayed after a sync): then False."""
        name = obstacle or intention.obstacle
        if name is None:
            raise InvalidRequest("intention.obstacle: an intention must name its obstacle")
        _valid_id(name)
        if obstacle is not None and intention.obstacle is not None and intention.obstacle != name:
            raise InvalidRequest(
                f"intention.obstacle: {intention.obstacle!r} does not match {obstacle!r}, the "
                "obstacle it is set for (a put's key)"
            )
        row: IntentionRow = (
            float(intention.t),
            as_pair(intention.position),
            as_pair(intention.velocity),
            as_pair(intention.position_variance),
            as_pair(intention.velocity_variance),
        )
        try:
            return self.store.set_intention(name, row, at, intention.category)
        except StaleObservation as e:
            raise InvalidRequest(f"intention.t: {e}") from None

    def _intend_one(self, intention: AnyIntention) -> None:
        """An ingest's intention: acknowledged only if it is the one now held."""
        if not self.set_intention(intention):
            raise InvalidRequest(
                f"intention of {intention.obstacle!r} not applied: the one held here (or its "
                "clearing) was sent later, by this replica's clock (did its clock step back?)",
                details={"superseded": True},
            )

    def clear_intention(self, obstacle: str, *, at: float | None = None) -> bool:
        """Drop an obstacle's intention; False when it had none (or ``at``, as for
        ``set_intention``, is older than the one held)."""
        _valid_id(obstacle)
        return self.store.clear_intention(obstacle, at)

    def set_hyper(self, obstacle: str, hyper: Hyper | None) -> None:
        """Per-obstacle kernel hyperparameters (None restores the service's)."""
        _valid_id(obstacle)  # it makes a track: a bad id would hold a slot of max_obstacles
        self.store.set_hyper(obstacle, hyper)

    def set_hyper_mode(self, obstacle: str, mode: Literal["fixed", "fitted"] | None) -> None:
        """``fitted``: refit this obstacle's θ as its data grows (``refit``); ``fixed``: keep its
        θ even in a ``fitted`` service; None: follow the service's ``hyper_mode``."""
        if mode not in ("fixed", "fitted", None):
            raise ValueError(f"expected mode 'fixed', 'fitted' or None, got {mode!r}")
        _valid_id(obstacle)
        self.store.set_mode(obstacle, mode)

    def refit(self, limit: int | None = None) -> int:
        """Fit the obstacles in ``fitted`` mode that have ``refit_every`` new observations.

        The service calls this from a background thread, so checks never wait
        for a fit. Returns how many obstacles were fitted.
        """
        if self.config.hyper_mode != "fitted" and not self.store.modes_set:
            return 0
        min_window = min(3, self.config.store.window)
        due = self.store.due_for_fit(self.config.refit_every, min_window, self.config.hyper_mode)
        due = due[:limit]
        done = 0
        for name in due:
            try:
                self.fit_hyper(name, self.config.fit_bounds)
                done += 1
            except (UnknownObstacle, InsufficientData):  # evicted meanwhile
                pass
        return done

    def fit_hyper(self, obstacle: str, bounds: Bounds | None = None) -> Hyper:
        """Fit the obstacle's hyperparameters to its window (maximum marginal likelihood).

        Warm-started from its current ones; the result is kept per obstacle (so
        checks pay nothing for it) until the next ``fit_hyper`` or ``set_hyper``.
        The intention is a belief, not data, and does not enter the fit.
        """
        snap = self.store.snapshot(obstacle)
        if snap is None:
            raise UnknownObstacle(
                f"obstacle {obstacle!r} is not tracked", details={"obstacle": obstacle}
            )
        rows = self.store.window_rows(snap)  # what its tube uses (max_age included)
        if not rows:
            raise InsufficientData(f"obstacle {obstacle!r} has no observation to fit")
        a = np.array(rows, dtype=float)
        s = a[:, 0] - a[0, 0]
        a[:, 1:3] -= prior_origin(a[0, 1:3], self.config.store.prior_mean)  # as the tube
        current = snap.hyper or self.config.store.hyper
        axes = [
            fit_axis(
                s,
                a[:, 1 + k],
                a[:, 3 + k],
                a[:, 5 + k],
                a[:, 7 + k],
                start=(current.x, current.y)[k],
                bounds=bounds,
            )
            for k in (0, 1)
        ]
        hyper = Hyper(axes[0], axes[1])
        self.store.set_hyper(obstacle, hyper, fitted=snap.added)
        return hyper

    # --- reads ----------------------------------------------------------------

    @property
    def obstacles(self) -> list[str]:
        """The obstacles a check without ``obstacles`` is against: every observed one (an
        intention alone makes no tube)."""
        self.store.sweep_if_due()
        return self.store.observed()

    @property
    def tracked(self) -> list[str]:
        """Every tracked obstacle: the observed ones and those with an intention only."""
        self.store.sweep_if_due()
        return self.store.names()

    def model(self, obstacle: str) -> TubeModel:
        """The exact tube of ``obstacle`` (cached by version)."""
        try:
            tube = self.store.tube(obstacle)
        except ValueError as e:
            raise InsufficientData(str(e), details={"obstacle": obstacle}) from None
        if tube is None:
            raise UnknownObstacle(
                f"obstacle {obstacle!r} is not tracked", details={"obstacle": obstacle}
            )
        return tube

    def default_until(self, tube: TubeModel) -> float:
        return float(tube.knots[-1]) + self.config.horizon

    def tube(self, obstacle: str, until: float | None = None, kappa: float = DEFAULT_KAPPA) -> Tube:
        """The ``Tube`` message of ``obstacle`` on ``[t_a, until]``."""
        if not 0 <= kappa <= MAX_KAPPA:  # the bounds of a CheckRequest (NaN fails too)
            raise InvalidRequest(f"kappa: expected a value in [0, {MAX_KAPPA:g}], got {kappa!r}")
        _valid_id(obstacle)  # as a Client says it: no tube has a key for it
        self.store.sweep_if_due()
        model = self.model(obstacle)
        if until is None:
            return model.to_wire(self.default_until(model), kappa)
        end = float(until)
        if not (model.as_of < end <= MAX_TIME):  # the bound on a caller's times, not ours
            raise InvalidRequest(
                f"until: expected a time after the newest observation {model.as_of!r} and at "
                f"most {MAX_TIME:g}, got {end!r}"
            )
        return model.to_wire(end, kappa)

    def check(self, request: AnyCheckRequest) -> CheckResult:
        """docs/collisions.md for every candidate against every requested obstacle."""
        result = msgspec.convert(self.check_wire(request), CheckResult)
        result.check_ids()
        return result

    def check_wire(self, request: AnyCheckRequest) -> dict[str, Any]:
        """``check`` as plain wire data: what ``codec.encode`` of its ``CheckResult`` holds.

        The service encodes this directly; building ~2 models per pair would
        dominate a check's cost.
        """
        inputs = checks.gather(self, request)
        raw = checks.search_all(inputs, request)
        return checks.assemble(request, inputs, solution(*raw), self)

    def check_bytes(self, request: AnyCheckRequest) -> bytes:
        """``codec.dumps(self.check_wire(request))``, msgpack, without building the dicts.

        The service's reply to a msgpack check, skipping the dicts and their packing
        (docs/performance.md); identical bytes, held so by the tests.
        """
        inputs = checks.gather(self, request)
        raw = checks.search_all(inputs, request)
        res, ends, count, cuts, touched, n_empty = raw
        rare = n_empty or touched or request.include_tubes or inputs.unobserved or inputs.ignored
        if rare or not check_reply.SUPPORTED:
            # errors, mended sets, tubes, unobserved obstacles and ignored fields are rare:
            # the dicts say them
            return codec.dumps(checks.assemble(request, inputs, solution(*raw), self))
        return check_reply.pack(inputs.tubes, inputs.paths, inputs.kappa, res, ends, count, cuts)


def _valid_id(obstacle: str) -> None:
    """``InvalidRequest`` for a string that is no obstacle id (the Client's error for it)."""
    try:
        check_obstacle_id(obstacle)
    except ValueError as e:
        raise InvalidRequest(f"obstacle: {e}", details={"obstacle": obstacle}) from None


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every numba kernel a check runs: the tube,
    the search and the msgpack writer, with the argument types of a live query; and the
    likelihood of online calibration's passes."""
    from tubecast.schemas import WaypointsTrajectory

    p = Predictor()
    for t in (0.0, 0.5, 1.0):
        p.observe(Observation(obstacle="warm", t=t, position=(t, 0.0), velocity=(1.0, 0.0)))
    line = WaypointsTrajectory(t=[1.0, 2.0], position=[(0.0, 0.0), (2.0, 0.0)])
    p.check_bytes(CheckRequest(trajectories=[line], safety_distance=1.0))
    fit_warm_up()  # online calibration's likelihood


__all__ = ["Predictor", "PredictorConfig", "axis_kappa", "kappa_for", "warm_up"]
