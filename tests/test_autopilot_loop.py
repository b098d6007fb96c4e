"""The mock autopilot's compiled steady server loop (bridge/mavlink/autopilot_loop.py).

Specification: the compiled loop only changes what a lockstep step costs the autopilot program, never what it
sends or counts. Stated here:
- ``serve_autopilot`` on loopback sockets, against a simulator (the HIL core, scripted on a TCP listener) and
  a companion (the offboard core, on a UDP socket, on the simulator's clock), flown once with the compiled
  loop and once with the general Python loop: the simulator and the companion receive the same bytes, in the
  same order, and the statistics (the autopilot's, every link's, the sockets') are the same but for host
  time spent waiting;
- that holds through what the loop must hand back to Python: garbage, a bad CRC, a chunk cut in two, a
  second sender on the HIL link, a datagram from a foreign address, a setpoint from an untrusted system and
  a non-finite one, a mode change and back, signals to the serving thread, the simulator leaving and coming
  back, a disarm, the companion falling silent (the lockstep wait times out), the stop;
- the loop takes most steady steps, and a planted difference in what it sends is seen;
- without numba (QUADLINK_NO_JIT=1) there is no loop: the general loop alone.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import select
import signal
import socket
import threading
import time
from typing import Any

from bridge.mavlink import autopilot_fast as apf
from bridge.mavlink import autopilot_loop as apl
from bridge.mavlink.autopilot import MockAutopilot, warm_up_compiled_baseline
from bridge.mavlink.autopilot_server import _now_us, serve_autopilot
from bridge.mavlink.core import MavlinkConnection, mavlink2
from bridge.mavlink.transport import parse_endpoint
from sim.jit import JIT_ENABLED
from _sans_io_chain import simulator_and_autopilot
from test_autopilot_fast import _snap

m = mavlink2
SCENARIO = "scenarios/ci_smoke.yaml"
E0 = 1500  # the vehicle flies offboard in lockstep from about step 1400
STEPS = 2600
RECONNECT_AT = E0 + 600  # (in the offboard flight: the compiled loop sees the simulator's end)
TIMEOUT_S = 20.0
# the autopilot's start: the first one compiles the loop's kernel (5-8 s on a quiet host; over 20 s once, in a
# fresh clone's cold cache on a loaded machine)
STARTUP_S = 180.0
FLOOD = 100  # datagrams from a foreign address at one step (300 overflowed the socket buffer of the general
# loop, slower to drain them: the setpoint behind them was lost)
# host-time statistics (how long the autopilot waited) and state (host clock readings): not the same twice
_TIMING = {"companion_wait_total_us", "companion_wait_max_us"}
_HOST_TIMES = ("_boot_host_us", "_host_us", "_next_heartbeat_us", "_next_idle_status_us", "_pending_host_us",
               "_wait_start_us", "_wait_deadline_us", "_next_gate_odometry_us", "_last_cycle_host_us")


def _state(core: MockAutopilot) -> Any:
    """The autopilot's whole state (test_autopilot_fast's picture) without its host clock readings."""
    for n in _HOST_TIMES:
        setattr(core, n, 0)
    for ln in core.links:
        ln.peers = dict.fromkeys(ln.peers, 0)  # (when each sender was last heard)
    for n in _TIMING:
        setattr(core.statistics, n, 0)
    return _snap(core, set())


def _companion(sc: Any) -> Any:
    from controllers.compiled import compiled_or_python
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference
    from bridge.mavlink import offboard as ofb

    c = sc.controller
    ctrl = compiled_or_python(make_outer_loop(c.name, sc.vehicle, c.outer, sc.rates.controller_hz))
    cfg = ofb.OffboardConfig(interface="actuators", control_rate_hz=sc.rates.controller_hz, duration_s=sc.duration_s,
                             initial_position_m=tuple(sc.initial.position_m), home=sc.sensors.home)
    return ofb.OffboardCompanion(cfg, ctrl, make_reference(sc.reference), sc.vehicle, 0, None, lean=True)


def _setpoint(conn: MavlinkConnection, t: int, controls: tuple) -> bytes:
    return conn.send(m.MAVLink_set_actuator_control_target_message(t, 0, 1, 1, list(controls) + [0.0] * 4))


def _command(conn: MavlinkConnection, cmd: int, *p: float) -> bytes:
    return conn.send(m.MAVLink_command_long_message(1, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p)))))


# the events, by step: what the simulator's chunk or the companion's answer comes with
CHUNK_EVENTS = {E0: "garbage", E0 + 40: "bad_crc", E0 + 80: "cut", E0 + 120: "sender"}
API_EVENTS = {E0 + 160: "foreign", E0 + 200: "untrusted", E0 + 240: "nan", E0 + 280: "hold", E0 + 285: "offboard",
              E0 + 320: "signal", E0 + 330: "signal", E0 + 340: "signal", E0 + 900: "disarm", E0 + 910: "mute"}


def _chunk_parts(what: str, chunk: bytes, sim2: MavlinkConnection) -> list[bytes]:
    if what == "garbage":
        return [b"\x00\x01garbage\xfe\x00" + chunk]
    if what == "bad_crc":  # one payload byte of the second frame flipped
        i = 12 + chunk[1] + 15
        return [chunk[:i] + bytes([chunk[i] ^ 0x40]) + chunk[i + 1:]]
    if what == "cut":  # in two inside a frame, two segments
        return [chunk[:37], chunk[37:]]
    if what == "sender":  # a second sender's frame after the step
        return [chunk + sim2.send(m.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))]
    return [chunk]


def _fly(loop: bool, plant_bug: bool = False, events: bool = True, **config: Any) -> dict[str, Any]:
    """serve_autopilot (on a thread) against the scripted simulator and companion; what they received, the
    statistics, the loop's work. ``events=False``: a plain flight (none of CHUNK_EVENTS, API_EVENTS, the
    reconnect); ``config``: AutopilotConfig values over the test's."""
    chunk_events, api_events = (CHUNK_EVENTS, API_EVENTS) if events else ({}, {})
    reconnect_at = RECONNECT_AT if events else -1
    warm_up_compiled_baseline()
    sc, step, hil, ap0 = simulator_and_autopilot(SCENARIO, ["duration_s=2.5"], ["--trusted-sysid", "1"])
    # the host-time timers out of the way (their bytes would fall on other steps in another run); the lockstep
    # wait long enough for a loaded machine, short enough for the test
    cfg = dataclasses.replace(ap0.config, heartbeat_interval_us=10**12, idle_status_interval_us=10**12,
                              companion_wait_us=1_500_000)
    cfg = dataclasses.replace(cfg, **config)
    core = MockAutopilot(cfg, ap0.nominal, now_us=_now_us())
    assert (apf.attach(core) is not None) == JIT_ENABLED
    comp = _companion(sc)
    lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    usock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    usock.bind(("127.0.0.1", 0))
    stranger_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger_sock.bind(("127.0.0.1", 0))
    env_old = os.environ.get("QUADLINK_AP_LOOP")
    os.environ["QUADLINK_AP_LOOP"] = "1" if loop else "0"
    ports: queue.Queue = queue.Queue()
    stop = threading.Event()
    result: dict[str, Any] = {}
    made: list = []
    orig_make = apl.make_loop

    def make(*a: Any) -> Any:
        lp = orig_make(*a)
        made.append(lp)
        if plant_bug and lp is not None:
            orig_call = lp._call

            def buggy(*b: Any) -> int:
                code = orig_call(*b)
                if lp.steps > 300 and not made[1:]:
                    made.append(True)
                    lp.fp.tx2[20] ^= 1  # (the last HIL_ACTUATOR_CONTROLS' copy: the next one is packed over it)
                    lp.fp.J[apf.J_HIL_SEQ] ^= 1  # one bit of the next one's sequence number
                return code
            lp._call = buggy
        return lp

    def serve() -> None:
        try:
            result["run"] = serve_autopilot(
                core, parse_endpoint(f"tcp://127.0.0.1:{lsock.getsockname()[1]}"),
                [(parse_endpoint(f"udp://127.0.0.1:{usock.getsockname()[1]}"), 0)],
                stop=stop.is_set, on_ready=ports.put)
        except BaseException as e:  # noqa: BLE001 - reported by the test
            result["error"] = e
            ports.put(None)

    apl.make_loop = make
    th = threading.Thread(target=serve, daemon=True)
    old_usr1 = signal.signal(signal.SIGUSR1, lambda *_: None)
    to_sim = bytearray()
    to_comp: list[bytes] = []
    sock = None
    try:
        th.start()
        got = ports.get(timeout=STARTUP_S)
        assert got is not None, result.get("error")
        ap_addr = ("127.0.0.1", got[0])
        lsock.settimeout(TIMEOUT_S)
        sock, _ = lsock.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        hil.on_connect()
        sim2 = MavlinkConnection(2, 51)
        stranger = MavlinkConnection(7, 191)  # not a trusted system
        forger = MavlinkConnection(1, 191)  # the companion's system id, its own sequence
        p = select.poll()
        p.register(sock.fileno(), select.POLLIN)
        p.register(usock.fileno(), select.POLLIN)
        steps = 0
        muted = False
        reconnected = False
        deadline = time.monotonic() + TIMEOUT_S

        def comp_out(now_v: int, what: str = "") -> None:
            if muted:
                return
            out = comp.data_to_send()
            grams = [out] if out else []
            if what == "untrusted":
                grams.insert(0, _setpoint(stranger, core_t[0], (0.1, 0.0, 0.0, 0.6)))
            elif what == "nan":
                grams.insert(0, _setpoint(forger, core_t[0], (float("nan"), 0.0, 0.0, 0.6)))
            elif what == "foreign":
                for _ in range(FLOOD):  # a flood from a foreign address: dropped and counted, never answered
                    stranger_sock.sendto(_setpoint(forger, core_t[0], (0.0, 0.0, 0.0, 0.6)), ap_addr)
            # commands before the step's setpoint: after it they would race the simulator's next chunk (which
            # of the two the autopilot reads first is the machine's timing: its COMMAND_ACK then falls before
            # or after that step's streams)
            elif what == "hold":
                grams.insert(0, _command(forger, m.MAV_CMD_DO_SET_MODE, 1, 4, 3))  # AUTO.LOITER
            elif what == "offboard":
                grams.insert(0, _command(forger, m.MAV_CMD_DO_SET_MODE, 1, 6))
            elif what == "disarm":
                grams.insert(0, _command(forger, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))
            elif what == "signal":
                signal.pthread_kill(th.ident, signal.SIGUSR1)  # (its poll returns EINTR)
            for g in grams:
                usock.sendto(g, ap_addr)

        core_t = [0]  # the ODOMETRY time the companion last saw (for the scripted setpoints' stamps)
        mon = MavlinkConnection(255, 0)
        api_done: set[int] = set()

        def to_companion(data: bytes) -> None:
            nonlocal muted
            now_v = hil.sim.t_us
            to_comp.append(data)
            if muted:
                return
            mon.receive_data(data)
            for msg in mon.events():
                if msg.get_type() == "ODOMETRY":
                    core_t[0] = msg.time_usec
            comp.receive_data(data, now_v)
            what = ""
            if steps in api_events and steps not in api_done:
                what = api_events[steps]
                api_done.add(steps)
                if what == "mute":
                    muted = True
                    return
            t = comp.get_timer()
            if t is not None and t <= now_v:
                comp.handle_timer(now_v)
            comp_out(now_v, what)

        while True:
            ready = p.poll(200)
            assert time.monotonic() < deadline, f"stalled after {steps} steps"
            if steps >= STEPS and hil.ready_to_step():
                break
            for fd, _ev in ready:
                if fd == usock.fileno():
                    to_companion(usock.recvfrom(65536)[0])
                    continue
                data = sock.recv(65536)
                assert data, "the autopilot closed the HIL link"
                to_sim += data
                hil.receive_data(data)
                if not hil.ready_to_step():
                    continue
                if steps >= STEPS:
                    break  # (the last step answered: the autopilot has nothing more to say)
                if steps == reconnect_at and not reconnected:  # the simulator leaves and comes back (same core)
                    reconnected = True
                    p.unregister(sock.fileno())
                    sock.close()
                    sock, _ = lsock.accept()  # (the autopilot retries every 0.5 s)
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    p.register(sock.fileno(), select.POLLIN)
                    hil.on_connect()
                    break
                # what the autopilot has sent the companion, read before the step: when the autopilot does
                # not wait for the companion (disarmed, in HOLD), the companion then sees a step's datagrams
                # at that step unless one is still on its way (the autopilot sends to the simulator first);
                # 25 repeated comparisons of the two loops had no difference
                usock.setblocking(False)
                try:
                    while True:
                        to_companion(usock.recvfrom(65536)[0])
                except BlockingIOError:
                    pass
                finally:
                    usock.setblocking(True)
                hil.step()
                steps += 1
                now_v = hil.sim.t_us
                t = comp.get_timer()
                if t is not None and t <= now_v:  # the companion's own timers, before the step's chunk
                    comp.handle_timer(now_v)
                    comp_out(now_v)
                chunk = hil.data_to_send()
                for part in _chunk_parts(chunk_events.get(steps, ""), chunk, sim2):
                    sock.sendall(part)
                    time.sleep(0.002) if len(part) < len(chunk) else None
        stop.set()
        th.join(TIMEOUT_S)
        assert not th.is_alive()
        assert "error" not in result, result.get("error")
        # what the autopilot sent at its end (its FIN after the last bytes)
        sock.settimeout(2.0)
        while True:
            try:
                d = sock.recv(65536)
            except OSError:
                break
            if not d:
                break
            to_sim += d
        usock.setblocking(False)
        while True:  # its last telemetry
            try:
                to_comp.append(usock.recv(65536))
            except OSError:
                break
    finally:
        stop.set()
        signal.signal(signal.SIGUSR1, old_usr1)
        apl.make_loop = orig_make
        if env_old is None:
            os.environ.pop("QUADLINK_AP_LOOP", None)
        else:
            os.environ["QUADLINK_AP_LOOP"] = env_old
        th.join(TIMEOUT_S)
        for s in (sock, lsock, usock, stranger_sock):
            if s is not None:
                s.close()
    stats = result["run"].statistics
    st = stats["autopilot"]
    for k in _TIMING:
        st.pop(k, None)
    return {"connects": result["run"].hil_connects, "to_sim": bytes(to_sim), "to_comp": to_comp, "stats": stats, "loop": made[0] if made else None,
            "core": core, "steps": steps}


