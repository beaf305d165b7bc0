"""Ingest of a request that failed as a whole: each item validated on its own."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import ValidationError

from tubecast.schemas import (
    IngestReply,
    IngestRequest,
    Intention,
    InvalidRequest,
    Observation,
    Rejection,
    WireModel,
    codec,
)
from tubecast.schemas.limits import MAX_INGEST_ITEMS
from tubecast.schemas.models import MAX_IGNORED

from ..predictor import Predictor


def ingest_itemwise(
    predictor: Predictor, data: Any, whole: InvalidRequest, counts: dict[str, int]
) -> IngestReply:
    """Ingest the items of a request that failed as a whole, each validated on its own.

    Items that fail are rejected with their index, as items the store refuses
    are. A request whose envelope is wrong (not an object, a list that is not
    one, too many items) raises ``whole``: no item of it is stored.
    """
    if not isinstance(data, dict):
        raise whole
    kinds: tuple[tuple[Literal["observations", "intentions"], type[WireModel]], ...] = (
        ("observations", Observation),
        ("intentions", Intention),
    )
    good: dict[str, list[Any]] = {"observations": [], "intentions": []}
    where: dict[str, list[int]] = {"observations": [], "intentions": []}
    rejected: list[Rejection] = []
    lists = [(item, model, data.get(item, [])) for item, model in kinds]
    if any(not isinstance(items, list) or len(items) > MAX_INGEST_ITEMS for _, _, items in lists):
        raise whole  # before any item is looked at: an oversized list costs nothing more
    for item, model, items in lists:
        for i, entry in enumerate(items):
            try:
                good[item].append(codec.validate(model, entry))
                where[item].append(i)
            except InvalidRequest as e:
                rejected.append(Rejection(index=i, item=item, code=e.code, message=e.message))
    try:
        request = IngestRequest.model_validate(good)
    except ValidationError:
        raise whole from None
    reply = predictor.ingest(request, counts=counts)
    for r in reply.rejected:  # indices into the items that were valid: back to the request's
        r.index = where[r.item][r.index]
    ignored = [str(k) for k in data if k not in IngestRequest.model_fields]
    for path in reply.ignored or ():
        kind, j, name = path.split(".", 2)
        ignored.append(f"{kind}.{where[kind][int(j)]}.{name}")
    reply.ignored = ignored[:MAX_IGNORED] or None
    # the order of the usual path: observations, then intentions, each by index
    reply.rejected = sorted(
        rejected + reply.rejected, key=lambda r: (r.item != "observations", r.index)
    )
    return reply
