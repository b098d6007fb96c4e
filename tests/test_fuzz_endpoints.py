"""Hostile input, one endpoint at a time: no datagram stops an endpoint or reaches its outputs non-finite.

Specification (issue 8, items 1 and 6). Each endpoint's receive path is fed
thousands of seeded inputs built from the messages it accepts:

- ``valid_v2`` / ``valid_v1``: the messages themselves, MAVLink 2 and 1;
- ``nonfinite``: NaN, +inf and -inf in every float field (every array element)
  of every accepted message (every parameter of every supported command);
- ``extreme_int``: every integer field at its type's minimum and maximum;
- ``random_payload``: random payloads of random length under a correct CRC
  (random field bits, so also random NaN/inf patterns and ids, reach the
  endpoint's own checks);
- ``mutated``: 1-4 payload bytes changed, CRC recomputed;
- ``bad_crc``, ``bitflip`` (anywhere, CRC not fixed), ``truncated``,
  ``oversized`` (a payload longer than the message's, CRC correct),
  ``unknown_id`` (CRC correct for a made-up CRC_EXTRA), ``signed`` (MAVLink 2
  signature block of random bytes), ``random_bytes`` and a few ``flood``
  chunks (repeated ``FE 00``, ``FD``, ``FE 01``; 6-60 KB).

After each input the endpoint must not have raised, and nothing non-finite
may have reached its outputs: the simulator's ``set_actuators`` (the plant),
the mock autopilot's mixers (controllers.px4_mixer) and every
HIL_ACTUATOR_CONTROLS it sends. Afterwards each endpoint still answers: a
COMMAND_LONG gets its ACK, a HIL step still runs, a setpoint still drives the
motors. The counts per category are printed (``pytest -s``) and are in each
assertion message.

The companion (bridge/mavlink/offboard.py) is tested through what it parses
with, ``MavlinkConnection.receive_data``: every decoded message is of its
declared type with its declared field types, a NaN sent is a NaN received
(the companion's own checks see it), and the good frames behind garbage still
decode.

Parser cost per byte of garbage is asserted by operation counts (the
parser's ``candidates`` and ``crc_bytes``), never by wall time.
"""

from __future__ import annotations

import itertools
import math
import random
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from bridge.mavlink import units
from bridge.mavlink.autopilot import FORCE_MAGIC, AutopilotConfig, MockAutopilot
from bridge.mavlink.core import (
    MAVLINK_MSG_ID_ESC_STATUS, MAVLink_esc_status_message, MavlinkConnection, crc_x25, mavlink2 as m,
)
from bridge.mavlink.estimator import EstimatorConfig
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from controllers.px4_mixer import Px4Mixer
from sim.sensors import BaroSample, GpsSample, HomeConfig, ImuSample, MagSample

NONFINITE = (float("nan"), float("inf"), float("-inf"))
INT_RANGES = {
    "uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
    "int64_t": (-2**63, 2**63 - 1),
}
HOME = HomeConfig()
Template = Callable[[], Any]


# ----------------------------------------------------------------------------- input generation
def _fields(msg: Any) -> list[tuple[str, str, int | None]]:
    """(name, type, array index or None) for every scalar slot of a message."""
    out = []
    for name, typ in zip(msg.fieldnames, msg.fieldtypes):
        v = getattr(msg, name)
        if typ == "char":
            continue
        if isinstance(v, (list, tuple)):
            out += [(name, typ, k) for k in range(len(v))]
        else:
            out.append((name, typ, None))
    return out


def _set(msg: Any, name: str, index: int | None, value: Any) -> None:
    if index is None:
        setattr(msg, name, value)
    else:
        v = list(getattr(msg, name))
        v[index] = value
        setattr(msg, name, v)


