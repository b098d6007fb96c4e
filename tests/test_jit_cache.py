"""numba's disk cache never serves a kernel whose compiled-in callees changed (sim.jit.refresh_cache_on_change)."""

import os
import subprocess
import sys
from pathlib import Path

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


@pytest.mark.skipif(not jit.JIT_ENABLED, reason="needs numba: its disk cache is what is checked")
def test_a_kernel_runs_its_callees_new_code_after_they_change(tmp_path):
    """End to end, each import in a fresh process (numba's disk cache between them): g compiles f in from
    another file; after f's file changes, g computes with the new f, not its cached copy."""
    repo = Path(__file__).resolve().parents[1]
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "loop.py").write_text(
        "from sim.jit import kernel, refresh_cache_on_change\n"
        "refresh_cache_on_change(__file__, ('pkg/dep.py',))\n"
        "from pkg.dep import f\n\n\n"
        "@kernel\ndef g(x):\n    return f(x) * 2.0\n")

    def g_of_1() -> float:
        code = f"import sys; sys.path[:0] = [{str(tmp_path)!r}, {str(repo)!r}]; from pkg.loop import g; print(g(1.0))"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        return float(out.stdout.split()[-1])

    (pkg / "dep.py").write_text("from sim.jit import kernel\n\n\n@kernel\ndef f(x):\n    return x + 1.0\n")
    assert g_of_1() == 4.0
    assert g_of_1() == 4.0  # from the cache
    assert list((pkg / "__pycache__").glob("loop.g-*.nbi"))  # (it was cached)
    (pkg / "dep.py").write_text("from sim.jit import kernel\n\n\n@kernel\ndef f(x):\n    return x + 2.0\n")
    assert g_of_1() == 6.0
