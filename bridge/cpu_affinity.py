"""One CPU for one lockstep chain: where a MAVLink run's programs may run.

A lockstep chain (simulator, autopilot or PX4, companion, proxies) runs
strictly in turn: each program waits in the kernel for the previous one's
datagram or segment. Spread over the cores by the scheduler, every hand-over
wakes an idle core; on a virtual machine that wake-up goes through the
hypervisor and costs more than the work it hands over. On one core the woken
program runs as soon as the waker blocks, and the caches hold only the chain.
So ``--cpu auto`` (opt-in) moves a lockstep, unpaced run's programs to one
CPU once they run (a PX4 that quadlink starts: from its start), measured in
docs/architecture.md ("One CPU for the chain").

Concurrent runs (a campaign, a test session) must not pile onto one core:
``auto`` claims a CPU with a lock file (``flock`` in ``default_lock_dir()``,
released at the run's end and, whatever happens, when its process exits), the
first free one among the CPUs this process may use, the idlest since the run
started first (so a core kept busy by other work is avoided); when every CPU
is claimed the run is not pinned and the scheduler places it. ``off`` never
pins; a number pins to that CPU without a claim (the user's choice, e.g. a
core kept free with ``isolcpus``).

Only the OS facts live here; which runs pin is ``bridge.mock_run``'s call.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = ["CpuPolicy", "CpuClaim", "parse_cpu_policy", "claim_cpu", "default_lock_dir", "cpu_idle_ticks",
           "idlest_first"]

CpuPolicy = str | int  # "auto", "off" or a CPU number


def parse_cpu_policy(text: str | int) -> CpuPolicy:
    """``auto``, ``off`` or a CPU number this process may run on; ValueError naming what was expected."""
    if isinstance(text, int) and not isinstance(text, bool):
        value: CpuPolicy = text
    else:
        word = str(text).strip().lower()
        if word in ("auto", "off"):
            return word
        try:
            value = int(word)
        except ValueError:
            raise ValueError(f"expected auto, off or a CPU number, found {text!r}") from None
    allowed = _allowed_cpus()
    if allowed is not None and value not in allowed:
        raise ValueError(f"CPU {value} is not one this process may use ({_ranges(allowed)})")
    return value


@dataclass
class CpuClaim:
    """The CPU a run's programs are pinned to (None: not pinned) and why; ``release()`` frees the claim."""

    policy: CpuPolicy
    cpu: int | None
    reason: str
    _fd: int | None = None
    programs: dict[str, list[int]] = field(default_factory=dict)  # what each started program may run on
    failed: list[str] = field(default_factory=list)  # programs ``pin`` could not move

    pinned_after_s: float | None = None  # wall time from the chain's start to its pin (None: not pinned)

    def observe(self, name: str, pid: int) -> None:
        """Record the CPUs the OS lets program ``pid`` (its main thread) run on, read back. A program
        that has exited is left out. No /proc: see ``pin``."""
        try:
            self.programs[name] = sorted(os.sched_getaffinity(pid))
        except OSError:
            pass

    def unpin(self, name: str, pid: int) -> None:
        """Give program ``pid`` back every CPU this process may use."""
        allowed = _allowed_cpus()
        if self.cpu is not None and allowed:
            try:
                os.sched_setaffinity(pid, allowed)
            except (OSError, ValueError):
                pass

    def pin(self, name: str, pid: int) -> None:
        """Move the running program ``pid``'s main thread to the claimed CPU (threads it starts later
        inherit it; quadlink's programs step on their main thread alone, their BLAS workers idle), then
        ``observe`` it. Nothing moves when no CPU was claimed. Done once the chain runs, not at its
        start: the programs' start-up (imports, compiled-code caches) uses every core meanwhile.

        Never through /proc: a process whose /proc entries were looked up (``/proc/PID/task``,
        ``.../children``), pinned to a CPU that a lockstep pair keeps busy, could not be reaped until
        the pair stopped (reproduced: docs/architecture.md, "One CPU for the chain")."""
        if self.cpu is not None:
            try:
                os.sched_setaffinity(pid, {self.cpu})
            except (OSError, ValueError):  # gone meanwhile, or not ours to move (read back below)
                pass
        self.observe(name, pid)
        seen = self.programs.get(name)
        if self.cpu is not None and seen is not None and seen != [self.cpu]:
            self.failed.append(name)
            self.reason += f"; {name} could not be moved (it may use CPUs {seen})"

    def preexec(self, then: Callable[[], None] | None = None) -> Callable[[], None]:
        """A ``preexec_fn`` that runs ``then`` (e.g. ``die_with_parent``) and starts the child on the
        claimed CPU: every thread it starts inherits it (PX4's dozens, without a walk through /proc)."""
        cpu = self.cpu

        def run() -> None:
            if then is not None:
                then()
            if cpu is not None:
                os.sched_setaffinity(0, {cpu})

        return run

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def as_dict(self) -> dict[str, object]:
        return {"policy": self.policy, "pinned_to": self.cpu, "reason": self.reason,
                "pinned_after_s": self.pinned_after_s, "programs": dict(self.programs),
                "not_moved": list(self.failed)}


