"""The companion's lean step (bridge/mavlink/offboard.py, ``OffboardCompanion(..., lean=True)``).

Specification: the lean step only changes what a control step costs, never what the companion says or
logs. Stated here:
- flown through the mock autopilot and the simulator (in-process, the mock run's 1 kHz), the lean
  companion sends, byte for byte, what the generic one (``lean=False``: every datagram through the
  parser and pymavlink's messages, the controller through ``step``) sends on the same input, writes the
  same log bytes, and counts the same link statistics;
- a hostile datagram (bit flips, cuts, glued garbage, signed or MAVLink 1 frames, unknown ids, oversize
  payloads, non-finite or out-of-range fields) is taken as the parser takes it: the same counters, the
  same answer, no crash;
- the measurement made from an ODOMETRY is the Python formulas' (numpy's norm and product, sim.frames),
  bit for bit; the mixer inversion is Px4Mixer's; the setpoint frames are send_fields' bytes;
- the socket loop waits at most until its next timer.
"""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest

from bridge.mavlink import offboard as ofb
from bridge.mavlink import offboard_kernel as ofk
from bridge.mavlink import units
from bridge.mavlink.core import MAVLink_esc_status_message, MavlinkConnection, MavlinkLocalError, crc_x25, mavlink2
from bridge.scenario import load_scenario
from _sans_io_chain import fire_due_timers, lockstep_turn, simulator_and_autopilot
from controllers.px4_mixer import Px4Mixer
from controllers.types import ActuatorCommand
from sim.frames import quat_to_euler, quat_to_rotation
from sim.jit import JIT_ENABLED

m = mavlink2
SCENARIO = "scenarios/ci_smoke.yaml"
needs_jit = pytest.mark.skipif(not JIT_ENABLED, reason="the lean step needs numba (QUADLINK_NO_JIT unset)")


def _companion(sc, lean: bool, log_path=None):
    from controllers.compiled import compiled_or_python
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    c = sc.controller
    ctrl = compiled_or_python(make_outer_loop(c.name, sc.vehicle, c.outer, sc.rates.controller_hz))
    cfg = ofb.OffboardConfig(interface="actuators", control_rate_hz=sc.rates.controller_hz, duration_s=sc.duration_s,
                             initial_position_m=tuple(sc.initial.position_m), home=sc.sensors.home)
    on_step, close = ofb._open_log(str(log_path), ctrl) if log_path is not None else (None, lambda: None)
    return ofb.OffboardCompanion(cfg, ctrl, make_reference(sc.reference), sc.vehicle, 0, on_step, lean=lean), close


def _fly(tmp_path, steps: int, on_datagram=None):
    """The mock run's three programs, sans IO, with a lean companion answering the autopilot and a generic
    shadow fed the same datagrams; every answer compared. ``on_datagram(k, data, lean, generic)`` first."""
    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, ["duration_s=1.0"])
    lean, close_a = _companion(sc, True, tmp_path / "lean.f64")
    generic, close_b = _companion(sc, False, tmp_path / "generic.f64")
    hil.on_connect()
    ap.hil_connected(0)
    now = 0
    for k in range(steps):
        now += step
        _, o = lockstep_turn(hil, ap, now)
        for _ in range(3):
            if not o:
                break
            if on_datagram is not None:
                on_datagram(k, o, lean, generic)
            lean.receive_data(o, now)
            generic.receive_data(o, now)
            out = lean.data_to_send()
            assert out == generic.data_to_send(), f"step {k}: the answers differ"
            ap.receive_mavlink(out, now, 0)
            o = ap.data_to_send(0)
        fire_due_timers((ap, lean, generic), now)
        assert lean.data_to_send() == generic.data_to_send()
        if lean.done:
            break
    close_a()
    close_b()
    return lean, generic


