"""The mock autopilot's compiled steady step (bridge/mavlink/autopilot_fast.py).

Specification: the compiled step only changes what a mock HIL step costs, never what the autopilot says or
becomes. Stated here:
- flown through the simulator and the companion (in-process, the mock run's 1 kHz lockstep), an autopilot
  with the compiled step sends, byte for byte, what a Python-only twin fed the same bytes at the same host
  times sends, after every input; their statistics (the autopilot's, every link's) and their whole state
  (the commander, the estimator's samples and filter, the stream schedule, the setpoint, the battery, the
  wait, the parsers' sequence tracking) are the same;
- that holds through what the kernels must hand back to Python: garbage, a bad CRC, a chunk cut in two,
  a second sender, a setpoint from an untrusted system, one with non-finite controls, one with a stale
  stamp, a non-finite truth, a mode change (and back), a message interval changed, the low-rate streams
  and the vehicle-time heartbeat coming due, a disarm;
- the compiled step takes the steady steps (most of them), and a planted difference in its output is seen;
- the two BLAS products it reproduces are numpy's here, bit for bit;
- without numba (QUADLINK_NO_JIT=1) there is no compiled step: the Python path alone.
"""

from __future__ import annotations

import struct
import types
from collections import deque
from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np

from bridge.mavlink import autopilot_fast as apf
from bridge.mavlink.autopilot import MockAutopilot, warm_up_compiled_baseline
from bridge.mavlink.core import MavlinkConnection, mavlink2
from sim.jit import JIT_ENABLED
from _sans_io_chain import fire_due_timers, simulator_and_autopilot

m = mavlink2
SCENARIO = "scenarios/ci_smoke.yaml"
E0 = 1500  # the first event's step: the vehicle flies offboard in lockstep from about step 1400
_SKIP_ATTRS = {"_steady", "_R9", "_RT", "_v3", "_R", "_v", "rng", "_listeners", "dialect", "_map", "_rx",
               "_plans", "_info", "_lean", "nominal"}  # scratch buffers, constants, callbacks


def _snap(x: Any, seen: set, depth: int = 0) -> Any:
    """A comparable picture of ``x``: floats by their bits, arrays by dtype, shape and bytes, objects by
    their attributes (scratch buffers and constants left out)."""
    if depth > 12:
        return "<deep>"
    if isinstance(x, float):
        return ("f", struct.pack("<d", x))
    if isinstance(x, (bool, int, str, bytes, type(None))):
        return x
    if isinstance(x, np.ndarray):
        return ("a", x.dtype.str, x.shape, x.tobytes())
    if isinstance(x, np.generic):
        return ("g", x.dtype.str, x.tobytes())
    if isinstance(x, (list, tuple, deque)):
        return (type(x).__name__, [_snap(v, seen, depth + 1) for v in x])
    if isinstance(x, dict):
        return ("d", sorted((repr(k), _snap(v, seen, depth + 1)) for k, v in x.items()))
    if callable(x) and not hasattr(x, "__dict__") and not hasattr(x, "__slots__"):
        return "<callable>"
    if id(x) in seen:
        return "<seen>"
    seen.add(id(x))
    if type(x).__module__.startswith("pymavlink"):
        return ("mav", getattr(x, "seq", None), getattr(x, "srcSystem", None), getattr(x, "srcComponent", None))
    names: list[str] = []
    if is_dataclass(x):
        names = [f.name for f in fields(x)]
    elif hasattr(x, "__dict__"):
        names = list(vars(x))
    for cls in type(x).__mro__:
        names += [s for s in getattr(cls, "__slots__", ()) if s not in names]
    out = []
    for n in names:
        v = getattr(x, n, None)
        if n in _SKIP_ATTRS or isinstance(v, (types.FunctionType, types.MethodType, types.BuiltinFunctionType)):
            continue
        out.append((n, _snap(v, seen, depth + 1)))
    return (type(x).__name__, out)


def _same_state(a: MockAutopilot, b: MockAutopilot) -> None:
    assert a.link_statistics() == b.link_statistics()
    sa, sb = _snap(a, set()), _snap(b, set())
    if sa != sb:  # name the first attribute that differs
        for (na, va), (nb, vb) in zip(sa[1], sb[1]):
            assert (na, va) == (nb, vb), f"state differs in {na}"
    assert sa == sb


