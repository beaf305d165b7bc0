"""The settings table is the one source of defaults, options, variables and the doc page."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from tubecast.service import PredictorConfig, StoreConfig
from tubecast.service.cli import build_parser
from tubecast.service.server import ServerConfig
from tubecast.service.settings import BY_NAME, SERVE, SETTINGS, markdown

PAGE = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def test_the_configuration_page_holds_the_table_the_code_prints() -> None:
    text = PAGE.read_text(encoding="utf-8")
    begin, end = "<!-- settings table: begin -->\n", "<!-- settings table: end -->"
    table = text[text.index(begin) + len(begin) : text.index(end)]
    assert table == markdown(), "regenerate: python -m tubecast.service.settings"
    out = subprocess.run(
        [sys.executable, "-m", "tubecast.service.settings"], capture_output=True, text=True
    )
    assert out.returncode == 0 and out.stdout == markdown()


@pytest.mark.parametrize(
    ("config", "names"),
    [
        (StoreConfig, ("window", "max_age", "ttl", "max_obstacles", "prior_mean")),
        (ServerConfig, ("namespace", "workers", "sync_timeout", "sync_wait", "max_wait")),
        (PredictorConfig, ("hyper_mode", "calibration", "max_check_work")),
    ],
)
def test_the_config_dataclasses_default_to_the_table(config, names) -> None:
    fields = {f.name: f.default for f in dataclasses.fields(config)}
    for name in names:
        assert fields[name] == BY_NAME[name].default, name


def test_serve_offers_every_setting_with_its_default_and_variable(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for s in SETTINGS:
        if not s.flag:
            assert s.option not in text
            continue
        assert s.option in text, s.name
        if s.choices is not None:
            assert "{" + ",".join(s.choices) + "}" in text, s.name
        if s.group != SERVE:
            continue
        assert f"${s.variable})" in text, s.name
        if s.default is not None:
            assert f"(default {s.default_text.strip('`')}; ${s.variable})" in text, s.name


def test_every_numeric_setting_is_read_from_its_variable(monkeypatch, capsys) -> None:
    """A bad value in a setting's variable stops ``serve`` naming that variable: the
    variable is the table's, not a literal of its own."""
    from tubecast.service.cli import main

    numeric = [s for s in SETTINGS if s.group == SERVE and s.kind in (int, float)]
    assert len(numeric) >= 8
    for s in numeric:
        monkeypatch.setenv(s.variable, "not-a-number")
        with pytest.raises(SystemExit) as e:
            main(["serve"])
        assert s.variable in str(e.value.code), s.name
        monkeypatch.delenv(s.variable)