def test_the_compiled_loop_sends_and_counts_exactly_what_the_general_loop_does():
    if not JIT_ENABLED:  # QUADLINK_NO_JIT=1: no loop, the general loop alone (and it still flies)
        a = _fly(loop=True)
        assert a["loop"] is None and a["steps"] >= 2000
        return
    a = _fly(loop=True)
    b = _fly(loop=False)
    assert b["loop"] is None
    lp = a["loop"]
    assert lp is not None
    # the events happened, in both
    for r in (a, b):
        st, core = r["stats"]["autopilot"], r["core"]
        assert st["companion_timeouts"] == 1 and st["disarms"] == 1, st
        assert st["untrusted_dropped"] >= 1 and st["rejected_non_finite"] >= 1
        assert r["stats"]["udp"]["mavlink0"]["foreign_datagrams"] == FLOOD
        assert core.hil.statistics.bad_crc >= 1 and core.hil.statistics.garbage_bytes > 0
        assert not core.armed and r["connects"] == 2  # (the simulator came back)
    # the loop flew most of the offboard flight, and returned for each kind of event
    reasons = dict(zip(apl.REASONS, lp.reasons))
    assert lp.steps > 500, (lp.steps, reasons)
    assert reasons["untaken_hil"] >= 4 and reasons["untaken_api"] >= 3, reasons
    # the flood, dropped in the loop (it returned for each, ~33 us of Python apiece): all of it, unless a
    # timer or the slice ended a call among its datagrams
    assert lp.foreign >= FLOOD // 2, (lp.foreign, lp.calls, reasons)
    assert reasons["recv_end"] >= 1, reasons  # the simulator's end, seen in the loop, left to the general loop
    # (the signals: whether one lands in the loop's poll or in Python is the machine's timing; either way the
    # bytes below are the same)
    # the same bytes to both peers, in the same order, and the same statistics
    assert len(a["to_comp"]) == len(b["to_comp"])
    for k, (x, y) in enumerate(zip(a["to_comp"], b["to_comp"])):
        assert x == y, f"datagram {k} to the companion differs"
    assert a["to_sim"] == b["to_sim"]
    assert a["stats"] == b["stats"]
    # and the autopilot became the same (what the loop keeps in arrays folded back: the estimator's samples and
    # filter, the stream schedule, the setpoint, the battery, the parsers' sequence tracking, ...)
    sa, sb = _state(a["core"]), _state(b["core"])
    if sa != sb:  # name the first attribute that differs
        for (na, va), (nb, vb) in zip(sa[1], sb[1]):
            assert (na, va) == (nb, vb), f"state differs in {na}"
    assert sa == sb