def _same_state(a: ofb.OffboardCompanion, b: ofb.OffboardCompanion) -> None:
    assert a.conn.statistics.as_dict() == b.conn.statistics.as_dict()
    sa, sb = a.statistics.as_dict(), b.statistics.as_dict()
    assert {k: v for k, v in sa.items() if v == v} == {k: v for k, v in sb.items() if v == v}  # NaN means: none
    assert (a.phase, a.result, list(a.reports)) == (b.phase, b.result, list(b.reports))
    for x, y in ((a._meas.position_m, b._meas.position_m), (a._meas.velocity_m_s, b._meas.velocity_m_s),
                 (a._meas.euler_rad, b._meas.euler_rad), (a._meas.body_rates_rad_s, b._meas.body_rates_rad_s),
                 (a._rotor, b._rotor), (a._q, b._q)):
        assert np.array_equal(x, y, equal_nan=True)
    assert (a._landed_state, a._rotor_t, a._last_setpoint) == (b._landed_state, b._rotor_t, b._last_setpoint)


@needs_jit
def test_the_lean_companion_answers_and_logs_exactly_as_the_generic_one(tmp_path, monkeypatch):
    taken = [0]
    scan = ofb._scan_datagram

    def counted(*a):
        k = scan(*a)
        taken[0] += k > 0
        return k

    monkeypatch.setattr(ofb, "_scan_datagram", counted)
    fused = ofk.fused_step_at

    def counted_fused(*a):  # the fused step (offboard_kernel) frames the datagram itself
        r = fused(*a)
        taken[0] += r != 0
        return r

    monkeypatch.setattr(ofk, "fused_step_at", counted_fused)
    lean, generic = _fly(tmp_path, 4000)
    assert lean.phase == "landing" or lean.done
    st = lean.statistics
    assert st.control_steps > 900 and st.setpoints_sent > 2000  # a flight of 1 s at 1 kHz, and the prestream
    assert taken[0] > 0.95 * st.odometry_in  # the kernel took the hot datagrams; the parser the rest
    _same_state(lean, generic)
    a, b = (tmp_path / "lean.f64").read_bytes(), (tmp_path / "generic.f64").read_bytes()
    assert len(a) > 1000 * 8 * 40 and a == b


