"""``Predictor``: the in-process engine behind the service (SPEC §5).

It takes and returns ``tubecast.schemas`` models, so code moves unchanged
between a ``Predictor`` and a ``tubecast.client.Client``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any, Literal

import numpy as np

from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestReply,
    IngestRequest,
    InsufficientData,
    Intention,
    Internal,
    InvalidRequest,
    Observation,
    Overloaded,
    Rejection,
    TooLarge,
    Tube,
    TubecastError,
    UnknownObstacle,
    codec,
    ignored_fields,
)
from tubecast.schemas.keys import check_obstacle_id
from tubecast.schemas.models import (
    MAX_COORDINATE,
    MAX_KAPPA,
    MAX_OBSTACLES_PER_CHECK,
    MAX_TIME,
)

from . import result_bytes
from .calibration import CalibrationConfig, Calibrator
from .core.collision import SearchBudget, Solution, search, solution
from .core.fit import Bounds, fit_axis
from .core.fit import warm_up as fit_warm_up
from .core.hyper import Hyper
from .core.trajectory import Path, from_model
from .core.tube import PriorMean, TubeModel, prior_origin
from .store import (
    IntentionRow,
    ObstacleStore,
    Row,
    StaleObservation,
    StoreConfig,
    as_pair,
)

DEFAULT_KAPPA = 2.0
"""The paper's 2σ tube."""


def kappa_for(kappa: float | None, confidence: float | None) -> float:
    """κ of a check: given, or from a joint-box confidence ``p``: ``Φ⁻¹((1 + √p)/2)``."""
    if kappa is not None:
        return float(kappa)
    if confidence is not None:
        # Φ⁻¹((1 + √p)/2) = −Φ⁻¹((1 − √p)/2), with 1 − √p = (1 − p)/(1 + √p): for p a float
        # step below 1, √p and (1 + √p)/2 round to 1, where Φ⁻¹ is infinite
        # (abs: the lower quantile is ≤ 0, and −0.0 would be echoed as such)
        return abs(NormalDist().inv_cdf((1.0 - confidence) / (2.0 * (1.0 + math.sqrt(confidence)))))
    return DEFAULT_KAPPA


def _names(names: list[str]) -> str:
    """The first ten of ``names``, quoted, and how many more."""
    more = f" (+{len(names) - 10} more)" if len(names) > 10 else ""
    return ", ".join(map(repr, names[:10])) + more


def check_width(count: int, what: str, narrow: str) -> None:
    """``TooLarge`` when ``what`` covers more obstacles than a check may name (4,096): the
    reply grows with them (10,000 obstacles × 64 candidates answered 127 MB)."""
    if count > MAX_OBSTACLES_PER_CHECK:
        raise TooLarge(
            f"{what} covers {count:,} obstacles, more than the {MAX_OBSTACLES_PER_CHECK:,} "
            f"a check may name: {narrow}",
            details={"obstacles": count, "cap": MAX_OBSTACLES_PER_CHECK},
        )


def axis_kappa(confidence: float) -> float:
    """Per-axis κ for a confidence ``p``: ``Φ⁻¹((1 + p)/2)`` (SPEC §2), as ``−Φ⁻¹((1 − p)/2)``
    (exact for every p < 1: ``(1 + p)/2`` rounds to 1 a float step below it)."""
    return abs(NormalDist().inv_cdf((1.0 - confidence) / 2.0))


