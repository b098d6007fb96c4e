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

    numba keys a cached kernel on its own source file's stamp (mtime, size) only, so a kernel
    that calls kernels of other files would keep running their old code after they change.
    This hashes the dependencies (paths relative to the repository root) and, when the hash
    differs from the one recorded beside the cache, touches ``kernel_file`` (content unchanged),
    which makes numba recompile. Does nothing when JIT is off.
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
        os.utime(src)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # read-only install: the cache may be stale, as numba's own behaviour
        pass
