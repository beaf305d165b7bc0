"""Where numba keeps its compiled kernels: a copy in a temporary folder when
``NUMBA_CACHE_DIR`` cannot be written; and no kernel loaded from a stale cache.

numba refuses to decorate a ``cache=True`` function whose cache folder it cannot
write ("no locator available"), so the service would die at import when the image
runs as another user (Kubernetes' ``runAsUser``, OpenShift's random ids) or with a
read-only root file system. A copy keeps the kernels the image compiled.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import os
import shutil
import tempfile

log = logging.getLogger("tubecast.service")

STAMP = "tubecast-kernels.sha256"
"""The digest of the kernels' sources that a cache folder's files were compiled from."""

COPY: str | None = None
"""The copy ``ensure_writable`` made in this process, if any (removed at exit)."""


def writable(path: str) -> bool:
    """Whether a file can be made in ``path`` (made if missing); ``os.access`` is True for
    root on a read-only file system."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            return True
    except OSError:
        return False


def ensure_writable() -> str | None:
    """Point ``NUMBA_CACHE_DIR`` at a writable copy of itself when it cannot be written;
    the copy's path, or None when nothing changed. Call before numba is imported (it
    reads the variable then)."""
    path = os.environ.get("NUMBA_CACHE_DIR")
    if not path or writable(path):
        return None
    try:
        copy = tempfile.mkdtemp(prefix="tubecast-numba-")
    except OSError:
        log.warning(
            "NUMBA_CACHE_DIR %s cannot be written and neither can the temporary folder: "
            "numba will refuse to load the kernels; mount a writable folder there",
            path,
        )
        return None
    try:
        if os.path.isdir(path):
            shutil.copytree(path, copy, dirs_exist_ok=True)
    except OSError as e:  # unreadable too (another user's 0700 folder): compile afresh
        log.warning("NUMBA_CACHE_DIR %s cannot be copied (%s): the kernels compile", path, e)
    global COPY
    COPY = copy
    atexit.register(shutil.rmtree, copy, ignore_errors=True)  # each start made its own
    os.environ["NUMBA_CACHE_DIR"] = copy
    log.info("NUMBA_CACHE_DIR %s cannot be written: using a copy in %s", path, copy)
    return copy


def drop_stale(source_dir: str) -> int:
    """Delete numba's cache files of the modules in ``source_dir`` when any of them changed
    since those files were written; how many were deleted.

    numba checks a cached function against its own file only, but a kernel inlines
    helpers from sibling modules: after an edit of one, the cached caller would run
    the helper's old code. So every module's cache goes when any module's source does.
    Call before the kernels are first called.
    """
    names = sorted(f for f in os.listdir(source_dir) if f.endswith(".py"))
    digest = hashlib.sha256()
    for name in names:
        with open(os.path.join(source_dir, name), "rb") as source:
            digest.update(name.encode() + b"\0" + source.read() + b"\0")
    stamp = digest.hexdigest()
    root = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(source_dir, "__pycache__")
    path = os.path.join(root, STAMP)
    try:
        with open(path, encoding="ascii") as f:
            if f.read().strip() == stamp:
                return 0
    except OSError:
        pass
    stems = tuple(n[:-3] + "." for n in names)
    dropped = 0
    for folder, _, files in os.walk(root):
        for name in files:
            if name.endswith((".nbi", ".nbc")) and name.startswith(stems):
                try:
                    os.remove(os.path.join(folder, name))
                    dropped += 1
                except OSError:  # another process's, or read-only: numba's own check remains
                    pass
    try:
        os.makedirs(root, exist_ok=True)
        with open(path, "w", encoding="ascii") as f:
            f.write(stamp + "\n")
    except OSError:
        pass
    return dropped