class Fuzzer:
    """Seeded hostile inputs from valid message templates; counts what it made per category."""

    def __init__(self, seed: int, system_id: int, component_id: int) -> None:
        self.rng = random.Random(seed)
        self.mav = m.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.counts: Counter[str] = Counter()

    def pack(self, msg: Any, v1: bool = False) -> bytes:
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return bytes(msg.pack(self.mav, force_mavlink1=v1))

    def _refit_crc(self, frame: bytearray) -> bytearray:
        """Recompute the CRC of a (possibly mutated) frame for the message its header names."""
        v2 = frame[0] == 0xFD
        hlen, plen = (10 if v2 else 6), frame[1]
        msgid = (frame[7] | frame[8] << 8 | frame[9] << 16) if v2 else frame[5]
        cls = m.mavlink_map.get(msgid)
        extra = cls.crc_extra if cls is not None else self.rng.randrange(256)
        struct.pack_into("<H", frame, hlen + plen, crc_x25(frame[1:hlen + plen], extra))
        return frame

    def _raw_v2(self, msgid: int, payload: bytes, extra: int, signed: bool = False) -> bytes:
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        hdr = bytes((0xFD, len(payload), 1 if signed else 0, 0, self.mav.seq, self.mav.srcSystem,
                     self.mav.srcComponent, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
        body = hdr + payload
        out = body + struct.pack("<H", crc_x25(body[1:], extra))
        return out + (self.rng.randbytes(13) if signed else b"")

    def inputs(self, templates: list[Template], n_random: int = 1500) -> Iterator[tuple[str, bytes]]:
        """Every category of the module text, shuffled with the seed.

        Frames are packed when they are handed out (templates read the endpoint's state then, e.g.
        the simulator's current time), so a seeded plan stays meaningful however long the run is.
        """
        rng = self.rng
        plan: list[tuple[str, Callable[[], bytes]]] = []
        for t_index, make in enumerate(templates):
            msg = make()
            versions = (False, True) if msg.id <= 255 else (False,)
            for v1 in versions:
                plan.append(("valid_v1" if v1 else "valid_v2", lambda make=make, v1=v1: self.pack(make(), v1)))
                for name, typ, k in _fields(msg):
                    if typ in ("float", "double"):
                        values: tuple = NONFINITE
                        cat = "nonfinite"
                    elif not v1:
                        values, cat = INT_RANGES[typ], "extreme_int"
                    else:
                        continue
                    for x in values:
                        def one(make: Template = make, name: str = name, k: int | None = k, x: Any = x,
                                v1: bool = v1) -> bytes:
                            mm = make()
                            _set(mm, name, k, x)
                            return self.pack(mm, v1)
                        plan.append((cat, one))
        for _ in range(n_random):
            kind = rng.randrange(9)
            plan.append((("random_payload", "mutated", "bad_crc", "bitflip", "truncated", "oversized",
                          "unknown_id", "signed", "random_bytes")[kind],
                         lambda kind=kind, make=rng.choice(templates): self._random(kind, make)))
        for pat in (b"\xfe\x00", b"\xfd", b"\xfe\x01", b"\xfd\x01\x00"):
            n = rng.choice((6_000, 60_000))
            plan.append(("flood", lambda pat=pat, n=n: (pat * (n // len(pat) + 1))[:n]))
        rng.shuffle(plan)
        for cat, make_bytes in plan:
            self.counts[cat] += 1
            yield cat, make_bytes()

    def _random(self, kind: int, make: Template) -> bytes:
        rng = self.rng
        msg = make()
        cls = m.mavlink_map[msg.id]
        base = bytearray(self.pack(msg, v1=msg.id <= 255 and rng.random() < 0.3))
        hlen = 10 if base[0] == 0xFD else 6
        if kind == 0:  # random payload, correct CRC
            return self._raw_v2(msg.id, rng.randbytes(rng.randrange(1, cls.unpacker.size + 1)), cls.crc_extra)
        if kind == 1:  # payload bytes changed, CRC recomputed
            for _ in range(rng.randrange(1, 5)):
                base[hlen + rng.randrange(base[1])] = rng.randrange(256)
            return bytes(self._refit_crc(base))
        if kind == 2:
            base[-1 - rng.randrange(2)] ^= rng.randrange(1, 256)
            return bytes(base)
        if kind == 3:
            bit = rng.randrange(len(base) * 8)
            base[bit // 8] ^= 1 << (bit % 8)
            return bytes(base)
        if kind == 4:
            return bytes(base[:rng.randrange(1, len(base))])
        if kind == 5:  # longer than the message, correct CRC
            n = min(255, cls.unpacker.size + 1 + rng.randrange(64))
            return self._raw_v2(msg.id, rng.randbytes(n), cls.crc_extra) if n > cls.unpacker.size else bytes(base)
        if kind == 6:
            mid = rng.randrange(1 << 24)
            while mid in m.mavlink_map:
                mid = rng.randrange(1 << 24)
            return self._raw_v2(mid, rng.randbytes(rng.randrange(1, 64)), rng.randrange(256))
        if kind == 7:
            return self._raw_v2(msg.id, rng.randbytes(rng.randrange(1, cls.unpacker.size + 1)), cls.crc_extra,
                                signed=True)
        return rng.randbytes(rng.randrange(1, 512))


def _report(name: str, counts: Counter[str], extra: dict[str, Any]) -> dict[str, Any]:
    summary = {"endpoint": name, "inputs": sum(counts.values()), **dict(sorted(counts.items())), **extra}
    print(f"\nfuzz {name}: {summary}")
    return summary


def _finite(values: Any) -> bool:
    return all(math.isfinite(float(v)) for v in values)


# ----------------------------------------------------------------------------- simulator (HIL core)
class PlantStub:
    """The Simulator API the HIL core drives; every actuator command it is given is checked."""

    physics_period_us = 1000

    def __init__(self) -> None:
        self.t_us = 0
        self._prev = 0
        self.calls = 0
        self.bad: list[list[float]] = []
        self.truth = SimpleNamespace(
            position_m=np.zeros(3), velocity_m_s=np.zeros(3), quaternion=np.array([1.0, 0, 0, 0]),
            body_rates_rad_s=np.zeros(3), acceleration_m_s2=np.zeros(3), wind_velocity_m_s=np.zeros(3),
            rotor_speed_rad_s=np.full(4, 300.0), motor_voltage_V=np.full(4, 6.0),
            motor_current_A=np.full(4, 2.0), current_saturated=np.zeros(4, dtype=bool), battery_voltage_V=11.1,
            battery_current_A=5.0, crashed=False)

    def set_actuators(self, u: Any, armed: bool = True) -> None:
        self.calls += 1
        u = [float(x) for x in u]
        if not all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in u):
            self.bad.append(u)

    def advance(self, us: int) -> None:
        self._prev, self.t_us = self.t_us, self.t_us + us

    def sensor_samples(self) -> list:
        t, p = self.t_us, self._prev
        out: list = [ImuSample(t, np.array([0.1, 0.2, 9.81]), np.array([0.01, 0.02, 0.03]))]
        if t // 10_000 > p // 10_000:
            out.append(MagSample(t, np.array([0.2, 0.0, -0.4])))
        if t // 20_000 > p // 20_000:
            out.append(BaroSample(t, 95_000.0, 12.5, 540.0))
        if t // 100_000 > p // 100_000:
            out.append(GpsSample(t, 47.4, 8.5, 500.0, np.array([1.0, 2.0, -0.5]), 0.3, 0.4, 3, 12))
        return out


def test_the_simulators_hil_endpoint_survives_hostile_autopilot_bytes() -> None:
    plant = PlantStub()
    core = HilSimulatorCore(plant, HilConfig(), home=HOME)
    ap = MavlinkConnection(1, 1)  # a well-behaved autopilot, interleaved with the fuzz
    decoded = MavlinkConnection(9, 9)  # what the core sends
    last_t = [0]

    def answer() -> None:
        decoded.receive_data(core.data_to_send())
        for msg in decoded.events():
            if msg.get_type() == "HIL_SENSOR":
                last_t[0] = msg.time_usec

    def actuators(t: int, u: float = 0.4) -> Any:
        return m.MAVLink_hil_actuator_controls_message(t, [u] * 4 + [0.0] * 12, 129, 1)

    templates: list[Template] = [
        lambda: actuators(last_t[0]),
        lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 129, 0, 4, 3),
        lambda: m.MAVLink_command_long_message(1, 51, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               float(m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION), 4000.0, 0, 0, 0, 0, 0),
        lambda: m.MAVLink_command_long_message(1, 51, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                               float(MAVLINK_MSG_ID_ESC_STATUS), 0, 0, 0, 0, 0, 0),
        lambda: m.MAVLink_command_long_message(1, 51, m.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0),
    ]
    fz = Fuzzer(seed=8, system_id=1, component_id=1)
    core.receive_data(ap.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 129, 0, 4, 3)))
    t0 = time.perf_counter()
    steps = 0
    for i, (cat, data) in enumerate(fz.inputs(templates, n_random=3000)):
        try:
            core.receive_data(data)
            if i % 4 == 0:  # the real autopilot answers the newest sensor: lockstep goes on
                core.receive_data(ap.send(actuators(last_t[0], 0.3)))
            if core.ready_to_step():
                core.step()
                steps += 1
            answer()
        except Exception as e:  # pragma: no cover - the failure report
            raise AssertionError(f"input {i} ({cat}) raised {e!r}: {data[:80].hex()}") from e
    elapsed = time.perf_counter() - t0
    # still stepping and still answering
    before = core.statistics.steps
    core.receive_data(ap.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 129, 0, 4, 3)))
    core.receive_data(bytes(300))  # flush a frame start the fuzz left half-way
    core.receive_data(ap.send(actuators(last_t[0], 0.5)))
    assert core.ready_to_step(), core.waiting_for
    core.step()
    core.receive_data(ap.send(m.MAVLink_command_long_message(1, 51, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                             float(m.MAVLINK_MSG_ID_ODOMETRY), 4000.0, 0, 0, 0, 0, 0)))
    decoded.receive_data(core.data_to_send())
    tail = list(decoded.events())
    link, hil = core.conn.statistics, core.statistics
    summary = _report("simulator", fz.counts, {
        "steps": steps, "plant_calls": plant.calls, "nan_controls": hil.nan_controls,
        "clamped_controls": hil.clamped_controls, "commands_denied": hil.commands_denied,
        "link_bad_crc": link.bad_crc, "link_bad_length": link.bad_length, "link_unknown_id": link.unknown_id,
        "link_frames_in": link.frames_in, "seconds": round(elapsed, 2)})
    assert sum(fz.counts.values()) >= 3000, summary
    assert not plant.bad, (plant.bad[:3], summary)
    assert core.statistics.steps == before + 1 and steps > 500, summary
    assert any(x.get_type() == "HIL_SENSOR" and x.time_usec == plant.t_us for x in tail), summary
    acks = [x for x in tail if x.get_type() == "COMMAND_ACK"]
    assert acks and acks[-1].command == m.MAV_CMD_SET_MESSAGE_INTERVAL and acks[-1].result == 0, summary
    assert hil.nan_controls > 0 and hil.commands_denied > 0 and link.bad_crc > 0, summary


# ----------------------------------------------------------------------------- mock autopilot
class MixerWatch:
    """Wraps controllers.px4_mixer.Px4Mixer.mix_with_status: counts calls and non-finite inputs/outputs."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls = 0
        self.bad: list[tuple] = []
        orig = Px4Mixer.mix_with_status

        def watched(mixer: Px4Mixer, roll: float, pitch: float, yaw: float, thrust: float) -> Any:
            self.calls += 1
            out = orig(mixer, roll, pitch, yaw, thrust)
            if not (_finite((roll, pitch, yaw, thrust)) and _finite(out[0])):
                self.bad.append((roll, pitch, yaw, thrust))
            return out

        monkeypatch.setattr(Px4Mixer, "mix_with_status", watched)


class AutopilotBench:
    """The mock with a scripted simulator on HIL and a companion on API link 0, outputs checked."""

    def __init__(self, estimator: str = "groundtruth") -> None:
        cfg = AutopilotConfig(params=(("COM_DISARM_PRFLT", 0.0), ("COM_DISARM_LAND", 0.0)),
                              estimator=EstimatorConfig(kind=estimator))
        self.ap = MockAutopilot(cfg, now_us=0)
        self.now, self.T = 0, 0
        self.sim = MavlinkConnection(1, 51)
        self.companion = MavlinkConnection(1, 191)
        self.hil_in = MavlinkConnection(9, 9)
        self.api_in = MavlinkConnection(9, 9)
        self.actuator_messages = 0
        self.last_actuator_t = -1
        self.bad_outputs: list[list[float]] = []
        self.acks: list[Any] = []
        self.ap.hil_connected(0)
        self.drain()

    def sensor_bytes(self, T: int) -> bytes:
        lat, lon, alt = units.local_to_geodetic([0.0, 0.0, 0.0], HOME)
        b = self.sim.send(m.MAVLink_hil_sensor_message(T, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.215, 0.01, 0.43,
                                                       955.0, 0.0, alt, 20.0, 7167, 0))
        b += self.sim.send(m.MAVLink_hil_gps_message(T, 3, units.deg_to_degE7(lat), units.deg_to_degE7(lon),
                                                     units.m_to_mm(alt), 30, 40, 0, 0, 0, 0, 0, 12, 0, 0))
        b += self.sim.send(m.MAVLink_hil_state_quaternion_message(
            T, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, units.deg_to_degE7(lat), units.deg_to_degE7(lon),
            units.m_to_mm(alt), 0, 0, 0, 0, 0, 0, 0, -1000))
        return b

    def step(self) -> None:
        # a hostile HIL_SENSOR may have moved the mock's clock ahead (within MAX_HIL_JUMP_US): the
        # simulator's next sensor follows it, else every step would be out of order for a while
        self.T = max(self.T, self.ap._last_hil_t) + 4000
        self.now += 4000
        self.ap.receive_hil(self.sensor_bytes(self.T), self.now)
        self.timers()
        self.drain()

    def timers(self) -> None:
        t = self.ap.get_timer()
        if t is not None and t <= self.now:
            self.ap.handle_timer(self.now)

    def drain(self) -> None:
        self.hil_in.receive_data(self.ap.data_to_send_hil())
        for msg in self.hil_in.events():
            if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.actuator_messages += 1
                self.last_actuator_t = msg.time_usec
                u = [float(x) for x in msg.controls[:4]]
                if not all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in u):
                    self.bad_outputs.append(u)
        self.api_in.receive_data(self.ap.data_to_send(0))
        self.acks += [x for x in self.api_in.events() if x.get_type() == "COMMAND_ACK"]
        if not _finite(self.ap.motor_outputs):
            self.bad_outputs.append(list(self.ap.motor_outputs))

    def send(self, msg: Any) -> None:
        self.ap.receive_mavlink(self.companion.send(msg), self.now, 0)
        self.drain()

    def setpoint(self, thrust: float = 0.5) -> None:
        self.send(m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, thrust, 0, 0, 0, 0]))

    def engage(self) -> None:
        """Armed in OFFBOARD again after whatever the fuzz did (forced arm: the fuzz may keep it flying)."""
        if not self.ap.armed:
            self.send(m.MAVLink_command_long_message(1, 1, 400, 0, 1.0, float(FORCE_MAGIC), 0, 0, 0, 0, 0))
        if self.ap.mode != "OFFBOARD":
            self.send(m.MAVLink_command_long_message(1, 1, 176, 0, 1.0, 6.0, 0.0, 0, 0, 0, 0))


def _api_templates() -> list[Template]:
    """Every message the mock takes on an API link, commands with valid parameters."""
    cl, ci = m.MAVLink_command_long_message, m.MAVLink_command_int_message
    commands = [
        (400, (1.0, 0.0)), (400, (0.0, float(FORCE_MAGIC))), (176, (1.0, 6.0, 0.0)), (176, (1.0, 4.0, 3.0)),
        (22, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 500.0)), (21, ()), (511, (32.0, 20000.0)), (510, (32.0,)),
        (512, (148.0,)), (520, (1.0,)), (410, ()), (183, (1.0, 1500.0)),
    ]
    out: list[Template] = []
    for cmd, p in commands:
        pp = list(p) + [0.0] * (7 - len(p))
        out.append(lambda cmd=cmd, pp=pp: cl(1, 1, cmd, 0, *pp))
        out.append(lambda cmd=cmd, pp=pp: ci(1, 1, m.MAV_FRAME_GLOBAL, cmd, 0, 0, *pp[:4], 0, 0, pp[6]))
    out += [
        lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
        lambda: m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.01, -0.02, 0.0, 0.5, 0, 0, 0, 0]),
        lambda: m.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.1, 0.05, 0.5),
        lambda: m.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0.99, 0.1, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5),
        lambda: m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b0000_1111_1100_0000,
                                                                1.0, 2.0, -1.5, 0.1, 0.0, -0.1, 0, 0, 0, 0.3, 0),
        lambda: m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b0000_1101_1111_1000,
                                                                0.5, 0.5, -1.0, 0, 0, 0, 0, 0, 0, 0, 0),
        lambda: m.MAVLink_param_request_list_message(1, 1),
        lambda: m.MAVLink_param_request_read_message(1, 1, b"MPC_XY_P", -1),
        lambda: m.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 0.95, m.MAV_PARAM_TYPE_REAL32),
        lambda: m.MAVLink_set_mode_message(1, 1, (6 << 16)),
        lambda: m.MAVLink_timesync_message(0, 123456789),
    ]
    return out


def _hil_templates(b: AutopilotBench) -> list[Template]:
    """Every message the mock takes from the simulator, at the simulator's current time."""
    lat, lon, alt = units.local_to_geodetic([0.0, 0.0, 0.0], HOME)
    la, lo, al = units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt)
    nan21 = [float("nan")] + [0.0] * 20
    return [
        lambda: m.MAVLink_hil_sensor_message(b.T + 4000, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4,
                                             955.0, 0.0, alt, 20.0, 7167, 0),
        lambda: m.MAVLink_hil_state_quaternion_message(b.T, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, la, lo, al,
                                                       0, 0, 0, 0, 0, 0, 0, -1000),
        lambda: m.MAVLink_hil_gps_message(b.T, 3, la, lo, al, 30, 40, 0, 0, 0, 0, 0, 12, 0, 0),
        lambda: m.MAVLink_odometry_message(b.T, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, 0.0, 0.0, 0.0,
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nan21, nan21,
                                           0, m.MAV_ESTIMATOR_TYPE_MOCAP, 100),
        lambda: MAVLink_esc_status_message(0, b.T, [3000] * 4, [6.0] * 4, [2.0] * 4),
        lambda: m.MAVLink_battery_status_message(0, 0, 1, 32767, [11100] + [65535] * 9, 500, -1, -1, 80),
        lambda: m.MAVLink_command_long_message(1, 1, 511, 0, 115.0, 4000.0, 0, 0, 0, 0, 0),
        lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_GENERIC, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
    ]


