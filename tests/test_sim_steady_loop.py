"""The simulator's compiled steady loop (bridge/mavlink/sim_fast.py) against the Python steps it replaces.

Specification: ``serve_hil(..., compiled_steady=True)`` runs the steady lockstep's
steps inside one compiled loop (its own receive and send), and hands anything
else to the Python step. Against a scripted autopilot (the same answers, and the
same hostile bytes, commands, stale and disarmed answers, NaN controls and a
second sender between them) it sends the same bytes, writes the same truth rows
and ends with the same statistics as the Python fast path; it stops within its
50 ms bound while the autopilot is silent, under periodic signals too.
"""

from __future__ import annotations

import math
import random
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

from bridge.mavlink.core import MavlinkConnection, mavlink2
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.sim_server import FirstThrustClock, TakeoffClockWind, _build_simulator, serve_hil
from bridge.mavlink.transport import TcpServer
from bridge.scenario import load_scenario
from sim.jit import JIT_ENABLED
from _hil_peer import LockstepPeer

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 10.0
STEPS = 600


class ScriptedAutopilot(LockstepPeer):
    """tests/_hil_peer.LockstepPeer disarmed, then armed at idle, then flying; NaN and out-of-range controls,
    a second sender and five lost frames on the way."""

    def __init__(self, port: int, extra: dict[int, list[bytes]]) -> None:
        super().__init__(port, extra)
        self.other_sender = MavlinkConnection(7, 3)  # a second sender on the same link

    def answer(self, k: int, t_us: int) -> bytes:
        armed = not (k < 40 or 420 <= k < 430)
        u = [0.55 + 0.01 * ((k + j) % 5) if k >= 60 else 0.0 for j in range(4)] + [0.0] * 12  # armed idle first
        if k == 150:
            u[1], u[2], u[3] = math.nan, 1.5, -0.2  # counted: one NaN, two clamped
        sender = self.other_sender if k == 350 else self.conn
        if k == 450:
            self.conn.mav.seq = (self.conn.mav.seq + 5) & 0xFF  # five frames lost on the way (counted)
        return sender.send(mavlink2.MAVLink_hil_actuator_controls_message(t_us, u, 129 if armed else 1, 1))


def _serve(tmp_path: Path, name: str, compiled: bool, gate=None):
    """serve_hil on ci_smoke's compiled plant, 1 ms steps, its wind on the take-off clock (quadlink sim's
    ``--wind-clock takeoff``), with its truth log, on a thread."""
    from bridge.mavlink.plant import compiled_plant
    from bridge.truthlog import TruthLog

    sc = load_scenario(str(REPO / "scenarios" / "ci_smoke.yaml"))
    sim = _build_simulator(sc)
    cores: list[HilSimulatorCore] = []
    sim.wind = TakeoffClockWind(sim.wind, FirstThrustClock(cores))
    plant = compiled_plant(sim) or sim
    core = HilSimulatorCore(plant, HilConfig.for_step(1000, boot_steps=1))
    cores.append(core)
    log = TruthLog(str(tmp_path / f"{name}.f64"), plant, core.clock_offset_us, sc)
    python_steps = [0]  # steps the Python step took (the rest: the compiled loop)
    step_on_answer, step = core.step_on_answer, core.step

    def counted(buf: bytearray, n: int) -> bytes | None:
        data = step_on_answer(buf, n)
        python_steps[0] += data is not None
        return data

    def counted_step() -> None:
        python_steps[0] += 1
        step()

    core.step_on_answer, core.step = counted, counted_step  # type: ignore[method-assign]
    tr = TcpServer("127.0.0.1", 0)
    stop = threading.Event()
    out: dict = {}

    def run() -> None:
        out["result"] = serve_hil(core, tr, speed=0.0, stop=stop.is_set, truth_log=log, compiled_steady=compiled,
                                  gate=gate)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return core, tr, log, stop, th, out, python_steps


