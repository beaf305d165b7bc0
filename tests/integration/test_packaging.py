"""The real wheel installs only the ``tubecast`` namespace (README, Architecture)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built from a copy of the sources: setuptools builds in the source
    tree's ``build/``, which two builds at once (parallel workers) would share."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE", "schemas", "client", "service"):
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        elif (ROOT / name).exists():
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("dist")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(src),
        ],
        check=True,
        timeout=300,
    )
    (built,) = out.glob("tubecast-*.whl")
    return built


def test_wheel_holds_only_the_namespace(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"tubecast"}
    assert "tubecast/__init__.py" not in names  # PEP 420 namespace
    for pkg in ("schemas", "client", "service"):
        assert f"tubecast/{pkg}/__init__.py" in names
        assert f"tubecast/{pkg}/py.typed" in names
    assert "tubecast/schemas/json/CheckRequest.schema.json" in names
    # every package folder of the source tree ships, with its py.typed
    for init in sorted(ROOT.glob("*/**/__init__.py")):
        rel = init.relative_to(ROOT)
        if rel.parts[0] not in ("schemas", "client", "service"):
            continue
        assert f"tubecast/{rel.as_posix()}" in names, rel
        assert f"tubecast/{rel.parent.as_posix()}/py.typed" in names, rel.parent
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert (
        "tubecast = tubecast.service.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
    )


def test_installed_wheel_imports_namespaced_names_only(wheel: Path, tmp_path: Path) -> None:
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
    )
    probe = (
        "import importlib, sys\n"
        "import tubecast.client, tubecast.schemas, tubecast.service\n"
        f"assert tubecast.client.__file__.startswith({str(target)!r}), tubecast.client.__file__\n"
        "for bare in ('client', 'schemas', 'service'):\n"
        "    try:\n"
        "        importlib.import_module(bare)\n"
        "    except ModuleNotFoundError:\n"
        "        continue\n"
        "    sys.exit(f'bare import {bare} worked')\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-P", "-c", probe],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