def _fuzz_autopilot(monkeypatch: pytest.MonkeyPatch, estimator: str, seed: int, n_random: int) -> dict[str, Any]:
    watch = MixerWatch(monkeypatch)
    b = AutopilotBench(estimator)
    for _ in range(300):  # a valid setpoint stream for > 1 s: OFFBOARD is available
        b.setpoint()
        b.step()
    b.engage()
    assert b.ap.armed and b.ap.mode == "OFFBOARD"
    api = Fuzzer(seed, system_id=1, component_id=191)
    hil = Fuzzer(seed + 1, system_id=1, component_id=51)
    # first the API link while flying (a companion or GCS gone bad), then the HIL link (a simulator gone
    # bad: its clock jumps restart sessions, so the vehicle is disarmed more often there)
    streams = itertools.chain((("api", x) for x in api.inputs(_api_templates(), n_random)),
                              (("hil", x) for x in hil.inputs(_hil_templates(b), n_random // 2)))
    t0 = time.perf_counter()
    engaged_steps = Counter()
    for i, (link, (cat, data)) in enumerate(streams):
        try:
            if link == "api":
                b.ap.receive_mavlink(data, b.now, 0)
            else:
                b.ap.receive_hil(data, b.now)
            b.drain()
            if i % 3 == 0:
                b.setpoint()
                b.step()
                engaged_steps[link] += b.ap.armed and b.ap.mode == "OFFBOARD"
                engaged_steps[link + "_of"] += 1
            if i % 5 == 0:
                b.engage()
        except Exception as e:  # pragma: no cover - the failure report
            raise AssertionError(f"input {i} on {link} ({cat}) raised {e!r}: {data[:80].hex()}") from e
    elapsed = time.perf_counter() - t0
    # still answering and still flying on valid setpoints
    b.ap.receive_hil(bytes(300), b.now)  # flush a frame start the fuzz left half-way on the HIL stream
    n_acks = len(b.acks)
    b.send(m.MAVLink_command_long_message(1, 1, 512, 0, float(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0, 0, 0, 0, 0, 0))
    assert [a.result for a in b.acks[n_acks:]] == [m.MAV_RESULT_ACCEPTED]
    for _ in range(300):
        b.setpoint(0.5)
        b.step()
    b.engage()
    before = b.actuator_messages
    for _ in range(10):
        b.setpoint(0.5)
        b.step()
    st = b.ap.statistics
    summary = _report(f"autopilot ({estimator})", api.counts + hil.counts, {
        "api_inputs": sum(api.counts.values()), "hil_inputs": sum(hil.counts.values()),
        "offboard_steps_api_phase": f"{engaged_steps['api']}/{engaged_steps['api_of']}",
        "offboard_steps_hil_phase": f"{engaged_steps['hil']}/{engaged_steps['hil_of']}",
        "actuator_messages": b.actuator_messages, "mixer_calls": watch.calls,
        **{k: getattr(st, k) for k in ("rejected_non_finite", "rejected_out_of_range", "commands_denied",
                                       "setpoints_rejected", "oversized_datagrams", "controller_resets",
                                       "estimator_resets")},
        "seconds": round(elapsed, 2)})
    assert not b.bad_outputs, (b.bad_outputs[:3], summary)
    assert not watch.bad, (watch.bad[:3], summary)
    assert b.actuator_messages >= before + 9 and b.last_actuator_t >= b.T - 4000, summary  # one per step
    assert b.ap.armed and b.ap.mode == "OFFBOARD" and b.ap.motor_outputs.min() > 0.1, summary
    assert st.rejected_non_finite > 0 and st.commands_denied > 0 and watch.calls > 500, summary
    assert engaged_steps["api"] > engaged_steps["api_of"] // 2, summary  # the fuzz met the flying mixer paths
    return summary


def test_the_mock_autopilot_survives_hostile_bytes_on_its_api_and_hil_links(monkeypatch: pytest.MonkeyPatch) -> None:
    summary = _fuzz_autopilot(monkeypatch, "groundtruth", seed=8, n_random=1600)
    assert summary["inputs"] >= 3000, summary


def test_the_complementary_estimator_survives_hostile_simulator_bytes(monkeypatch: pytest.MonkeyPatch) -> None:
    summary = _fuzz_autopilot(monkeypatch, "complementary", seed=9, n_random=400)
    assert summary["inputs"] >= 1000, summary


# ----------------------------------------------------------------------------- boundary rules (one each)
def test_a_command_with_a_non_finite_parameter_it_uses_is_denied_and_counted() -> None:
    b = AutopilotBench()
    cases = [(400, (math.nan, 0.0)), (400, (1.0, math.inf)), (400, (1.0, -math.inf)), (176, (1.0, math.nan, 0.0)),
             (176, (1.0, 6.0, -math.inf)),
             (176, (1e9, 6.0, 0.0)), (511, (32.0, math.inf)), (511, (32.0, 1e12)), (22, (0, 0, 0, 0, 0, 0, math.inf))]
    for cmd, p in cases:
        pp = list(p) + [0.0] * (7 - len(p))
        for msg in (m.MAVLink_command_long_message(1, 1, cmd, 0, *pp),
                    m.MAVLink_command_int_message(1, 1, 0, cmd, 0, 0, *pp[:4], 0, 0, pp[6])):
            n = len(b.acks)
            b.send(msg)
            assert [(a.command, a.result) for a in b.acks[n:]] == [(cmd, m.MAV_RESULT_DENIED)], (cmd, p)
    assert b.ap.statistics.commands_denied == 2 * len(cases) and not b.ap.armed
    # an optional parameter left out as NaN (as MAVSDK sends it) is "not set", not an error
    n = len(b.acks)
    b.send(m.MAVLink_command_long_message(1, 1, 400, 0, 1.0, *[math.nan] * 6))
    assert [a.result for a in b.acks[n:]] == [m.MAV_RESULT_TEMPORARILY_REJECTED]  # pre-arm checks, not forced
    b.send(m.MAVLink_command_long_message(1, 1, 22, 0, *[math.nan] * 7))  # takeoff to the default altitude
    assert b.acks[-1].result != m.MAV_RESULT_DENIED and b.ap.statistics.commands_denied == 2 * len(cases)


def test_a_hil_peer_asking_an_infinite_interval_is_denied() -> None:
    plant = PlantStub()
    core = HilSimulatorCore(plant, HilConfig())
    ap, out = MavlinkConnection(1, 1), MavlinkConnection(9, 9)
    for p2 in (math.inf, math.nan, -math.inf, 1e12):
        core.receive_data(ap.send(m.MAVLink_command_long_message(1, 51, 511, 0, 115.0, p2, 0, 0, 0, 0, 0)))
    out.receive_data(core.data_to_send())
    assert [a.result for a in out.events()] == [m.MAV_RESULT_DENIED] * 4
    assert core.statistics.commands_denied == 4


def test_non_finite_setpoints_are_dropped_so_the_last_one_holds_and_the_stream_times_out() -> None:
    b = AutopilotBench()
    for _ in range(300):
        b.setpoint(0.5)
        b.step()
    b.engage()
    b.step()
    held = b.ap.motor_outputs
    assert held.min() > 0.1
    nan = math.nan
    bad = [m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, nan, 0, 0, 0, 0]),
           m.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1.0, 0, 0, 0], nan, 0.0, 0.0, 0.5),
           m.MAVLink_set_attitude_target_message(0, 1, 1, 0, [nan, 0, 0, 0], 0.0, 0.0, 0.0, 0.5),
           m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b1101_1111_1000,
                                                           nan, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)]
    rejected = b.ap.statistics.rejected_non_finite
    for k in range(150):  # 0.6 s of NaN setpoints only: > COM_OF_LOSS_T (0.5 s)
        b.send(bad[k % len(bad)])
        b.step()
        if k < 100:
            assert np.array_equal(b.ap.motor_outputs, held)  # the last valid setpoint holds
    assert b.ap.statistics.rejected_non_finite == rejected + 150
    assert b.ap.mode == "HOLD" and b.ap.failsafe and not b.bad_outputs  # the offboard timeout took over
    # ignored fields may be anything (type_mask): a position setpoint with NaN velocity is taken
    b.send(m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b1101_1111_1000,
                                                           0.0, 0.0, -1.0, nan, nan, nan, nan, nan, nan, nan, nan))
    assert b.ap.statistics.rejected_non_finite == rejected + 150 and b.ap._setpoint.kind == "position"


