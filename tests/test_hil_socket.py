"""The HIL endpoint over real loopback sockets (bridge/mavlink/transport.py, sim_server.py).

Specification: the simulator listens (127.0.0.1, a free port); a MAVLink client
(pymavlink's mavutil, as a stand-in for PX4's simulator_mavlink) connects,
receives HIL_SENSOR, answers HIL_ACTUATOR_CONTROLS and sees simulated time
advance one 4000 us step per answer; hostile bytes do not crash the server; a
client may leave and another connect; a second concurrent client is refused.
Every test is bounded in time and closes its sockets.
"""

from __future__ import annotations

import json
import math
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.mavlink.core import MavlinkConnection, mavlink2
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.sim_server import Pacer, cli_main, serve_hil
from bridge.mavlink.transport import TcpServer, UdpEndpoint, parse_endpoint
from sim.config import EscConfig, InitialState, RatesConfig, SimConfig
from sim.params import VehicleParams
from sim.sensors import SensorConfig, SensorSuite
from sim.simulator import Simulator
from sim.wind import AeroParams, NoWind
from _hil_peer import LockstepPeer

TIMEOUT_S = 10.0


def real_sim() -> tuple[Simulator, float]:
    """The plant hovering 10 m up in open-loop duty at its equilibrium, with noisy sensors."""
    p = VehicleParams()
    cfg = SimConfig(rates=RatesConfig(esc_hz=2000.0, physics_hz=1000.0, controller_hz=1000.0),
                    esc=EscConfig(mode="open_loop"))
    sim = Simulator(p, cfg, NoWind(), AeroParams(), SensorSuite(SensorConfig(), np.random.default_rng(1)),
                    None, np.random.default_rng(2))
    wh = p.airframe.hover_rotor_speed_rad_s
    m = p.motor
    i_h = (m.B_m_N_m_s_rad * wh + p.airframe.kappa_tau * wh * wh) / m.K_m_N_m_A
    sim.reset(InitialState(position_m=(0.0, 0.0, 10.0), rotor_speed_rad_s=wh))
    return sim, (m.R_ohm * i_h + m.K_b_V_s_rad * wh) / p.battery.voltage_V


class Server:
    """serve_hil on a background thread; stopped and joined by the fixture."""

    def __init__(self, transport, config: HilConfig, speed: float = 0.0) -> None:
        self.sim, self.u_h = real_sim()
        self.core = HilSimulatorCore(self.sim, config)
        self.transport = transport
        self.stop = threading.Event()
        self.result = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(speed,), daemon=True)
        self.thread.start()

    def _run(self, speed: float) -> None:
        try:
            self.result = serve_hil(self.core, self.transport, speed=speed, stop=self.stop.is_set)
        except BaseException as e:  # reported by the test, not lost in the thread
            self.error = e

    def shutdown(self) -> None:
        self.stop.set()
        self.thread.join(TIMEOUT_S)
        self.transport.close()
        assert not self.thread.is_alive(), "server did not stop within its bound"
        assert self.error is None, repr(self.error)


@pytest.fixture
def tcp_server() -> Iterator[Server]:
    s = Server(TcpServer("127.0.0.1", 0), HilConfig(boot_steps=1))
    yield s
    s.shutdown()


@pytest.fixture
def mavutil_v2(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """mavutil speaking MAVLink 2 with the common dialect; its global dialect restored afterwards."""
    previous = mavutil.current_dialect
    monkeypatch.setenv("MAVLINK20", "1")
    mavutil.set_dialect("common")
    yield
    mavutil.set_dialect(previous)


def px4_like_client(port: int):
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=1, retries=3)
    m.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 1, 0, 3)
    return m


def lockstep_over(m, steps: int, u: float, seen: list | None = None) -> list[int]:
    """Answer ``steps`` HIL_SENSOR messages as PX4 does; the time_usec seen (other messages into ``seen``)."""
    times: list[int] = []
    deadline = time.monotonic() + TIMEOUT_S
    while len(times) < steps:
        msg = m.recv_match(blocking=True, timeout=max(0.0, deadline - time.monotonic()))
        assert msg is not None, f"no HIL_SENSOR after {len(times)} steps"
        if msg.get_type() != "HIL_SENSOR":
            if seen is not None:
                seen.append(msg)
            continue
        times.append(msg.time_usec)
        m.mav.hil_actuator_controls_send(msg.time_usec, [u] * 4 + [0.0] * 12, 129, 1)
    return times


