"""Security of the links (issue 8, item 7, and item 5's "one HIL peer at a time").

Specification:

- MAVLink 2 signing (bridge/mavlink/core.py, https://mavlink.io/en/guide/message_signing.html):
  a signed link takes frames signed with its key and drops, and counts, unsigned
  frames (``unsigned_rejected``), frames signed with another key or altered
  (``bad_signature``) and replays (``replayed``: a timestamp not newer than its
  stream's last, or a new stream more than one minute behind ours). Timestamps
  are 10 us units since 2015-01-01, monotonic per message. pymavlink's own
  signature check accepts what we sign. The key comes from a file or
  ``QUADLINK_SIGNING_KEY``, and never shows in a repr, an error or a statistic.
- The companion and the mock autopilot fly signed, through the in-process
  chain; a companion with another key never finds the autopilot.
- The mock autopilot answers its configured peer only: a stray sender on
  loopback neither diverts its telemetry nor gets an answer (``foreign_datagrams``).
- State-changing commands are taken only from trusted system ids: others get
  COMMAND_ACK DENIED (arm, even forced) or are dropped (setpoints, PARAM_SET),
  and are counted.
- One HIL peer at a time: a second client is refused and counted while one is
  active; after the active one leaves, the next is accepted only once the
  vehicle is on the ground with its ESCs disarmed; a client that closes and
  reconnects at once (a restarting PX4) is accepted, not refused.
- Loopback by default everywhere; another address prints a warning.

Network tests use 127.0.0.1 only, are bounded in time and close every socket.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bridge.mavlink.autopilot import FORCE_MAGIC, AutopilotConfig, MockAutopilot
from bridge.mavlink.core import (
    SIGNING_EPOCH_UNIX_S, SIGNING_KEY_ENV, SIGNING_NEW_STREAM_WINDOW, MavlinkConnection, SigningConfig, SigningKey,
    SigningKeyError, load_signing_key, mavlink2 as m, signing_timestamp,
)
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.offboard import OffboardCompanion, OffboardConfig
from bridge.mavlink.sim_server import serve_hil
from bridge.mavlink.transport import TcpServer, exposure_warning, is_loopback, parse_endpoint
from _sans_io_chain import fire_due_timers

KEY = SigningKey(bytes(range(1, 33)))
OTHER_KEY = SigningKey(bytes(range(101, 133)))
T0 = 300_000_000_000  # a signing timestamp (10 us units since 2015): 2024-07
TIMEOUT_S = 10.0


def heartbeat():
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)


def signed(sysid: int = 1, compid: int = 191, key: SigningKey = KEY, ts: int = T0, link_id: int = 0):
    return MavlinkConnection(sysid, compid, signing=SigningConfig(key, link_id=link_id, initial_timestamp=ts))


def received(conn: MavlinkConnection, *frames: bytes) -> list:
    for f in frames:
        conn.receive_datagram(f)
    return list(conn.events())


# ----------------------------------------------------------------------------- signing, sans-IO
def test_a_signed_link_takes_signed_frames_and_drops_unsigned_wrongly_signed_and_replayed_ones():
    sender, receiver = signed(), signed(1, 1, ts=T0 - 5)
    good = [sender.send(heartbeat()) for _ in range(5)]
    unsigned = [MavlinkConnection(1, 191).send(heartbeat()) for _ in range(3)]
    wrong_key = [signed(1, 191, key=OTHER_KEY, ts=T0 + 1000).send(heartbeat()) for _ in range(4)]

    assert len(received(receiver, *good)) == 5
    assert received(receiver, *unsigned, *wrong_key) == []
    assert received(receiver, good[2], good[4], good[4]) == []  # replays, the newest one too
    st = receiver.statistics
    assert (st.signed_in, st.unsigned_rejected, st.bad_signature, st.replayed) == (5, 3, 4, 3)
    assert st.frames_in == 5 and st.bad_crc == 0 and st.decode_errors == 0  # rejected frames decode nothing
    assert (st.as_dict()["unsigned_rejected"], st.as_dict()["bad_signature"], st.as_dict()["replayed"]) == (3, 4, 3)
    assert len(received(receiver, sender.send(heartbeat()))) == 1  # the stream goes on


def test_signed_frames_carry_the_spec_layout_and_pymavlink_verifies_them():
    sender = signed(ts=T0, link_id=7)
    frame = sender.send(heartbeat())
    assert frame[0] == 0xFD and frame[2] & 0x01  # MAVLink 2, incompatibility flag "signed"
    sig = frame[-13:]
    assert sig[0] == 7 and int.from_bytes(sig[1:7], "little") == T0 + 1  # link id, 48-bit timestamp
    mav = m.MAVLink(None)
    mav.signing.secret_key = KEY.secret
    assert mav.decode(bytearray(frame)).get_type() == "HEARTBEAT"
    assert mav.signing.goodsig_count == 1


def test_timestamps_are_10us_units_since_2015_monotonic_and_never_behind_the_clock():
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S) == 0
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.0) == 100_000
    clock = [SIGNING_EPOCH_UNIX_S + 3_000_000.0]  # 2015-02-04
    conn = MavlinkConnection(1, 191, signing=SigningConfig(KEY, clock=lambda: clock[0]))
    stamps = []
    for _ in range(4):
        stamps.append(int.from_bytes(conn.send(heartbeat())[-12:-6], "little"))
    start = 300_000_000_000  # the clock's timestamp at the start
    assert stamps == [start + 1 + k for k in range(4)]  # +1 per frame while the clock stands still
    clock[0] += 2.0
    assert int.from_bytes(conn.send(heartbeat())[-12:-6], "little") == start + 200_000  # the clock
    clock[0] -= 100.0  # a clock that steps back never takes the timestamp back
    assert int.from_bytes(conn.send(heartbeat())[-12:-6], "little") == start + 200_001


def test_a_valid_newer_timestamp_received_raises_ours():
    a, b = signed(ts=T0), signed(1, 1, ts=T0 + 10_000_000)
    received(a, b.send(heartbeat()))
    assert a.signing_timestamp == T0 + 10_000_001
    assert int.from_bytes(a.send(heartbeat())[-12:-6], "little") == T0 + 10_000_002


def test_a_new_stream_more_than_a_minute_behind_is_a_replay_and_within_a_minute_is_taken():
    receiver = signed(1, 1, ts=T0)
    late = signed(1, 191, ts=T0 - SIGNING_NEW_STREAM_WINDOW - 2)  # its first frame: 1 min + 1 tick behind
    close = signed(1, 192, ts=T0 - SIGNING_NEW_STREAM_WINDOW + 5)
    assert received(receiver, late.send(heartbeat())) == []
    assert len(received(receiver, close.send(heartbeat()))) == 1
    assert (receiver.statistics.replayed, receiver.statistics.signed_in) == (1, 1)


def test_streams_are_per_system_component_and_link_id():
    receiver = signed(1, 1)
    a, b = signed(1, 191, ts=T0, link_id=0), signed(1, 191, ts=T0, link_id=1)  # same timestamps, two links
    fa, fb = a.send(heartbeat()), b.send(heartbeat())
    assert len(received(receiver, fa, fb)) == 2
    assert received(receiver, fa) == [] and receiver.statistics.replayed == 1


def test_an_altered_signature_block_is_a_bad_signature_and_a_forgery_cannot_silence_a_stream():
    sender, receiver = signed(), signed(1, 1)
    frame = bytearray(sender.send(heartbeat()))
    refreshed = bytearray(frame)
    refreshed[-12:-6] = (T0 + 99_999_999).to_bytes(6, "little")  # a replay "made newer": not CRC-covered
    relinked = bytearray(frame)
    relinked[-13] ^= 0x01
    assert received(receiver, bytes(refreshed), bytes(relinked)) == []
    assert receiver.statistics.bad_signature == 2
    # a frame with a far-future timestamp but the wrong key does not move the stream's timestamp
    # (pymavlink's own check would: it stores the timestamp before comparing the signature)
    forger = signed(1, 191, key=OTHER_KEY, ts=T0 + 10**9)
    received(receiver, forger.send(heartbeat()))
    assert len(received(receiver, bytes(frame))) == 1


def test_an_unsigned_link_still_reads_signed_frames_and_allow_listed_ids_may_come_unsigned():
    plain = MavlinkConnection(1, 1)
    assert len(received(plain, signed().send(heartbeat()))) == 1  # as the C library without signing
    lenient = MavlinkConnection(1, 1, signing=SigningConfig(KEY, accept_unsigned=frozenset({109})))
    radio = MavlinkConnection(3, 68).send(m.MAVLink_radio_status_message(200, 190, 100, 10, 10, 0, 0))
    assert [x.get_type() for x in received(lenient, radio, MavlinkConnection(1, 191).send(heartbeat()))] == \
        ["RADIO_STATUS"]
    assert lenient.statistics.unsigned_rejected == 1


def test_the_key_loads_from_a_raw_or_hex_file_or_the_environment_and_never_shows(tmp_path: Path):
    raw, hexf = tmp_path / "key.bin", tmp_path / "key.hex"
    raw.write_bytes(KEY.secret)
    hexf.write_text(KEY.secret.hex() + "\n")
    assert load_signing_key(raw, environ={}) == KEY == load_signing_key(hexf, environ={})
    assert load_signing_key(None, environ={SIGNING_KEY_ENV: KEY.secret.hex()}) == KEY
    assert load_signing_key(None, environ={}) is None
    assert load_signing_key(raw, environ={SIGNING_KEY_ENV: OTHER_KEY.secret.hex()}) == KEY  # the file first
    secret_hex = KEY.secret.hex()
    for text in (repr(KEY), str(KEY), repr(SigningConfig(KEY)), json.dumps(signed().statistics.as_dict())):
        assert secret_hex not in text
    assert "redacted" in repr(KEY)
    bad = tmp_path / "short.hex"
    bad.write_text(secret_hex[:-2])
    with pytest.raises(SigningKeyError, match="short.hex") as e:
        load_signing_key(bad, environ={})
    assert secret_hex[:20] not in str(e.value)
    with pytest.raises(SigningKeyError, match=SIGNING_KEY_ENV) as e:
        load_signing_key(None, environ={SIGNING_KEY_ENV: secret_hex[:-1] + "g"})
    assert secret_hex[:20] not in str(e.value)
    with pytest.raises(SigningKeyError, match="all-zero"):
        SigningKey(bytes(32))
    with pytest.raises(SigningKeyError, match="missing"):
        load_signing_key(tmp_path / "missing", environ={})


# ----------------------------------------------------------------------------- the signed chain
def _chain(signing_ap: SigningConfig | None, signing_comp: SigningConfig | None, steps: int = 2200):
    """Simulator -> HIL -> mock autopilot -> ODOMETRY -> companion and back, in-process (tests/test_offboard.py)."""
    from bridge.runner import build_simulator
    from bridge.scenario import load_scenario
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    sc = load_scenario("scenarios/ci_smoke.yaml", ["duration_s=1.0"])
    sim = build_simulator(sc)
    hil = HilSimulatorCore(sim, HilConfig())
    ap = MockAutopilot(AutopilotConfig(params=(("COM_DISARM_LAND", 1.0),), trusted_system_ids=(1,)),
                       sc.vehicle, now_us=0, signing=signing_ap)
    ctrl = make_outer_loop(sc.controller.name, sc.vehicle, sc.controller.outer, 250.0)
    comp = OffboardCompanion(OffboardConfig(duration_s=sc.duration_s, home=sc.sensors.home), ctrl,
                             make_reference(sc.reference), sc.vehicle, 0, signing=signing_comp)
    now = 0
    hil.on_connect()
    ap.hil_connected(now)
    for _ in range(steps):
        now += 1000
        hil.receive_data(ap.data_to_send_hil())
        if hil.ready_to_step():
            hil.step()
        ap.receive_hil(hil.data_to_send(), now)
        for _ in range(3):
            comp.receive_data(ap.data_to_send(0), now)
            ap.receive_mavlink(comp.data_to_send(), now, 0)
        fire_due_timers((ap, comp), now)
        if comp.done:
            break
    return sim, ap, comp


def test_the_companion_and_the_mock_autopilot_fly_signed_through_the_chain():
    sim, ap, comp = _chain(SigningConfig(KEY, initial_timestamp=T0), SigningConfig(KEY, initial_timestamp=T0))
    print(f"\nsigned chain: phase {comp.phase}, result {comp.result}, companion took "
          f"{comp.conn.statistics.signed_in} signed frames, the autopilot {ap.links[0].conn.statistics.signed_in}")
    assert comp.phase == "done" and comp.result == "completed"
    assert ap.statistics.arms == 1 and not ap.armed and ap.statistics.untrusted_commands == 0
    for st in (comp.conn.statistics, ap.links[0].conn.statistics):
        assert st.signed_in > 500 and st.frames_in == st.signed_in
        assert st.unsigned_rejected == st.bad_signature == st.replayed == 0


@pytest.mark.parametrize("autopilot", ["unsigned", "other key"])
def test_a_signed_companion_never_takes_an_autopilot_it_cannot_authenticate(autopilot):
    ap_signing = None if autopilot == "unsigned" else SigningConfig(OTHER_KEY, initial_timestamp=T0)
    sim, ap, comp = _chain(ap_signing, SigningConfig(KEY, initial_timestamp=T0), steps=1500)
    st = comp.conn.statistics
    assert comp.phase == "wait_heartbeat" and st.frames_in == 0 and st.signed_in == 0
    assert (st.unsigned_rejected if autopilot == "unsigned" else st.bad_signature) > 100
    assert ap.statistics.arms == 0 and sim.truth.landed


# ----------------------------------------------------------------------------- trusted system ids
class Bench:
    """The mock autopilot with a scripted simulator (at rest on the ground), messages from any system id."""

    def __init__(self, **cfg) -> None:
        self.ap = MockAutopilot(AutopilotConfig(**cfg), now_us=0)
        self.now = self.T = 0
        self.sim = MavlinkConnection(1, 51)
        self.rx = MavlinkConnection(9, 9)
        self.senders: dict[int, MavlinkConnection] = {}
        self.ap.hil_connected(0)
        for _ in range(50):
            self.T += 4000
            self.now += 4000
            self.ap.receive_hil(self.sim.send(m.MAVLink_hil_sensor_message(
                self.T, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.215, 0.01, 0.43, 955.0, 0.0, 540.0, 20.0, 7167, 0)) +
                self.sim.send(m.MAVLink_hil_state_quaternion_message(
                    self.T, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 473_977_420, 85_455_940, 488_000,
                    0, 0, 0, 0, 0, 0, 0, 0)), self.now)
        self.drain()

    def drain(self) -> list:
        self.rx.receive_data(self.ap.data_to_send(0))
        return list(self.rx.events())

    def send(self, sysid: int, msg) -> list:
        conn = self.senders.setdefault(sysid, MavlinkConnection(sysid, 190))
        self.drain()
        self.ap.receive_mavlink(conn.send(msg), self.now, 0)
        return self.drain()

    def ack(self, sysid: int, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        acks = [x for x in self.send(sysid, m.MAVLink_command_long_message(1, 1, cmd, 0, *p))
                if x.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == cmd and acks[0].target_system == sysid
        return acks[0].result


def test_only_trusted_system_ids_can_arm_write_parameters_or_send_setpoints():
    b = Bench(trusted_system_ids=(245,))
    st = b.ap.statistics
    arm = m.MAV_CMD_COMPONENT_ARM_DISARM
    assert b.ack(66, arm, 1.0, float(FORCE_MAGIC)) == m.MAV_RESULT_DENIED  # not even forced
    assert b.ack(66, m.MAV_CMD_DO_SET_MODE, 1.0, 4.0, 3.0) == m.MAV_RESULT_DENIED
    b.send(66, m.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 9.0, m.MAV_PARAM_TYPE_REAL32))
    b.send(66, m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0, 0, 0, 1.0, 0, 0, 0, 0]))
    assert not b.ap.armed and b.ap.params.get("COM_OF_LOSS_T") != 9.0 and st.setpoints_in == 0
    assert (st.untrusted_commands, st.untrusted_dropped) == (2, 2)
    # reading is open to anyone on the link
    assert b.ack(66, m.MAV_CMD_REQUEST_MESSAGE, float(m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)) == m.MAV_RESULT_ACCEPTED
    # the trusted system arms (its pre-arm checks pass: on the ground with a valid estimate)
    assert b.ack(245, arm, 1.0) == m.MAV_RESULT_ACCEPTED and b.ap.armed
    assert (st.untrusted_commands, st.untrusted_dropped) == (2, 2)


def test_by_default_any_system_but_the_broadcast_id_0_may_command():
    b = Bench()
    assert b.ack(0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == m.MAV_RESULT_DENIED
    assert b.ack(42, m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == m.MAV_RESULT_ACCEPTED
    assert b.ap.statistics.untrusted_commands == 1
    with pytest.raises(ValueError, match="trusted_system_ids"):
        AutopilotConfig(trusted_system_ids=(0,))


# ----------------------------------------------------------------------------- the configured peer (sockets)
def test_a_stray_sender_on_loopback_neither_diverts_telemetry_nor_gets_answers():
    from bridge.mavlink.autopilot_server import serve_autopilot

    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # a simulator port nobody listens on
    companion.bind(("127.0.0.1", 0))
    stray.bind(("127.0.0.1", 0))
    dead.bind(("127.0.0.1", 0))
    sim_url = f"tcp://127.0.0.1:{dead.getsockname()[1]}"
    dead.close()
    core = MockAutopilot(AutopilotConfig(heartbeat_interval_us=100_000), now_us=time.monotonic_ns() // 1000)
    ports: list[int] = []
    stop = threading.Event()
    result: dict = {}
    th = threading.Thread(target=lambda: result.update(r=serve_autopilot(
        core, parse_endpoint(sim_url), [(parse_endpoint(f"udp://127.0.0.1:{companion.getsockname()[1]}"), 0)],
        stop=stop.is_set, on_ready=ports.extend)), daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not ports and time.monotonic() < deadline:
            time.sleep(0.01)
        ap_addr = ("127.0.0.1", ports[0])
        rogue = MavlinkConnection(7, 1)
        hb = rogue.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        arm = rogue.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0,
                                                        float(FORCE_MAGIC), 0, 0, 0, 0, 0))
        companion.settimeout(0.05)
        stray.settimeout(0.0)
        got = MavlinkConnection(9, 9)
        heartbeats = stray_got = 0
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            stray.sendto(hb, ap_addr)  # every ~50 ms: the old mock then sent its telemetry here
            stray.sendto(arm, ap_addr)
            try:
                got.receive_datagram(companion.recv(65536))
                heartbeats += sum(1 for x in got.events() if x.get_type() == "HEARTBEAT")
            except socket.timeout:
                pass
            try:
                while stray.recv(65536):
                    stray_got += 1
            except (BlockingIOError, socket.timeout):
                pass
    finally:
        stop.set()
        th.join(TIMEOUT_S)
        companion.close()
        stray.close()
    udp = result["r"].statistics["udp"]["mavlink0"]
    print(f"\nstray sender: {udp['foreign_datagrams']} datagrams dropped; the companion got {heartbeats} "
          f"heartbeats, the stray {stray_got} datagrams")
    assert not th.is_alive()
    assert heartbeats >= 6 and stray_got == 0  # 10 Hz heartbeats for 1 s, all to the configured peer
    assert udp["foreign_datagrams"] >= 20 and not core.armed and core.statistics.commands_in == 0


# ----------------------------------------------------------------------------- one HIL peer at a time (sockets)
def _hovering_sim(z_m: float = 10.0):
    """The plant hovering ``z_m`` up (open-loop duty at its equilibrium), ground contact on."""
    from sim.config import EscConfig, InitialState, RatesConfig, SimConfig
    from sim.params import VehicleParams
    from sim.sensors import SensorConfig, SensorSuite
    from sim.simulator import Simulator
    from sim.wind import AeroParams, NoWind

    p = VehicleParams()
    cfg = SimConfig(rates=RatesConfig(esc_hz=2000.0, physics_hz=1000.0, controller_hz=1000.0),
                    esc=EscConfig(mode="open_loop"))
    sim = Simulator(p, cfg, NoWind(), AeroParams(), SensorSuite(SensorConfig(), np.random.default_rng(1)),
                    None, np.random.default_rng(2))
    wh = p.airframe.hover_rotor_speed_rad_s
    mo = p.motor
    i_h = (mo.B_m_N_m_s_rad * wh + p.airframe.kappa_tau * wh * wh) / mo.K_m_N_m_A
    sim.reset(InitialState(position_m=(0.0, 0.0, z_m), rotor_speed_rad_s=wh))
    return sim, (mo.R_ohm * i_h + mo.K_b_V_s_rad * wh) / p.battery.voltage_V


class HilClient:
    """A PX4-like HIL client on a raw socket: heartbeat, then one HIL_ACTUATOR_CONTROLS per HIL_SENSOR."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S)
        self.conn = MavlinkConnection(1, 1)
        self.sock.sendall(self.conn.send(heartbeat()))

    def steps(self, n: int, u: float) -> list[int]:
        times: list[int] = []
        deadline = time.monotonic() + TIMEOUT_S
        while len(times) < n and time.monotonic() < deadline:
            data = self.sock.recv(65536)
            assert data, "the simulator closed the connection"
            self.conn.receive_data(data)
            for msg in self.conn.events():
                if msg.get_type() == "HIL_SENSOR":
                    times.append(msg.time_usec)
                    self.sock.sendall(self.conn.send(m.MAVLink_hil_actuator_controls_message(
                        msg.time_usec, [u] * 4 + [0.0] * 12, 129, 1)))
        return times

    def closed_by_server(self, within_s: float) -> bool:
        self.sock.settimeout(within_s)
        try:
            while True:
                if not self.sock.recv(65536):
                    return True
        except ConnectionResetError:
            return True
        except socket.timeout:
            return False

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def hil_server(request):
    sim, u_h = _hovering_sim(getattr(request, "param", 10.0))
    core = HilSimulatorCore(sim, HilConfig(boot_steps=1))
    transport = TcpServer("127.0.0.1", 0)
    stop = threading.Event()
    box: dict = {"log": []}

    def run() -> None:
        try:
            box["result"] = serve_hil(core, transport, speed=0.0, stop=stop.is_set, log=box["log"].append)
        except BaseException as e:  # reported by the test
            box["error"] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    yield sim, core, transport, u_h, box
    stop.set()
    th.join(TIMEOUT_S)
    transport.close()
    assert not th.is_alive() and "error" not in box, box.get("error")