def test_a_controller_whose_state_goes_non_finite_is_reset_and_the_vehicle_fails_safe() -> None:
    b = AutopilotBench()
    for _ in range(300):
        b.send(m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 0b1101_1111_1000,
                                                               0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0))
        b.step()
    b.engage()
    b.step()
    pid = b.ap.flight.pid()
    pid._vel_int[:] = np.nan  # what a NaN setpoint did before it was rejected at the boundary
    b.step()
    st = b.ap.statistics
    assert st.controller_resets == 1 and b.ap.failsafe and b.ap.mode == "HOLD"
    assert not b.bad_outputs and _finite(b.ap.motor_outputs)
    for _ in range(50):
        b.step()
    assert st.controller_resets == 1 and _finite(b.ap.flight.pid()._vel_int) and b.ap.motor_outputs.max() > 0


def test_an_oversized_datagram_is_dropped_whole_and_a_cut_off_frame_holds_nothing_back() -> None:
    b = AutopilotBench()
    hb = b.companion.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
    b.ap.receive_mavlink(hb * 400, b.now, 0)  # 8.4 KB > max_datagram_bytes
    assert b.ap.statistics.oversized_datagrams == 1 and not b.ap.links[0].peers
    n = len(b.acks)
    b.ap.receive_mavlink(b"\xfe\xff", b.now, 0)  # a hostile tail: a frame start claiming 263 bytes
    b.send(m.MAVLink_command_long_message(1, 1, 512, 0, 148.0, 0, 0, 0, 0, 0, 0))
    assert [a.result for a in b.acks[n:]] == [m.MAV_RESULT_ACCEPTED]  # answered at once, not held back