def test_mavutil_client_drives_lockstep_over_tcp(tcp_server: Server, mavutil_v2: None) -> None:
    m = px4_like_client(tcp_server.transport.port)
    seen: list = []
    try:
        times = lockstep_over(m, 60, tcp_server.u_h, seen)
    finally:
        m.close()
    assert times == [4000 * (k + 1) for k in range(60)]  # one 4000 us step per answer, no gap
    gps = [g for g in seen if g.get_type() == "HIL_GPS"]
    assert [g.fix_type for g in gps] == [3, 3]  # 10 Hz over 0.24 s
    assert {g.get_type() for g in seen} >= {"HEARTBEAT", "HIL_STATE_QUATERNION", "RAW_RPM"}
    deadline = time.monotonic() + TIMEOUT_S
    while tcp_server.core.statistics.disconnects == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    st = tcp_server.core.statistics
    assert st.actuator_messages == 60 and st.disconnects == 1
    assert tcp_server.core.conn.statistics.bad_crc == 0


def test_boot_steps_then_lockstep_with_a_client_that_answers_every_sensor(mavutil_v2: None) -> None:
    """PX4 answers every HIL_SENSOR, also those queued during boot: the stream stays gap-free."""
    s = Server(TcpServer("127.0.0.1", 0), HilConfig(boot_steps=20))
    try:
        m = px4_like_client(s.transport.port)
        try:
            deadline = time.monotonic() + TIMEOUT_S  # a slow-booting autopilot: silent for all 20 boot steps
            while not s.core.statistics.boot_bound_reached and time.monotonic() < deadline:
                time.sleep(0.01)
            assert s.core.waiting_for == "boot_bound"
            times = lockstep_over(m, 120, s.u_h)
        finally:
            m.close()
    finally:
        s.shutdown()
    assert times == [4000 * (k + 1) for k in range(120)]
    assert s.core.statistics.boot_steps == 20
    assert s.core.statistics.stale_actuator_messages == 19  # answers to the older queued boot sensors


def test_hostile_bytes_do_not_crash_the_server_and_a_new_client_is_served(tcp_server: Server,
                                                                         mavutil_v2: None) -> None:
    rng = random.Random(7)
    hb = MavlinkConnection(1, 1)
    frame = hb.send(hb.mav.heartbeat_encode(2, 12, 0, 0, 3))
    with socket.create_connection(("127.0.0.1", tcp_server.transport.port), timeout=TIMEOUT_S) as raw:
        raw.sendall(bytes(rng.randrange(256) for _ in range(20_000)))
        raw.sendall(frame[:7] + b"\xfd\xff\x00" + bytes(40) + b"\xfe")  # truncated and bogus starts
        raw.sendall(bytes(300))
    # The hostile client is gone; a well-behaved one connects and gets served.
    m = px4_like_client(tcp_server.transport.port)
    try:
        times = lockstep_over(m, 10, tcp_server.u_h)
    finally:
        m.close()
    assert times == sorted(times) and len(set(times)) == 10
    assert all(b - a == 4000 for a, b in zip(times, times[1:]))
    link = tcp_server.core.conn.statistics
    assert link.garbage_bytes > 10_000 and link.bad_length + link.bad_crc + link.unknown_id > 0
    assert tcp_server.transport.statistics.connections == 2


