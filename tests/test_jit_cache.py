"""numba's disk cache never serves a kernel whose compiled-in callees changed (sim.jit.refresh_cache_on_change)."""

import os

import pytest

from sim import jit


@pytest.fixture
def tree(tmp_path, monkeypatch):
    monkeypatch.setattr(jit, "JIT_ENABLED", True)
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "loop.py").write_text("# the kernel that compiles the others in\n")
    (pkg / "dep.py").write_text("X = 1\n")
    return pkg


def stamp(path):
    return os.stat(path).st_mtime_ns


def test_a_changed_dependency_touches_the_kernel_file_once(tree):
    loop = tree / "loop.py"
    os.utime(loop, ns=(1_000_000_000, 1_000_000_000))
    jit.refresh_cache_on_change(str(loop), ("pkg/dep.py",))
    first = stamp(loop)
    assert first != 1_000_000_000  # first sight of these dependencies: touched
    os.utime(loop, ns=(2_000_000_000, 2_000_000_000))
    jit.refresh_cache_on_change(str(loop), ("pkg/dep.py",))
    assert stamp(loop) == 2_000_000_000  # unchanged dependencies: the cache stays valid
    (tree / "dep.py").write_text("X = 2\n")
    jit.refresh_cache_on_change(str(loop), ("pkg/dep.py",))
    assert stamp(loop) != 2_000_000_000  # changed: numba sees a new stamp and recompiles
    assert loop.read_text() == "# the kernel that compiles the others in\n"


def test_without_jit_nothing_is_touched(tree, monkeypatch):
    monkeypatch.setattr(jit, "JIT_ENABLED", False)
    loop = tree / "loop.py"
    os.utime(loop, ns=(3_000_000_000, 3_000_000_000))
    jit.refresh_cache_on_change(str(loop), ("pkg/dep.py",))
    assert stamp(loop) == 3_000_000_000
    assert not (tree / "__pycache__").exists()
