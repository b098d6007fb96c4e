"""The lean MAVLink step (issue 9, part 3): the fast paths send and decode exactly what the slow ones did.

Protocol rules stated here:
- every message of the dialect decodes, through the parser's own decoder, to the message pymavlink's
  ``MAVLink.decode`` gives (fields, header, buffers), whole or truncated (MAVLink 2 trailing zeros);
- ``MavlinkConnection.send_fields`` / ``send_payload`` frame the bytes ``send`` frames, signed or not;
- the simulator program on compiled physics (bridge.mavlink.plant) sends, step for step, the bytes the
  Python simulator sends (disarmed boot, take-off wind clock, arming, disarming, open-loop ESCs);
- per HIL step the simulator sends one HIL_SENSOR, HIL_GPS at the GPS rate, and the interval streams at
  the rates the autopilot asked for (PX4: HIL_STATE_QUATERNION every 5000 us), nothing else.
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from bridge.mavlink.core import MavlinkConnection, SigningConfig, SigningKey, mavlink2
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.plant import JIT_ENABLED, CompiledPlant
from bridge.mavlink.sim_server import TakeoffClockWind, _build_simulator
from bridge.scenario import load_scenario


def _same(a, b) -> bool:
    """Message equality with NaN == NaN (repr of the fields)."""
    return repr(sorted(a.to_dict().items())) == repr(sorted(b.to_dict().items()))


def _classes():
    return sorted(mavlink2.mavlink_map.items())


def test_every_message_decodes_as_pymavlink_decodes_it():
    rng = random.Random(7)
    tx = MavlinkConnection(3, 7)
    rx = MavlinkConnection(9, 9)
    ref = mavlink2.MAVLink(None)
    checked = 0
    for msgid, cls in _classes():
        size = cls.unpacker.size
        for trial in range(3):
            payload = bytes(rng.randrange(256) for _ in range(size))
            if trial == 2:  # trailing zeros, which MAVLink 2 truncates
                payload = payload[: size // 2] + bytes(size - size // 2)
            frame = tx.send_payload(msgid, cls.crc_extra, payload, cls.msgname)
            rx.receive_data(frame)
            got = rx.next_event()
            want = ref.decode(bytearray(frame))
            assert got is not None, cls.msgname
            assert type(got) is type(want)
            assert _same(got, want), cls.msgname
            assert (got.get_seq(), got.get_srcSystem(), got.get_srcComponent(), got.get_msgId()) == \
                   (want.get_seq(), want.get_srcSystem(), want.get_srcComponent(), want.get_msgId())
            assert bytes(got.get_msgbuf()) == bytes(want.get_msgbuf())
            assert bytes(got._payload) == bytes(want._payload) and got._crc == want._crc
            assert got._header.mlen == want._header.mlen and got._header.incompat_flags == 0
            checked += 1
    assert checked == 3 * len(mavlink2.mavlink_map)
    assert rx.statistics.frames_in == checked and rx.statistics.errors == 0


@pytest.mark.parametrize("signed", [False, True])
def test_send_fields_frames_the_bytes_send_frames(signed):
    key = SigningKey(bytes(range(1, 33)))

    def conn():
        return MavlinkConnection(1, 51, signing=SigningConfig(key, link_id=2, initial_timestamp=1000)
                                 if signed else None)

    a, b = conn(), conn()
    ref = mavlink2.MAVLink(None)
    rng = random.Random(3)
    for msgid, cls in _classes():
        payload = bytes(rng.randrange(256) for _ in range(cls.unpacker.size))
        msg = ref.decode(bytearray(MavlinkConnection(1, 51).send_payload(msgid, cls.crc_extra, payload,
                                                                          cls.msgname)))
        try:
            want = a.send(msg)
        except Exception:
            b.mav.seq = a.mav.seq
            b._sign_ts, b.mav.signing.timestamp = a._sign_ts, a.mav.signing.timestamp
            continue  # a value pymavlink itself cannot pack back (a NaN in an int field cannot happen)
        got = b.send_payload(msgid, cls.crc_extra, cls.unpacker.pack(*cls.unpacker.unpack(payload)), cls.msgname)
        assert got == want, cls.msgname
    assert a.statistics.messages_out == b.statistics.messages_out
    assert a.statistics.bytes_out == b.statistics.bytes_out
    # the sequence wraps the same way and the signing timestamps moved alike
    assert a.mav.seq == b.mav.seq and a.signing_timestamp == b.signing_timestamp


def _chain(scenario: str, step_us: int, compiled: bool):
    sc = load_scenario(scenario)
    sim = _build_simulator(sc)
    cores: list = []
    sim.wind = TakeoffClockWind(sim.wind, lambda: cores[0].statistics.first_thrust_us if cores else None)
    plant = CompiledPlant(sim) if compiled else sim
    core = HilSimulatorCore(plant, HilConfig.for_step(step_us))
    cores.append(core)
    ap = MavlinkConnection(1, 1)
    core.on_connect()
    core.receive_data(ap.send(ap.mav.heartbeat_encode(2, 12, 0, 0, 3, 3)))
    for mid, iv in ((115, step_us), (331, step_us), (291, step_us), (147, 1_000_000)):  # the mock's requests
        core.receive_data(ap.send(ap.mav.command_long_encode(1, 51, 511, 0, mid, iv, 0, 0, 0, 0, 0)))
    core.data_to_send()
    return plant, core, ap


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled plant needs numba")
@pytest.mark.parametrize("scenario,step_us,steps", [("scenarios/paper_px4.yaml", 4000, 450),
                                                     ("scenarios/paper_px4_pid.yaml", 4000, 450),
                                                     ("scenarios/paper_simulink.yaml", 1000, 900)])
def test_compiled_plant_sends_the_python_simulators_bytes(scenario, step_us, steps):
    chains = [_chain(scenario, step_us, False), _chain(scenario, step_us, True)]
    rng = np.random.default_rng(1)
    armed_from, disarm_at, rearm_at = steps // 3, (2 * steps) // 3, (5 * steps) // 6
    for k in range(steps):
        out = []
        for plant, core, _ in chains:
            core.step()
            out.append(core.data_to_send())
        assert out[0] == out[1], f"step {k}"
        (pa, _, _), (pb, _, _) = chains
        ta, tb = pa.truth, pb.truth
        for f in ("position_m", "velocity_m_s", "quaternion", "euler_rad", "rotor_speed_rad_s", "motor_current_A",
                  "motor_voltage_V", "omega_ref_rad_s", "current_ref_A", "wind_velocity_m_s", "aero_force_N",
                  "voltage_saturated", "current_saturated"):
            assert np.array_equal(getattr(ta, f), getattr(tb, f), equal_nan=True), (k, f)
        assert (ta.t_us, ta.landed, ta.crashed, ta.battery_voltage_V, ta.battery_current_A) == \
               (tb.t_us, tb.landed, tb.crashed, tb.battery_voltage_V, tb.battery_current_A)
        armed = armed_from <= k < disarm_at or k >= rearm_at
        u = [0.0] * 16
        if armed:
            u[:4] = [float(v) for v in 0.5 + 0.02 * rng.standard_normal(4)]
        for plant, core, ap in chains:
            core.receive_data(ap.send(mavlink2.MAVLink_hil_actuator_controls_message(
                plant.t_us, u, 129 if armed else 1, 1)))
    assert chains[1][1].statistics.first_thrust_us is not None
    assert not chains[1][0].truth.landed  # it flew: the armed physics and the wind were compared
    # the compiled chain framed its steps and decoded its actuators in the kernels (hil_kernel), and
    # counted what the Python chain counted
    (_, ca, _), (_, cb, _) = chains
    assert cb._lean is not None and ca._lean is None
    assert ca.statistics.as_dict() == cb.statistics.as_dict()
    assert ca.conn.statistics.as_dict() == cb.conn.statistics.as_dict()


def test_per_step_messages_follow_the_autopilots_requests():
    """Against PX4 (HIL_STATE_QUATERNION asked every 5000 us): per 4000 us step one HIL_SENSOR and one
    ODOMETRY, HIL_STATE_QUATERNION on 4 steps of 5, HIL_GPS at the GPS rate, the rest at their slow rates."""
    sc = load_scenario("scenarios/paper_px4.yaml")
    sim = _build_simulator(sc)
    plant = CompiledPlant(sim) if JIT_ENABLED else sim
    core = HilSimulatorCore(plant, HilConfig.for_step(4000))
    ap = MavlinkConnection(1, 1)
    core.on_connect()
    core.receive_data(ap.send(ap.mav.heartbeat_encode(2, 12, 0, 0, 3, 3)))
    core.receive_data(ap.send(ap.mav.command_long_encode(1, 51, 511, 0, 115, 5000, 0, 0, 0, 0, 0)))
    rx = MavlinkConnection(9, 9)
    rx.receive_data(core.data_to_send())
    assert [m.get_type() for m in rx.events()] == ["COMMAND_ACK"]
    steps = 500  # 2 s
    for _ in range(steps):
        core.step()
        rx.receive_data(core.data_to_send())
        core.receive_data(ap.send(mavlink2.MAVLink_hil_actuator_controls_message(plant.t_us, [0.0] * 16, 1, 1)))
    got = rx.statistics.messages_in
    t_end = steps * 4000
    assert got["HIL_SENSOR"] == steps and got["ODOMETRY"] == steps
    assert got["HIL_STATE_QUATERNION"] == pytest.approx(steps * 4000 / 5000, abs=1)
    # interval streams: at the first step, then every interval (HilConfig's defaults)
    assert got["HEARTBEAT"] == got["ESC_INFO"] == 1 + t_end // 1_000_000
    assert got["ESC_STATUS"] == 1 + t_end // 100_000 and got["RAW_RPM"] == 4 * got["ESC_STATUS"]
    assert 0 < got["HIL_GPS"] <= 20 * t_end / 1e6  # the GPS model's rate (<= 20 Hz), none in between
    assert set(got) == {"COMMAND_ACK", "HIL_SENSOR", "ODOMETRY", "HIL_STATE_QUATERNION", "HEARTBEAT", "ESC_INFO", "ESC_STATUS",
                        "RAW_RPM", "HIL_GPS"}


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled plant needs numba")
def test_the_compiled_truth_row_is_the_python_row(tmp_path):
    """bridge.truthlog on a compiled plant writes, row for row, what it writes on the Python simulator."""
    from bridge.truthlog import TruthLog

    sc = load_scenario("scenarios/paper_px4.yaml")
    chains = [_chain("scenarios/paper_px4.yaml", 4000, False), _chain("scenarios/paper_px4.yaml", 4000, True)]
    logs = [TruthLog(str(tmp_path / f"truth{i}.f64"), plant, lambda: 7, sc) for i, (plant, _, _) in enumerate(chains)]
    assert logs[1].write.__name__ == "_write_compiled" and logs[0].write.__name__ == "write"
    rng = np.random.default_rng(2)
    for k in range(300):
        armed = k >= 60
        u = [0.0] * 16
        if armed:
            u[:4] = [float(v) for v in 0.5 + 0.02 * rng.standard_normal(4)]
        for (plant, core, ap), log in zip(chains, logs):
            core.step()
            core.data_to_send()
            log.write()
            core.receive_data(ap.send(mavlink2.MAVLink_hil_actuator_controls_message(
                plant.t_us, u, 129 if armed else 1, 1)))
        assert np.array_equal(logs[0]._row, logs[1]._row, equal_nan=True), k
    assert np.isfinite(logs[1]._row[-8:]).all()  # the ESC law's true variations were compared, not NaNs
    for log in logs:
        log.close()
    assert (tmp_path / "truth0.f64").read_bytes() == (tmp_path / "truth1.f64").read_bytes()


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled plant needs numba")
def test_a_bad_actuator_frame_on_the_compiled_path_is_dropped_and_counted():
    """The kernel decodes only a whole, unsigned HIL_ACTUATOR_CONTROLS with a good CRC; anything else goes
    to the parser, which drops it and counts it; a frame split over two reads still arrives."""
    _, core, ap = _chain("scenarios/paper_px4.yaml", 4000, True)
    assert core._lean is not None
    core.step()
    core.data_to_send()
    good = ap.send(mavlink2.MAVLink_hil_actuator_controls_message(4000, [0.25] * 4 + [0.0] * 12, 129, 1))
    bad = bytearray(good)
    bad[20] ^= 0x40  # a flipped bit in the payload
    st = core.conn.statistics
    core.receive_data(bytes(bad))
    assert st.bad_crc == 1 and core.statistics.actuator_messages == 0 and not core.actuator_seen
    core.receive_data(good[:7])
    core.receive_data(good[7:])
    assert core.statistics.actuator_messages == 1 and core.actuator_seen and core.ready_to_step()
    assert core.sim.MOT[0].tolist() == pytest.approx([core.sim.sim._idle + (1 - core.sim.sim._idle) * 0.25] * 4)
    frames = st.frames_in
    core.receive_data(good[:-3])  # a truncated frame: waits for its end, decodes nothing
    assert st.frames_in == frames and core.statistics.actuator_messages == 1


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled plant needs numba")
def test_step_on_answer_is_receive_then_step_then_send():
    """The steady lockstep's one call (``HilSimulatorCore.step_on_answer``, the answer in a reused buffer)
    queues and counts exactly what ``receive_data``, ``step`` and ``data_to_send`` do, for good answers,
    stale ones, commands, garbage and a frame split over two reads; and it steps only when a step is
    granted."""
    a = _chain("scenarios/paper_px4.yaml", 4000, True)
    b = _chain("scenarios/paper_px4.yaml", 4000, True)
    buf = bytearray(65536)
    rng = np.random.default_rng(5)
    for (plant, core, _) in (a, b):
        core.step()
        core.data_to_send()
    stepped = 0
    for k in range(300):
        t = a[0].t_us
        u = [float(v) for v in 0.5 + 0.05 * rng.standard_normal(4)] + [0.0] * 12
        if k % 50 == 7:
            u[1] = float("nan")  # counted, set to 0
        if k % 50 == 9:
            u[2] = 1.5  # clamped
        frames = [a[2].send(mavlink2.MAVLink_hil_actuator_controls_message(t, u, 129, 1))]
        b[2].send(mavlink2.MAVLink_hil_actuator_controls_message(t, u, 129, 1))  # b's sequence numbers alike
        if k % 40 == 13:  # a stale answer first (an older HIL_SENSOR): no step
            frames.insert(0, a[2].send(mavlink2.MAVLink_hil_actuator_controls_message(t - 4000, u, 129, 1)))
            b[2].send(mavlink2.MAVLink_hil_actuator_controls_message(t - 4000, u, 129, 1))
        if k % 40 == 21:  # a command in its own read
            frames.insert(0, a[2].send(a[2].mav.command_long_encode(1, 51, 511, 0, 147, 200000, 0, 0, 0, 0, 0)))
            b[2].send(b[2].mav.command_long_encode(1, 51, 511, 0, 147, 200000, 0, 0, 0, 0, 0))
        if k % 40 == 29:  # garbage, then the answer split over two reads
            frames = [bytes(rng.integers(0, 256, 300, dtype=np.uint8)), frames[0][:9], frames[0][9:]]
        for data in frames:
            _, ca, _ = a
            _, cb, _ = b
            buf[:len(data)] = data
            got = ca.step_on_answer(buf, len(data))
            cb.receive_data(data)
            want = None
            if cb.ready_to_step():
                cb.step()
                want = cb.data_to_send()
            assert got == want, k
            if got is None:
                assert ca.data_to_send() == cb.data_to_send(), k
            else:
                stepped += 1
    (_, ca, _), (_, cb, _) = a, b
    assert stepped == 300 and ca.statistics.steps == cb.statistics.steps
    assert ca.statistics.as_dict() == cb.statistics.as_dict()
    assert ca.statistics.nan_controls == 6 and ca.statistics.clamped_controls == 6
    assert ca.statistics.stale_actuator_messages > 0 and ca.statistics.commands_received > 0
    assert ca.conn.statistics.as_dict() == cb.conn.statistics.as_dict() and ca.conn.statistics.garbage_bytes > 0
    assert np.array_equal(a[0].X, b[0].X) and np.array_equal(a[0].M, b[0].M)
    with pytest.raises(ValueError):  # a length beyond the buffer: refused, never read past it
        ca.step_on_answer(bytearray(64), 65)
