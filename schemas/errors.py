"""Error codes and the exceptions built from them.

Exception hierarchy::

    Exception
    └── TubecastError               any tubecast failure; ``.code`` names it
        │   wire codes (``ERROR_CODES``): sent in ``Error`` replies
        ├── InvalidRequest          invalid_request      the message is malformed or out of range
        ├── UnknownObstacle         unknown_obstacle     a named obstacle is not tracked
        ├── InsufficientData        insufficient_data    too little data to predict
        ├── TooLarge                too_large            payload or check work over its cap
        ├── UnsupportedVersion      unsupported_version  wrong protocol version chunk
        ├── Overloaded              overloaded           the service sheds load; retry later
        ├── Internal                internal             the service failed (a bug)
        │   client codes (``CLIENT_CODES``): raised by the client, never sent
        └── TransportError          transport            no answer reached the client
            ├── Timeout             timeout              none before the deadline
            │                                            (also a builtin ``TimeoutError``)
            └── NoReplica           no_replica           no service answered at all

The service raises these and maps them onto ``Error`` replies; the client
raises them again from the replies it receives, so the same ``except`` works
in process and over zenoh. A ``TransportError`` means nothing was decided:
its codes are the client's own, so they never pass for a service's answer.
"""

from __future__ import annotations

from typing import Any, ClassVar, Final

INVALID_REQUEST: Final = "invalid_request"
"""The request could not be decoded or failed validation; not retryable."""
UNKNOWN_OBSTACLE: Final = "unknown_obstacle"
"""An obstacle named by the request is not tracked. Never reported as safe."""
INSUFFICIENT_DATA: Final = "insufficient_data"
"""The obstacle is known but its window holds no usable observation."""
TOO_LARGE: Final = "too_large"
"""The payload exceeds the 4 MB cap, or a check the service's work cap (``--max-check-work``).
A list longer than its schema allows (65 trajectories, 10,001 items) is ``invalid_request``."""
UNSUPPORTED_VERSION: Final = "unsupported_version"
"""The key expression names a protocol version this service does not speak."""
OVERLOADED: Final = "overloaded"
"""The service is saturated; retry later or on another replica."""
INTERNAL: Final = "internal"
"""Unexpected failure inside the service; a bug worth reporting."""

ERROR_CODES: Final = (
    INVALID_REQUEST,
    UNKNOWN_OBSTACLE,
    INSUFFICIENT_DATA,
    TOO_LARGE,
    UNSUPPORTED_VERSION,
    OVERLOADED,
    INTERNAL,
)
"""Every code an ``Error`` reply may carry."""

TRANSPORT: Final = "transport"
"""The client got no answer it could use (closed, or the session failed); client side only."""
TIMEOUT: Final = "timeout"
"""No reply arrived before the client's deadline; client side only."""
NO_REPLICA: Final = "no_replica"
"""No service answered the query; client side only."""

CLIENT_CODES: Final = (TRANSPORT, TIMEOUT, NO_REPLICA)
"""Codes of the client's own failures: never on the wire, so never in :data:`ERROR_CODES`."""

RETRYABLE_CODES: Final = frozenset({OVERLOADED})
"""Codes a client may retry (on the same or another replica)."""


class TubecastError(Exception):
    """Base of every tubecast failure; ``code`` is one of :data:`ERROR_CODES`, or of
    :data:`CLIENT_CODES` for a ``TransportError``."""

    code: ClassVar[str] = INTERNAL

    def __init__(self, message: str, *, details: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.message!r})"


class InvalidRequest(TubecastError):
    code = INVALID_REQUEST


class UnknownObstacle(TubecastError):
    code = UNKNOWN_OBSTACLE


class InsufficientData(TubecastError):
    code = INSUFFICIENT_DATA


class TooLarge(TubecastError):
    code = TOO_LARGE


class UnsupportedVersion(TubecastError):
    code = UNSUPPORTED_VERSION


class Overloaded(TubecastError):
    code = OVERLOADED


class Internal(TubecastError):
    code = INTERNAL


class TransportError(TubecastError):
    """The client could not get an answer; nothing was decided. Retryable."""

    code = TRANSPORT


class Timeout(TransportError, TimeoutError):
    """No reply arrived before the client's deadline (``except TimeoutError`` catches it)."""

    code = TIMEOUT


class NoReplica(TransportError):
    """The query matched no service, or every service dropped it."""

    code = NO_REPLICA


_BY_CODE: dict[str, type[TubecastError]] = {
    cls.code: cls
    for cls in (
        InvalidRequest,
        UnknownObstacle,
        InsufficientData,
        TooLarge,
        UnsupportedVersion,
        Overloaded,
        Internal,
    )
}


def exception_for(code: str, message: str, details: dict[str, Any] | None = None) -> TubecastError:
    """Build the exception that matches a wire ``code``. Any other code maps to ``Internal``,
    a client code too: a service that sends one has failed, it did not time out."""
    cls = _BY_CODE.get(code, Internal)
    return cls(message, details=details)
