"""A cache folder numba cannot write: the kernels load from a copy, the service starts."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tubecast.service.core import numba_cache

UNWRITABLE = "/proc/tubecast-numba-cache"  # even root cannot make a file there


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv"
)
def test_the_service_imports_as_another_user_with_an_unwritable_cache_folder() -> None:
    """numba refused to decorate the kernels ("no locator available") when the image ran
    as another user or read-only, so ``serve`` died at import. Run as ``nobody``, who can
    write neither the cache folder nor the installed sources' ``__pycache__`` (root could:
    numba falls back there)."""
    pytest.importorskip("numba")
    code = (
        "import os, tubecast.service.predictor, tubecast.service.check_reply; "
        "from numba.core import config; "
        "print(os.environ['NUMBA_CACHE_DIR'], config.CACHE_DIR)"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": UNWRITABLE}
    nobody = ["setpriv", "--reuid", "65534", "--regid", "65534", "--clear-groups"]
    done = subprocess.run(
        [*nobody, sys.executable, "-c", code],
        env=env, capture_output=True, text=True, timeout=120, cwd="/",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    used, seen = done.stdout.split()
    assert used == seen and used != UNWRITABLE
    assert not Path(used).exists(), "the copy outlived the process"


def test_an_unwritable_cache_is_copied_and_a_writable_one_is_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    built = tmp_path / "built"
    (built / "sub").mkdir(parents=True)
    (built / "sub" / "kernel.nbi").write_bytes(b"index")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(built))
    assert numba_cache.writable(str(built)) and numba_cache.ensure_writable() is None
    assert not numba_cache.writable(UNWRITABLE)
    # a folder as the image leaves it, but not ours to write: ``writable`` says no
    real = numba_cache.writable
    monkeypatch.setattr(numba_cache, "writable", lambda p: p != str(built) and real(p))
    copy = numba_cache.ensure_writable()
    try:
        assert copy is not None and os.environ["NUMBA_CACHE_DIR"] == copy
        assert numba_cache.COPY == copy
        assert (Path(copy) / "sub" / "kernel.nbi").read_bytes() == b"index"
    finally:
        if copy:
            shutil.rmtree(copy)
    monkeypatch.setattr(numba_cache, "COPY", None)


def test_a_change_to_any_kernel_module_drops_every_cached_kernel(tmp_path, monkeypatch) -> None:
    """numba checks a cached kernel against its own file only; a helper it inlined from a
    sibling module may have changed. Any module's edit drops every module's cache files,
    and an unchanged tree keeps them."""
    from tubecast.service.core.numba_cache import drop_stale

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    (tmp_path / "caller.py").write_text("def check(): pass\n")
    (tmp_path / "helper.py").write_text("def step(): return 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()

    def compiled() -> list[str]:
        for name in ("caller.check-1.py311.nbi", "caller.check-1.py311.0.nbc", "other.f-1.nbi"):
            (cache / name).write_bytes(b"")
        return sorted(p.name for p in cache.iterdir() if p.suffix in (".nbi", ".nbc"))

    compiled()
    assert drop_stale(str(tmp_path)) == 2, "a cache of unknown provenance is dropped"
    assert [p.name for p in cache.glob("*.nb?")] == ["other.f-1.nbi"], "not ours: kept"
    kept = compiled()
    assert drop_stale(str(tmp_path)) == 0
    assert sorted(p.name for p in cache.glob("*.nb?")) == kept, "unchanged sources keep it"
    (tmp_path / "helper.py").write_text("def step(): return 2\n")
    assert drop_stale(str(tmp_path)) == 2, "the caller's cache goes when a helper changes"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "elsewhere"))
    nested = tmp_path / "elsewhere" / "core_123"
    nested.mkdir(parents=True)
    (nested / "helper.step-1.py311.nbi").write_bytes(b"")
    assert drop_stale(str(tmp_path)) == 1, "NUMBA_CACHE_DIR's subfolders are ours too"