def test_udp_variant_learns_its_peer_from_the_first_datagram() -> None:
    s = Server(UdpEndpoint("127.0.0.1", 0), HilConfig(boot_steps=1))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        client.settimeout(TIMEOUT_S)
        conn = MavlinkConnection(1, 1)
        addr = ("127.0.0.1", s.transport.port)
        client.sendto(conn.send(conn.mav.heartbeat_encode(2, 12, 0, 0, 3)), addr)
        times: list[int] = []
        deadline = time.monotonic() + TIMEOUT_S
        while len(times) < 10 and time.monotonic() < deadline:
            conn.receive_data(client.recv(65536))
            for msg in conn.events():
                if msg.get_type() == "HIL_SENSOR":
                    times.append(msg.time_usec)
                    client.sendto(conn.send(mavlink2.MAVLink_hil_actuator_controls_message(
                        msg.time_usec, [s.u_h] * 4 + [0.0] * 12, 129, 1)), addr)
    finally:
        client.close()
        s.shutdown()
    assert times == [4000 * (k + 1) for k in range(10)]


def test_endpoint_urls() -> None:
    assert parse_endpoint("tcp://127.0.0.1:4560").port == 4560
    e = parse_endpoint("udp://localhost:14560")
    assert (e.scheme, e.host, e.port) == ("udp", "localhost", 14560)
    for bad in ("serial:///dev/ttyACM0", "tcp://127.0.0.1:99999", "tcp://127.0.0.1:4560/x"):
        with pytest.raises(ValueError):
            parse_endpoint(bad)


def test_pacer_keeps_sim_time_at_speed_times_wall_time() -> None:
    now = [0.0]
    p = Pacer(2.0, clock=lambda: now[0])
    assert p.wait_s() == 0.0
    p.stepped(4000)  # 4 ms simulated at 2x: the next step 2 ms later
    assert p.wait_s() == pytest.approx(0.002)
    now[0] = 0.002
    p.stepped(4000)
    assert p.wait_s() == pytest.approx(0.002)
    now[0] = 5.0  # the autopilot was away for seconds: restart from now, no burst
    p.stepped(4000)
    assert p.wait_s() == pytest.approx(0.002)
    assert Pacer(0.0).wait_s() == 0.0
    with pytest.raises(ValueError):
        Pacer(-1.0)


def test_speed_paces_a_lockstep_run(mavutil_v2: None) -> None:
    s = Server(TcpServer("127.0.0.1", 0), HilConfig(boot_steps=1), speed=1.0)
    try:
        m = px4_like_client(s.transport.port)
        try:
            lockstep_over(m, 5, s.u_h)
            t0 = time.monotonic()
            times = lockstep_over(m, 50, s.u_h)  # 0.2 s of simulated time
            wall = time.monotonic() - t0
        finally:
            m.close()
    finally:
        s.shutdown()
    sim_s = (times[-1] - times[0]) * 1e-6
    assert sim_s == pytest.approx(0.196)
    assert 0.9 * sim_s <= wall <= 3.0 * sim_s + 0.2  # real time, within the shared machine's jitter


def test_stats_json_is_serialisable(tcp_server: Server, mavutil_v2: None) -> None:
    m = px4_like_client(tcp_server.transport.port)
    try:
        lockstep_over(m, 3, tcp_server.u_h)
    finally:
        m.close()
    tcp_server.shutdown()
    assert tcp_server.result is not None
    d = json.loads(json.dumps(tcp_server.result.as_dict()))
    assert d["reason"] == "stopped" and d["hil"]["steps"] >= 3 and d["link"]["messages_in"]["HEARTBEAT"] == 1


# ----------------------------------------------------------------------------- the command line
REPO = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_serves_a_scenario_until_the_autopilot_leaves(tmp_path: Path, mavutil_v2: None) -> None:
    port, stats = free_port(), tmp_path / "stats.json"
    argv = [str(REPO / "scenarios" / "hover.yaml"), "--hil", f"tcp://127.0.0.1:{port}", "--speed", "0",
            "--boot-steps", "1", "--exit-on-disconnect", "--stats", str(stats)]
    out: dict[str, int] = {}
    th = threading.Thread(target=lambda: out.setdefault("rc", cli_main(argv)), daemon=True)
    th.start()
    try:
        # PX4 retries its connection until the simulator listens; so does this client.
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=1,
                                       retries=100, reconnect_delay=0.1)
        m.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 1, 0, 3)
        try:
            times = lockstep_over(m, 20, 0.0)
        finally:
            m.close()
    finally:
        th.join(TIMEOUT_S)
    assert not th.is_alive() and out["rc"] == 0
    assert times == [4000 * (k + 1) for k in range(20)]
    summary = json.loads(stats.read_text())
    assert summary["reason"] == "disconnected" and summary["hil"]["actuator_messages"] == 20
    assert summary["link"]["messages_in"] == {"HEARTBEAT": 1, "HIL_ACTUATOR_CONTROLS": 20}


