"""The companion's fused step (bridge/mavlink/offboard_kernel.py: one compiled call per ODOMETRY datagram).

Specification: the fused step only changes what a step costs. Flown through the mock autopilot and the
simulator (sans IO, the mock run's 1 kHz), a companion with it answers byte for byte what the same
companion without it (the lean Python path) answers, writes the same log bytes and ends with the same
counters and state, for each controller the kernels cover; the statistics read in mid-flight are
already the Python path's (the fused counters are folded in whenever they are read). The fused step
takes the steady steps (flying, prestream, the autopilot's landing) -- it is not left unused -- and its
products are numpy's BLAS products bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from bridge.mavlink import offboard as ofb
from bridge.mavlink import offboard_kernel as ofk
from _sans_io_chain import fire_due_timers, lockstep_turn, simulator_and_autopilot
from controllers.px4_mixer import Px4Mixer
from sim.jit import JIT_ENABLED

pytestmark = pytest.mark.skipif(not JIT_ENABLED, reason="the fused step needs numba (QUADLINK_NO_JIT unset)")
SCENARIO = "scenarios/ci_smoke.yaml"


def _companion(sc, log_path, fused: bool):
    from controllers.compiled import compiled_or_python
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    c = sc.controller
    gains = c.px4 if c.name == "px4_pid" else c.outer
    ctrl = compiled_or_python(make_outer_loop(c.name, sc.vehicle, gains, sc.rates.controller_hz))
    cfg = ofb.OffboardConfig(interface="actuators", control_rate_hz=sc.rates.controller_hz, duration_s=sc.duration_s,
                             initial_position_m=tuple(sc.initial.position_m), home=sc.sensors.home)
    on_step, close = ofb._open_log(str(log_path), ctrl)
    comp = ofb.OffboardCompanion(cfg, ctrl, make_reference(sc.reference), sc.vehicle, 0, on_step, lean=True)
    if not fused:
        comp._fused = None
    return comp, close


def _fly_both(hil, ap, fast, slow, step: int, steps: int, check_every: int = 0) -> tuple[int, bytes | None]:
    """Fly the mock autopilot's datagrams to both companions in lockstep (the fast one's answers drive it),
    ``steps`` HIL steps or until the flight is done; every answer must be the same, and every
    ``check_every`` steps the state read in mid-flight (the fused counters folded in). (host time, the
    last datagram the companions got)."""
    hil.on_connect()
    ap.hil_connected(0)
    now, last = 0, None
    for k in range(steps):
        now += step
        _, o = lockstep_turn(hil, ap, now)
        for _ in range(3):
            if not o:
                break
            last = o
            fast.receive_data(o, now)
            slow.receive_data(o, now)
            out = fast.data_to_send()
            assert out == slow.data_to_send(), f"step {k}: the answers differ"
            ap.receive_mavlink(out, now, 0)
            o = ap.data_to_send(0)
        if check_every and k % check_every == 0:
            _same_state(fast, slow)
        fire_due_timers((ap, fast, slow), now)
        assert fast.data_to_send() == slow.data_to_send()
        if fast.done:
            break
    return now, last


def _same_state(a: ofb.OffboardCompanion, b: ofb.OffboardCompanion) -> None:
    assert a.conn.statistics.as_dict() == b.conn.statistics.as_dict()
    sa, sb = a.statistics.as_dict(), b.statistics.as_dict()
    assert {k: v for k, v in sa.items() if v == v} == {k: v for k, v in sb.items() if v == v}  # NaN: none
    assert a.conn.mav.seq == b.conn.mav.seq and a.conn._last_seq == b.conn._last_seq
    assert (a.phase, a.result, list(a.reports)) == (b.phase, b.result, list(b.reports))
    for x, y in ((a._M, b._M), (a._R, b._R), (a._rotor, b._rotor), (a._q, b._q),
                 (a.controller.telemetry(), b.controller.telemetry()), (a.controller.P, b.controller.P),
                 (a.controller.S, b.controller.S)):
        assert np.array_equal(x, y, equal_nan=True)
    ma, mb = a._meas, b._meas
    assert ma.landed == mb.landed
    assert (ma.rotor_speed_rad_s is None) == (mb.rotor_speed_rad_s is None)
    if ma.rotor_speed_rad_s is not None:
        assert np.array_equal(ma.rotor_speed_rad_s, mb.rotor_speed_rad_s)
    ra, rb = a._ref, b._ref
    assert (ra.yaw_rad, ra.yaw_rate_rad_s, ra.yaw_acceleration_rad_s2) == (
        rb.yaw_rad, rb.yaw_rate_rad_s, rb.yaw_acceleration_rad_s2)
    for name in ("_landed_state", "_rotor_t", "_last_setpoint", "_last_odom_t", "_last_control_t", "_hb_last_us",
                 "_hb_vehicle_t"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.last_odometry_us == b.last_odometry_us


@pytest.mark.parametrize("overrides", [["duration_s=1.0"], ["duration_s=0.5", "controller.name=nominal"],
                                       ["duration_s=0.5", "controller.name=px4_pid", "esc.mode=open_loop"]])
def test_the_fused_step_answers_logs_and_counts_as_the_python_path(tmp_path, monkeypatch, overrides):
    taken = [0]
    fused_step = ofk.fused_step_at

    def counted(*a):
        r = fused_step(*a)
        taken[0] += r != 0
        return r

    monkeypatch.setattr(ofk, "fused_step_at", counted)
    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, overrides)
    fast, close_a = _companion(sc, tmp_path / "fused.f64", True)
    slow, close_b = _companion(sc, tmp_path / "python.f64", False)
    assert fast._fused is not None  # the kernels cover this companion (and numpy's BLAS order holds here)
    _fly_both(hil, ap, fast, slow, step, 6000, check_every=397)
    close_a()
    close_b()
    assert fast.phase == "done"
    _same_state(fast, slow)
    st = fast.statistics
    assert taken[0] > 0.9 * st.odometry_in  # the fused step took the steady steps
    a, b = (tmp_path / "fused.f64").read_bytes(), (tmp_path / "python.f64").read_bytes()
    assert len(a) > 8 * 40 * 400 and a == b


def test_the_fused_products_are_numpys_blas_products_bit_for_bit():
    inv = Px4Mixer("quad_x")._inverse
    assert ofk.blas_order_matches(inv, cases=4000, seed=3)
    # and a summation order that is not numpy's is told apart
    rng = np.random.default_rng(4)
    x = rng.uniform(0.0, 1.0, (2000, 4))
    left_to_right = ((inv[:, 0] * x[:, None, 0] + inv[:, 1] * x[:, None, 1]) + inv[:, 2] * x[:, None, 2]) \
        + inv[:, 3] * x[:, None, 3]
    numpy = np.array([inv @ r for r in x])
    assert not np.array_equal(left_to_right, numpy)
    ours = np.zeros(4)
    for r, want in zip(x, numpy):
        ofk.gemv4_blas(inv, r, ours)
        assert np.array_equal(ours, want)


def test_a_companion_the_fused_step_does_not_cover_keeps_the_python_path(tmp_path):
    from bridge.scenario import load_scenario

    sc = load_scenario(SCENARIO)
    comp, close = _companion(sc, tmp_path / "x.f64", True)
    assert comp._fused is not None
    close()
    rates = ofb.OffboardCompanion(ofb.OffboardConfig(interface="rates", control_rate_hz=1000.0), comp.controller,
                                  comp.reference, sc.vehicle, 0, None, lean=True)
    assert rates._fused is None  # SET_ATTITUDE_TARGET: the Python path
    generic = ofb.OffboardCompanion(ofb.OffboardConfig(control_rate_hz=1000.0), comp.controller, comp.reference,
                                    sc.vehicle, 0, None, lean=False)
    assert generic._fused is None


def test_odometry_between_control_ticks_and_zero_twists_are_taken_as_the_python_path_takes_them(tmp_path):
    """Two cases a run at the control rate does not meet: an ODOMETRY half a control period after the last
    tick (the Python path echoes the setpoint and still samples the reference), and a vehicle at rest (a
    zero twist, signs of zero included, at many attitudes: BLAS's products are +0.0 there). Same answers,
    the same state bit for bit (signs of zero included), the same log bytes."""
    import copy

    from pymavlink.dialects.v20 import common as m

    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, ["duration_s=3.0"])
    fast, close_a = _companion(sc, tmp_path / "fused.f64", True)
    slow, close_b = _companion(sc, tmp_path / "python.f64", False)
    now, last = _fly_both(hil, ap, fast, slow, step, 2500)
    assert fast._fz is not None and fast.phase == "flying"  # flying on the fused step
    parser = m.MAVLink(None)
    odo = next(x for x in parser.parse_buffer(last) if x.get_type() == "ODOMETRY")
    tx = m.MAVLink(None, srcSystem=odo.get_srcSystem(), srcComponent=odo.get_srcComponent())
    tx.seq = (odo.get_seq() + 1) & 0xFF
    t_us = [odo.time_usec]
    rng = np.random.default_rng(5)

    def turn(dt_us: int, **fields) -> None:
        msg = copy.copy(odo)
        t_us[0] += dt_us
        msg.time_usec = t_us[0]
        for k, v in fields.items():
            setattr(msg, k, v)
        data = msg.pack(tx)
        tx.seq = (tx.seq + 1) & 0xFF
        fast.receive_data(data, now + t_us[0])
        slow.receive_data(data, now + t_us[0])
        assert fast.data_to_send() == slow.data_to_send()
        for x, y in ((fast._M, slow._M), (fast._R, slow._R)):
            assert x.tobytes() == y.tobytes()  # (bits: -0.0 is not +0.0)

    turn(4000)
    turn(fast.config.control_period_us // 2)  # between two control ticks
    turn(fast.config.control_period_us // 2)
    for k in range(48):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        signs = [(-0.0 if (k >> b) & 1 else 0.0) for b in range(3)]
        turn(4000, q=[float(np.float32(c)) for c in q], vx=signs[0], vy=signs[1], vz=signs[2])
    _same_state(fast, slow)
    close_a()
    close_b()
    assert (tmp_path / "fused.f64").read_bytes() == (tmp_path / "python.f64").read_bytes()