@dataclass
class PredictorConfig:
    """Service-wide settings; every field is documented in docs/reference.md."""

    store: StoreConfig = field(default_factory=StoreConfig)
    position_variance: tuple[float, float] = (0.01, 0.01)
    """Default measurement variance of positions when an observation omits it, m²."""
    velocity_variance: tuple[float, float] = (0.01, 0.01)
    """Default measurement variance of velocities when an observation omits it, (m/s)²."""
    horizon: float = 5.0
    """Default tube length after the last data time (newest observation or intention), s."""
    hyper_mode: Literal["fixed", "fitted"] = "fixed"
    """``fixed``: the service's (or a per-obstacle) θ, as the paper. ``fitted``: each obstacle's
    θ are refitted to its window (``refit``), warm-started from its last fit."""
    refit_every: int = 5
    """In ``fitted`` mode, refit after this many new observations of an obstacle."""
    fit_bounds: Bounds | None = None
    """Search box of fits (e.g. ``Bounds.physical(max_speed, max_accel)``); None: loose."""
    calibration: Literal["online", "off"] = "online"
    """``online``: tubes use their category's learnt θ, noise scale and per-horizon
    correction once it has enough scored predictions (docs/calibration.md); ``off``: the
    configured θ as they are."""
    calibration_settings: CalibrationConfig = field(default_factory=CalibrationConfig)
    """Pool sizes and the pass interval of online calibration."""
    max_check_work: int | None = 2**22
    """Largest check, in candidate pieces × obstacles (1–3 µs each, so 5–13 s at the cap):
    past it a check is ``too_large`` instead of holding a worker for minutes (64 × 1,024
    pieces against 4,096 obstacles would take 5–14). Every candidate piece counts against
    every checked obstacle, whatever the horizon; without ``obstacles``, every observed
    one. None: no limit."""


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

    # --- writes ---------------------------------------------------------------

    def row(self, obs: Observation) -> Row:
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

    def _observe_one(self, obs: Observation, obstacle: str | None = None) -> bool:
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
        try:
            new = self.store.add(name, row, obs.category)
        except StaleObservation as e:
            raise InvalidRequest(f"observation.t: {e}") from None
        if new and self.calibrator is not None:
            self.calibrator.observed(name, obs.category, row[0], row[1], row[2], self.store.rows)
        return new

    def observe(
        self, observation: Observation | Sequence[Observation], *, obstacle: str | None = None
    ) -> int:
        """Add one observation or several; returns how many were new.

        Good items are stored even when a later one fails; the first failure
        is then raised, saying how many were accepted.
        """
        self.store.sweep_if_due()
        items = [observation] if isinstance(observation, Observation) else list(observation)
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
        self, request: IngestRequest, *, counts: dict[str, int] | None = None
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
        self, intention: Intention, *, obstacle: str | None = None, at: float | None = None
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

    def _intend_one(self, intention: Intention) -> None:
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

    def check(self, request: CheckRequest) -> CheckResult:
        """SPEC §3 for every candidate against every requested obstacle."""
        return CheckResult.model_validate(self.check_wire(request))

    def check_wire(self, request: CheckRequest) -> dict[str, Any]:
        """``check`` as plain wire data: what ``codec.encode`` of its ``CheckResult`` holds.

        The service encodes this directly; building ~2 models per pair was
        most of a check's cost.
        """
        inputs, raw = self._search(request)
        return self._assemble(request, inputs, solution(*raw))

    def check_bytes(self, request: CheckRequest) -> bytes:
        """``codec.dumps(self.check_wire(request))``, msgpack, without building the dicts.

        The service's reply to a msgpack check (a third of its time went into
        the dicts and their packing); identical bytes, held so by the tests.
        """
        inputs, raw = self._search(request)
        res, ends, count, cuts, touched, n_empty = raw
        rare = n_empty or touched or request.include_tubes or inputs.unobserved or inputs.ignored
        if rare or not result_bytes.SUPPORTED:
            # errors, mended sets, tubes, unobserved obstacles and ignored fields are rare:
            # the dicts say them
            return codec.dumps(self._assemble(request, inputs, solution(*raw)))
        return result_bytes.pack(inputs.tubes, inputs.paths, inputs.kappa, res, ends, count, cuts)

    def _search(self, request: CheckRequest) -> tuple[Inputs, tuple[Any, ...]]:
        """A check's ``_inputs`` and the compiled pass over them."""
        inputs = self._inputs(request)
        try:
            raw = search(
                inputs.tubes, inputs.paths, request.safety_distance, inputs.kappa, request.horizon
            )
        except SearchBudget as e:
            raise TooLarge(str(e), details={"budget": "search"}) from None
        if not raw[5] and not np.isfinite(raw[0][2:]).all():  # spans fine, a distance is not
            # the schema's bounds keep every distance finite; never send one that is not
            raise Internal("a check overflowed: a distance or its time is not finite")
        return inputs, raw

    def _inputs(self, request: CheckRequest) -> Inputs:
        """The tubes (request order, each once), paths and κ of a check; unknown obstacles,
        bad trajectories, a check past ``max_check_work`` and a check of nothing raise."""
        _held(request)
        unobserved: list[str] = []
        self.store.sweep_if_due()
        if request.obstacles is None:
            refused = self.store.refused()
            if refused:
                held = self.config.store.max_obstacles
                raise Overloaded(
                    f"the service holds its cap of {held:,} obstacles and refused "
                    f"{len(refused):,} that may still be live ({_names(refused)}): a check "
                    "against every known obstacle would miss them; name the obstacles to "
                    "check, or raise the cap",
                    details={"cap": held, "refused": refused[:32]},
                )
            names, unobserved = self.store.partition()
            if not names:
                raise InsufficientData(
                    "no obstacle is tracked (none observed yet, or every one evicted by the "
                    "TTL): a check against every observed "
                    "obstacle would check nothing, and that is never 'safe'",
                    details={"unobserved": unobserved[:32]} if unobserved else None,
                )
            check_width(  # the bound of a named list, and its why
                len(names),
                "a check against every observed obstacle",
                "name the obstacles to check (those near the candidates, say)",
            )
        else:
            names = list(dict.fromkeys(request.obstacles))
            if not names:  # the schema refuses it too; a model built without validation may not
                raise InvalidRequest("obstacles: an empty list would check nothing")
        unknown = [n for n in names if n not in self.store]
        if unknown:
            capped = set(unknown) & set(self.store.refused())
            raise UnknownObstacle(
                f"obstacles not tracked: {_names(unknown)}"
                + (" (refused at the cap here: another replica may hold them)" if capped else ""),
                # replicas near the cap may have taken different ones: the client asks on
                details={"obstacles": unknown, "retry_elsewhere": True}
                if capped
                else {"obstacles": unknown},
            )
        paths: list[Path] = []
        for i, traj in enumerate(request.trajectories):
            try:
                paths.append(from_model(traj, i))
            except ValueError as e:
                raise InvalidRequest(f"trajectories.{i}: {e}") from None
        cap = self.config.max_check_work
        if cap is not None:
            work = len(names) * sum(len(p.breakpoints) - 1 for p in paths)
            if work > cap:
                raise TooLarge(
                    f"a check of {work:,} candidate pieces × obstacles exceeds the cap of "
                    f"{cap:,}: name fewer obstacles, or split the candidates",
                    details={"work": work, "cap": cap},
                )
        tubes: list[TubeModel] = []
        for n in names:
            try:
                tubes.append(self.model(n))
            except UnknownObstacle:
                raise UnknownObstacle(
                    f"obstacle {n!r} was evicted while checking", details={"obstacles": [n]}
                ) from None
        kappa = kappa_for(request.kappa, request.confidence)
        return Inputs(tubes, paths, kappa, unobserved, ignored_fields(request))

    def _assemble(self, request: CheckRequest, inputs: Inputs, sol: Solution) -> dict[str, Any]:
        """The wire dicts of a solved check (or the error of a span left empty)."""
        tubes, paths, kappa = inputs.tubes, inputs.paths, inputs.kappa
        width = len(tubes)
        if sol.empty:
            k = next(k for k, (lo, hi) in enumerate(zip(sol.lo, sol.hi, strict=True)) if hi < lo)
            j, i = divmod(k, width)
            raise InvalidRequest(
                f"trajectories.{j}: {_why_empty(paths[j], tubes[i], request.horizon)}",
                details={"trajectory": j, "obstacle": tubes[i].obstacle},
            )
        out: list[dict[str, Any]] = []
        least, where, span_lo, span_hi = sol.least, sol.where, sol.lo, sol.hi
        for j, path in enumerate(paths):
            obstacles = []
            first = math.inf
            for i, t in enumerate(tubes):
                k = j * width + i
                ax, ay, box, hit = sol.sets(k)
                if hit and hit[0][0] < first:
                    first = hit[0][0]
                obstacles.append(
                    {
                        "obstacle": t.obstacle,
                        "version": t.version,
                        "as_of": t.as_of,
                        "kappa": kappa,
                        "collision": bool(hit),
                        "intervals": hit,
                        "box_intervals": box,
                        "axis_intervals": {"x": ax, "y": ay},
                        "min_distance": least[k],
                        "min_distance_time": where[k],
                        "span": (span_lo[k], span_hi[k]),
                    }
                )
            trajectory: dict[str, Any] = {"trajectory": path.name, "safe": first == math.inf}
            if first != math.inf:
                trajectory["first_collision"] = first
            if width:
                row = least[j * width : (j + 1) * width]
                k = j * width + row.index(min(row))
                trajectory["min_distance"] = least[k]
                trajectory["min_distance_time"] = where[k]
            trajectory["obstacles"] = obstacles
            out.append(trajectory)
        wire: dict[str, Any] = {"results": out}
        if request.include_tubes:
            end = max(
                (hi for lo, hi in zip(span_lo, span_hi, strict=True) if hi >= lo), default=None
            )
            wire["tubes"] = [
                t.to_wire(max(end or 0.0, self.default_until(t)), kappa).model_dump(
                    mode="json", exclude_none=True
                )
                for t in tubes
            ]
        if inputs.unobserved:
            wire["unobserved"] = inputs.unobserved
        if inputs.ignored:
            wire["ignored"] = inputs.ignored
        return wire