def test_cli_rejects_bad_arguments_with_exit_code_2(capsys: pytest.CaptureFixture[str]) -> None:
    hover = str(REPO / "scenarios" / "hover.yaml")
    assert cli_main([hover, "--hil", "serial:///dev/ttyACM0"]) == 2
    assert cli_main([hover, "--speed", "-1"]) == 2
    assert cli_main([hover, "--duration", "0"]) == 2
    assert cli_main([str(REPO / "scenarios" / "no_such.yaml")]) == 2
    assert cli_main([hover, "--step-us", "1500"]) == 2  # not whole 1000 us physics steps
    assert cli_main([hover, "--step-us", "0"]) == 2
    err = capsys.readouterr().err
    assert "--hil" in err and "--speed" in err and "--duration" in err and "no_such.yaml" in err
    assert err.count("--step-us") >= 2


def test_cli_step_us_sets_the_hil_step(tmp_path: Path, mavutil_v2: None) -> None:
    """``--step-us 1000``: each answer advances 1000 us (a 1 kHz controller), ground truth every step."""
    port = free_port()
    argv = [str(REPO / "scenarios" / "hover.yaml"), "--hil", f"tcp://127.0.0.1:{port}", "--speed", "0",
            "--boot-steps", "1", "--exit-on-disconnect", "--step-us", "1000"]
    out: dict[str, int] = {}
    th = threading.Thread(target=lambda: out.setdefault("rc", cli_main(argv)), daemon=True)
    th.start()
    seen: list = []
    try:
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=1, source_component=1,
                                       retries=100, reconnect_delay=0.1)
        m.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 1, 0, 3)
        try:
            times = lockstep_over(m, 12, 0.0, seen)
        finally:
            m.close()
    finally:
        th.join(TIMEOUT_S)
    assert not th.is_alive() and out["rc"] == 0
    assert times == [1000 * (k + 1) for k in range(12)]
    odo = [x.time_usec for x in seen if x.get_type() == "ODOMETRY"]
    assert odo[:11] == times[:11]


def test_the_takeoff_wind_clock_is_calm_until_the_first_thrust_then_the_scenarios_wind_from_zero() -> None:
    """``--wind-clock takeoff``: the wrapped model gets the times (and so draws the noise) of a run from 0."""
    from bridge.mavlink.sim_server import TakeoffClockWind
    from sim.wind import PaperGust

    def gust() -> PaperGust:
        g = PaperGust(20 / 3.6, 7 * math.pi / 4, 0.1)
        g.reset(np.random.default_rng(5))
        return g

    start: list[int] = []
    w = TakeoffClockWind(gust(), lambda: start[0] if start else None)
    p = np.zeros(3)
    assert all(not w.velocity(t, p).any() for t in range(0, 1_300_000, 1000))  # calm before the take-off
    start.append(1_300_000)
    shifted = [w.velocity(1_300_000 + t, p) for t in range(0, 50_000, 1000)]
    ref = gust()
    assert all(np.array_equal(a, ref.velocity(t, p)) for a, t in zip(shifted, range(0, 50_000, 1000)))
    assert w.t0_us == 1_300_000


def test_sigint_shuts_the_server_down_cleanly() -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "sim", str(REPO / "scenarios" / "hover.yaml"),
         "--hil", f"tcp://127.0.0.1:{port}"],
        cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # "listening on ..." once the socket is bound
        if "Python physics" in line:  # (QUADLINK_NO_JIT=1: the notice that the Python plant flies comes first)
            line = proc.stderr.readline()
        assert "listening on tcp://127.0.0.1:" in line, line
        with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S):
            pass  # a client came and went: the server keeps listening
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=TIMEOUT_S)
        rest = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    assert rc == 130  # quadlink's "interrupted"
    assert "stopped (stopped)" in rest
    with pytest.raises(OSError):  # and the port is closed
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()


