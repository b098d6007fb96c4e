"""``quadlink sim SCENARIO --hil tcp://127.0.0.1:4560``: the simulator as PX4's HIL peer.

How it works. One loop joins three pieces that know nothing of each other: a
transport (``transport.TcpServer`` / ``UdpEndpoint``: bytes and connect
events), the sans-IO ``hil.HilSimulatorCore`` (bytes in, bytes out, "may I
step?") and a ``Pacer`` (the only wall clock). Each turn: poll the transport
(blocking at most until the next step is due, or 50 ms while the core waits
for the autopilot), hand events to the core, run a step if the core allows it
and the pacer says it is time, send what the core queued.

``--speed X`` keeps simulated time at X times wall time (0: as fast as the
autopilot answers). In lockstep the autopilot's answers bound the speed
anyway; pacing only slows it down. A pacer that fell behind by more than
0.1 s (the autopilot was slow or absent) restarts from now instead of
bursting to catch up.

``--step-us N`` sets the HIL step (default 4000 us, PX4 SITL's 250 Hz; a
multiple of the scenario's physics period): the ground truth
(HIL_STATE_QUATERNION and ODOMETRY) then goes out every N us. ``--wind-clock
takeoff`` runs the scenario's wind on the flight's clock instead of the
simulator's: calm air until the first armed, non-zero motor command
(``HilSimulatorCore.first_thrust_us``), then ``wind(t - t_takeoff)``, so the
gust's phase and noise samples are those of an in-process run whose t = 0
is the take-off (the autopilot's boot and the companion's arming take the
first second or so of simulator time). ``--wind-clock sim`` (default) keeps
``wind(t)``.

One autopilot at a time: while one is connected, another connection is
refused within 0.1 s and counted (``transport.refused_connections``; the
grace tells a restarting PX4, whose old connection's EOF may still be on its
way, from a second peer: transport.py). When the
autopilot leaves, its motors are stopped through the disarmed ESC and the
simulator keeps stepping, sending nothing, until the vehicle is on the ground
(or crashed, or ``HilConfig.safe_timeout_us`` of simulator time has passed:
``HilSimulatorCore.safe_step``); only then is the next autopilot accepted, so
none inherits a vehicle in the air. A restarting PX4's reconnect waits in the
backlog meanwhile and is served then.

Cost per step (issue 9's lean step). The plant runs on compiled kernels by
default (``--physics compiled``: ``bridge.mavlink.plant``, one numba call per
HIL step, bit-identical to the Python simulator, which ``--physics python``
keeps); the step's messages are packed straight into their wire layout
(``hil``); the step's bytes go out before the truth row is written, so the
truth log runs while the autopilot works on the step (``timing``:
``simulator_compute_s`` is the step up to its send, ``simulator_overlapped_s``
the truth log after it). Measured against PX4 v1.15 lockstep (paper_px4,
gated, 2 shared cores): the simulator's step 0.46-0.53 ms -> 0.16-0.19 ms,
the run 2.9-3.3x -> 4.8-5.0x real time.

The fast path. In the steady lockstep (unpaced, past the boot, one TCP peer,
nothing held, pending or queued) the loop leaves the general turn for a tight
one: one wait on the autopilot's socket alone and one receive of its answer
into a reused buffer (``TcpServer.recv_into``, at most 50 ms, signals or not:
``stop`` is still checked at least that often), the step it grants (``HilSimulatorCore.step_on_answer``: the
kernel's decode, the step, the frames), the send; only then the truth row and
the checks the general turn makes before it waits (stop, duration, safing,
the companion gate, the lockstep flag). Anything else (a timeout, a
disconnect, a stale answer, a command, garbage) goes back to the general
turn, as does every 20 ms of wall time, so that its poll sees a second
client on the listener. The same steps, bytes and logs; only the companion
gate is asked before the answer is read instead of after (nothing the
simulator does changes in between). ``timing`` then counts
``simulator_compute_s`` from the answer read (its decode included) to the
step's sensors sent: the whole critical path but the kernel's wake-up.

The compiled steady loop (``quadlink sim``; ``serve_hil(compiled_steady=True)``
on a compiled plant, with the compiled truth log or none; behind a companion
gate too, reading its stamps and holding as ``CompanionGate.holding`` and
``wait`` do):
the fast path's steps run inside one compiled call (``sim_fast.steady_loop``:
the wait, the receive, the decode, the step, the frames, the send and the
truth row, on libc's socket calls), which comes back here only for what is
not the steady step (that answer then goes to ``step_on_answer``), a client
knocking on the listener (it watches it, so its slice is ``_STEADY_SLICE_S``)
or ``stop``'s 50 ms bound. The same bytes, rows and counters
(tests/test_sim_steady_loop.py), and no Python in a steady step.

``--hil`` listens on 127.0.0.1 unless another address is given; a
non-loopback one prints a warning on stderr.

The run ends on SIGINT/SIGTERM (exit code 130), after ``--duration`` seconds
of simulated time or (``--exit-on-disconnect``) when the first autopilot
leaves (exit code 0); otherwise a new client is accepted after one leaves.
Bad arguments exit with 2, a port that cannot be bound with 1. At the end the
link statistics are printed to stderr and, with ``--stats PATH``, written as
JSON (the ``HilRunResult.as_dict()`` layout).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .core import mavlink2
from .hil import HilConfig, HilSimulatorCore
from .transport import TcpServer, UdpEndpoint, exposure_warning, open_server, parse_endpoint

__all__ = ["Pacer", "HilRunResult", "TakeoffClockWind", "FirstThrustClock", "serve_hil", "add_arguments",
           "run_from_args", "cli_main"]

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # quadlink's convention (bridge/cli.py): stopped by SIGINT/SIGTERM
_IDLE_POLL_S = 0.05
_MAX_LAG_S = 0.1
_FAST_SLICE_S = 0.02  # the fast path hands back to the general loop's poll (the listener) this often
_RECV_SIZE = 65536
_GATE_READ_S = 0.005  # the companion gate reads its stamps at least this often (its release is that exact)
_SILENT_S = 0.05  # the fast path's receive waits this long for an answer before the general loop's turn
_FAST_STOP_S = 0.045  # the compiled steady loop's waits end this long after a stop check (the 50 ms bound)
# sim_fast's loop watches the listener itself: the general loop's turn only this often (or when a client knocks)
_STEADY_SLICE_S = 1.0


class Pacer:
    """Wall-clock pacing of simulated steps: X simulated seconds per wall second (0: unpaced)."""

    def __init__(self, speed: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be a finite number >= 0, got {speed!r}")
        self.speed = speed
        self.clock = clock
        self._next: float | None = None

    def wait_s(self) -> float:
        """Seconds until the next step may run (0: now)."""
        if self.speed == 0 or self._next is None:
            return 0.0
        return max(0.0, self._next - self.clock())

    def stepped(self, step_us: int) -> None:
        """A step of ``step_us`` simulated microseconds just ran."""
        if self.speed == 0:
            return
        now = self.clock()
        base = self._next if self._next is not None and now - self._next <= _MAX_LAG_S else now
        self._next = base + step_us * 1e-6 / self.speed


class TakeoffClockWind:
    """A wind model on the take-off clock: calm until ``start_us()`` gives a time t0, then ``inner(t - t0)``.

    ``start_us`` is asked at every physics step until it answers (a cheap
    attribute read: ``lambda: core.first_thrust_us``). The inner model is
    called exactly as often, and with the same times, as in a run that
    starts at t0 = 0, so its noise stream gives the same samples.
    """

    def __init__(self, inner: Any, start_us: Callable[[], int | None]) -> None:
        self.inner = inner
        self._start_us = start_us
        self.t0_us: int | None = None

    def reset(self, rng: Any) -> None:
        self.inner.reset(rng)
        self.t0_us = None

    def velocity(self, t_us: int, position_m: Any) -> Any:
        t0 = self.t0_us
        if t0 is None:
            t0 = self._start_us()
            if t0 is None or t_us < t0:
                return np.zeros(3)
            self.t0_us = t0
        return self.inner.velocity(t_us - t0, position_m)


class FirstThrustClock:
    """``TakeoffClockWind``'s start: the first armed thrust of ``cores[0]`` (None before it, or before the core is
    built). A type of its own so that sim_fast, which computes that first thrust itself, knows the wind waits
    for it."""

    def __init__(self, cores: list[HilSimulatorCore]) -> None:
        self.cores = cores

    def __call__(self) -> int | None:
        return self.cores[0].statistics.first_thrust_us if self.cores else None


@dataclass
class HilRunResult:
    reason: str  # "stopped" | "duration" | "disconnected"
    sim_time_us: int
    wall_time_s: float
    hil: dict[str, Any]
    link: dict[str, Any]
    transport: dict[str, Any]
    crashed: bool
    # where the wall time went: the simulator's own work per step (physics, sensors, encoding, truth log)
    # and the wait from a step's sensors going out to the autopilot's answer (PX4's share of a lockstep step)
    timing: dict[str, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "reason": self.reason, "sim_time_s": self.sim_time_us * 1e-6, "wall_time_s": self.wall_time_s,
            "crashed": self.crashed, "hil": self.hil, "link": self.link, "transport": self.transport,
            "timing": self.timing,
        }


class CompanionGate:
    """Lockstep through a companion the autopilot does not wait for (PX4 SITL and an offboard computer).

    The companion sends the vehicle time of each ODOMETRY it has answered (8 bytes, little-endian µs;
    ``serve_offboard(gate=...)``) to this UDP port. The simulator does not step more than ``lag_us``
    ahead of it, so PX4, whose clock is the simulator's, runs as fast as PX4 and the companion go and
    the companion's latency stays bounded in vehicle time. Before the first stamp, and once none has
    come for ``release_s`` of wall time (the companion finished or died, or its stamps are lost), it
    holds nothing. A step held for ``step_release_s`` while no newer stamp came for as long goes
    through: the companion is then waiting for an ODOMETRY that PX4 sends only once the simulator runs
    on (one lost on a faulty link, or sent late). A stale or repeated stamp is no answer.
    """

    MAX_LAG_US = 2**62  # (sim_fast's loop compares t - lag in int64: any stamp, no overflow)
    # PX4's 8 ms ODOMETRY period and two of its 4 ms steps: the simulator reaches the step at which PX4 sends
    # the next ODOMETRY (v1.13 sends some three steps after their own time), and no further, or the companion
    # flies on older estimates than a real one would (docs/px4.md, "The companion gate's lag")
    DEFAULT_LAG_US = 16_000

    def __init__(self, port: int, lag_us: int = DEFAULT_LAG_US, release_s: float = 0.1, host: str = "127.0.0.1",
                 step_release_s: float = 0.005) -> None:
        import socket

        if not 0 <= lag_us <= self.MAX_LAG_US:
            raise ValueError(f"lag_us: expected microseconds from 0 to 2**62, found {lag_us}")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.lag_us, self.release_s, self.step_release_s = int(lag_us), float(release_s), float(step_release_s)
        self.read_s = _GATE_READ_S  # (sim_fast's loop reads the stamps and holds as holding() and wait() do)
        self.hold_wait_s = 0.002  # serve_hil's wait while it holds
        self.latest_us: int | None = None
        self._last_wall = 0.0  # when the latest stamp was read (at most _GATE_READ_S after it came)
        self._drained_at = 0.0
        self.holds = 0
        self.hold_s = 0.0
        self.bad_datagrams = 0
        self.step_releases = 0  # held steps let through after step_release_s
        self._held_t = -1  # the simulator time of the step held, and since when (wall)
        self._held_since = 0.0  # (-inf once let through)

    def _drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if len(data) != 8:
                self.bad_datagrams += 1
                continue
            t = int.from_bytes(data, "little", signed=True)
            if self.latest_us is None or t > self.latest_us:  # (a stale or repeated stamp is no answer)
                self.latest_us = t
                self._last_wall = time.monotonic()

    def holding(self, t_us: int) -> bool:
        """True while the simulator at ``t_us`` must wait for the companion."""
        latest, now = self.latest_us, time.monotonic()
        if latest is not None and t_us - latest <= self.lag_us and now - self._drained_at < _GATE_READ_S:
            return False  # within the lag a newer stamp cannot make it hold: read every _GATE_READ_S only
        self._drained_at = now
        self._drain()
        now = time.monotonic()
        if not (self.latest_us is not None and t_us - self.latest_us > self.lag_us
                and now - self._last_wall < self.release_s):
            return False
        if self._held_t != t_us:
            self._held_t, self._held_since = t_us, now
        elif self._held_since == -math.inf:
            return False  # (let through already, asked again before it stepped)
        elif now - self._held_since >= self.step_release_s and now - self._last_wall >= self.step_release_s:
            # held that long, and no newer stamp for as long: the companion waits for PX4 (one whose stamps
            # come less than step_release_s apart is waited for)
            self.step_releases += 1
            self._held_since = -math.inf
            return False
        return True

    def wait(self, timeout_s: float) -> None:
        import select

        t0 = time.monotonic()
        select.select([self.sock], [], [], timeout_s)
        self.holds += 1
        self.hold_s += time.monotonic() - t0

    def statistics(self) -> dict[str, Any]:
        return {"holds": self.holds, "hold_s": self.hold_s, "lag_us": self.lag_us,
                "step_releases": self.step_releases, "bad_datagrams": self.bad_datagrams}

    def close(self) -> None:
        self.sock.close()


def serve_hil(
    core: HilSimulatorCore,
    transport: TcpServer | UdpEndpoint,
    *,
    speed: float = 1.0,
    duration_us: int | None = None,
    stop: Callable[[], bool] = lambda: False,
    exit_on_disconnect: bool = False,
    log: Callable[[str], None] | None = None,
    on_step: Callable[[], None] | None = None,
    gate: CompanionGate | None = None,
    truth_log: Any = None,
    compiled_steady: bool = False,
) -> HilRunResult:
    """Run the HIL endpoint until ``stop()``, the duration, or (optionally) a disconnect.

    Never blocks longer than 50 ms without checking ``stop``. The transport is
    not closed here (its owner does). ``truth_log`` (a bridge.truthlog.TruthLog)
    is written after every step (``on_step`` then defaults to its ``write``);
    ``compiled_steady`` runs the steady lockstep in sim_fast's compiled loop
    where it applies (module docstring, "The fast path").
    """
    say = log or (lambda _m: None)
    if truth_log is not None and on_step is None:
        on_step = truth_log.write
    pacer = Pacer(speed)
    steady = None  # sim_fast.SteadyLoop: the same steps, many per call, when it covers this run
    if (compiled_steady and speed == 0 and core.config.lockstep
            and (on_step is None or (truth_log is not None and on_step == truth_log.write))):
        from . import sim_fast  # numba's, imported only here

        try:
            steady = sim_fast.SteadyLoop(core, transport, truth_log)  # compiled (or loaded) here, before the clocks
        except NotImplementedError:
            steady = None
        steady_on, untaken = sim_fast.CARRY_ON, sim_fast.R_UNTAKEN
        interrupted = sim_fast.R_INTERRUPTED
    boot_pacer = Pacer(1.0)  # the boot: real time at most (below)
    sim = core.sim
    t_start = sim.t_us
    wall0 = time.monotonic()
    cpu0 = time.process_time()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    reason = "stopped"
    waiting_said: str | None = None
    flag_warned = False
    step_us = core.config.step_us
    compute_s = answer_wait_s = overlapped_s = 0.0
    answered = 0
    compiled_steps = 0  # of them, the steps sim_fast's compiled loop took
    # the steady lockstep's fast path: unpaced, on a transport that has it (TcpServer.recv_into)
    fast = pacer.speed == 0 and core.config.lockstep and hasattr(transport, "recv_into")
    if not fast:
        steady = None
    if fast:
        fast_ready, recv_into, send = transport.fast_ready, transport.recv_into, transport.send
        step_on_answer, statistics, monotonic = core.step_on_answer, core.statistics, time.monotonic
        buf = bytearray(_RECV_SIZE)
    t_end_us = t_start + duration_us if duration_us is not None else 2**62
    t_sent: float | None = None  # when the last step's sensors went out, until the answer makes us ready
    while True:
        if stop():
            reason = "stopped"
            break
        if duration_us is not None and sim.t_us - t_start >= duration_us:
            reason = "duration"
            break
        ready = core.ready_to_step() or core.safing
        # Boot steps (before the autopilot's first HIL_ACTUATOR_CONTROLS) at real time at most: the
        # autopilot's answer then arrives after a few of them whatever the host's speed, so a lockstep
        # run's first controlled step, and everything after it, is the same on a fast or slow machine.
        step_pacer = boot_pacer if (core.config.lockstep and not core.actuator_seen) else pacer
        timeout = min(step_pacer.wait_s(), _IDLE_POLL_S) if ready else _IDLE_POLL_S
        gone = False
        for kind, value in transport.poll(timeout):
            if kind == "data":
                core.receive_data(value)
            elif kind == "connected":
                say(f"autopilot connected from {value}")
                core.on_connect()
            elif kind == "disconnected":
                say(f"autopilot disconnected: {value}")
                core.on_disconnect()
                gone = True
            elif kind == "refused":
                say(f"refused a second autopilot connection from {value}: one at a time")
        flag = core.statistics.autopilot_lockstep_flag
        if flag is not None and flag != core.config.lockstep and not flag_warned:
            say(f"the autopilot says lockstep={flag} (HIL_ACTUATOR_CONTROLS.flags) but this simulator runs "
                f"{'lockstep' if core.config.lockstep else 'free'}: "
                f"{'use --free-run for a px4_sitl_nolockstep build' if core.config.lockstep else 'drop --free-run'}")
            flag_warned = True
        if gone and exit_on_disconnect:
            reason = "disconnected"
            transport.send(core.data_to_send())
            break
        if core.safing:
            # no peer: disarmed ESCs and nothing sent, down to the ground before the next autopilot
            if pacer.wait_s() == 0.0:
                core.safe_step()
                if on_step is not None:
                    on_step()
                pacer.stepped(step_us)
            if not core.safing:
                say(f"vehicle safe ({core.statistics.safe_reason}, t = {sim.t_us * 1e-6:.3f} s): "
                    "accepting an autopilot")
            t_sent = None
        if not core.safing and not transport.accepting:
            transport.accept_peers()
        ready = core.ready_to_step()
        if ready and t_sent is not None:
            answer_wait_s += time.monotonic() - t_sent
            answered += 1
            t_sent = None
        if ready and gate is not None and gate.holding(sim.t_us):
            gate.wait(gate.hold_wait_s)
            continue
        step_pacer = boot_pacer if (core.config.lockstep and not core.actuator_seen) else pacer
        if ready and step_pacer.wait_s() == 0.0:
            c0 = time.monotonic()
            core.step()
            transport.send(core.data_to_send())
            t_sent = time.monotonic()
            compute_s += t_sent - c0
            # the step's truth row is written while the autopilot works on the step's sensors (it reads
            # what the step left, which nothing changes before the autopilot's answer is taken)
            if on_step is not None:
                on_step()
                overlapped_s += time.monotonic() - t_sent
            step_pacer.stepped(step_us)
            waiting_said = None
            if fast and core.actuator_seen:
                # The steady lockstep (module docstring, "The fast path"): per step one bounded receive of
                # the answer, the step it grants, the send; then, off the critical path, the truth row and
                # what the general loop checks before it waits. Back to the general loop for anything else.
                slice_end = t_sent + _FAST_SLICE_S
                steady_end = t_sent + _STEADY_SLICE_S
                while True:
                    if (stop() or (duration_us is not None and sim.t_us - t_start >= duration_us)
                            or core.safing or not fast_ready()
                            or (not flag_warned and statistics.autopilot_lockstep_flag is False)):
                        break
                    compiled = steady is not None and steady.usable()
                    if not compiled and gate is not None and gate.holding(sim.t_us):
                        break  # (the compiled loop asks the gate itself, and waits while it holds)
                    if t_sent >= (steady_end if compiled else slice_end):
                        break
                    if compiled:
                        # many steps in one call (sim_fast); back here for what needs Python
                        code = steady.run(buf, t_sent, steady_end, monotonic() + _FAST_STOP_S, t_end_us, gate)
                        c_s, w_s, o_s, k, n_steps = steady.timing()
                        compute_s, answer_wait_s, overlapped_s, answered = (
                            compute_s + c_s, answer_wait_s + w_s, overlapped_s + o_s, answered + k)
                        compiled_steps += n_steps
                        t_sent = steady.t_sent
                        if code in steady_on:
                            if code == interrupted and monotonic() - t_sent >= _SILENT_S:
                                break  # signals, and no answer for 50 ms: the general loop's, as recv_into's bound
                            continue  # its loose ends folded in (or a signal): check, then on
                        if code != untaken:
                            break  # the slice, the duration, silence, a failed or closed socket
                        n = steady.rx_n  # an answer that is not the steady one: the general step takes it
                    else:
                        n = recv_into(buf)
                        if not n:
                            break  # nothing within 50 ms, or the autopilot left: the general loop's poll says
                    t_in = monotonic()
                    data = step_on_answer(buf, n)
                    if data is None:  # no step (a stale answer, a command, garbage, half a frame): what
                        send(core.data_to_send())  # it queued (an ACK) goes now, as the general turn sends it
                        break
                    send(data)
                    answer_wait_s += t_in - t_sent
                    answered += 1
                    t_sent = monotonic()
                    compute_s += t_sent - t_in
                    if on_step is not None:
                        on_step()
                        overlapped_s += monotonic() - t_sent
            continue
        else:
            why = core.waiting_for
            if why is not None and why != waiting_said and why not in ("actuators", "safing"):
                say({"autopilot": "waiting for the autopilot's heartbeat",
                     "boot_bound": f"no HIL_ACTUATOR_CONTROLS after {core.config.boot_steps} boot steps: "
                                   "waiting (motors keep their last command)"}[why])
                waiting_said = why
        transport.send(core.data_to_send())
    return HilRunResult(
        reason=reason, sim_time_us=sim.t_us - t_start, wall_time_s=time.monotonic() - wall0,
        hil=core.statistics.as_dict(), link=core.conn.statistics.as_dict(),
        transport=transport.statistics.as_dict(), crashed=bool(getattr(sim.truth, "crashed", False)),
        timing={"simulator_compute_s": compute_s, "autopilot_answer_wait_s": answer_wait_s,
                "answered_steps": answered, "compiled_steps": compiled_steps,
                "autopilot_answer_mean_ms": 1e3 * answer_wait_s / answered if answered else None,
                "simulator_step_mean_ms": 1e3 * compute_s / max(core.statistics.steps, 1),
                # the simulator's work after a step's sensors went out, done while the autopilot works
                # (the truth log): not on the lockstep's critical path, so not in simulator_compute_s
                "simulator_overlapped_s": overlapped_s,
                # all of this process's CPU time (user + system, every thread) while it served: what the
                # simulator costs the machine per step, whatever ran in between (PX4 woken by our send)
                "simulator_cpu_s": time.process_time() - cpu0,
                # of it, the kernel's (the sockets' calls, the context switches at each wait): the floor
                # no work of ours removes; and how often the process was switched out
                **_kernel_share(ru0),
                **({"companion_gate": gate.statistics()} if gate is not None else {})},
    )


def _kernel_share(ru0: resource.struct_rusage) -> dict[str, Any]:
    """This process's system CPU time and context switches since ``ru0`` (getrusage: every thread)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"simulator_system_cpu_s": ru.ru_stime - ru0.ru_stime,
            "context_switches": {"voluntary": ru.ru_nvcsw - ru0.ru_nvcsw,
                                 "involuntary": ru.ru_nivcsw - ru0.ru_nivcsw}}