def _companion(sc):
    from controllers.compiled import compiled_or_python
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference
    from bridge.mavlink import offboard as ofb

    c = sc.controller
    ctrl = compiled_or_python(make_outer_loop(c.name, sc.vehicle, c.outer, sc.rates.controller_hz))
    cfg = ofb.OffboardConfig(interface="actuators", control_rate_hz=sc.rates.controller_hz, duration_s=sc.duration_s,
                             initial_position_m=tuple(sc.initial.position_m), home=sc.sensors.home)
    c = ofb.OffboardCompanion(cfg, ctrl, make_reference(sc.reference), sc.vehicle, 0, None, lean=True)
    return c


def _setpoint(conn: MavlinkConnection, t: int, controls: tuple, target: int = 1) -> bytes:
    return conn.send(m.MAVLink_set_actuator_control_target_message(t, 0, target, 1, list(controls) + [0.0] * 4))


def _command(conn: MavlinkConnection, cmd: int, *p: float) -> bytes:
    args = list(p) + [0.0] * (7 - len(p))
    return conn.send(m.MAVLink_command_long_message(1, 1, cmd, 0, *args))


def _hostile_chunk(k: int, chunk: bytes, other: MavlinkConnection, t: int) -> list[bytes]:
    """The simulator's chunk of event ``k`` (0: as sent)."""
    if k == 1:
        return [b"\x00\x01garbage\xfe\x00" + chunk]
    if k == 2:  # a bad CRC: one payload byte of the second frame flipped
        i = 12 + chunk[1] + 15
        return [chunk[:i] + bytes([chunk[i] ^ 0x40]) + chunk[i + 1:]]
    if k == 3:  # cut in two inside a frame
        return [chunk[:37], chunk[37:]]
    if k == 4:  # a second sender's frame after the step
        return [chunk + other.send(m.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3))]
    if k == 5:  # a non-finite truth: a fifth frame, the first four as always
        nan = float("nan")
        return [chunk, other.send(m.MAVLink_hil_state_quaternion_message(
            t, [nan, 0.0, 0.0, 0.0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))]
    return [chunk]


def _fly(steps: int, plant_bug: bool = False) -> tuple[MockAutopilot, MockAutopilot, Any]:
    """The chain with the compiled autopilot answering; its Python twin fed the same inputs; every output
    compared after every input, the states at every event and at the end."""
    warm_up_compiled_baseline()  # (as the autopilot program does: the compiled mixer the kernel calls)
    sc, step, hil, ap = simulator_and_autopilot(SCENARIO, ["duration_s=3.0"], ["--trusted-sysid", "1"])
    twin = MockAutopilot(ap.config, ap.nominal, now_us=0)
    fp = apf.attach(ap)
    assert fp is not None
    if plant_bug:
        orig = apf.sp_datagram_at

        def buggy(A, data, n):
            size = orig(A, data, n)
            if size and fp.taken_api == 150:
                fp.tx2[20] ^= 1  # one bit of one motor output, once
            return size
        apf.sp_datagram_at = buggy
    comp = _companion(sc)
    stranger = MavlinkConnection(7, 191)  # not a trusted system
    forger = MavlinkConnection(1, 191)  # the companion's ids, its own sequence
    sim2 = MavlinkConnection(2, 51)
    both = (ap, twin)

    def pump(now: int, what: str) -> None:
        """The autopilots' telemetry to the companion, its answers (and the event's datagrams) to both."""
        o = ap.data_to_send(0)
        assert o == twin.data_to_send(0)
        for _r in range(4):
            if o:
                comp.receive_data(o, now)
            out = comp.data_to_send()
            grams = [out] if out else []
            if what == "untrusted":
                grams.insert(0, _setpoint(stranger, ap.t_us, (0.1, 0.0, 0.0, 0.6)))
            elif what == "nan":
                grams.insert(0, _setpoint(forger, ap.t_us, (float("nan"), 0.0, 0.0, 0.6)))
            elif what == "stale":
                grams.insert(0, _setpoint(forger, ap.t_us - step, (0.0, 0.0, 0.0, 0.6)))
            elif what == "interval":
                grams.append(_command(forger, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_SYSTEM_TIME, 3000))
            elif what == "hold":
                grams.append(_command(forger, m.MAV_CMD_DO_SET_MODE, 1, 4, 3))  # AUTO.LOITER
            elif what == "offboard":
                grams.append(_command(forger, m.MAV_CMD_DO_SET_MODE, 1, 6))
            elif what == "disarm":
                grams.append(_command(forger, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))
            elif what == "mute":
                mute[0] = True
            if mute[0]:
                grams = []
            what = ""
            for g in grams:
                for a in both:
                    a.receive_mavlink(g, now, 0)
                assert b"".join(ap._hil_out) == b"".join(twin._hil_out)  # (left queued for the simulator)
            o = ap.data_to_send(0)
            assert o == twin.data_to_send(0)
            if not o and not grams:
                break

    hil.on_connect()
    ap.hil_connected(0)
    twin.hil_connected(0)
    now = 0
    # the events, by step: (chunk event, what the companion's datagram comes with)
    events: dict[int, tuple[int, str]] = {
        E0: (1, ""), E0 + 30: (2, ""), E0 + 60: (3, ""), E0 + 90: (4, ""), E0 + 120: (5, ""),
        E0 + 150: (0, "untrusted"), E0 + 180: (0, "nan"), E0 + 210: (0, "stale"), E0 + 240: (0, "interval"),
        E0 + 270: (0, "hold"), E0 + 275: (0, "offboard"), E0 + 900: (0, "disarm"), E0 + 905: (0, "hold"),
        E0 + 910: (0, "mute")}
    mute = [False]  # from "mute" on, the companion's datagrams are lost: the lockstep wait times out
    try:
        for k in range(steps):
            now += step
            to_sim = ap.data_to_send_hil()
            assert to_sim == twin.data_to_send_hil()
            hil.receive_data(to_sim)
            if hil.ready_to_step():
                hil.step()
            chunk = hil.data_to_send()
            kind, what = events.get(k, (0, ""))
            for c in _hostile_chunk(kind, chunk, sim2, ap._last_hil_t + step) if chunk else []:
                for a in both:
                    a.receive_hil(c, now)
            pump(now, what)
            assert ap.get_timer() == twin.get_timer()
            fire_due_timers((ap, twin, comp), now)
            pump(now, "")
            if k in events or k - 1 in events:
                _same_state(ap, twin)
            if comp.done and not mute[0]:
                break
    finally:
        if plant_bug:
            apf.sp_datagram_at = orig
    _same_state(ap, twin)
    return ap, twin, fp


def test_the_compiled_step_sends_counts_and_becomes_exactly_what_the_python_step_does():
    if not JIT_ENABLED:  # (QUADLINK_NO_JIT=1): the Python path alone
        sc, step, hil, ap = simulator_and_autopilot(SCENARIO, ["duration_s=0.1"])
        assert apf.attach(ap) is None and ap._steady is None
        return
    ap, twin, fp = _fly(2700)
    st = ap.statistics
    # the flight and the events happened: steady steps compiled, the rest handed back
    assert fp.taken_hil > 800 and fp.taken_api > 800, (fp.taken_hil, fp.taken_api)
    assert fp.declined_hil > 100 and fp.declined_api > 10
    assert min(fp.taken_by_state) > 50, fp.taken_by_state  # in flight; on the ground, alone and with the companion
    assert st.companion_timeouts == 1
    assert st.untrusted_dropped >= 1 and st.rejected_non_finite >= 1 and st.disarms == 1
    assert ap.hil.statistics.bad_crc >= 1 and ap.hil.statistics.garbage_bytes > 0
    assert not ap.armed and ap.links[0].streams[m.MAVLINK_MSG_ID_SYSTEM_TIME].interval_us == 3000


def test_a_planted_difference_in_the_kernels_output_is_caught():
    if not JIT_ENABLED:
        return
    try:
        _fly(1700, plant_bug=True)
    except AssertionError:
        return
    raise AssertionError("a flipped output bit went unnoticed")


def test_the_two_blas_products_are_numpys_bit_for_bit_or_the_fast_path_stays_off():
    ok = apf.gemv_orders_match(cases=2000, seed=3)
    assert ok == JIT_ENABLED  # (OpenBLAS on this machine; on another BLAS attach() would leave it off)
