"""The lean endpoints (issue 9, part 3): the mock autopilot's and the companion's fast paths send exactly
what their slow paths sent.

Protocol rules stated here:
- the streams the autopilot sends every HIL step (ODOMETRY, ESC_STATUS, EXTENDED_SYS_STATE), packed
  without message objects, are byte for byte what ``send(self._msg_...(t))`` gives, signed or not;
- HIL_ACTUATOR_CONTROLS carries the step's HIL_SENSOR time, the lockstep flag, the motor outputs and the
  armed/custom mode flags, framed as pymavlink frames that message;
- the companion's SET_ACTUATOR_CONTROL_TARGET / SET_ATTITUDE_TARGET are pymavlink's bytes for its setpoint;
- the PX4-style baseline on its compiled kernel flies the vehicle to the same motor outputs, bit for bit, as
  the class (HOLD/TAKEOFF/LAND and the landing after the offboard flight), and hands its state back to the
  class for the rate path.
"""

from __future__ import annotations


import numpy as np
import pytest

from bridge.mavlink import autopilot as apm
from bridge.mavlink import offboard as ofb
from bridge.mavlink.autopilot import _ApiLink
from bridge.mavlink.core import MavlinkConnection, SigningConfig, SigningKey, mavlink2
from _sans_io_chain import fire_due_timers, lockstep_turn, simulator_and_autopilot

m = mavlink2
SCENARIO = "scenarios/ci_smoke.yaml"


def _chain(signing: SigningConfig | None = None):
    """The mock run's three programs, sans IO, at the scenario's 1 kHz (the run's configuration)."""
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, autopilot_args=["--trusted-sysid", "1"], signing=signing)
    c = sc.controller
    ctrl = make_outer_loop(c.name, sc.vehicle, c.outer, sc.rates.controller_hz)
    ocfg = ofb.OffboardConfig(interface="actuators", control_rate_hz=sc.rates.controller_hz,
                              duration_s=sc.duration_s, initial_position_m=tuple(sc.initial.position_m),
                              home=sc.sensors.home)
    comp = ofb.OffboardCompanion(ocfg, ctrl, make_reference(sc.reference), sc.vehicle, 0, signing=signing)
    hil.on_connect()
    ap.hil_connected(0)
    return hil, ap, comp


def _run(hil, ap, comp, steps: int, each=None):
    """Lockstep steps; ``each(k, hil_bytes_from_ap, api_bytes_to_comp, comp_bytes)`` after every exchange."""
    now = 0
    for k in range(steps):
        now += 1000
        to_sim, o = lockstep_turn(hil, ap, now)
        for _ in range(3):
            if not o:
                break
            comp.receive_data(o, now)
            out = comp.data_to_send()
            if each is not None:
                each(k, to_sim, o, out)
            if not out:
                break
            ap.receive_mavlink(out, now, 0)
            o = ap.data_to_send(0)
        fire_due_timers((ap, comp), now)
        if comp.done:
            break


def _frames(data: bytes, sysid: int = 200) -> list:
    rx = MavlinkConnection(sysid, 1)
    rx.receive_data(data)
    return list(rx.events())


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_per_step_streams_are_the_slow_paths_bytes(signed):
    key = SigningKey(bytes(range(1, 33)))
    hil, ap, comp = _chain()
    checked = {"ODOMETRY": 0, "ESC_STATUS": 0, "EXTENDED_SYS_STATE": 0}
    ln = ap.links[0]

    def twins():
        sg = SigningConfig(key, link_id=0) if signed else None
        return (_ApiLink(0, "onboard", ln.conn.system_id, ln.conn.component_id, sg),
                _ApiLink(0, "onboard", ln.conn.system_id, ln.conn.component_id, sg))

    def each(k, _to_sim, _o, _out):
        if k % 7:
            return
        t = ap.t_us
        for mid, slow in ((m.MAVLINK_MSG_ID_ODOMETRY, ap._msg_odometry),
                          (apm.MAVLINK_MSG_ID_ESC_STATUS, ap._msg_esc_status),
                          (m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, ap._msg_extended_sys_state)):
            a, b = twins()
            msg = slow(t)
            sent = apm._FAST_STREAMS[mid](ap, a, t)
            assert sent == (msg is not None)
            if msg is None:
                continue
            b.send(msg)
            assert a.out == b.out, msg.msgname
            checked[msg.msgname] += 1

    _run(hil, ap, comp, 3000, each)
    assert min(checked.values()) > 300, checked


