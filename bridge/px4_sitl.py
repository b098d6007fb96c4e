"""PX4 SITL as a child process of a run: start it with quadlink's airframe, stop it by PID, keep its logs.

The launcher is any program with the interface of ``../shared/px4-sitl/px4-sitl``
(``LAUNCHER [--nolockstep | --v1.15] [--airframe FILE] WORKDIR``, PX4 in the
foreground, ``PX4_INSTANCE`` shifting the ports); ``QUADLINK_PX4_SITL`` names
it by default. PX4 runs in ``RUN_DIR/px4`` (its parameters, dataman and
``.ulg`` logs go there); its console goes to ``RUN_DIR/px4.out``; after the
run the newest ``.ulg`` is copied to ``RUN_DIR/px4.ulg``.

Ports, as PX4 shifts them by instance N: the simulator listens on TCP
4560 + N, PX4 sends offboard MAVLink to UDP 14540 + N and ground-station
MAVLink to UDP 14550 + N, and its system id is N + 1.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

ENV_LAUNCHER = "QUADLINK_PX4_SITL"
AIRFRAMES = Path(__file__).resolve().parent / "px4" / "airframes"
AIRFRAME_NAME = "4901_quadlink_x"

Px4Version = Literal["v1.13", "v1.15"]


def die_with_parent() -> None:
    """For ``preexec_fn``: the child gets SIGKILL when its parent dies (Linux PR_SET_PDEATHSIG), so no
    simulator, autopilot or PX4 outlives a ``quadlink run`` killed with -9."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


class Px4LaunchError(RuntimeError):
    """PX4 could not be started (no launcher, a launcher that exits at once, no free instance)."""


def airframe_file(version: Px4Version) -> Path:
    """quadlink's airframe for the paper's vehicle, for this PX4 version (docs/px4.md)."""
    return AIRFRAMES / version / AIRFRAME_NAME


def airframe_defaults(version: Px4Version = "v1.13") -> dict[str, float]:
    """The ``param set-default NAME VALUE`` lines of quadlink's airframe outside its conditional blocks:
    what PX4 boots with for this vehicle (the mock autopilot takes the same values)."""
    out: dict[str, float] = {}
    depth = 0
    for line in airframe_file(version).read_text(encoding="utf-8").splitlines():
        words = line.split()
        if words[:1] == ["if"]:
            depth += 1
        elif words[:1] == ["fi"]:
            depth -= 1
        elif depth == 0 and words[:2] == ["param", "set-default"] and len(words) >= 4:
            out[words[2]] = float(words[3])
    return out


def default_launcher() -> str | None:
    """The launcher named by ``QUADLINK_PX4_SITL``, or None."""
    v = os.environ.get(ENV_LAUNCHER, "").strip()
    return v or None


@dataclass(frozen=True)
class Px4Ports:
    instance: int

    @property
    def hil_tcp(self) -> int:
        return 4560 + self.instance

    @property
    def offboard_udp(self) -> int:
        return 14540 + self.instance

    @property
    def gcs_udp(self) -> int:
        return 14550 + self.instance

    @property
    def system_id(self) -> int:
        return self.instance + 1


def _port_free(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(first: int = 0, last: int = 9) -> int:
    """The lowest PX4 instance whose simulator, offboard and PX4-side ports are all free on loopback."""
    for n in range(first, last + 1):
        p = Px4Ports(n)
        if (_port_free(socket.SOCK_STREAM, p.hil_tcp) and _port_free(socket.SOCK_DGRAM, p.offboard_udp)
                and _port_free(socket.SOCK_DGRAM, 14580 + n) and _port_free(socket.SOCK_DGRAM, 18570 + n)):
            return n
    raise Px4LaunchError(f"no free PX4 instance in {first}..{last} (ports 4560+N, 14540+N, 14580+N in use)")


class Px4Process:
    """One PX4 SITL child: ``start()``, ``alive``, ``stop()`` (SIGTERM, then SIGKILL), ``collect()`` logs."""

    def __init__(self, launcher: str | os.PathLike[str], run_dir: Path, *, version: Px4Version = "v1.13",
                 lockstep: bool = True, instance: int | None = None, vision: bool = False,
                 airframe: Path | None = None) -> None:
        if version == "v1.15" and not lockstep:
            raise Px4LaunchError("the fixture has no v1.15 build without lockstep")
        self.launcher = Path(launcher)
        self.run_dir = Path(run_dir)
        self.version, self.lockstep, self.vision = version, lockstep, vision
        self.instance = free_instance() if instance is None else int(instance)
        self.ports = Px4Ports(self.instance)
        self.airframe = airframe if airframe is not None else airframe_file(version)
        self.workdir = self.run_dir / "px4"
        self.console = self.run_dir / "px4.out"
        self.proc: subprocess.Popen | None = None

    def command(self) -> list[str]:
        cmd = [str(self.launcher)]
        if self.version == "v1.15":
            cmd.append("--v1.15")
        elif not self.lockstep:
            cmd.append("--nolockstep")
        return cmd + ["--airframe", str(self.airframe), str(self.workdir)]

    def start(self, preexec: Callable[[], None] = die_with_parent) -> None:
        """Start PX4; ``preexec`` runs in the child before the launcher (default: die with the parent)."""
        if not self.launcher.is_file() or not os.access(self.launcher, os.X_OK):
            raise Px4LaunchError(f"PX4 launcher {self.launcher} is not an executable file "
                                 f"(--px4-sitl or ${ENV_LAUNCHER})")
        if not self.airframe.is_file():
            raise Px4LaunchError(f"airframe {self.airframe} not found")
        env = dict(os.environ, PX4_INSTANCE=str(self.instance), QUADLINK_EKF2_VISION="1" if self.vision else "0")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.console, "wb") as out:
            # its own session: a Ctrl-C on the terminal reaches quadlink, which stops PX4 by PID
            self.proc = subprocess.Popen(self.command(), stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                         preexec_fn=preexec)
        time.sleep(0.3)
        if self.proc.poll() is not None:
            raise Px4LaunchError(f"PX4 exited at once (code {self.proc.returncode}); see {self.console}")

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def console_text(self) -> str:
        try:
            return self.console.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, term_wait_s: float = 3.0) -> int | None:
        """SIGTERM to PX4's process group, SIGKILL after ``term_wait_s`` (a lockstep PX4 without its
        simulator does not exit on SIGTERM). Returns PX4's exit code."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            for sig, wait in ((signal.SIGTERM, term_wait_s), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    p.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        return p.returncode

    def collect(self) -> Path | None:
        """Copy PX4's newest ``.ulg`` log to ``RUN_DIR/px4.ulg``; its path, or None when PX4 wrote none."""
        logs = sorted(self.workdir.glob("log/**/*.ulg"), key=lambda f: f.stat().st_mtime)
        if not logs:
            return None
        dst = self.run_dir / "px4.ulg"
        shutil.copyfile(logs[-1], dst)
        return dst
