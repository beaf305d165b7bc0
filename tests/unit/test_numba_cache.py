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
        "import os, tubecast.service.predictor, tubecast.service.result_bytes; "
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
