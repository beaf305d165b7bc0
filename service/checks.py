"""The check pipeline: a ``CheckRequest``'s inputs, the compiled search, the answer's dicts.

``Predictor.check``, ``check_wire`` and ``check_bytes`` share it; what a check
decides is in docs/collisions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from tubecast.schemas import (
    InsufficientData,
    Internal,
    InvalidRequest,
    Overloaded,
    TooLarge,
    UnknownObstacle,
)
from tubecast.schemas.limits import MAX_COORDINATE, MAX_KAPPA, MAX_OBSTACLES_PER_CHECK
from tubecast.schemas.models import ignored_fields
from tubecast.schemas.strict import AnyCheckRequest

from .confidence import kappa_for
from .core.collision import SearchBudget, Solution, search
from .core.trajectory import Path, from_model
from .core.tube import TubeModel

if TYPE_CHECKING:
    from .predictor import Predictor


def _names(names: list[str]) -> str:
    """The first ten of ``names``, quoted, and how many more."""
    more = f" (+{len(names) - 10} more)" if len(names) > 10 else ""
    return ", ".join(map(repr, names[:10])) + more


def check_width(count: int, what: str, narrow: str) -> None:
    """``TooLarge`` when ``what`` covers more obstacles than a check may name (4,096): the
    reply grows with obstacles × candidates."""
    if count > MAX_OBSTACLES_PER_CHECK:
        raise TooLarge(
            f"{what} covers {count:,} obstacles, more than the {MAX_OBSTACLES_PER_CHECK:,} "
            f"a check may name: {narrow}",
            details={"obstacles": count, "cap": MAX_OBSTACLES_PER_CHECK},
        )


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


def check_bounds(request: AnyCheckRequest) -> None:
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


def gather(predictor: Predictor, request: AnyCheckRequest) -> Inputs:
    """The tubes (request order, each once), paths and κ of a check; unknown obstacles,
    bad trajectories, a check past ``max_check_work`` and a check of nothing raise."""
    check_bounds(request)
    unobserved: list[str] = []
    predictor.store.sweep_if_due()
    if request.obstacles is None:
        refused = predictor.store.refused()
        if refused:
            held = predictor.config.store.max_obstacles
            raise Overloaded(
                f"the service holds its cap of {held:,} obstacles and refused "
                f"{len(refused):,} that may still be live ({_names(refused)}): a check "
                "against every known obstacle would miss them; name the obstacles to "
                "check, or raise the cap",
                details={"cap": held, "refused": refused[:32]},
            )
        names, unobserved = predictor.store.partition()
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
    unknown = [n for n in names if n not in predictor.store]
    if unknown:
        capped = set(unknown) & set(predictor.store.refused())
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
    cap = predictor.config.max_check_work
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
            tubes.append(predictor.model(n))
        except UnknownObstacle:
            raise UnknownObstacle(
                f"obstacle {n!r} was evicted while checking", details={"obstacles": [n]}
            ) from None
    kappa = kappa_for(request.kappa, request.confidence)
    return Inputs(tubes, paths, kappa, unobserved, ignored_fields(request))


def search_all(inputs: Inputs, request: AnyCheckRequest) -> tuple[Any, ...]:
    """The compiled pass over a check's inputs (``collision.search``'s arrays)."""
    try:
        raw = search(
            inputs.tubes, inputs.paths, request.safety_distance, inputs.kappa, request.horizon
        )
    except SearchBudget as e:
        raise TooLarge(str(e), details={"budget": "search"}) from None
    if not raw[5] and not np.isfinite(raw[0][2:]).all():  # spans fine, a distance is not
        # the schema's bounds keep every distance finite; never send one that is not
        raise Internal("a check overflowed: a distance or its time is not finite")
    return raw


def assemble(
    request: AnyCheckRequest, inputs: Inputs, sol: Solution, predictor: Predictor
) -> dict[str, Any]:
    """The wire dicts of a solved check (or the error of a span left empty)."""
    tubes, paths, kappa = inputs.tubes, inputs.paths, inputs.kappa
    width = len(tubes)
    if sol.empty:
        k = next(k for k, (lo, hi) in enumerate(zip(sol.lo, sol.hi, strict=True)) if hi < lo)
        j, i = divmod(k, width)
        raise InvalidRequest(
            f"trajectories.{j}: {why_empty(paths[j], tubes[i], request.horizon)}",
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
        end = max((hi for lo, hi in zip(span_lo, span_hi, strict=True) if hi >= lo), default=None)
        wire["tubes"] = [
            msgspec.to_builtins(t.to_wire(max(end or 0.0, predictor.default_until(t)), kappa))
            for t in tubes
        ]
    if inputs.unobserved:
        wire["unobserved"] = inputs.unobserved
    if inputs.ignored:
        wire["ignored"] = inputs.ignored
    return wire


def why_empty(path: Path, tube: TubeModel, horizon: tuple[float, float] | None) -> str:
    """Why a path's checked span against ``tube`` is empty (docs/collisions.md: domain ∩ [t_b, ∞) ∩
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
