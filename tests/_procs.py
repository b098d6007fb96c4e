"""Shared by the tests that start programs: which of them are still running."""

from __future__ import annotations

import os
from pathlib import Path


def alive_with(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of running processes whose command line mentions ``marker`` (e.g. a run's
    own output directory); a zombie, which has already exited, is not counted."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (Path("/proc") / pid / "stat").read_text()
        except OSError:
            continue
        if marker in cmd and ") Z " not in stat:
            found.append((int(pid), cmd))
    return found
