"""The mock autopilot's lean HIL step: what it computes on floats and payload tuples is, bit for bit, what
the numpy / pymavlink formulation computed, and hostile input is still dropped and counted.

Protocol and numeric rules stated here:
- ``MavlinkConnection.set_lean``: a frame of a lean id becomes ``(msgid, payload tuple, system, component)``
  with the values pymavlink's decoder gives, a skipped id no event at all, and the link's statistics
  (frames, messages per type, sequence drops, garbage, CRC and length errors) are those of the full
  decoder, on clean and on hostile byte streams alike;
- the ground-truth estimator's float path (truth, its dequantizing filter, ODOMETRY's float pose, the
  estimate and its finiteness check) gives the floats of the numpy formulation it replaces;
- the ODOMETRY the mock sends (its pose and body twist) is that formulation's too, and the streams packed
  without message objects are the bytes the message classes frame;
- the compiled mixer of the offboard actuator path gives PX4's mixer's outputs and desaturation flag;
- HIL and setpoint payloads with non-finite or out-of-range fields are rejected and counted, as before.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
import pytest

from bridge.mavlink import autopilot as apm
from bridge.mavlink import units
from bridge.mavlink.autopilot import AutopilotConfig, MockAutopilot, _ApiLink
from bridge.mavlink.core import MAVLink_esc_status_message, MavlinkConnection, mavlink2
from bridge.mavlink.estimator import EstimatorConfig, GroundTruthEstimator, estimate_finite
from controllers.px4_mixer import Px4Mixer
from sim.frames import quat_to_euler, quat_to_rotation
from sim.sensors import HomeConfig

m = mavlink2
HOME = HomeConfig()


# ----------------------------------------------------------------------------- lean decoding
def _hil_stream(rng: random.Random, n: int) -> bytes:
    """A simulator's steps (the four per-step messages, GPS and heartbeats now and then)."""
    tx = MavlinkConnection(1, 51)
    out = b""
    for k in range(n):
        T = 1000 * (k + 1)
        r = [rng.uniform(-3, 3) for _ in range(40)]
        out += tx.send(m.MAVLink_hil_sensor_message(T, *r[:13], rng.choice((0, 7167, 0x1FFF)), 0))
        if k % 5 == 0:
            out += tx.send(m.MAVLink_hil_gps_message(T, 3, 473977420, 85455940, 488000, 30, 40, 0, 0, 0, 0, 0,
                                                     12, 0, 0))
        out += tx.send(m.MAVLink_hil_state_quaternion_message(
            T, [0.9, 0.1, -0.2, 0.3], r[13], r[14], r[15], 473977420 + k, 85455940 - k, 488000, 12, -3, 1, 0, 0,
            7, -9, -1000))
        out += tx.send(MAVLink_esc_status_message(0, T, [3000 + k, 3001, 3002, 3003], r[16:20], r[20:24]))
        out += tx.send(m.MAVLink_odometry_message(T, 1, 12, *r[24:27], [0.9, 0.1, -0.2, 0.3], *r[27:33],
                                                  [float("nan")] + [0.0] * 20, [float("nan")] + [0.0] * 20,
                                                  0, 0, 100))
        if k % 7 == 0:
            out += tx.send(m.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
    return out


def _damaged(data: bytes, rng: random.Random) -> bytes:
    """Flipped bits, dropped and inserted bytes, garbage runs and cut frames."""
    b = bytearray(data)
    for _ in range(len(b) // 150):
        i = rng.randrange(len(b))
        what = rng.randrange(4)
        if what == 0:
            b[i] ^= 1 << rng.randrange(8)
        elif what == 1:
            del b[i:i + rng.randrange(1, 30)]
        elif what == 2:
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        else:
            b[i:i] = b"\xfd" + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 12)))
    return bytes(b)