def claim_cpu(policy: CpuPolicy, lock_dir: Path | None = None, prefer: Sequence[int] = ()) -> CpuClaim:
    """The CPU for one lockstep chain under ``policy`` (module docstring): under ``auto`` the first
    free one in ``prefer`` order (e.g. ``idlest_first``), then by number. Never raises for a host
    that cannot pin (no ``sched_setaffinity``, one CPU, no lock directory): the claim says why not."""
    if policy == "off":
        return CpuClaim(policy, None, "off (--cpu off)")
    allowed = _allowed_cpus()
    if allowed is None:
        return CpuClaim(policy, None, "this platform cannot set CPU affinity")
    if isinstance(policy, int):
        if policy not in allowed:
            return CpuClaim(policy, None, f"CPU {policy} is not one this process may use ({_ranges(allowed)}): "
                                          "not pinned")
        return CpuClaim(policy, policy, f"CPU {policy} (--cpu {policy})")
    if len(allowed) < 2:
        return CpuClaim(policy, None, "one CPU only: nothing to choose")
    d = lock_dir if lock_dir is not None else default_lock_dir()
    try:
        d.mkdir(mode=0o700, exist_ok=True)
    except OSError as e:
        return CpuClaim(policy, None, f"no lock directory {d}: {e.strerror or e}")
    order = [c for c in prefer if c in allowed] + sorted(allowed - set(prefer))
    for cpu in order:
        try:
            fd = os.open(d / f"cpu{cpu}.lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        except OSError as e:
            return CpuClaim(policy, None, f"cannot open a lock in {d}: {e.strerror or e}")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return CpuClaim(policy, cpu, f"CPU {cpu}, the first free one of {_ranges(allowed)}"
                                         f"{' (idlest first)' if prefer else ''}", fd)
        except OSError:
            os.close(fd)  # another run has this CPU
        except BaseException:  # e.g. Ctrl-C between the lock and the claim: no lock left behind
            os.close(fd)
            raise
    return CpuClaim(policy, None, f"every CPU ({_ranges(allowed)}) is claimed by another run: not pinned")


def default_lock_dir() -> Path:
    """Where the claims live: ``$QUADLINK_CPU_LOCK_DIR`` (tests give each session its own), else one
    directory per user under /tmp (not ``$TMPDIR``: runs with different ones must still see each other)."""
    env = os.environ.get("QUADLINK_CPU_LOCK_DIR")
    if env:
        return Path(env)
    base = Path("/tmp") if Path("/tmp").is_dir() else Path(tempfile.gettempdir())
    return base / f"quadlink-cpu-{os.getuid()}"


def cpu_idle_ticks() -> dict[int, int]:
    """Idle time so far of each CPU (idle + iowait, in clock ticks, from /proc/stat); {} where the
    kernel does not say."""
    out: dict[int, int] = {}
    try:
        with open("/proc/stat", encoding="ascii") as f:
            for line in f:
                name, *fields = line.split()
                if name.startswith("cpu") and name[3:].isdigit() and len(fields) >= 5:
                    out[int(name[3:])] = int(fields[3]) + int(fields[4])
    except (OSError, ValueError):
        return {}
    return out


def idlest_first(since: dict[int, int], now: dict[int, int] | None = None) -> list[int]:
    """The CPUs by idle time between two ``cpu_idle_ticks`` readings, the idlest first (then by
    number): a CPU kept busy by other work meanwhile comes last."""
    now = cpu_idle_ticks() if now is None else now
    return sorted((c for c in now if c in since), key=lambda c: (-(now[c] - since[c]), c))


def _allowed_cpus() -> set[int] | None:
    """The CPUs this process may run on, or None where affinity cannot be read or set."""
    if not hasattr(os, "sched_getaffinity") or not hasattr(os, "sched_setaffinity"):
        return None
    try:
        return set(os.sched_getaffinity(0))
    except OSError:
        return None


def _ranges(cpus: set[int]) -> str:
    """{0, 1, 2, 5} -> 'CPUs 0-2,5'."""
    parts: list[str] = []
    run: list[int] = []
    for c in sorted(cpus):
        if run and c == run[-1] + 1:
            run.append(c)
            continue
        if run:
            parts.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [c]
    if run:
        parts.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return "CPUs " + ",".join(parts)