def test_a_second_hil_client_is_refused_and_counted_while_one_is_active(hil_server):
    sim, core, transport, u_h, box = hil_server
    first = HilClient(transport.port)
    try:
        first.steps(5, u_h)
        second = HilClient(transport.port)
        try:
            assert second.closed_by_server(within_s=2.0)  # refused: closed, never served
        finally:
            second.close()
        assert len(first.steps(5, u_h)) == 5  # the first one is undisturbed
    finally:
        first.close()
    print(f"\nHIL: {transport.statistics.refused_connections} connection refused; log: {box['log']}")
    assert transport.statistics.refused_connections == 1 and transport.statistics.connections == 1
    assert any("refused" in line for line in box["log"])


def test_after_the_autopilot_leaves_the_next_one_gets_the_vehicle_only_on_the_ground(hil_server):
    sim, core, transport, u_h, box = hil_server
    first = HilClient(transport.port)
    first.steps(20, u_h)  # hovering about 10 m up
    z_left = float(sim.truth.position_m[2])
    first.close()
    nxt = HilClient(transport.port)  # waits in the backlog while the vehicle is made safe
    try:
        times = nxt.steps(3, 0.0)
        # read while the next one is still connected: its own disconnect (below) would count once more
        st = replace(core.statistics)
    finally:
        nxt.close()
    print(f"\nHIL: left at z = {z_left:.2f} m; the next autopilot got the vehicle after {st.safing_steps} "
          f"safing steps ({st.safe_reason}) at t = {times[0] * 1e-6:.3f} s")
    assert z_left > 9.0
    assert st.made_safe == 1 and st.safe_reason in ("on the ground", "crashed") and st.safing_steps > 200
    assert times[0] > 20 * 4000 + st.safing_steps * 4000 - 4000  # it saw the vehicle only after the fall
    assert transport.statistics.connections == 2 and transport.statistics.refused_connections == 0