def test_a_lockstep_wait_beyond_int64s_sums_neither_times_out_nor_stops_the_autopilot():
    """companion_wait_us of a "forever" (2**63 - 1, 2**63: beyond what the loop's int64 sums hold): every step
    waits for its setpoint as the general loop's Python ints make it wait; serve_autopilot does not raise."""
    if not JIT_ENABLED:
        return
    for wait in (2**63 - 1, 2**63):
        r = _fly(loop=True, events=False, companion_wait_us=wait)
        st = r["stats"]["autopilot"]
        assert st["companion_timeouts"] == 0 and st["companion_matched"] > 2000, (wait, st)


def test_a_planted_difference_in_what_the_loop_sends_is_caught():
    if not JIT_ENABLED:
        return
    a = _fly(loop=True, plant_bug=True)
    b = _fly(loop=False)
    assert a["to_sim"] != b["to_sim"]


def test_the_loop_is_off_without_the_compiled_step_or_when_switched_off(monkeypatch):
    from bridge.mavlink.autopilot_server import HilClient, _Poller

    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, ["duration_s=0.1"])
    hl = HilClient(parse_endpoint("tcp://127.0.0.1:9"), _Poller())
    assert apl.make_loop(ap, hl, [object()]) is None  # no compiled step attached: nothing to loop on
    warm_up_compiled_baseline()
    assert (apf.attach(ap) is not None) == JIT_ENABLED
    monkeypatch.setenv("QUADLINK_AP_LOOP", "0")
    assert apl.make_loop(ap, hl, [object()]) is None  # switched off
    udp = HilClient(parse_endpoint("udp://127.0.0.1:9"), _Poller())
    monkeypatch.setenv("QUADLINK_AP_LOOP", "1")
    assert apl.make_loop(ap, udp, [object()]) is None  # (a UDP simulator link: the general loop's)
