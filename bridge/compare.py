"""``quadlink compare``: one scenario, several controllers, the identical plant, wind and seed."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

from .logging import LOG_FILE, read_log
from .runner import run_inprocess, with_controller
from .scenario import Scenario


def run_comparison(scenario: Scenario, controllers: Sequence[str], out_dir: str | None = None, *,
                   progress: bool | None = None) -> tuple[Path, int]:
    """Run each controller into ``out/<controller>/`` and write ``out/compare.md`` with overlay plots.

    Exit code 0 when every run completed (crashes included: a crash is a result
    to compare), 1 when a run failed or was interrupted.
    """
    from .report import write_comparison

    out = Path(out_dir) if out_dir else Path("runs") / f"compare-{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    code = 0
    for name in controllers:
        res = run_inprocess(with_controller(scenario, name), out / name, progress=progress)
        log = res.log if res.log is not None else read_log(res.out_dir / LOG_FILE)  # read once, by the run
        runs.append((name, log, res.summary))
        if res.summary["status"] not in ("completed", "crashed"):
            code = 1
    write_comparison(out, runs)
    return out, code
