"""Error codes and their exceptions: wire codes map both ways, client codes never travel."""

from __future__ import annotations

import pytest

from tubecast.schemas import Error, codec, errors


def test_error_codes_map_to_exceptions() -> None:
    assert len(errors.ERROR_CODES) == 7
    for code in errors.ERROR_CODES:
        exc = errors.exception_for(code, "m")
        assert exc.code == code and isinstance(exc, errors.TubecastError)
    assert isinstance(errors.exception_for("unknown_obstacle", "x"), errors.UnknownObstacle)
    assert isinstance(errors.exception_for("bogus", "x"), errors.Internal)
    err = Error(code="unknown_obstacle", message="ghost", details={"obstacles": ["ghost"]})
    assert codec.decode(Error, codec.encode(err)) == err


def test_client_side_errors_have_codes_of_their_own() -> None:
    """No answer reached the client: that is not the service failing (``internal``)."""
    assert errors.TransportError("x").code == errors.TRANSPORT == "transport"
    assert errors.Timeout("x").code == errors.TIMEOUT == "timeout"
    assert errors.NoReplica("x").code == errors.NO_REPLICA == "no_replica"
    assert errors.CLIENT_CODES == ("transport", "timeout", "no_replica")
    assert not set(errors.CLIENT_CODES) & set(errors.ERROR_CODES)  # never on the wire
    assert {cls.code for cls in (errors.Timeout, errors.NoReplica)} <= set(errors.CLIENT_CODES)


@pytest.mark.parametrize("code", ["transport", "timeout", "no_replica"])
def test_a_client_code_off_the_wire_is_the_service_failing(code: str) -> None:
    """``exception_for`` maps wire codes only: a service that sends a client code has
    failed, it did not time out."""
    exc = errors.exception_for(code, "m", {"k": 1})
    assert type(exc) is errors.Internal and exc.code == "internal" and exc.details == {"k": 1}


def test_a_timeout_is_a_builtin_timeout_error() -> None:
    late = errors.Timeout("no reply", details={"tries": 4})
    assert isinstance(late, TimeoutError) and isinstance(late, errors.TransportError)
    assert isinstance(late, errors.TubecastError)
    assert (str(late), late.message, late.details) == ("no reply", "no reply", {"tries": 4})
    assert repr(late) == "Timeout('no reply')"
    with pytest.raises(TimeoutError, match="no reply"):
        raise late
    assert not isinstance(errors.NoReplica("x"), TimeoutError)
    assert not isinstance(errors.TransportError("x"), TimeoutError)
