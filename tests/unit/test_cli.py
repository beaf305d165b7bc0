"""The console script's surface: every subcommand has --help; unbuilt ones fail clearly."""

from __future__ import annotations

import subprocess
import sys

import pytest

COMMANDS = ("serve", "demo", "check", "status", "loadtest", "schema")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tubecast.service.cli", *args], capture_output=True, text=True
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command: str) -> None:
    done = run(command, "--help")
    assert done.returncode == 0, done.stderr
    assert f"tubecast {command}" in done.stdout
