"""PX4's chain starts the simulator and PX4 only once the companion is ready (``quadlink offboard --ready-file``):
PX4 does not wait for a companion still compiling its kernels, and would fly its boot, take-off wait and
failsafes without it."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from bridge.mock_run import _wait_ready


def test_the_wait_ends_when_the_companion_is_ready(tmp_path: Path) -> None:
    ready = tmp_path / "offboard.ready"
    p = subprocess.Popen([sys.executable, "-c",
                          f"import time, pathlib; time.sleep(0.5); pathlib.Path({str(ready)!r}).write_text('1');"
                          " time.sleep(30)"])
    try:
        t0 = time.perf_counter()
        _wait_ready(ready, p, 20.0)
        waited = time.perf_counter() - t0
        assert ready.exists() and p.poll() is None and 0.4 < waited < 10.0, waited
    finally:
        p.kill()
        p.wait()


def test_the_wait_ends_when_the_companion_exits_or_the_bound_passes(tmp_path: Path) -> None:
    ready = tmp_path / "offboard.ready"
    p = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"])
    _wait_ready(ready, p, 20.0)
    assert p.returncode == 3 and not ready.exists()
    q = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        t0 = time.perf_counter()
        _wait_ready(ready, q, 0.3)
        assert q.poll() is None and time.perf_counter() - t0 >= 0.3
    finally:
        q.kill()
        q.wait()


def test_the_companion_writes_its_ready_file_before_it_serves(tmp_path: Path) -> None:
    """The real program: ready once built (its kernels compiled), then serving until its timeout."""
    root = Path(__file__).resolve().parents[1]
    ready = tmp_path / "ready"
    p = subprocess.Popen([sys.executable, "-m", "bridge.cli", "offboard", str(root / "scenarios" / "ci_smoke.yaml"),
                          "--connect", "udp://127.0.0.1:0", "--timeout", "60", "--ready-file", str(ready)],
                         cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_ready(ready, p, 120.0)
        assert ready.exists() and p.poll() is None
        assert ready.read_text().strip() == str(p.pid)
    finally:
        p.terminate()
        p.wait(10)