def _payload(msg) -> tuple:
    """A pymavlink message's fields as its unpacker's tuple (wire order, arrays spread)."""
    out = []
    for name in msg.ordered_fieldnames:
        v = getattr(msg, name)
        out += list(v) if isinstance(v, (list, tuple)) else [v]
    return tuple(out)


def _same(a: tuple, b: tuple) -> bool:
    return repr(a) == repr(b)  # NaN == NaN


def _fed_in_chunks(data: bytes, rng: random.Random, max_chunk: int) -> tuple[Any, Any, list, list]:
    """A full and a lean (the mock autopilot's HIL set) parser fed ``data`` in the same TCP-like chunks
    (frames cut anywhere): (full, lean, full's events, lean's events)."""
    full, lean = MavlinkConnection(1, 1), MavlinkConnection(1, 1)
    lean.set_lean(decode=apm._HIL_LEAN, skip=apm._hil_skip_ids())
    got_full: list = []
    got_lean: list = []
    pos = 0
    while pos < len(data):
        k = rng.randrange(1, max_chunk)
        for c in (full, lean):
            c.receive_data(data[pos:pos + k])
        pos += k
        got_full += list(full.events())
        got_lean += list(lean.events())
    return full, lean, got_full, got_lean


@pytest.mark.parametrize("damage", [False, True], ids=["clean", "hostile"])
def test_lean_decoding_hands_out_the_decoders_values_and_keeps_every_statistic(damage):
    rng = random.Random(11)
    data = _hil_stream(rng, 300)
    if damage:
        data = _damaged(data, rng)
    full, lean, got_full, got_lean = _fed_in_chunks(data, rng, 700)
    assert full.statistics.as_dict() == lean.statistics.as_dict()
    skip = set(apm._hil_skip_ids())
    want = [x for x in got_full if x.get_msgId() not in skip]
    assert len(want) == len(got_lean) > (0 if damage else 1200)
    for a, b in zip(want, got_lean):
        if a.get_msgId() in apm._HIL_LEAN:
            assert type(b) is tuple and b[0] == a.get_msgId()
            assert _same(b[1], _payload(a)) and b[2:] == (a.get_srcSystem(), a.get_srcComponent())
        else:
            assert type(b) is type(a) and bytes(b.get_msgbuf()) == bytes(a.get_msgbuf())
    if damage:
        st = lean.statistics
        assert st.bad_crc + st.bad_length + st.garbage_bytes > 0  # the damage was seen, and counted alike