# ----------------------------------------------------------------------------- CLI
# ``--stream NAME=US``: the HilConfig field of each interval stream
_STREAM_FIELDS = {"HEARTBEAT": "heartbeat_interval_us", "HIL_STATE_QUATERNION": "state_interval_us",
                  "RAW_RPM": "raw_rpm_interval_us", "ESC_STATUS": "esc_status_interval_us",
                  "ESC_INFO": "esc_info_interval_us", "BATTERY_STATUS": "battery_interval_us",
                  "ODOMETRY": "odometry_interval_us"}


def _stream_intervals(specs: Sequence[str]) -> dict[str, int]:
    """``--stream`` values as HilConfig keyword arguments; ValueError naming the option and the value."""
    out: dict[str, int] = {}
    for spec in specs:
        name, sep, value = spec.partition("=")
        field = _STREAM_FIELDS.get(name.strip().upper())
        if not sep or field is None:
            raise ValueError(f"--stream {spec!r}: expected NAME=US with NAME one of {', '.join(_STREAM_FIELDS)}")
        try:
            us = int(value)
        except ValueError:
            us = -1
        if not 0 <= us <= 60_000_000:
            raise ValueError(f"--stream {spec!r}: expected an interval in microseconds from 0 (off) to 60000000")
        out[field] = us
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``quadlink sim`` options (for the lead's bridge/cli.py subparser)."""
    p.add_argument("scenario", help="scenario YAML file")
    p.add_argument("--hil", default="tcp://127.0.0.1:4560", metavar="URL",
                   help="where the autopilot connects: tcp://HOST:PORT (PX4 default) or udp://HOST:PORT; "
                        "127.0.0.1 unless HOST says otherwise (then a warning is printed)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="simulated time per wall time (0 = as fast as the autopilot answers; default 1)")
    p.add_argument("--free-run", action="store_true",
                   help="no lockstep: step on the wall clock (PX4 built without lockstep)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of simulated time (default: run until interrupted)")
    p.add_argument("--exit-on-disconnect", action="store_true",
                   help="stop when the autopilot disconnects instead of waiting for a new one")
    p.add_argument("--step-us", type=int, default=HilConfig.step_us, metavar="US",
                   help="HIL step in microseconds, a multiple of the physics period (default %(default)s: "
                        "PX4's 250 Hz); ground truth goes out every step")
    p.add_argument("--wind-clock", choices=("sim", "takeoff"), default="sim",
                   help="sim: wind(t) on the simulator clock (default); takeoff: calm until the first armed "
                        "non-zero motor command, then wind(t - t_takeoff), the in-process run's phase")
    p.add_argument("--stream", action="append", default=[], metavar="NAME=US", dest="streams",
                   help="the interval of one of the simulator's streams in simulator microseconds, 0: off "
                        f"(repeatable; {', '.join(_STREAM_FIELDS)}); the autopilot's SET_MESSAGE_INTERVAL "
                        "still sets it")
    p.add_argument("--boot-steps", type=int, default=HilConfig.boot_steps, metavar="N",
                   help="steps sent before the first actuator message, then wait (default %(default)s)")
    p.add_argument("--companion-gate", type=int, default=None, metavar="PORT",
                   help="lockstep through a companion: UDP port (127.0.0.1) where the companion stamps the "
                        "ODOMETRY it answered (quadlink offboard --gate); the simulator stays within "
                        "--gate-lag-us of it while it answers")
    p.add_argument("--gate-lag-us", type=int, default=CompanionGate.DEFAULT_LAG_US, metavar="US",
                   help="how far the simulator may run ahead of the companion (default %(default)s: PX4's 8 ms "
                        "ODOMETRY period and two 4 ms steps)")
    p.add_argument("--odometry-as", choices=("mocap", "vision"), default="mocap",
                   help="ODOMETRY's estimator_type: mocap (PX4 v1.13's EKF2 ignores it; default) or vision "
                        "(fused by EKF2 when its vision parameters are set: QUADLINK_EKF2_VISION=1)")
    p.add_argument("--physics", choices=("compiled", "python"), default="compiled",
                   help="compiled: each HIL step's physics in one numba call (bridge.mavlink.plant; default, "
                        "Python where a scenario needs what the kernels lack); python: sim.simulator's objects")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a scenario value (repeatable)")
    p.add_argument("--stats", default=None, metavar="PATH", help="write the run's link statistics as JSON")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="binary log of the ground truth after every HIL step (bridge.truthlog columns): PATH "
                        "(.f64) and its .columns.json (bridge.logging; CSV: quadlink export)")


def _build_simulator(scenario: Any) -> Any:
    """The scenario's simulator (the in-process runner's construction, so both modes fly the same plant)."""
    from bridge.runner import build_simulator

    return build_simulator(scenario)


def run_from_args(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> int:
    """Run ``quadlink sim`` from parsed arguments; the exit code."""
    from bridge.scenario import ScenarioError, load_scenario

    def say(msg: str) -> None:
        print(f"quadlink sim: {msg}", file=sys.stderr, flush=True)

    try:
        endpoint = parse_endpoint(args.hil)
    except ValueError as e:
        say(f"--hil: {e}")
        return EXIT_BAD_INPUT
    exposed = exposure_warning(endpoint.host, "--hil")
    if exposed:
        say(exposed)
    if not (math.isfinite(args.speed) and args.speed >= 0):
        say(f"--speed: expected a number >= 0, found {args.speed}")
        return EXIT_BAD_INPUT
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        say(f"--duration: expected seconds > 0, found {args.duration}")
        return EXIT_BAD_INPUT
    if not 0 <= args.gate_lag_us <= CompanionGate.MAX_LAG_US:
        say(f"--gate-lag-us: expected microseconds from 0 to 2**62, found {args.gate_lag_us}")
        return EXIT_BAD_INPUT
    try:
        scenario = load_scenario(args.scenario, args.overrides)
    except ScenarioError as e:
        say(str(e))
        return EXIT_BAD_INPUT
    except OSError as e:
        say(f"{args.scenario}: {e.strerror or e}")
        return EXIT_BAD_INPUT
    try:
        streams = _stream_intervals(args.streams)
    except ValueError as e:
        say(str(e))
        return EXIT_BAD_INPUT
    try:
        estimator = {"mocap": mavlink2.MAV_ESTIMATOR_TYPE_MOCAP, "vision": mavlink2.MAV_ESTIMATOR_TYPE_VISION}
        config = HilConfig.for_step(args.step_us, lockstep=not args.free_run, boot_steps=args.boot_steps,
                                    odometry_estimator_type=estimator[args.odometry_as], **streams)
    except ValueError as e:
        say(f"--step-us/--boot-steps: {e}")
        return EXIT_BAD_INPUT
    sim = _build_simulator(scenario)
    cores: list[HilSimulatorCore] = []  # the core, once built (the take-off clock asks it)
    if args.wind_clock == "takeoff":
        sim.wind = TakeoffClockWind(sim.wind, FirstThrustClock(cores))
    plant: Any = sim
    if getattr(args, "physics", "compiled") == "compiled":
        # one compiled call per HIL step (bridge.mavlink.plant); the Python Simulator where it cannot
        from .plant import compiled_plant

        plant = compiled_plant(sim) or sim
        if plant is sim:
            say("--physics compiled: not available for this scenario (or numba is off); Python physics")
    try:
        core = HilSimulatorCore(plant, config)
    except ValueError as e:
        say(f"--step-us: {e}")
        return EXIT_BAD_INPUT
    cores.append(core)
    try:
        transport = open_server(endpoint)
    except OSError as e:
        say(f"cannot listen on {endpoint.url()}: {e}")
        return 1
    stop_flag = threading.Event()
    old_handlers: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, lambda *_: stop_flag.set())  # checked every <= 50 ms
    mode = "free-running" if args.free_run else "lockstep"
    say(f"{scenario.name}: listening on {endpoint.scheme}://{endpoint.host}:{transport.port} ({mode}, "
        f"{config.step_us} us steps, speed {'max' if args.speed == 0 else f'{args.speed:g}x'}, "
        f"wind on the {args.wind_clock} clock)")
    duration_us = None if args.duration is None else int(round(args.duration * 1e6))
    try:
        gate = CompanionGate(args.companion_gate, args.gate_lag_us) if args.companion_gate is not None else None
    except OSError as e:
        transport.close()
        say(f"--companion-gate {args.companion_gate}: {e}")
        return 1
    truth_log = None
    if args.log:
        from bridge.truthlog import TruthLog

        truth_log = TruthLog(args.log, plant, core.clock_offset_us, scenario)
    try:
        result = serve_hil(core, transport, speed=args.speed, duration_us=duration_us, gate=gate,
                           stop=lambda: stop_flag.is_set() or (stop is not None and stop()),
                           exit_on_disconnect=args.exit_on_disconnect, log=say,
                           truth_log=truth_log, compiled_steady=True)
        summary = result.as_dict()
        link = summary["link"]
        say(f"stopped ({result.reason}) at t = {result.sim_time_us * 1e-6:.3f} s sim, "
            f"{result.wall_time_s:.2f} s wall; {summary['hil']['steps']} steps, {link['frames_in']} frames in, "
            f"{link['frames_out']} out, {link['bad_crc']} bad CRC, {link['drops']} drops")
        if args.stats:
            Path(args.stats).write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    finally:
        # a SIGINT that arrives while the log and statistics are written only sets the flag
        transport.close()
        if gate is not None:
            gate.close()
        if truth_log is not None:
            truth_log.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    return EXIT_INTERRUPTED if stop_flag.is_set() else 0


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``quadlink sim SCENARIO --hil URL [--speed X] [--free-run] [--duration S]`` (argv without "sim")."""
    p = argparse.ArgumentParser(prog="quadlink sim",
                                description="The simulator as PX4's HIL peer: lockstep HIL over TCP (or UDP).")
    add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else None)
    return run_from_args(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())
