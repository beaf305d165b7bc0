"""What the replies to a query say: answers, coded errors, silence, and their merging.

A zenoh reply is a service's answer (a sample), its coded error, or zenoh's own
timeout, which is silence. ``Replies`` collects one round's, either until the first
answer settles it or from every replica that answers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TypeVar

import zenoh
from pydantic import BaseModel

from tubecast.schemas import (
    Error,
    IngestReply,
    Rejection,
    Result,
    Timeout,
    TubecastError,
    codec,
    errors,
)

M = TypeVar("M", bound=BaseModel | Result)

Answer = zenoh.Sample | TubecastError
"""A replica's answer to a query, or its coded error."""

UNATTRIBUTED = "unattributed-"
"""Stands in for the zenoh id of a reply that does not carry its replier's."""


def answer_of(reply: zenoh.Reply) -> Answer | None:
    """A reply as the service's answer or error; None for zenoh's own timeout (silence)."""
    if reply.ok is not None:
        return reply.ok
    if reply.err is None or zenoh_timed_out(reply.err):
        return None
    return error_from(reply.err)


def zenoh_timed_out(err: zenoh.ReplyError) -> bool:
    """zenoh answers a query that outlived its timeout with this error, not with silence."""
    return err.payload.to_bytes() == b"Timeout"


def error_from(err: zenoh.ReplyError) -> TubecastError:
    """A service's ``Error`` reply as its exception; one that does not decode is the
    service's failure (``Internal``)."""
    try:
        # the request cap still holds: an error is a line or two, a huge one is not ours
        enc = codec.media_type(err.encoding)
        e = codec.decode(Error, err.payload.to_bytes(), enc, strict_keys=False)
    except TubecastError:
        return errors.Internal(f"undecodable error reply: {err.payload.to_bytes()[:200]!r}")
    return errors.exception_for(e.code, e.message, e.details)


def is_final(answer: Answer | None) -> bool:
    """An error that asking again, or elsewhere, would not change (a replica that refuses a
    check because it has not synced says so in ``details``: another one may answer)."""
    if not isinstance(answer, TubecastError) or answer.code in errors.RETRYABLE_CODES:
        return False
    return not (answer.details or {}).get("retry_elsewhere")


def decode_reply(model: type[M], sample: zenoh.Sample) -> M:
    """A service's good reply as ``model``; one that does not decode is the service's fault
    (``Internal``), never the caller's ``InvalidRequest``."""
    try:
        payload, enc = sample.payload.to_bytes(), codec.media_type(sample.encoding)
        return codec.decode_reply(model, payload, enc)
    except TubecastError as e:
        raise errors.Internal(
            f"the reply on {sample.key_expr} is not a valid {model.__name__}: {e.message}"
        ) from None


def first_refusal(bad: dict[str, TubecastError]) -> tuple[str, TubecastError] | None:
    """The refusal to act on among replicas' (their zenoh id and error): one a retry may
    change first."""
    return min(bad.items(), key=lambda refusal: is_final(refusal[1]), default=None)


def merge_ingest_replies(replies: list[tuple[str, IngestReply]], total: int) -> IngestReply:
    """One ``IngestReply`` for the replicas' own: the same when they agree; otherwise
    an item any replica rejected is rejected (naming that replica), so ``accepted``
    counts what every replica stored."""
    first = replies[0][1]
    if all(r == first for _, r in replies[1:]):
        return first
    rejected: dict[tuple[str, int], Rejection] = {}
    for zid, r in replies:
        for x in r.rejected:
            if (x.item, x.index) not in rejected:
                rejected[(x.item, x.index)] = x.model_copy(
                    update={"message": f"{x.message} (replica {zid})"}
                )
    order = sorted(rejected, key=lambda k: (k[0] != "observations", k[1]))
    return IngestReply(
        accepted=total - len(rejected),
        duplicates=min(r.duplicates for _, r in replies),
        rejected=[rejected[k] for k in order],
        ignored=first.ignored,  # the request's fields: the same for every replica
    )


def acknowledgement(
    total: int, expected: Callable[[], Iterable[str]], what: str = "write"
) -> Callable[[Replies], IngestReply | TubecastError | None]:
    """``Query.decide`` of an acknowledged write of ``total`` items that every replica of
    ``expected()`` must store: the merged reply, or an error that says which replicas
    stored it and which refused or stayed silent."""

    def acknowledged(replies: Replies) -> IngestReply | TubecastError | None:
        stored = {zid: decode_reply(IngestReply, s) for zid, s in replies.good.items()}
        seen = set(stored) | set(replies.bad)
        missing = sorted(set(expected()) - seen) if replies.attributed() else []
        refusal = first_refusal(replies.bad)
        if (refusal or missing) and stored:
            where = f"stored by replica {', '.join(sorted(stored))}, not by "
            if refusal is not None:
                zid, e = refusal
                return type(e)(f"{e.message} ({where}{zid})", details=e.details)
            return Timeout(f"{what} {where}{', '.join(missing)} (no answer)")
        if refusal is not None:
            return refusal[1]
        return merge_ingest_replies(list(stored.items()), total) if stored else None

    return acknowledged


class Replies:
    """The replies of one query round.

    ``every`` False: the round asks replicas in turn for one answer, and ``first`` is
    the first good reply, else the first error (None: silence); a good reply, or a first
    error no retry would change, settles the round. ``every`` True: the round asks every
    replica on one key and waits for all of them; ``good`` and ``bad`` hold each replier's
    answer (a good reply wins over the same replier's error), ``samples`` every good reply
    in the order it came."""

    __slots__ = ("bad", "every", "first", "good", "samples")

    def __init__(self, every: bool) -> None:
        self.every = every
        self.first: Answer | None = None
        self.good: dict[str, zenoh.Sample] = {}
        self.bad: dict[str, TubecastError] = {}
        self.samples: list[zenoh.Sample] = []

    @property
    def consolidation(self) -> zenoh.ConsolidationMode | None:
        """How zenoh should consolidate the replies: every replica replies on the same key,
        and zenoh's default keeps one (a refusal could hide behind an acknowledgement)."""
        return zenoh.ConsolidationMode.NONE if self.every else None

    def settles(self, answer: Answer | None) -> bool:
        """Whether ``answer``, from a hedge, settles the round whatever came before."""
        return not self.every and (isinstance(answer, zenoh.Sample) or is_final(answer))

    def add(self, reply: zenoh.Reply, answer: Answer) -> bool:
        """Record ``answer`` (of ``reply``); True when the round is settled."""
        if self.every:
            rid = reply.replier_id
            n = len(self.good) + len(self.bad)
            zid = str(rid.zid) if rid is not None else f"{UNATTRIBUTED}{n}"
            if isinstance(answer, zenoh.Sample):
                self.good[zid] = answer
                self.bad.pop(zid, None)
                self.samples.append(answer)
            elif zid not in self.good:
                self.bad[zid] = answer
            return False
        if isinstance(answer, zenoh.Sample):
            self.first = answer
            return True
        if self.first is None:
            self.first = answer
        return is_final(self.first)

    def settle(self, answer: Answer) -> None:
        """A hedge's answer that ``settles`` the round: the round's outcome."""
        self.first = answer

    def attributed(self) -> bool:
        """Whether every reply named its replier (a reply without cannot be matched to a
        replica's token)."""
        return not any(z.startswith(UNATTRIBUTED) for z in (*self.good, *self.bad))