def _extras() -> dict[int, list[bytes]]:
    c = MavlinkConnection(1, 1)
    bad = bytearray(c.send(mavlink2.MAVLink_hil_actuator_controls_message(0, [0.5] * 16, 129, 1)))
    bad[20] ^= 0x10
    every_step = c.send(c.mav.command_long_encode(1, 51, 511, 0, 147, 1000, 0, 0, 0, 0, 0))  # BATTERY_STATUS
    off = c.send(c.mav.command_long_encode(1, 51, 511, 0, 147, -1, 0, 0, 0, 0, 0))
    once = c.send(c.mav.command_long_encode(1, 51, 512, 0, 0, 0, 0, 0, 0, 0, 0))  # one HEARTBEAT
    return {100: [bytes(random.Random(3).randrange(256) for _ in range(2000))], 120: [bytes(bad)],
            250: [every_step], 300: [off], 310: [once], 200: [c.send(c.mav.heartbeat_encode(2, 12, 0, 0, 3))]}


def test_the_compiled_steady_loop_sends_the_python_steps_bytes_rows_and_counters(tmp_path: Path) -> None:
    runs = []
    for name, compiled in (("compiled", True), ("python", False)):
        core, tr, log, stop, th, out, python_steps = _serve(tmp_path, name, compiled)
        ap = ScriptedAutopilot(tr.port, _extras())
        try:
            ap.run(STEPS)
            time.sleep(0.01)  # the last answer taken alone (its step's bytes are compared)
            # a stale answer (an older sensor's time): no step, counted
            ap.sock.sendall(ap.answer(STEPS, ap.times[-2]))
            time.sleep(0.01)
            ap.settle()
        finally:
            stop.set()
            th.join(TIMEOUT_S)
            ap.sock.close()
            tr.close()
            log.close()
        assert "result" in out
        runs.append((bytes(ap.received), ap.times, core.statistics.as_dict(), core.conn.statistics.as_dict(),
                     tr.statistics.as_dict(), (tmp_path / f"{name}.f64").read_bytes(), python_steps[0]))
    (rx_c, t_c, hil_c, link_c, tr_c, log_c, py_c), (rx_p, t_p, hil_p, link_p, tr_p, log_p, py_p) = runs
    assert t_c == t_p == [1000 * (k + 1) for k in range(STEPS)]
    assert len(rx_c) > STEPS * 300 and rx_c == rx_p
    assert log_c == log_p and len(log_c) == 8 * len(log.writer.columns) * (STEPS + 1)
    assert hil_c == hil_p and link_c == link_p and tr_c == tr_p
    assert hil_c["steps"] == STEPS + 1 and hil_c["stale_actuator_messages"] == 1
    assert hil_c["nan_controls"] == 1 and hil_c["clamped_controls"] == 2
    assert hil_c["disarmed_actuator_messages"] == 50 and link_c["garbage_bytes"] > 1000 and link_c["bad_crc"] >= 1
    assert link_c["drops"] >= 5
    assert link_c["messages_out"]["BATTERY_STATUS"] == 50 and link_c["messages_out"]["COMMAND_ACK"] == 3
    assert py_p == STEPS + 1 and hil_c["first_thrust_us"] == 61000
    if JIT_ENABLED:  # the compiled loop took the steady steps, the Python step the rest
        assert py_c < STEPS // 4, py_c


