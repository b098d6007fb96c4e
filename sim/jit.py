"""The one switch for compiled kernels, and the decorator that applies it.

Kernels (``*_kernel.py`` modules, ``bridge.compiled_loop``) are plain Python
functions over float64 arrays and scalars in numba's nopython subset. With
numba installed they are compiled on first call and cached on disk
(``cache=True``: the cost is paid once per machine and source version);
``QUADLINK_NO_JIT=1`` leaves them plain Python, e.g. to debug them or to check
their results. numba itself is imported by the first ``@kernel`` (a kernel
module's import), never by this module alone.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Callable, TypeVar

JIT_ENABLED: bool = (os.environ.get("QUADLINK_NO_JIT", "").strip().lower() in ("", "0", "false", "no")
                     and importlib.util.find_spec("numba") is not None)

F = TypeVar("F", bound=Callable)


def kernel(fn: F) -> F:
    """``numba.njit(cache=True)(fn)`` when JIT_ENABLED, else ``fn`` itself."""
    if not JIT_ENABLED:
        return fn
    import numba

    return numba.njit(cache=True)(fn)


def refresh_cache_on_change(kernel_file: str, dependencies: tuple[str, ...]) -> None:
    """Invalidate ``kernel_file``'s numba cache when a file its kernels compile in has changed.

    numba keys a cached kernel on its own source file only (its contents' hash since numba
    0.57, its mtime and size before), so a kernel that calls kernels of other files would keep
    running their old code after they change. This hashes the dependencies (paths relative to
    the repository root) and, when the hash differs from the one recorded beside the cache,
    deletes ``kernel_file``'s cache entries wherever numba may keep them and touches the file
    (content unchanged, for the mtime-keyed versions): numba then recompiles. Does nothing when
    JIT is off.
    """
    if not JIT_ENABLED:
        return
    import hashlib
    from pathlib import Path

    src = Path(kernel_file).resolve()
    root = src.parent.parent  # the repository root: the first folder above the kernel holding the dependencies
    for up in src.parents:
        if dependencies and (up / dependencies[0]).is_file():
            root = up
            break
    h = hashlib.sha256()
    for rel in dependencies:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    digest = h.hexdigest()
    stamp = src.parent / "__pycache__" / f"{src.stem}.kernel-deps"
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    try:
        for folder in _numba_cache_dirs(src):
            for entry in (*folder.glob(f"{src.stem}.*.nbi"), *folder.glob(f"{src.stem}.*.nbc")):
                entry.unlink(missing_ok=True)
        os.utime(src)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # read-only install: the cache may be stale, as numba's own behaviour
        pass


def _numba_cache_dirs(src: "Path") -> list["Path"]:
    """Where numba may keep ``src``'s compiled kernels: the folder of each of its cache locators that
    takes the file (NUMBA_CACHE_DIR, the in-tree ``__pycache__``, the user-wide cache), else the
    ``__pycache__`` beside it."""
    from pathlib import Path

    dirs = [src.parent / "__pycache__"]
    try:
        from numba.core.caching import _CacheImpl

        locators = list(_CacheImpl._locator_classes)
    except (ImportError, AttributeError):  # another numba layout: the in-tree folder only
        return dirs

    def probe() -> None:  # a function "of" src for the locators (they read its first line number)
        pass

    for cls in locators:
        try:
            loc = cls.from_function(probe, str(src))
        except Exception:  # noqa: BLE001 - a locator that does not take this file
            continue
        if loc is not None and Path(loc.get_cache_path()) not in dirs:
            dirs.append(Path(loc.get_cache_path()))
    return dirs