def test_actuator_controls_and_setpoints_are_pymavlinks_frames():
    hil, ap, comp = _chain()
    seen = {"HIL_ACTUATOR_CONTROLS": 0, "armed": 0, "SET_ACTUATOR_CONTROL_TARGET": 0}

    def each(k, to_sim, _o, out):
        for data, sysid in ((to_sim, 200), (out, 201)):
            for msg in _frames(data, sysid):
                name = msg.get_type()
                if name not in seen:
                    continue
                seen[name] += 1
                # pymavlink's own framing of the same fields (same ids and sequence number) gives these bytes
                tx = MavlinkConnection(msg.get_srcSystem(), msg.get_srcComponent())
                tx.mav.seq = msg.get_seq()
                fields = {f: getattr(msg, f) for f in msg.get_fieldnames()}
                again = type(msg)(**fields)
                assert tx.send(again) == bytes(msg.get_msgbuf()), name
                if name == "HIL_ACTUATOR_CONTROLS":
                    assert msg.flags == 1  # lockstep
                    assert msg.mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                    assert list(msg.controls[4:]) == [0.0] * 12
                    if msg.mode & m.MAV_MODE_FLAG_SAFETY_ARMED and min(msg.controls[:4]) > 0.0:
                        seen["armed"] += 1  # flying: four motor outputs
                    assert all(0.0 <= u <= 1.0 for u in msg.controls[:4])
                else:
                    assert msg.group_mlx == 0 and list(msg.controls[4:]) == [0.0] * 4
                    assert (msg.target_system, msg.target_component) == (1, 1)
                    # the setpoint the companion says it sent, as float32 on the wire
                    sp = np.float32(comp._last_setpoint)
                    assert np.array_equal(np.float32(msg.controls[:4]), sp)

    _run(hil, ap, comp, 2500, each)
    assert seen["HIL_ACTUATOR_CONTROLS"] > 2000 and seen["armed"] > 500 and seen["SET_ACTUATOR_CONTROL_TARGET"] > 2000


def test_attitude_setpoint_fast_send_is_pymavlinks_bytes():
    hil, ap, comp = _chain()
    comp.config = ofb.OffboardConfig(interface="rates", control_rate_hz=1000.0)
    comp._target = (1, 1)
    for t, sp in ((1_234_567, (0.1, -0.2, 0.3, 0.55)), (9_000_000_123, (-1.0, 0.0, 2.5, 0.0))):
        tx = MavlinkConnection(comp.conn.system_id, comp.conn.component_id)
        tx.mav.seq = comp.conn.mav.seq
        want = tx.send(m.MAVLink_set_attitude_target_message(
            (t // 1000) & 0xFFFFFFFF, 1, 1, ofb._ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0], *sp))
        comp._send_setpoint(t, sp)
        assert comp.data_to_send() == want


@pytest.mark.skipif(not apm.warm_up_compiled_baseline(), reason="needs the JIT (numba)")
def test_compiled_baseline_flies_the_classes_outputs_bit_for_bit(monkeypatch):
    """Two chains, one with the baseline on the kernel, one on the class: the same HIL bytes every step
    (through the offboard flight, the autopilot's LAND and its land detector's disarm)."""
    import types

    calls = [0]

    def counted(*a):
        calls[0] += 1
        return real.px4_pid_step(*a)

    real = apm._KERNEL
    kernel = types.SimpleNamespace(px4_pid_step=counted, pack_px4_pid=apm._KERNEL.pack_px4_pid,
                                   make_px4_pid_arrays=apm._KERNEL.make_px4_pid_arrays)
    runs = []
    for k in (kernel, None):
        monkeypatch.setattr(apm, "_KERNEL", k)
        hil, ap, comp = _chain()
        sent: list[bytes] = []
        _run(hil, ap, comp, 7000, lambda _k, to_sim, _o, _out: sent.append(to_sim))
        runs.append((sent, ap.statistics.as_dict(), comp.phase))
    (a, sa, pa), (b, sb, pb) = runs
    assert pa == pb == "done"
    assert calls[0] > 1000  # the autopilot's LAND after the offboard flight, on the kernel
    assert len(a) == len(b) and a == b
    assert sa == sb


@pytest.mark.skipif(not apm.warm_up_compiled_baseline(), reason="needs the JIT (numba)")
def test_compiled_baselines_state_goes_back_to_the_class_for_the_rate_path():
    """HOLD on the kernel, then the rate path (class methods) without a reset: it continues from the
    kernel's state, as the class alone would have."""
    from bridge.mavlink.params import ParamStore
    from sim.params import VehicleParams

    def fc():
        f = apm._FlightControl(VehicleParams(), "quad_x", ParamStore(), "speed_loop", 1000.0)
        return f

    rng = np.random.default_rng(3)
    fk, fp = fc(), fc()
    ref = apm.FlatReference()
    for i in range(200):
        x = rng.normal(0.0, 0.2, 12)
        outs = []
        for f, use in ((fk, apm._KERNEL), (fp, None)):
            saved = apm._KERNEL
            apm._KERNEL = use
            try:
                mm = f._meas
                mm.position_m[:], mm.velocity_m_s[:] = x[0:3], x[3:6]
                mm.euler_rad[:], mm.body_rates_rad_s[:] = 0.3 * x[6:9], x[9:12]
                ref.position_m[:] = (0.0, 0.0, 1.0)
                outs.append(f._position_step(ref, i * 1e-3))
            finally:
                apm._KERNEL = saved
        assert np.array_equal(outs[0], outs[1])
        assert fk.healthy(outs[0]) and fp.healthy(outs[1])
    assert fk._k is not None
    a, b = fk.pid(), fp.pid()  # the kernel's state, written back
    assert fk._k is None
    assert a._t_prev == b._t_prev
    for name in apm._PID_STATE + ("_sat_pos", "_sat_neg"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a._dgyro.d1, b._dgyro.d1) and np.array_equal(a._dgyro.d2, b._dgyro.d2)
