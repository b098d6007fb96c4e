"""Time the mock autopilot's sans-IO core without its sockets: record a mock run's calls into it, replay them.

    python tools/autopilot_replay.py record SCENARIO DIR [quadlink run options]
    python tools/autopilot_replay.py replay DIR [--lines module:Qualified.name,...]

``record`` flies ``quadlink run SCENARIO --mode mock --out DIR/run`` with the autopilot's every call into
``MockAutopilot`` (bytes and host clock in, timers, what it sends) written to ``DIR/calls.pkl``.
``replay`` builds the core again as the autopilot program builds it (the same arguments and boot time),
makes the same calls in a loop with no sockets, checks that everything it asks to send is byte for byte
what it sent in the run, and prints its CPU time per cycle: the core's own cost, against the program's
``cpu_s`` per step in the run (``DIR/run/summary.json``, ``mavlink.hil.cpu_per_step_us``).
``--lines`` adds a line_profiler report of the named functions (``pip install line_profiler``);
``QUADLINK_AP_CPROFILE=FILE`` in the environment of ``replay`` dumps a cProfile of the replay to FILE.
A developer's tool (docs/architecture.md, "Where a mock step goes"), not part of quadlink's runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOOK = Path(__file__).resolve().parent / "autopilot_replay"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HOOK), str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.update(extra)
    return env


def record(scenario: str, out: Path, options: list[str]) -> int:
    out.mkdir(parents=True, exist_ok=True)
    calls = out / "calls.pkl"
    cmd = [sys.executable, "-m", "bridge.cli", "run", scenario, "--mode", "mock", "--out", str(out / "run"),
           "--no-figures", *options]
    code = subprocess.call(cmd, cwd=ROOT, env=_env(QUADLINK_AP_RECORD=str(calls)))
    if not calls.exists():
        print(f"autopilot_replay: the autopilot wrote no calls ({calls})", file=sys.stderr)
        return 1
    return code


def replay(out: Path, lines: str | None) -> int:
    calls = out / "calls.pkl"
    try:
        argv = json.loads((out / "calls.pkl.boot").read_text())["argv"]
    except (OSError, ValueError, KeyError) as e:
        print(f"autopilot_replay: {out} holds no recorded run ({e})", file=sys.stderr)
        return 2
    extra = {"QUADLINK_AP_REPLAY": str(calls)}
    if lines:
        extra["QUADLINK_AP_LINES"] = lines
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", *argv], cwd=ROOT, env=_env(**extra),
                          capture_output=True, text=True)
    try:
        res = json.loads((out / "calls.pkl.result.json").read_text())
    except (OSError, ValueError):
        print(proc.stderr[-2000:], file=sys.stderr)
        return 1
    live = None
    try:
        live = json.loads((out / "run" / "summary.json").read_text())["mavlink"]["hil"]["cpu_per_step_us"]["autopilot"]
    except (OSError, ValueError, KeyError):
        pass
    print(f"replayed {res['calls']} calls, {res['cycles']} cycles: {res['cpu_us_per_cycle']:.1f} us of CPU a cycle "
          f"({res['wall_us_per_cycle']:.1f} us wall); outputs differing from the run: {res['output_mismatches']}"
          + (f"; in the run the program took {live:.1f} us a HIL step" if live else ""))
    if lines:
        print(f"line profile: {calls}.lines.txt")
    return 0 if res["output_mismatches"] == 0 else 1


def main(argv: list[str]) -> int:
    if len(argv) >= 3 and argv[0] == "record":
        return record(argv[1], Path(argv[2]), argv[3:])
    if len(argv) >= 2 and argv[0] == "replay":
        lines = None
        if len(argv) == 4 and argv[2] == "--lines":
            lines = argv[3]
        elif len(argv) != 2:
            print(__doc__, file=sys.stderr)
            return 2
        return replay(Path(argv[1]), lines)
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