def _hostile(rng: np.random.Generator, data: bytes, src: MavlinkConnection, t: int, last: bool) -> list[bytes]:
    """Variants of one of the autopilot's datagrams, each with something the kernel must not take as is;
    ``last``: also the frames that end the flight (a clock far ahead, wild rotor speeds, landed)."""
    b = bytearray(data)
    out = []
    for _ in range(3):  # bit flips
        c = bytearray(b)
        for _ in range(int(rng.integers(1, 4))):
            c[int(rng.integers(0, len(c)))] ^= 1 << int(rng.integers(0, 8))
        out.append(bytes(c))
    out.append(bytes(b[:int(rng.integers(1, len(b)))]))  # cut short
    out.append(bytes(b[:20]))  # a frame's start (the parser keeps it for the next datagram)
    out.append(bytes(rng.integers(0, 256, 7, dtype=np.uint8)) + bytes(b))  # garbage glued before
    out.append(bytes(b) + b"\xfd\x05\x00")  # and after
    out.append(bytes(b) + bytes(b))  # twice
    c = bytearray(b)
    c[2] = 1  # the signed flag (no signature follows)
    out.append(bytes(c))
    # frames with good CRCs: non-finite and out-of-range fields, a MAVLink 1 frame, an unknown id, an oversize one
    nan = float("nan")
    out.append(src.send(m.MAVLink_odometry_message(t + 1000, 1, 12, nan, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                   0.0, 0.0, 0.0, 0.0, [nan] * 21, [nan] * 21, 0, 1, 100)))
    out.append(src.send(m.MAVLink_odometry_message(t + 2000, 1, 12, 0.1, 0.2, -0.3, [0.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                   0.0, 0.0, 0.0, 0.0, [nan] * 21, [nan] * 21, 0, 1, 100)))
    v1 = bytearray([0xFE, 2, 0, 1, 1, 245, 0, 1])  # EXTENDED_SYS_STATE as MAVLink 1
    v1 += struct.pack("<H", crc_x25(bytes(v1[1:]), 130))
    out.append(bytes(v1))
    unknown = bytearray([0xFD, 3, 0, 0, 7, 1, 1, 0x34, 0x12, 0, 1, 2, 3])
    out.append(bytes(unknown + struct.pack("<H", crc_x25(bytes(unknown[1:]), 0))))
    big = bytearray([0xFD, 3, 0, 0, 8, 1, 1, 245, 0, 0, 0, 1, 9])  # EXTENDED_SYS_STATE has 2 bytes, not 3
    out.append(bytes(big + struct.pack("<H", crc_x25(bytes(big[1:]), 130))))
    out.append(b"")
    if last:
        out.append(src.send(m.MAVLink_extended_sys_state_message(0, 1)) + src.send(
            MAVLink_esc_status_message(0, t, [1000, -5, 2 ** 31 - 1, -2 ** 31], [0.0] * 4, [0.0] * 4)))
        out.append(src.send(m.MAVLink_odometry_message(2 ** 64 - 1, 1, 12, 0.1, 0.2, -0.3, [1.0, 0.0, 0.0, 0.0],
                                                       1.0, 0.0, 0.0, 0.0, 0.0, 0.0, [nan] * 21, [nan] * 21, 0, 1,
                                                       100)))
    return out


@needs_jit
def test_hostile_datagrams_are_taken_as_the_parser_takes_them(tmp_path):
    rng = np.random.default_rng(7)
    src = MavlinkConnection(1, 1)  # the autopilot's ids, its own sequence
    fed = [0]

    def each(k, data, lean, generic):
        if k < 1700 or (k % 7 and k != 2599):  # in flight, every 7th step; at the end what ends the flight
            return
        for bad in _hostile(rng, data, src, lean.last_odometry_us or 0, k == 2599):
            lean.receive_data(bad, (k + 1) * 1000)
            generic.receive_data(bad, (k + 1) * 1000)
            assert lean.data_to_send() == generic.data_to_send()
            fed[0] += 1
        _same_state(lean, generic)

    lean, generic = _fly(tmp_path, 2600, each)
    assert fed[0] > 1500
    st = lean.conn.statistics
    assert st.bad_crc > 100 and st.garbage_bytes > 100 and st.unknown_id > 10 and st.bad_length > 10
    _same_state(lean, generic)


def _old_measurement(vals, origin, body: bool):
    """offboard._fill_measurement before the lean step: numpy and sim.frames on the decoded fields."""
    x, y, z, q, v, w = (float(vals[0]), float(vals[1]), float(vals[2]), [float(a) for a in vals[3:7]],
                        [float(a) for a in vals[7:10]], [float(a) for a in vals[10:13]])
    q_ned = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q_ned))
    if not (0.5 < n < 1.5):
        return None
    q_ned /= n
    v = np.array(v, dtype=float)
    if body:
        v = quat_to_rotation(q_ned) @ v
    q_enu = units.q_enu_flu_from_q_ned_frd(q_ned)
    return (np.array([y + origin[0], x + origin[1], -z + origin[2]]), np.array([v[1], v[0], -v[2]]),
            quat_to_euler(q_enu), np.array([w[0], -w[1], -w[2]]), q_enu)


def test_the_measurement_is_the_python_formulas_bit_for_bit():
    sc = load_scenario(SCENARIO)
    comp, close = _companion(sc, True)
    rng = np.random.default_rng(11)
    comp._origin = np.array([0.3, -12.5, 4.0])
    odo = np.zeros(ofb._V_COLS)
    checked = 0
    for i in range(3000):
        q = rng.normal(0, 1, 4)
        q *= rng.uniform(0.4, 1.6) / np.linalg.norm(q)  # near unit, a few too far off
        vals = np.float32(np.concatenate([rng.normal(0, 30, 3), q, rng.normal(0, 5, 6)])).astype(float)
        odo[:13] = vals
        body = i % 3 != 0
        odo[ofb._V_CHILD] = m.MAV_FRAME_BODY_FRD if body else m.MAV_FRAME_LOCAL_NED
        odo[ofb._V_FINITE] = 1.0
        want = _old_measurement(vals, comp._origin, body)
        got = comp._fill_measurement(odo, 1000 * i)
        assert got == (want is not None)
        if want is None:
            continue
        mm = comp._meas
        for a, b in zip((mm.position_m, mm.velocity_m_s, mm.euler_rad, mm.body_rates_rad_s, comp._q), want):
            assert np.array_equal(a, b), (i, a, b)
        checked += 1
    assert 2000 < checked < 3000
    close()