@pytest.mark.parametrize("hil_server", [0.0], indirect=True, ids=["on the ground"])
def test_an_autopilot_that_reconnects_at_once_is_accepted_not_refused(hil_server):
    """A restarting PX4: the old connection closes and the new one follows at once (the old EOF may be read
    after the new connection arrives)."""
    sim, core, transport, u_h, box = hil_server
    for _ in range(5):
        c = HilClient(transport.port)
        try:
            assert len(c.steps(3, 0.0)) == 3  # on the ground, motors at 0
        finally:
            c.close()
    assert transport.statistics.connections == 5 and transport.statistics.refused_connections == 0
    st = core.statistics
    assert st.made_safe == 4 and st.safe_reason == "on the ground" and st.safing_steps == 0  # nothing to wait for


# ----------------------------------------------------------------------------- loopback by default
def test_every_program_listens_on_loopback_by_default_and_warns_for_any_other_address(capsys):
    import argparse

    from bridge.mavlink import autopilot_server, offboard, sim_server

    for mod, argv, options in ((sim_server, ["s.yaml"], ["hil"]), (offboard, ["s.yaml"], ["connect"]),
                               (autopilot_server, [], ["hil", "mavlink"])):
        p = argparse.ArgumentParser()
        mod.add_arguments(p)
        args = p.parse_args(argv)
        for opt in options:
            assert is_loopback(parse_endpoint(getattr(args, opt)).host), (mod.__name__, opt)
    assert p.parse_args([]).bind == "127.0.0.1"
    for host in ("127.0.0.1", "127.0.0.53", "localhost", "::1", "[::1]"):
        assert exposure_warning(host, "--x") is None, host
    for host in ("0.0.0.0", "192.0.2.10", "::"):
        assert "not loopback" in exposure_warning(host, "--x")
    # each program prints it (then stops on a bad argument, before binding anything)
    assert sim_server.cli_main(["s.yaml", "--hil", "tcp://0.0.0.0:4560", "--speed", "-1"]) == 2
    assert autopilot_server.cli_main(["--bind", "0.0.0.0", "--param", "BAD"]) == 2
    assert offboard.cli_main(["missing.yaml", "--connect", "udp://0.0.0.0:14540"]) == 2
    err = capsys.readouterr().err
    assert err.count("not loopback") == 3 and "--hil uses every interface" in err and "--bind" in err