# ----------------------------------------------------------------------------- companion receive path
def _companion_templates() -> list[Template]:
    cov = [0.0] * 21  # (finite here, so that each NaN/inf input carries exactly one)
    return [
        lambda: m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4, 3),
        lambda: m.MAVLink_odometry_message(123_456, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, 1.0, 2.0, -3.0,
                                           [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.01, 0.02, 0.03, cov, cov,
                                           0, 1, 100),
        lambda: m.MAVLink_command_ack_message(400, 0, 0, 0, 1, 191),
        lambda: MAVLink_esc_status_message(0, 123_456, [5000, 5001, 5002, 5003], [6.0] * 4, [2.0] * 4),
        lambda: m.MAVLink_extended_sys_state_message(0, m.MAV_LANDED_STATE_ON_GROUND),
        lambda: m.MAVLink_sys_status_message(1, 1, 1, 0, 11100, 500, 80, 0, 0, 0, 0, 0, 0),
        lambda: m.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0),
        lambda: m.MAVLink_timesync_message(5, 7),
        lambda: m.MAVLink_statustext_message(6, b"Armed by external command", 0, 0),
    ]


def test_the_companions_receive_path_decodes_hostile_bytes_into_typed_messages_or_nothing() -> None:
    conn = MavlinkConnection(1, 191)  # as bridge.mavlink.offboard.OffboardCompanion builds its link
    probe = MavlinkConnection(1, 191)  # each NaN/inf frame alone: it must arrive as sent
    fz = Fuzzer(seed=10, system_id=1, component_id=1)
    expected_types = {"float": float, "double": float}
    sent_valid = decoded = nonfinite_seen = 0
    t0 = time.perf_counter()
    templates = _companion_templates()
    for i, (cat, data) in enumerate(fz.inputs(templates, n_random=2800)):
        try:
            conn.receive_data(data)
            msgs = list(conn.events())
        except Exception as e:  # pragma: no cover - the failure report
            raise AssertionError(f"input {i} ({cat}) raised {e!r}: {data[:80].hex()}") from e
        sent_valid += cat.startswith("valid") or cat in ("nonfinite", "extreme_int")
        decoded += len(msgs)
        if cat == "nonfinite":
            probe.reset()
            probe.receive_data(data)
            alone = list(probe.events())
            assert len(alone) == 1, (cat, data.hex())
            bad = [name for name, typ in zip(alone[0].fieldnames, alone[0].fieldtypes) if typ in expected_types
                   and not _finite(getattr(alone[0], name) if isinstance(getattr(alone[0], name), (list, tuple))
                                   else [getattr(alone[0], name)])]
            nonfinite_seen += len(bad) == 1
        assert conn.pending_bytes <= 280
        for msg in msgs:
            cls = m.mavlink_map[msg.get_msgId()]
            assert type(msg) is cls
            for name, typ in zip(msg.fieldnames, msg.fieldtypes):
                v = getattr(msg, name)
                want = expected_types.get(typ, bytes if typ == "char" else int)
                vals = v if isinstance(v, (list, tuple)) and typ != "char" else [v]
                if typ == "char":
                    assert isinstance(v, (str, bytes)), (name, v)
                else:
                    assert all(isinstance(x, want) for x in vals), (msg.get_type(), name, vals)
    elapsed = time.perf_counter() - t0
    conn.receive_data(bytes(300))
    decoded += len(list(conn.events()))
    # still decoding, exactly
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    conn.receive_data(templates[1]().pack(mav) + templates[0]().pack(mav, force_mavlink1=True))
    odo, hb = list(conn.events())
    st = conn.statistics
    summary = _report("companion (receive path)", fz.counts, {
        "decoded": decoded, "valid_sent": sent_valid, "nonfinite_delivered_as_sent": nonfinite_seen,
        "link_bad_crc": st.bad_crc, "link_bad_length": st.bad_length, "link_unknown_id": st.unknown_id,
        "link_garbage_bytes": st.garbage_bytes, "seconds": round(elapsed, 2)})
    assert sum(fz.counts.values()) >= 3000, summary
    assert decoded >= sent_valid, summary  # every good frame decodes, whatever came before it
    assert nonfinite_seen == fz.counts["nonfinite"], summary  # a NaN sent is a NaN the companion sees
    assert (odo.get_type(), odo.x, odo.z, hb.get_type(), hb.autopilot) == ("ODOMETRY", 1.0, -3.0, "HEARTBEAT", 12)