@dataclass(slots=True)
class Inputs:
    """What a check runs on."""

    tubes: list[TubeModel]
    """Request order, each obstacle once."""
    paths: list[Path]
    kappa: float
    unobserved: list[str]
    """Obstacles a default check left out: an intention but no observation (no tube)."""
    ignored: list[str]
    """Fields of the request no model defines (``ignored_fields``)."""


def _held(request: CheckRequest) -> None:
    """The schema's bounds on a check's numbers, again: a caller may have assigned to the
    model since it was built (pydantic checks construction only), and the engine would take
    a negative Δ or a confidence of 1.5 as they come."""
    d, k, c = request.safety_distance, request.kappa, request.confidence
    if not (isinstance(d, (int, float)) and 0 < d <= MAX_COORDINATE):
        raise InvalidRequest(
            f"safety_distance: expected a value in (0, {MAX_COORDINATE:g}], got {d!r}"
        )
    if k is not None and not (isinstance(k, (int, float)) and 0 < k <= MAX_KAPPA):
        raise InvalidRequest(f"kappa: expected a value in (0, {MAX_KAPPA:g}], got {k!r}")
    if c is not None and not (isinstance(c, (int, float)) and 0 < c < 1):
        raise InvalidRequest(f"confidence: expected a value in (0, 1), got {c!r}")


def _valid_id(obstacle: str) -> None:
    """``InvalidRequest`` for a string that is no obstacle id (the Client's error for it)."""
    try:
        check_obstacle_id(obstacle)
    except ValueError as e:
        raise InvalidRequest(f"obstacle: {e}", details={"obstacle": obstacle}) from None


def _why_empty(path: Path, tube: TubeModel, horizon: tuple[float, float] | None) -> str:
    """Why a path's checked span against ``tube`` is empty (SPEC §3: domain ∩ [t_b, ∞) ∩
    horizon), naming the cause that applies."""
    where = f"the trajectory [{path.t0!r}, {path.t1!r}]"
    if horizon is not None and (path.t1 < horizon[0] or path.t0 > horizon[1]):
        return f"{where} lies outside the horizon [{horizon[0]!r}, {horizon[1]!r}]"
    end = path.t1 if horizon is None else min(path.t1, horizon[1])
    part = where if end == path.t1 else f"{where} within the horizon"
    return (
        f"nothing to check against obstacle {tube.obstacle!r}: {part} ends at {end!r}, "
        f"before its newest observation {tube.as_of!r}"
    )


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
