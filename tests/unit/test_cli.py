"""The console script's surface: every subcommand has --help; unbuilt ones fail clearly."""

from __future__ import annotations

import subprocess
import sys

import pytest

COMMANDS = ("serve", "demo", "check", "status", "loadtest", "schema", "router")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tubecast.service.cli", *args], capture_output=True, text=True
    )


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command: str) -> None:
    done = run(command, "--help")
    assert done.returncode == 0, done.stderr
    assert f"tubecast {command}" in done.stdout


def test_service_commands_without_the_extra_say_what_to_install() -> None:
    code = (
        "import sys; sys.modules['scipy'] = None\n"
        "from tubecast.service.cli import main\n"
        "sys.exit(main(['serve']))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode != 0
    assert "pip install 'tubecast[service]'" in done.stderr


def test_unknown_subcommand_fails_clearly() -> None:
    done = run("frobnicate")
    assert done.returncode == 2 and "invalid choice" in done.stderr