# ----------------------------------------------------------------------------- parser cost
GARBAGE = {
    "FE 00 (the reported flood)": b"\xfe\x00",
    "FD 00": b"\xfd\x00",
    "FD": b"\xfd",
    "FE (v1 starts everywhere)": b"\xfe",
    "FE 01 (CRC checked every 2 bytes)": b"\xfe\x01",
    "FD 01 00": b"\xfd\x01\x00",
}


def _work(data: bytes, datagram: bool = False) -> tuple[int, int]:
    c = MavlinkConnection(1, 1)
    if datagram:
        c.receive_datagram(data)
    else:
        c.receive_data(data)
    assert c.statistics.frames_in == 0
    return c.statistics.candidates, c.statistics.crc_bytes


def test_parser_work_per_byte_of_garbage_is_bounded_and_linear() -> None:
    """Operation counts, not time: one frame-start check per byte at most, at most 263 CRC bytes per
    check, 10x the garbage costs 10x (never more); the reported flood costs no check at all."""
    rng = random.Random(5)
    cases = {**GARBAGE, "random": None}
    rows = {}
    for name, pat in cases.items():
        def make(n: int) -> bytes:
            return rng.randbytes(n) if pat is None else (pat * (n // len(pat) + 1))[:n]
        small, big = make(6_000), make(60_000)
        (c6, b6), (c60, b60) = _work(small), _work(big)
        cd, bd = _work(big, datagram=True)
        rows[name] = {"candidates_per_byte": round(c60 / 60_000, 3), "crc_bytes_per_byte": round(b60 / 60_000, 3)}
        assert c60 <= 60_000 and b60 <= 263 * c60, (name, c60, b60)
        assert c60 <= 10 * (c6 + 300) and b60 <= 10 * (b6 + 300 * 263), (name, c6, c60, b6, b60)
        assert cd <= 60_000 and bd <= 263 * cd + 263 * 263, (name, cd, bd)
    print("\nparser work per byte of garbage:", rows)
    assert rows["FE 00 (the reported flood)"] == {"candidates_per_byte": 0.0, "crc_bytes_per_byte": 0.0}, rows
    assert rows["FD 00"]["candidates_per_byte"] == 0.0 and rows["FD"]["candidates_per_byte"] == 0.0, rows
    assert rows["random"]["candidates_per_byte"] < 0.01, rows


def test_good_frames_after_a_flood_still_decode() -> None:
    c = MavlinkConnection(1, 1)
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    for pat in GARBAGE.values():
        c.receive_data((pat * 30_000)[:60_000] + bytes(300) + hb.pack(mav))
    assert [x.get_type() for x in c.events()] == ["HEARTBEAT"] * len(GARBAGE)


def test_a_stream_message_that_cannot_be_packed_is_skipped_and_counted_not_fatal() -> None:
    """A finite estimate beyond float32 (3e38 m/s rotated grows past it) cannot go into ODOMETRY's float
    fields: the mock skips that message, counts it, and keeps serving the other streams."""
    bench = AutopilotBench()
    ap = bench.ap
    for _ in range(5):
        bench.step()
    ap._odometry_values = lambda: (1e39,) * 13  # what struct.pack("<f") cannot hold
    for ln in ap.links:
        for s in ln.streams.values():
            s.once = True
    ap._emit_streams(bench.T)  # would raise OverflowError before
    assert ap.statistics.streams_unpackable >= 1