def test_quadlink_run_mock_passes_the_environment_key_to_the_children(tmp_path: Path, monkeypatch):
    """--mode mock starts its programs with the parent's environment: both MAVLink ends sign."""
    from bridge.mock_run import run_mock
    from bridge.scenario import load_scenario

    monkeypatch.setenv(SIGNING_KEY_ENV, KEY.secret.hex())
    sc = load_scenario("scenarios/ci_smoke.yaml", ["duration_s=0.5"])
    result = run_mock(sc, tmp_path / "run")
    out = Path(result.out_dir)
    ap = json.loads((out / "autopilot_stats.json").read_text())["links"]["mavlink0"]
    comp = json.loads((out / "offboard_stats.json").read_text())["link"]
    text = "".join(p.read_text(errors="replace") for p in out.iterdir() if p.is_file() and p.suffix != ".f64")
    print(f"\nmock run, signed: autopilot took {ap['signed_in']} signed frames, the companion {comp['signed_in']}")
    # flown and landed (a 0.5 s run is not judged by ci_smoke's 3 s expectations, so its exit code is not)
    assert result.summary["status"] == "completed" and not result.summary["crashed"]
    assert ap["signed_in"] > 100 and comp["signed_in"] > 100
    assert ap["unsigned_rejected"] == comp["unsigned_rejected"] == 0
    assert KEY.secret.hex() not in text  # not in any summary, statistics or program output