def test_the_compiled_steady_loop_sees_stop_within_its_bound_under_periodic_signals(tmp_path: Path) -> None:
    """A silent autopilot in the steady lockstep, a 100 Hz no-op SIGALRM handler: stop is seen within 0.15 s."""
    from bridge.mavlink.plant import compiled_plant
    from bridge.truthlog import TruthLog

    sc = load_scenario(str(REPO / "scenarios" / "ci_smoke.yaml"))
    plant = compiled_plant(_build_simulator(sc)) or _build_simulator(sc)
    core = HilSimulatorCore(plant, HilConfig.for_step(1000, boot_steps=1))
    log = TruthLog(str(tmp_path / "t.f64"), plant, core.clock_offset_us, sc)
    tr = TcpServer("127.0.0.1", 0)
    stop = threading.Event()
    stopped_at: list[float] = []

    def autopilot() -> None:
        ap = ScriptedAutopilot(tr.port, {})
        try:
            ap.run(200)
            ap.settle()
            time.sleep(0.2)  # silent, connected
            stopped_at.append(time.monotonic())
            stop.set()
            time.sleep(1.0)
        finally:
            ap.sock.close()

    old = signal.signal(signal.SIGALRM, lambda *_: None)
    signal.setitimer(signal.ITIMER_REAL, 0.01, 0.01)
    th = threading.Thread(target=autopilot, daemon=True)
    th.start()
    try:
        result = serve_hil(core, tr, speed=0.0, stop=stop.is_set, truth_log=log, compiled_steady=True)
        returned = time.monotonic()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        th.join(TIMEOUT_S)
        tr.close()
        log.close()
    assert result.reason == "stopped" and result.hil["steps"] == 201
    assert stopped_at and returned - stopped_at[0] < 0.15, returned - stopped_at[0]
    assert result.timing["answered_steps"] == 200


def test_a_second_client_is_refused_while_the_compiled_loop_serves_the_first(tmp_path: Path) -> None:
    """The compiled loop watches the listener: a second client is refused (after the restart grace) while the
    first flies on in the steady lockstep, and is never served."""
    core, tr, log, stop, th, out, python_steps = _serve(tmp_path, "t", True)
    ap = ScriptedAutopilot(tr.port, {})
    try:
        ap.run(100)
        second = socket.create_connection(("127.0.0.1", tr.port), timeout=TIMEOUT_S)
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5:  # the first keeps flying, past the 0.1 s restart grace
                ap.run(len(ap.times) + 20)
            refused = tr.statistics.refused_connections
            second.settimeout(2.0)
            assert second.recv(1) == b""  # closed, never served
        finally:
            second.close()
        steps = len(ap.times)
    finally:
        stop.set()
        th.join(TIMEOUT_S)
        ap.sock.close()
        tr.close()
        log.close()
    assert refused == 1 and tr.statistics.connections == 1
    assert ap.times == [1000 * (k + 1) for k in range(steps)]
    if JIT_ENABLED:  # the compiled loop served part of it (how much: the machine's timing around the knock,
        # whose 0.1 s grace the general loop serves; 114 of 540 steps once in a fresh clone's test run)
        assert python_steps[0] <= steps - 50, (python_steps[0], steps)