def test_lean_datagrams_keep_the_decoders_statistics():
    rng = random.Random(5)
    tx = MavlinkConnection(1, 191)
    full, lean = MavlinkConnection(1, 1), MavlinkConnection(1, 1)
    lean.set_lean(decode=apm._API_LEAN, skip=apm._api_skip_ids())
    skip = set(apm._api_skip_ids())
    for k in range(400):
        d = tx.send(m.MAVLink_set_actuator_control_target_message(k, 0, 1, 1, [rng.uniform(-1, 1)] * 8))
        if k % 3 == 0:
            d += tx.send(m.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
        if k % 5 == 0:
            d += tx.send(m.MAVLink_system_time_message(k, k))  # read by nobody: counted, dropped
        if k % 4 == 0:
            d = _damaged(d, rng)
        full.receive_datagram(d)
        lean.receive_datagram(d)
        a = [x for x in full.events() if x.get_msgId() not in skip]
        b = list(lean.events())
        assert len(a) == len(b)
        for x, y in zip(a, b):
            if type(y) is tuple:
                assert y[0] == x.get_msgId() and _same(y[1], _payload(x))
    assert full.statistics.as_dict() == lean.statistics.as_dict()


# ----------------------------------------------------------------------------- the estimator's float path
class _NumpyGroundTruth:
    """The numpy formulation of GroundTruthEstimator (no delay, no noise), as it was before the float path."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self.home = None
        self.kf = None
        self.origin = None
        self.sample = None

    def on_truth(self, f: tuple) -> None:
        lat, lon, alt = units.degE7_to_deg(f[8]), units.degE7_to_deg(f[9]), units.mm_to_m(f[10])
        if self.home is None:
            self.home = HomeConfig(lat_deg=lat, lon_deg=lon, alt_m=alt)
        t = int(f[0])
        q = units.q_enu_flu_from_q_ned_frd(f[1:5])
        rates = units.frd_to_flu((f[5], f[6], f[7]))
        vel = units.ned_to_enu((units.cm_s_to_m_s(f[11]), units.cm_s_to_m_s(f[12]), units.cm_s_to_m_s(f[13])))
        pos = units.geodetic_to_local(lat, lon, alt, self.home)
        acc = units.ned_to_enu((units.mG_to_m_s2(f[16]), units.mG_to_m_s2(f[17]), units.mG_to_m_s2(f[18])))
        L, kf = self.cfg.dequantize_gain, self.kf
        if kf is None or not (0 < t - kf[0] < 100_000):
            self.kf = (t, pos.copy(), vel.copy(), acc)
        else:
            dt = (t - kf[0]) * 1e-6
            a_mid = 0.5 * (kf[3] + acc)
            p = kf[1] + kf[2] * dt + 0.5 * a_mid * dt * dt
            v = kf[2] + a_mid * dt
            v += L * (vel - v)
            p += L * (pos - p)
            self.kf = (t, p, v, acc)
            pos, vel = p.copy(), v.copy()
        self.sample = [t, pos, vel, q, rates]

    def on_odometry(self, f: tuple) -> None:
        v = np.array([f[8], f[9], f[10]], dtype=float)
        if f[57] == 12:
            v = quat_to_rotation(np.asarray(f[4:8], dtype=float)) @ v
        pos = units.ned_to_enu((f[1], f[2], f[3]))
        if self.origin is None:
            self.origin = pos.copy()
        pos -= self.origin
        self.sample[1], self.sample[2] = pos, units.ned_to_enu(v)

    def estimate(self) -> tuple:
        _, pos, vel, q, rates = self.sample
        return tuple(np.concatenate([pos, vel, q, quat_to_euler(q), rates]).tolist())


def _odometry_values_numpy(est) -> tuple:
    """ODOMETRY's pose and body twist from an estimate, as _odometry_values computed them with numpy."""
    p = units.enu_to_ned(est.position_m)
    q = units.q_ned_frd_from_q_enu_flu(est.quaternion)
    v_body = quat_to_rotation(q).T @ units.enu_to_ned(est.velocity_m_s)
    w = units.flu_to_frd(est.body_rates_rad_s)
    return tuple(float(x) for x in (*p, *q, *v_body, *w))


def _truth_payload(rng: np.random.Generator, t: int) -> tuple:
    q = rng.normal(size=4)
    q = (q / np.linalg.norm(q)).astype(np.float32).astype(float)
    r = rng.normal(0.0, 2.0, 3).astype(np.float32).astype(float)
    return (t, *q.tolist(), *r.tolist(), int(473977420 + rng.integers(-20000, 20000)),
            int(85455940 + rng.integers(-20000, 20000)), int(488000 + rng.integers(-5000, 5000)),
            *(int(x) for x in rng.integers(-3000, 3000, 3)), 0, 0, *(int(x) for x in rng.integers(-20000, 20000, 3)))


def _odometry_payload(rng: np.random.Generator, t: int, child: int) -> tuple:
    q = rng.normal(size=4)
    q = (q / np.linalg.norm(q)).astype(np.float32).astype(float)
    xyz = rng.normal(0.0, 50.0, 3).astype(np.float32).astype(float)
    v = rng.normal(0.0, 5.0, 6).astype(np.float32).astype(float)
    return (t, *xyz.tolist(), *q.tolist(), *v.tolist(), *([0.0] * 42), 1, child, 0, 0, 100)


@pytest.mark.parametrize("child", [12, 1], ids=["body_frd_twist", "ned_twist"])
def test_the_float_estimator_gives_the_numpy_formulations_floats(child):
    rng = np.random.default_rng(7)
    cfg = EstimatorConfig()
    est, ref = GroundTruthEstimator(cfg, np.random.default_rng(0)), _NumpyGroundTruth(cfg)
    ap = MockAutopilot(AutopilotConfig(estimator=cfg))
    t = 0
    for k in range(3000):
        t += 1000 if k % 97 else 150_000  # now and then a gap: the filter starts over
        f = _truth_payload(rng, t)
        est.on_truth_fields(f)
        ref.on_truth(f)
        if k % 3:  # ODOMETRY for most steps: its pose replaces the truth's
            o = _odometry_payload(rng, t, child)
            est.on_odometry_fields(o)
            ref.on_odometry(o)
        e, finite = est.update_checked(t)
        got = tuple(np.concatenate([e.position_m, e.velocity_m_s, e.quaternion, e.euler_rad,
                                    e.body_rates_rad_s]).tolist())
        assert got == ref.estimate(), k
        assert finite and estimate_finite(e)
        ap.estimate = e
        assert ap._odometry_values() == _odometry_values_numpy(e)


def test_the_estimates_finiteness_is_numpys_also_near_overflow():
    est = GroundTruthEstimator(EstimatorConfig(), np.random.default_rng(0))
    for big, finite in ((1e150, True), (9e153, True), (1e154, False), (float("inf"), False),
                        (float("nan"), False)):  # (two squares of 1e154 overflow)
        est._queue.clear()
        est._odom_origin = None
        est.on_truth_fields(_truth_payload(np.random.default_rng(1), 5000))
        est._queue[-1].position_m = (big, 0.0, big)  # (no wire value reaches this: the bound itself)
        with np.errstate(over="ignore"):
            e, ok = est.update_checked(5000)
            assert ok == estimate_finite(e) == finite


# ----------------------------------------------------------------------------- streams and mixer
def _bench_autopilot() -> MockAutopilot:
    """A mock that has a valid estimate, a sensor sample and ESC telemetry, so every stream has content."""
    ap = MockAutopilot(AutopilotConfig())
    ap.hil_connected(0)
    tx = MavlinkConnection(1, 51)
    rng = np.random.default_rng(3)
    for k in range(1, 40):
        T = 1000 * k
        data = tx.send(m.MAVLink_hil_sensor_message(T, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0.2, 0.01, 0.4, 955.0,
                                                    0.0, 488.0, 20.0, 7167, 0))
        f = _truth_payload(rng, T)
        data += tx.send(m.MAVLink_hil_state_quaternion_message(T, list(f[1:5]), *f[5:8], *f[8:19]))
        data += tx.send(MAVLink_esc_status_message(0, T, [3000, 3100, 3200, 3300], [15.0] * 4, [2.5] * 4))
        ap.receive_hil(data, T)
        ap.data_to_send_hil()
    assert ap.estimate.valid and ap._esc is not None
    return ap


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_fast_stream_is_the_message_classes_bytes(signed):
    from bridge.mavlink.core import SigningConfig, SigningKey

    ap = _bench_autopilot()
    key = SigningKey(bytes(range(1, 33)))
    for mid, fast in apm._FAST_STREAMS.items():
        for t in (1_234_000, 987_654_321):
            sg = SigningConfig(key, link_id=0) if signed else None
            a, b = _ApiLink(0, "onboard", 1, 1, sg), _ApiLink(0, "onboard", 1, 1, sg)
            msgs = ap._build(mid, t)
            assert fast(ap, a, t) == bool(msgs)
            for msg in msgs or ():
                b.send(msg)
            assert a.out == b.out, apm._NAME_OF.get(mid, mid)
    assert len(apm._FAST_STREAMS) >= 8


def _flag_numpy(mixer: Px4Mixer, c: tuple) -> tuple[np.ndarray, bool]:
    u = mixer.mix_with_status(*c)[0]
    return u, bool(np.abs(u - mixer.table @ np.asarray(c, dtype=float)).max() > 1e-9)


@pytest.mark.skipif(not apm.warm_up_compiled_baseline(), reason="needs the JIT (numba)")
@pytest.mark.parametrize("airframe,tmf", [("quad_x", 0.0), ("quad_x", 0.6), ("quad_w", 1.0)])
def test_the_compiled_mixer_gives_px4s_outputs_and_flag_bit_for_bit(airframe, tmf):
    from bridge.mavlink.params import ParamStore
    from sim.params import VehicleParams

    fc = apm._FlightControl(VehicleParams(), airframe, ParamStore(overrides={"THR_MDL_FAC": tmf}), "speed_loop")
    mixer = fc.mixer()
    rng = np.random.default_rng(9)
    flags = 0
    for k in range(4000):
        if k % 4 == 0:  # saturating: large demands, thrust at the ends
            c = tuple(rng.uniform(-1.0, 1.0, 3).tolist()) + (float(rng.choice([0.0, 0.02, 0.98, 1.0])),)
        else:
            c = tuple(rng.normal(0.0, 0.1, 3).tolist()) + (float(rng.uniform(0.0, 1.0)),)
        u, sat = fc._mix_actuator(c)
        want, want_sat = _flag_numpy(mixer, c)
        assert type(u) is tuple and u == tuple(want.tolist()), c
        assert sat == want_sat
        flags += sat
    assert flags > 100 and (tmf > 0.0 or flags < 3000)  # (a thrust model bends every output)


def test_a_wrapped_mixer_is_flown_by_the_class_itself(monkeypatch):
    """A Px4Mixer whose mix is replaced (a probe, a subclass) never goes through the compiled copy."""
    from bridge.mavlink.params import ParamStore
    from sim.params import VehicleParams

    calls = []
    orig = Px4Mixer.mix_with_status
    monkeypatch.setattr(Px4Mixer, "mix_with_status", lambda self, *c: calls.append(c) or orig(self, *c))
    fc = apm._FlightControl(VehicleParams(), "quad_x", ParamStore(), "speed_loop")
    u, _ = fc._mix_actuator((0.1, 0.0, 0.0, 0.5))
    assert calls == [(0.1, 0.0, 0.0, 0.5)] and isinstance(u, np.ndarray)


# ----------------------------------------------------------------------------- hostile payloads
def test_hostile_hil_payloads_are_rejected_and_counted_and_the_step_still_runs():
    nan, inf = float("nan"), float("inf")
    ap = _bench_autopilot()
    st = ap.statistics
    tx = MavlinkConnection(1, 51)
    T = 100_000
    cases = [
        (m.MAVLink_hil_sensor_message(T, nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), "non_finite"),
        (m.MAVLink_hil_state_quaternion_message(T, [1.0, 0, 0, inf], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
         "non_finite"),
        (m.MAVLink_hil_state_quaternion_message(T, [3.0, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
         "out_of_range"),
        (m.MAVLink_hil_state_quaternion_message(T, [1.0, 0, 0, 0], 0, 0, 0, 950_000_000, 0, 0, 0, 0, 0, 0, 0, 0,
                                                0, 0), "out_of_range"),
        (m.MAVLink_odometry_message(T, 1, 12, 0, nan, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21, 0, 0,
                                    100), "non_finite"),
        (m.MAVLink_odometry_message(T, 1, 12, 0, 0, 0, [0.1, 0, 0, 0], 0, 0, 0, 0, 0, 0, [0] * 21, [0] * 21, 0,
                                    0, 100), "out_of_range"),
        (MAVLink_esc_status_message(0, T, [1, 2, 3, 4], [nan, 1, 1, 1], [1, 1, 1, 1]), "non_finite"),
    ]
    before = ap.estimate.position_m.copy()
    for k, (msg, kind) in enumerate(cases):
        nf, oor = st.rejected_non_finite, st.rejected_out_of_range
        cycles = st.cycles
        sensor = b"" if msg.get_type() == "HIL_SENSOR" else tx.send(m.MAVLink_hil_sensor_message(
            T + 1000 * (k + 1), 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 955.0, 0, 488.0, 20.0, 7167, 0))
        msg.time_usec = T + 1000 * (k + 1)
        ap.receive_hil(sensor + tx.send(msg), 0)
        ap.handle_timer(10**9)  # (the truth wait, where the step's truth was the rejected message)
        assert (st.rejected_non_finite - nf, st.rejected_out_of_range - oor) == \
               ((1, 0) if kind == "non_finite" else (0, 1)), msg.get_type()
        assert st.cycles > cycles  # lockstep goes on
    assert np.array_equal(ap.estimate.position_m, before) and all(math.isfinite(x) for x in ap._u)


def test_hostile_actuator_setpoints_are_rejected_dropped_or_ignored_and_counted():
    ap = MockAutopilot(AutopilotConfig(trusted_system_ids=(1,)))
    st = ap.statistics
    nan = float("nan")

    def send(sysid: int, msg) -> None:
        ap.receive_mavlink(MavlinkConnection(sysid, 191).send(msg), 0, 0)

    sp = m.MAVLink_set_actuator_control_target_message
    send(1, sp(5, 0, 1, 1, [0.0, 0.0, nan, 0.5, 0, 0, 0, 0]))
    assert st.rejected_non_finite == 1 and st.setpoints_in == 0
    send(9, sp(5, 0, 1, 1, [0.0, 0.0, 0.0, 0.5, 0, 0, 0, 0]))
    assert st.untrusted_dropped == 1 and st.setpoints_in == 0
    send(1, sp(5, 0, 7, 1, [0.0, 0.0, 0.0, 0.5, 0, 0, 0, 0]))  # for another system: not ours to take
    send(1, sp(5, 2, 1, 1, [0.0, 0.0, 0.0, 0.5, 0, 0, 0, 0]))  # group 2: not a multicopter's
    assert st.setpoints_in == 0 and st.untrusted_dropped == 1
    send(1, sp(5, 0, 0, 0, [3.0, -3.0, 0.2, 1.7, 0, 0, 0, 0]))  # broadcast target, clamped as PX4
    assert st.setpoints_in == 1 and ap._setpoint.controls == (1.0, -1.0, np.float32(0.2).item(), 1.0)


def test_a_link_without_lean_decoding_flies_the_same_step():
    """The hot messages as pymavlink objects (set_lean off) take the tuples' path: the same bytes out."""
    outs = []
    for lean in (True, False):
        ap = MockAutopilot(AutopilotConfig())
        if not lean:
            ap.hil.set_lean()
            ap.links[0].conn.set_lean()
        ap.hil_connected(0)
        tx, comp = MavlinkConnection(1, 51), MavlinkConnection(1, 191)
        rng = np.random.default_rng(3)
        out = []
        for k in range(1, 60):
            T = 1000 * k
            f = _truth_payload(rng, T)
            data = tx.send(m.MAVLink_hil_sensor_message(T, 0.1, 0.2, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 955.0,
                                                        0.0, 488.0, 20.0, 7167, 0))
            data += tx.send(m.MAVLink_hil_state_quaternion_message(T, list(f[1:5]), *f[5:8], *f[8:19]))
            data += tx.send(MAVLink_esc_status_message(0, T, [3000] * 4, [15.0] * 4, [2.5] * 4))
            ap.receive_hil(data, T)
            ap.receive_mavlink(comp.send(m.MAVLink_set_actuator_control_target_message(
                T, 0, 1, 1, [0.0, 0.0, 0.0, 0.4, 0, 0, 0, 0])), T, 0)
            out += [ap.data_to_send_hil(), ap.data_to_send(0)]
        outs.append((out, ap.statistics.as_dict()))
    assert outs[0] == outs[1] and outs[0][1]["setpoints_in"] > 50


# ----------------------------------------------------------------------------- the per-step work, leaner
def _two_sender_stream(rng: random.Random, n: int) -> bytes:
    """The four lean HIL messages (some with MAVLink 2's truncated trailing zeros) from two senders, the
    sender changing inside a run, with frames lost from each sender's sequence now and then."""
    txs = [MavlinkConnection(1, 51), MavlinkConnection(7, 3)]
    out = b""
    for k in range(n):
        tx = txs[rng.randrange(2)]
        if rng.random() < 0.1:
            tx.mav.seq = (tx.mav.seq + rng.randrange(1, 5)) & 0xFF  # frames lost
        T = 1000 * (k + 1)
        what = rng.randrange(4)
        if what == 0:
            out += tx.send(m.MAVLink_hil_sensor_message(T, *[rng.uniform(-3, 3) for _ in range(13)], 0, 0))
        elif what == 1:
            out += tx.send(m.MAVLink_hil_state_quaternion_message(T, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 473977420,
                                                                  85455940, 488000, 0, 0, 0, 0, 0, 0, 0, 0))
        elif what == 2:  # all-zero currents and index: the payload's tail is truncated on the wire
            out += tx.send(MAVLink_esc_status_message(0, T, [3000, 0, 0, 0], [15.0, 0, 0, 0], [0.0] * 4))
        else:
            out += tx.send(m.MAVLink_odometry_message(T, 1, 12, 1.0, 2.0, 3.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                                      [0.0] * 21, [0.0] * 21, 0, 0, 100))
    return out


@pytest.mark.parametrize("damage", [False, True], ids=["clean", "hostile"])
def test_the_lean_run_tracks_each_senders_sequence_as_the_decoder_does(damage):
    rng = random.Random(21)
    data = _two_sender_stream(rng, 1500)
    if damage:
        data = _damaged(data, rng)
    full, lean, got_full, got_lean = _fed_in_chunks(data, rng, 900)
    st = lean.statistics
    assert full.statistics.as_dict() == st.as_dict()
    assert st.drops > 50 and st.frames_in > (0 if damage else 1400)  # gaps were counted, per sender
    assert len(got_full) == len(got_lean)
    for a, b in zip(got_full, got_lean):
        assert type(b) is tuple and b[0] == a.get_msgId() and _same(b[1], _payload(a))
        assert b[2:] == (a.get_srcSystem(), a.get_srcComponent())


def test_small_arrays_filled_in_place_hold_numpys_doubles():
    """struct.pack_into, as the estimator and the mock fill their rotation, twist, estimate and output
    buffers, stores exactly what ``a[:] = (...)`` stores (signed zeros, infinities, NaN, subnormals, ints),
    and struct.unpack_from reads back what ``.tolist()`` gives."""
    from bridge.mavlink import estimator as em

    rng = np.random.default_rng(4)
    special = [0.0, -0.0, float("inf"), -float("inf"), float("nan"), 5e-324, -2.2e-308, 1.7976931348623157e308, 3]
    for k in range(300):
        for put, n in ((em._PUT3, 3), (em._PUT9, 9), (em._PUT16, 16), (apm._PUT4, 4)):
            vals = [float(x) for x in rng.normal(0.0, 10.0 ** rng.integers(-300, 300), n)]
            for j in range(n):
                if rng.random() < 0.2:
                    vals[j] = special[int(rng.integers(len(special)))]
            a, b = np.full(n, 7.0), np.full(n, 7.0)
            a[:] = tuple(vals)
            put(b, 0, *vals)
            assert a.tobytes() == b.tobytes(), vals
            get = {3: apm._GET3, 4: apm._GET4, 16: apm._GET16}.get(n)
            if get is not None:  # read back as the mock reads its own buffers: .tolist()'s floats
                assert repr(get(a)) == repr(tuple(a.tolist()))
                assert repr(em._GET3(a[:3])) == repr(tuple(a[:3].tolist()))
    R = np.empty((3, 3))
    em._PUT9(R, 0, *range(9))
    assert R.tolist() == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]  # row-major, as R.reshape(9)[:]


def _fill_estimate(e, rng: np.random.Generator, k: int) -> None:
    """A random estimate (unit quaternion of either sign, gimbal lock now and then, signed zeros)."""
    q = rng.normal(size=4)
    if k % 7 == 0:
        q = np.array([1.0, 0.0, 1.0, 0.0]) * rng.choice([-1.0, 1.0])  # pitch at +-90 deg: asin's clip
    elif k % 11 == 0:
        q = np.array([0.0, 0.0, 0.0, 1.0])  # w + z and w - z of opposite signs about zero
    q = q / np.linalg.norm(q)
    e.quaternion[:] = q
    e.position_m[:] = rng.normal(0.0, 30.0, 3)
    e.velocity_m_s[:] = rng.normal(0.0, 3.0, 3) if k % 5 else (-0.0, 0.0, -0.0)
    e.body_rates_rad_s[:] = rng.normal(0.0, 1.0, 3) if k % 3 else (0.0, -0.0, 0.0)


def test_the_slower_streams_fields_on_floats_are_the_numpy_formulations():
    """ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT (and the Euler angles the
    others use) from float arithmetic: units' frame conversions and sim.frames.quat_to_euler on arrays gave
    these very values (repr: signed zeros too)."""
    ap = _bench_autopilot()
    rng = np.random.default_rng(12)
    cm = units.m_s_to_cm_s
    for k in range(2000):
        e = ap.estimate
        _fill_estimate(e, rng, k)
        tb = ap._time_boot_ms()
        q = units.q_ned_frd_from_q_enu_flu(e.quaternion)
        eul = quat_to_euler(q)
        w = units.flu_to_frd(e.body_rates_rad_s)
        p, v = units.enu_to_ned(e.position_m), units.enu_to_ned(e.velocity_m_s)
        assert repr(ap._euler_ned()) == repr((float(eul[0]), float(eul[1]), float(eul[2])))
        assert repr(ap._attitude_fields(0)) == repr((tb, *(float(x) for x in eul), *(float(x) for x in w)))
        assert repr(ap._attitude_quaternion_fields(0)) == repr(
            (tb, *(float(x) for x in q), *(float(x) for x in w), 0.0, 0.0, 0.0, 0.0))
        assert repr(ap._local_position_fields(0)) == repr((tb, *(float(x) for x in p), *(float(x) for x in v)))
        lat, lon, alt = ap.estimator.geodetic(e.position_m)
        hdg = int(round(math.degrees(float(eul[2])) * 100.0)) % 36000
        assert ap._global_position_fields(0) == (
            tb, units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt), units.m_to_mm(ap._height()),
            cm(float(v[0])), cm(float(v[1])), cm(float(v[2])), hdg)


def test_odometry_from_the_estimators_buffer_is_odometry_from_its_vectors():
    """_odometry_values reads the ground truth's estimate as one buffer; an estimate of separate vectors
    (another estimator's) gives the same ODOMETRY, and both are the numpy formulation's."""
    from bridge.mavlink.estimator import StateEstimate

    ap = _bench_autopilot()
    assert ap.estimate.position_m.base is ap.estimator._est16
    rng = np.random.default_rng(13)
    for k in range(500):
        e = ap.estimate
        _fill_estimate(e, rng, k)
        one = ap._odometry_values()
        ap.estimate = StateEstimate(position_m=e.position_m.copy(), velocity_m_s=e.velocity_m_s.copy(),
                                    quaternion=e.quaternion.copy(), euler_rad=e.euler_rad.copy(),
                                    body_rates_rad_s=e.body_rates_rad_s.copy(), attitude_valid=True,
                                    position_valid=True)
        assert repr(ap._odometry_values()) == repr(one) == repr(_odometry_values_numpy(e))
        ap.estimate = e