# ----------------------------------------------------------------------------- the steady lockstep's fast path
class RawLockstepClient(LockstepPeer):
    """tests/_hil_peer.LockstepPeer answering a fixed thrust pattern of the step number, armed."""

    def answer(self, k: int, t_us: int) -> bytes:
        u = [0.5 + 0.01 * ((k + j) % 7) for j in range(4)] + [0.0] * 12
        return self.conn.send(mavlink2.MAVLink_hil_actuator_controls_message(t_us, u, 129, 1))

    def run(self, steps: int, extra: dict[int, bytes] | None = None) -> None:
        """Answer ``steps`` HIL_SENSOR; ``extra[k]`` goes out (alone) before the k-th answer."""
        self.extra = {k: [b] for k, b in (extra or {}).items()}
        super().run(steps)


def _compiled_server(speed: float) -> Server:
    """serve_hil on paper_px4's plant on compiled physics (the lean HIL step; the Python Simulator under
    QUADLINK_NO_JIT=1, which the fast path serves the same way), one boot step."""
    from bridge.mavlink.plant import compiled_plant
    from bridge.mavlink.sim_server import _build_simulator
    from bridge.scenario import load_scenario

    s = Server.__new__(Server)
    sim = _build_simulator(load_scenario(str(REPO / "scenarios" / "paper_px4.yaml")))
    plant = compiled_plant(sim) or sim
    s.sim, s.u_h = plant, 0.5
    s.core = core = HilSimulatorCore(plant, HilConfig(boot_steps=1))
    s.fast_steps = 0  # steps the fast path took (HilSimulatorCore.step_on_answer granted a step)
    step_on_answer = core.step_on_answer

    def counted(buf: bytearray, n: int) -> bytes | None:
        data = step_on_answer(buf, n)
        s.fast_steps += data is not None
        return data

    core.step_on_answer = counted  # type: ignore[method-assign]
    s.transport = TcpServer("127.0.0.1", 0)
    s.stop, s.result, s.error = threading.Event(), None, None
    s.thread = threading.Thread(target=s._run, args=(speed,), daemon=True)
    s.thread.start()
    return s


def test_the_fast_path_sends_the_general_loops_bytes_on_the_lean_step() -> None:
    """Unpaced lockstep takes the fast path (one receive, the kernel's decode, the step, the send); paced
    (here at 10^6 times real time, so never waiting) it takes the general loop: the same bytes, step for
    step, and the same link statistics."""
    runs = []
    for speed in (0.0, 1e6):
        s = _compiled_server(speed)
        c = RawLockstepClient(s.transport.port)
        try:
            c.run(400)
            c.settle()  # the 401st step's sensors: the server now waits for their answer
            runs.append((bytes(c.received), s.core.statistics.as_dict(), s.core.conn.statistics.as_dict(),
                         c.times, s.fast_steps))
        finally:
            c.close()
            s.shutdown()
        from sim.jit import JIT_ENABLED

        assert (s.core._lean is not None) == JIT_ENABLED and s.result is not None  # the lean step with numba
    (fast, hil_f, link_f, t_f, n_fast), (slow, hil_s, link_s, t_s, n_slow) = runs
    assert n_fast > 350 and n_slow == 0  # the first run took the fast path, the paced one never did
    assert t_f == t_s == [4000 * (k + 1) for k in range(400)]
    assert len(fast) > 400 * 100 and fast == slow
    assert hil_f == hil_s and hil_f["steps"] == 401 and hil_f["actuator_messages"] == 400
    assert link_f == link_s


