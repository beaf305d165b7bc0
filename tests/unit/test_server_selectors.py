"""``server.selectors``: selector parameters are read strictly."""

from __future__ import annotations

import pytest
import zenoh

from tubecast.schemas import InvalidRequest
from tubecast.service.server.selectors import float_param


@pytest.mark.parametrize(
    ("text", "value"),
    [("kappa=3", 3.0), ("kappa=-2.5e1", -25.0), ("kappa=+.5", 0.5), ("kappa=7.", 7.0), ("", None)],
)
def test_a_number_is_read_as_json_writes_it(text: str, value: float | None) -> None:
    assert float_param(zenoh.Parameters(text), "kappa") == value


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("kappa=", "got nothing"),  # a bare name would be a tube at the default κ
        ("kappa=1_000", "expected a number"),  # float() alone reads these three
        ("kappa=infinity", "expected a number"),
        ("kappa=nan", "expected a number"),
        ("kappa=1e999", "finite"),
        ("kappa=0x10", "expected a number"),
    ],
)
def test_anything_else_is_refused_naming_the_parameter(text: str, why: str) -> None:
    with pytest.raises(InvalidRequest, match=f"kappa: .*{why}"):
        float_param(zenoh.Parameters(text), "kappa")