def test_the_companion_answers_only_the_autopilot_it_found_not_a_stray_sender():
    """serve_offboard learns the autopilot's address from its first heartbeat; a stray sender on loopback
    afterwards is neither read nor answered (counted)."""
    import socket
    import threading

    from bridge.mavlink.core import MavlinkConnection, mavlink2 as m
    from bridge.mavlink.offboard import OffboardCompanion, OffboardConfig, serve_offboard
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference
    from bridge.scenario import load_scenario

    sc = load_scenario("scenarios/ci_smoke.yaml")
    core = OffboardCompanion(OffboardConfig(duration_s=1.0), make_outer_loop("robust", sc.vehicle, sc.controller.outer, 250.0),
                             make_reference(sc.reference), sc.vehicle, 0)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    stop = threading.Event()
    th = threading.Thread(target=serve_offboard, args=(core, ("127.0.0.1", port)),
                          kwargs={"stop": stop.is_set, "timeout_s": 10.0}, daemon=True)
    th.start()
    ap, stray = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s_ in (ap, stray):
        s_.bind(("127.0.0.1", 0))
        s_.settimeout(0.3)
    px4 = MavlinkConnection(1, 1)
    try:
        import time

        time.sleep(0.3)  # the companion binds its port
        ap.settimeout(2.0)
        ap.sendto(px4.send(m.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)), ("127.0.0.1", port))
        assert ap.recv(4096)  # the autopilot is answered (its telemetry requests)
        for _ in range(5):  # then a stray "autopilot" on another port
            stray.sendto(MavlinkConnection(7, 1).send(m.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)),
                         ("127.0.0.1", port))
            ap.sendto(px4.send(m.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)), ("127.0.0.1", port))
        time.sleep(0.2)
        try:
            stray.recv(4096)
            answered_stray = True
        except TimeoutError:
            answered_stray = False
        assert not answered_stray
        assert core.target == (1, 1) and core.statistics.foreign_datagrams >= 1
    finally:
        stop.set()
        th.join(5)
        ap.close()
        stray.close()