def test_hostile_bytes_in_the_steady_lockstep_are_dropped_counted_and_the_run_goes_on() -> None:
    """Garbage, a corrupted answer and a command between two answers on the fast path: the garbage and the
    bad frame are dropped and counted, the command is acknowledged, and every step is still one answer."""
    s = _compiled_server(0.0)
    c = RawLockstepClient(s.transport.port)
    bad = bytearray(c.answer(0, 0))
    bad[20] ^= 0x10
    cmd = c.conn.send(c.conn.mav.command_long_encode(1, 51, 511, 0, 331, 8000, 0, 0, 0, 0, 0))
    try:
        c.run(300, extra={100: bytes(random.Random(3).randrange(256) for _ in range(3000)), 150: bytes(bad),
                          200: cmd})
        c.run(310)  # the ACK comes with the next steps
        c.settle()  # the last answer taken
    finally:
        c.close()
        s.shutdown()
    assert c.times == [4000 * (k + 1) for k in range(310)]
    assert s.fast_steps > 250  # the steady lockstep's fast path met the hostile bytes
    link = s.core.conn.statistics
    assert link.garbage_bytes > 1000 and link.bad_crc >= 1
    assert s.core.statistics.actuator_messages == 310 and s.core.statistics.commands_received == 1
    acks = [m for m in c.other if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(511, mavlink2.MAV_RESULT_ACCEPTED)]


def test_the_fast_path_checks_stop_while_the_autopilot_is_silent() -> None:
    """A client that stops answering in the steady lockstep: serve_hil still sees stop within its 50 ms
    bound (plus the machine's jitter), not at the next answer."""
    s = _compiled_server(0.0)
    c = RawLockstepClient(s.transport.port)
    try:
        c.run(50)
        time.sleep(0.2)  # silent: the server waits in its receive
        t0 = time.monotonic()
        s.stop.set()
        s.thread.join(TIMEOUT_S)
        stopped_s = time.monotonic() - t0
    finally:
        c.close()
        s.shutdown()
    assert s.result is not None and s.result.reason == "stopped"
    assert stopped_s < 0.5


def test_a_second_client_is_refused_while_the_fast_path_serves_the_first() -> None:
    s = _compiled_server(0.0)
    c = RawLockstepClient(s.transport.port)
    try:
        c.run(20)
        second = socket.create_connection(("127.0.0.1", s.transport.port), timeout=TIMEOUT_S)
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5:  # the first keeps flying, past the 0.1 s restart grace
                c.run(len(c.times) + 20)
            refused = s.transport.statistics.refused_connections  # while the first was stepping
            second.settimeout(2.0)
            assert second.recv(1) == b""  # closed, never served
        finally:
            second.close()
        steps = len(c.times)
    finally:
        c.close()
        s.shutdown()
    assert refused == 1 and s.transport.statistics.connections == 1
    assert c.times == [4000 * (k + 1) for k in range(steps)] and s.fast_steps > steps // 2


def test_periodic_signals_do_not_hold_the_fast_path_past_its_stop_bound() -> None:
    """The fast path waits for the answer at most 50 ms between stop checks, signals or not: with a 100 Hz
    no-op SIGALRM handler (a profiler, a status timer) and a silent autopilot, stop is seen within 0.15 s.
    (A blocking recv under SO_RCVTIMEO restarted its whole timeout at every signal and never returned.)"""
    from bridge.mavlink.sim_server import _build_simulator
    from bridge.mavlink.plant import compiled_plant
    from bridge.scenario import load_scenario

    sim = _build_simulator(load_scenario(str(REPO / "scenarios" / "paper_px4.yaml")))
    core = HilSimulatorCore(compiled_plant(sim) or sim, HilConfig(boot_steps=1))
    tr = TcpServer("127.0.0.1", 0)
    stop = threading.Event()
    stopped_at: list[float] = []

    def autopilot() -> None:
        c = RawLockstepClient(tr.port)
        try:
            c.run(50)
            c.settle()
            time.sleep(0.2)  # silent, connected
            stopped_at.append(time.monotonic())
            stop.set()
            time.sleep(1.0)
        finally:
            c.close()

    old = signal.signal(signal.SIGALRM, lambda *_: None)
    signal.setitimer(signal.ITIMER_REAL, 0.01, 0.01)
    th = threading.Thread(target=autopilot, daemon=True)
    th.start()
    try:
        serve_hil(core, tr, speed=0.0, stop=stop.is_set)  # on the main thread, where the handler runs
        returned = time.monotonic()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        th.join(TIMEOUT_S)
        tr.close()
    assert stopped_at and returned - stopped_at[0] < 0.15, returned - stopped_at[0]