@needs_jit
def test_the_mixer_inversion_and_the_setpoint_frames_are_the_python_ones():
    sc = load_scenario(SCENARIO)
    comp, close = _companion(sc, True)
    comp._target = (1, 1)
    mixer = Px4Mixer("quad_x")
    rng = np.random.default_rng(5)
    u = np.zeros(4)

    class Fixed:  # a controller with the outputs under test
        def step(self, meas, ref, t):
            return ActuatorCommand(u=u.copy(), esc_mode="speed_loop", U=np.zeros(4),
                                   rotor_speed_ref_rad_s=np.zeros(4), saturated=np.zeros(4, dtype=bool))

    comp.controller, comp._filled_step = Fixed(), False
    outside = 0
    for i in range(2000):
        u[:] = rng.uniform(-0.2, 1.2, 4) if i % 2 else 0.5 + rng.normal(0, 0.05, 4)
        before = comp.statistics.unreproducible
        comp._last_control_t = None
        tx = MavlinkConnection(comp.conn.system_id, comp.conn.component_id)
        tx.mav.seq = comp.conn.mav.seq
        comp._step_controller(1000 + i, 0.001 * i, log=False)
        r, p, y, t = mixer.unmix(u)
        sp = (ofb._clip(r, -1.0, 1.0), ofb._clip(p, -1.0, 1.0), ofb._clip(y, -1.0, 1.0), ofb._clip(t, 0.0, 1.0))
        assert comp._last_setpoint == sp
        assert comp.statistics.unreproducible - before == (0 if mixer.reproducible(u) else 1)
        outside += comp.statistics.unreproducible - before
        want = tx.send_fields(ofb._SET_ACTUATOR_CONTROL_TARGET, 1000 + i, *sp, 0.0, 0.0, 0.0, 0.0, 0, 1, 1)
        assert comp.data_to_send() == want
    assert 200 < outside < 1800
    # odd values: huge times, the time_boot_ms wrap, NaN and infinities, -0.0; float32 overflow refused alike
    cases = [(0, (0.0, -0.0, 1.0, 0.5)), (2 ** 63 - 1, (float("nan"), float("inf"), -float("inf"), 1e-40)),
             (2 ** 64 - 1, (0.1, 0.2, 0.3, 0.4)), (4_294_967_296_123, (3.4e38, -3.4e38, 1e-45, 2.0))]
    for interface in ("actuators", "rates"):
        comp.config = ofb.OffboardConfig(interface=interface, control_rate_hz=1000.0)
        for t, sp in cases:
            tx = MavlinkConnection(comp.conn.system_id, comp.conn.component_id)
            tx.mav.seq = comp.conn.mav.seq
            if interface == "actuators":
                want = tx.send_fields(ofb._SET_ACTUATOR_CONTROL_TARGET, t, *sp, 0.0, 0.0, 0.0, 0.0, 0, 1, 1)
            else:
                want = tx.send(m.MAVLink_set_attitude_target_message(
                    (t // 1000) & 0xFFFFFFFF, 1, 1, ofb._ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0], *sp))
            comp._send_setpoint(t, sp)
            assert comp.data_to_send() == want
        try:  # float32 cannot hold it: refused as send_fields refuses it
            tx.send_fields(ofb._SET_ACTUATOR_CONTROL_TARGET, 5, 1e39, *[0.0] * 7, 0, 1, 1)
        except (MavlinkLocalError, OverflowError) as e:
            refused = type(e)
        seq = comp.conn.mav.seq
        with pytest.raises(refused):
            comp._send_setpoint(5, (1e39, 0.0, 0.0, 0.0))
        assert comp.conn.mav.seq == seq and comp.data_to_send() == b""
    close()


def test_the_socket_loop_waits_for_a_datagram_or_its_next_timer_no_longer():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        rx = ofb._Receiver(s)
        for wait_us in (0, 2_000, 15_000, 45_000, 50_000):
            t0 = time.monotonic()
            assert rx.recv(wait_us) is None
            dt_us = (time.monotonic() - t0) * 1e6
            assert dt_us <= max(wait_us, 1000) + 5_000  # never much later than the timer
        c.sendto(b"\xfd", s.getsockname())
        t0 = time.monotonic()
        got = rx.recv(50_000)
        assert got is not None and got[0] == b"\xfd" and time.monotonic() - t0 < 0.01
        rx.send(b"x" * 10, c.getsockname())
        c.settimeout(1.0)
        assert c.recvfrom(100)[0] == b"x" * 10
    finally:
        s.close()
        c.close()