def test_behind_a_companion_gate_the_compiled_loop_steps_as_the_python_steps_and_never_past_the_lag(
        tmp_path: Path) -> None:
    """PX4's chain: the simulator keeps within the gate's lag of the companion's stamps (CompanionGate). A
    scripted autopilot answers every step and stamps each answered step's time, except for four stretches of
    steps with no stamps (holds, steps let through one at a time, then the gate's release), and one datagram
    that is no stamp. Both paths send
    the same bytes and count the stray; before the stretch no HIL_SENSOR is ever more than lag + one step
    past the newest stamp sent before it. The compiled loop reads the stamps and holds itself: Python steps
    none of it but the first."""
    from bridge.mavlink.sim_server import CompanionGate

    lag_us, stretches = 5000, (range(200, 240), range(300, 320), range(400, 420), range(500, 520))
    quiet = set().union(*stretches)
    runs = []
    for name, compiled in (("compiled", True), ("python", False)):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        gate = CompanionGate(port, lag_us=lag_us, release_s=0.05)
        core, tr, log, stop, th, out, python_steps = _serve(tmp_path, name, compiled, gate=gate)
        stamp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ap = ScriptedAutopilot(tr.port, {})
        newest: list[int] = []  # the newest stamp sent when each HIL_SENSOR arrived
        sent = [-1]
        answer = ap.answer

        def answer_and_stamp(k: int, t_us: int) -> bytes:
            newest.append(sent[0])
            if k not in quiet:
                stamp.sendto(t_us.to_bytes(8, "little", signed=True), ("127.0.0.1", port))
                sent[0] = t_us
            if k == 100:
                stamp.sendto(b"not a stamp", ("127.0.0.1", port))
            return answer(k, t_us)

        ap.answer = answer_and_stamp  # type: ignore[method-assign]
        try:
            ap.run(STEPS)
            ap.settle()
        finally:
            stop.set()
            th.join(TIMEOUT_S)
            ap.sock.close()
            stamp.close()
            tr.close()
            log.close()
            gate.close()
        assert "result" in out
        runs.append((bytes(ap.received), ap.times, newest, core.statistics.as_dict(), core.conn.statistics.as_dict(),
                     (tmp_path / f"{name}.f64").read_bytes(), gate.holds, python_steps[0], gate.bad_datagrams,
                     gate.step_releases))
    ((rx_c, t_c, new_c, hil_c, link_c, log_c, holds_c, py_c, bad_c, rel_c),
     (rx_p, t_p, new_p, hil_p, link_p, log_p, holds_p, _, bad_p, rel_p)) = runs
    assert rx_c == rx_p and t_c == t_p and log_c == log_p and hil_c == hil_p and link_c == link_p
    assert bad_c == bad_p == 1
    for times, newest in ((t_c, new_c), (t_p, new_p)):
        for k in range(1, stretches[0].start):  # (step 0's sensor precedes every stamp)
            assert times[k] <= newest[k] + lag_us + 1000, (k, times[k], newest[k])
    assert holds_c >= 4 and holds_p >= 4  # each quiet stretch held the simulator until the gate let go
    # (a step at a time, each after step_release_s, until the companion's silence released the gate)
    assert rel_c >= 4 and rel_p >= 4, (rel_c, rel_p)
    if JIT_ENABLED:
        # (the first step and those a due stream the loop does not pack makes Python's, 6 here; where the
        # loop left the gate to Python: 6 + one after each hold, and each step of a released gate)
        assert py_c <= 8, (py_c, holds_c)


@pytest.mark.parametrize("hostile", ["time_usec near 2**64", "a gate stamp near 2**63"])
def test_a_hostile_clock_value_leaves_the_compiled_loop_serving_as_the_python_steps(tmp_path: Path, hostile) -> None:
    """An answer whose time_usec is beyond int64 (the field is uint64), or a companion stamp at 2**63 - 1,
    is taken as the Python step takes it (a clock offset Python keeps, a gate that holds nothing back):
    the simulator serves every step on both paths, and sends the same bytes."""
    from bridge.mavlink.sim_server import CompanionGate

    runs = []
    for name, compiled in (("compiled", True), ("python", False)):
        gate = None
        if hostile.startswith("a gate"):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                probe.bind(("127.0.0.1", 0))
                port = probe.getsockname()[1]
            gate = CompanionGate(port)
        core, tr, log, stop, th, out, _ = _serve(tmp_path, name, compiled, gate=gate)
        ap = ScriptedAutopilot(tr.port, {})
        answer = ap.answer
        stamp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def hostile_answer(k: int, t_us: int) -> bytes:
            if k == 100 and gate is None:
                t_us = 2**64 - 1
            if k == 100 and gate is not None:
                stamp.sendto((2**63 - 1).to_bytes(8, "little", signed=True), ("127.0.0.1", port))
            return answer(k, t_us)

        ap.answer = hostile_answer  # type: ignore[method-assign]
        try:
            ap.run(300)
        finally:
            stop.set()
            th.join(TIMEOUT_S)
            ap.sock.close()
            stamp.close()
            tr.close()
            log.close()
            if gate is not None:
                gate.close()
        assert "result" in out and len(ap.times) == 300, (name, out)
        runs.append(bytes(ap.received))
    assert runs[0] == runs[1]