def _stamp(t_us: int) -> bytes:
    return t_us.to_bytes(8, "little", signed=True)


def test_a_step_the_companion_gate_held_for_step_release_s_goes_through_then_the_next_one_is_held() -> None:
    """A live companion that has gone silent (it waits for an ODOMETRY that PX4 sends only once the
    simulator runs on): each step is held step_release_s, then let through, once, and counted. One that
    still answers, however slowly, is waited for."""
    from bridge.mavlink.sim_server import CompanionGate

    port = free_port(socket.SOCK_DGRAM)
    gate = CompanionGate(port, lag_us=8000, release_s=10.0, step_release_s=0.05)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(_stamp(0), ("127.0.0.1", port))
        time.sleep(0.005)
        for k, t_us in enumerate((12_000, 16_000, 20_000)):
            t0 = time.monotonic()
            while gate.holding(t_us):
                assert time.monotonic() - t0 < 1.0
                gate.wait(gate.hold_wait_s)
            held = time.monotonic() - t0
            assert 0.05 <= held < 0.5, (t_us, held)
            assert not gate.holding(t_us)  # (asked again for the step it let through: still through)
            assert gate.step_releases == k + 1
        tx.sendto(_stamp(16_000), ("127.0.0.1", port))  # the companion answers again: within the lag
        time.sleep(0.01)
        assert not gate.holding(24_000) and gate.step_releases == 3
        assert gate.statistics()["step_releases"] == 3
        # a companion whose stamps come less than step_release_s apart is waited for: a newer one every
        # 10 ms, each still behind ...
        t0, stamp = time.monotonic(), 16_000
        while time.monotonic() - t0 < 0.3:
            stamp += 10
            tx.sendto(_stamp(stamp), ("127.0.0.1", port))
            time.sleep(0.01)
            assert gate.holding(28_000)
        assert gate.step_releases == 3
        # ... but a stale or repeated stamp is no answer: the step goes through as from a silent companion
        t0 = time.monotonic()
        while gate.holding(28_000):
            tx.sendto(_stamp(stamp), ("127.0.0.1", port))
            assert time.monotonic() - t0 < 1.0
            time.sleep(0.01)
        assert gate.step_releases == 4
    finally:
        tx.close()
        gate.close()


def test_the_companion_gate_holds_a_simulator_ahead_and_releases_a_silent_companion() -> None:
    """CompanionGate: the simulator may not run more than lag_us ahead of the companion's last answered
    ODOMETRY; once the companion has been silent for release_s of wall time nothing holds, even if its last
    stamp arrived while the simulator was within the lag (and so was not read at once)."""
    from bridge.mavlink.sim_server import CompanionGate

    port = free_port(socket.SOCK_DGRAM)
    gate = CompanionGate(port, lag_us=24_000, release_s=0.1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert not gate.holding(10**9)  # before the first stamp it holds nothing
        tx.sendto(_stamp(0), ("127.0.0.1", port))
        time.sleep(0.005)
        assert not gate.holding(4000) and gate.latest_us == 0
        assert gate.holding(24_001)  # beyond the lag of a live companion: hold
        tx.sendto(_stamp(4000), ("127.0.0.1", port))  # its last stamp
        last = time.monotonic()
        while time.monotonic() - last < 0.15:  # the simulator steps on within the lag
            assert not gate.holding(8000)
            time.sleep(0.01)
        assert gate.latest_us == 4000
        assert not gate.holding(28_001)  # silent for 150 ms > release_s: released
        tx.sendto(b"short", ("127.0.0.1", port))
        time.sleep(0.005)
        gate.holding(10**9)
        assert gate.statistics()["bad_datagrams"] == 1
    finally:
        tx.close()
        gate.close()
