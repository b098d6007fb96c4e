"""The mock PX4 autopilot's sans-IO core (bridge/mavlink/autopilot.py), clock advanced by hand.

Specification: the mock speaks MAVLink as PX4 v1.13 SITL does for the
features quadlink uses. Heartbeats say PX4/quadrotor with PX4's mode
encoding; every COMMAND_LONG gets one COMMAND_ACK; parameters travel with
PX4's bytewise INT32 encoding; telemetry follows SET_MESSAGE_INTERVAL on
vehicle time; arming has pre-arm checks; OFFBOARD needs a setpoint stream
above 2 Hz for 1 s; an offboard loss longer than COM_OF_LOSS_T triggers
HOLD, then LAND, then the landing disarm; in lockstep, each HIL_SENSOR gets
exactly one HIL_ACTUATOR_CONTROLS with its time_usec, held for a lockstep
companion's matching setpoint but never longer than the bound.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest

from bridge.mavlink import units
from bridge.mavlink.autopilot import (
    FORCE_MAGIC, AutopilotConfig, MockAutopilot, decode_px4_custom_mode, px4_custom_mode,
)
from bridge.mavlink.core import MAVLINK_MSG_ID_ESC_STATUS, MavlinkConnection, mavlink2 as m
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParamStore, decode_value
from controllers.px4_mixer import Px4Mixer
from sim.config import EscConfig, RatesConfig, SimConfig
from sim.params import VehicleParams
from sim.sensors import HomeConfig, SensorConfig, SensorSuite
from sim.simulator import Simulator
from sim.wind import AeroParams, NoWind

STEP_US = 4000
HOME = HomeConfig()


class Bench:
    """The mock with a scripted simulator (vehicle at rest on the ground) and a ground station."""

    def __init__(self, **cfg) -> None:
        cfg.setdefault("params", ())
        self.ap = MockAutopilot(AutopilotConfig(**cfg), now_us=0)
        self.now = 0  # host time [us]
        self.T = 0  # simulator time [us]
        self.sim = MavlinkConnection(1, 51)
        self.gcs = MavlinkConnection(245, 190)
        self.hil_in = MavlinkConnection(9, 9)  # decodes what the mock sends to the simulator
        self.api_in = MavlinkConnection(9, 9)  # decodes what the mock sends on link 0
        self.api_log: list = []
        self.hil_log: list = []
        self.capture_hil = True  # False when a real simulator core takes the HIL output

    # ---- simulator side
    def connect_sim(self) -> None:
        self.ap.hil_connected(self.now)
        self.drain()

    def sensor_bytes(self, T: int, z_m: float = 0.0) -> bytes:
        lat, lon, alt = units.local_to_geodetic([0.0, 0.0, z_m], HOME)
        b = self.sim.send(m.MAVLink_hil_sensor_message(T, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.215, 0.01, 0.43,
                                                       955.0, 0.0, alt, 20.0, 7167, 0))
        b += self.sim.send(m.MAVLink_hil_state_quaternion_message(
            T, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, units.deg_to_degE7(lat), units.deg_to_degE7(lon),
            units.m_to_mm(alt), 0, 0, 0, 0, 0, 0, 0, 0))
        return b

    def step(self, n: int = 1, host_per_step_us: int = STEP_US) -> None:
        """n HIL steps of the scripted simulator, host time advancing with them."""
        for _ in range(n):
            self.T += STEP_US
            self.now += host_per_step_us
            self.ap.receive_hil(self.sensor_bytes(self.T), self.now)
            self.timers()
            self.drain()

    def timers(self) -> None:
        t = self.ap.get_timer()
        if t is not None and t <= self.now:
            self.ap.handle_timer(self.now)

    def advance_host(self, us: int, tick_us: int = 10_000) -> None:
        end = self.now + us
        while self.now < end:
            self.now = min(end, self.now + tick_us)
            self.timers()
        self.drain()

    def drain(self) -> None:
        if self.capture_hil:
            self.hil_in.receive_data(self.ap.data_to_send_hil())
            self.hil_log += list(self.hil_in.events())
        self.api_in.receive_data(self.ap.data_to_send(0))
        self.api_log += list(self.api_in.events())

    # ---- ground-station side
    def send(self, msg) -> None:
        self.ap.receive_mavlink(self.gcs.send(msg), self.now, 0)
        self.drain()

    def command(self, cmd: int, *params: float, target: int = 1) -> list:
        p = list(params) + [0.0] * (7 - len(params))
        start = len(self.api_log)
        self.send(m.MAVLink_command_long_message(target, 1, cmd, 0, *p))
        return [x for x in self.api_log[start:] if x.get_type() == "COMMAND_ACK"]

    def ack(self, cmd: int, *params: float) -> int:
        acks = self.command(cmd, *params)
        assert len(acks) == 1 and acks[0].command == cmd
        return acks[0].result

    def of_type(self, name: str, since: int = 0) -> list:
        return [x for x in self.api_log[since:] if x.get_type() == name]

    def setpoint(self, thrust: float = 0.0, stamp: int = 0) -> None:
        self.send(m.MAVLink_set_actuator_control_target_message(stamp, 0, 1, 1, [0, 0, 0, thrust, 0, 0, 0, 0]))


def ready_bench(**cfg) -> Bench:
    b = Bench(**cfg)
    b.connect_sim()
    b.step(50)
    return b


# ----------------------------------------------------------------------------- heartbeat and identity
def test_heartbeat_is_px4_quadrotor_and_goes_out_at_1hz_before_any_simulator():
    b = Bench()
    b.advance_host(5_000_000)
    hbs = b.of_type("HEARTBEAT")
    assert len(hbs) in (5, 6)
    hb = hbs[0]
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_px4_custom_mode(hb.custom_mode) == (4, 3)  # AUTO.LOITER (HOLD)
    assert hb.custom_mode == (4 << 16) | (3 << 24)
    assert hb.system_status == m.MAV_STATE_STANDBY
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1


def test_px4_custom_mode_encoding_round_trips():
    for main, sub in ((6, 0), (4, 3), (4, 6), (4, 2), (1, 0)):
        assert decode_px4_custom_mode(px4_custom_mode(main, sub)) == (main, sub)
    assert px4_custom_mode(6) == 393216  # OFFBOARD as MAVSDK decodes it


def test_connecting_to_the_simulator_greets_it_like_px4():
    b = Bench()
    b.connect_sim()
    types = [x.get_type() for x in b.hil_log]
    assert types[0] == "HEARTBEAT"
    intervals = {int(x.param1): x.param2 for x in b.hil_log if x.get_type() == "COMMAND_LONG"
                 and x.command == m.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert intervals[m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION] == 4000.0


# ----------------------------------------------------------------------------- commands
def test_every_command_long_gets_one_ack_unsupported_ones_too():
    b = Bench()
    assert b.ack(m.MAV_CMD_DO_SET_SERVO, 1, 1500) == m.MAV_RESULT_UNSUPPORTED
    assert b.ack(m.MAV_CMD_PREFLIGHT_CALIBRATION, 1) == m.MAV_RESULT_UNSUPPORTED
    assert b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 100000) == m.MAV_RESULT_ACCEPTED
    # addressed to another system: PX4 stays silent
    assert b.command(m.MAV_CMD_DO_SET_SERVO, 1, 1500, target=7) == []
    assert b.ap.statistics.commands_unsupported == 2


def test_a_retried_command_is_acked_again():
    """MAVSDK resends a COMMAND_LONG (confirmation + 1) when its ACK is lost: each copy is answered."""
    b = Bench()
    for conf in range(3):
        b.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, conf, 148, 0, 0, 0, 0, 0, 0))
    acks = b.of_type("COMMAND_ACK")
    assert [a.result for a in acks] == [m.MAV_RESULT_ACCEPTED] * 3
    assert len(b.of_type("AUTOPILOT_VERSION")) == 3


def test_autopilot_version_answers_request_message_and_capabilities():
    b = Bench()
    assert b.ack(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == m.MAV_RESULT_ACCEPTED
    assert b.ack(m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == m.MAV_RESULT_ACCEPTED
    versions = b.of_type("AUTOPILOT_VERSION")
    assert len(versions) == 2
    v = versions[0]
    assert v.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not v.capabilities & m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert (v.flight_sw_version >> 24, (v.flight_sw_version >> 16) & 0xFF) == (1, 13)


def test_request_message_of_something_the_mock_cannot_produce_is_denied():
    b = Bench()
    assert b.ack(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION) == m.MAV_RESULT_DENIED  # no home yet
    assert b.ack(m.MAV_CMD_REQUEST_MESSAGE, 12345) == m.MAV_RESULT_DENIED
    b.connect_sim()
    b.step(10)
    assert b.ack(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION) == m.MAV_RESULT_ACCEPTED
    hp = b.of_type("HOME_POSITION")[-1]
    assert abs(hp.latitude - units.deg_to_degE7(HOME.lat_deg)) <= 1
    assert abs(hp.altitude - 488000) <= 1


# ----------------------------------------------------------------------------- telemetry
def _times_ms(msgs) -> list[int]:
    return [x.time_boot_ms for x in msgs]


def test_set_message_interval_sets_the_rate_on_vehicle_time_and_minus_one_disables():
    b = ready_bench()
    assert b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 40_000) == m.MAV_RESULT_ACCEPTED
    start = len(b.api_log)
    b.step(250, host_per_step_us=500)  # 1 s of simulator time in 0.125 s of host time
    att = b.of_type("ATTITUDE", start)
    assert len(att) in (25, 26)
    assert set(np.diff(_times_ms(att))) == {40}
    acks_before = len(b.of_type("MESSAGE_INTERVAL"))
    assert b.ack(m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE) == m.MAV_RESULT_ACCEPTED
    mi = b.of_type("MESSAGE_INTERVAL")[acks_before:]
    assert (mi[0].message_id, mi[0].interval_us) == (m.MAVLINK_MSG_ID_ATTITUDE, 40_000)
    assert b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, -1) == m.MAV_RESULT_ACCEPTED
    start = len(b.api_log)
    b.step(100)
    assert b.of_type("ATTITUDE", start) == []
    assert b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE, 0) == m.MAV_RESULT_ACCEPTED  # default
    start = len(b.api_log)
    b.step(250)
    assert len(b.of_type("ATTITUDE", start)) in (100, 101)  # PX4 onboard default 100 Hz


def test_telemetry_is_in_ned_frd_with_px4_units():
    b = ready_bench()
    b.step(100)
    lp = b.of_type("LOCAL_POSITION_NED")[-1]
    gp = b.of_type("GLOBAL_POSITION_INT")[-1]
    att = b.of_type("ATTITUDE")[-1]
    aq = b.of_type("ATTITUDE_QUATERNION")[-1]
    imu = b.of_type("HIGHRES_IMU")[-1]
    assert abs(lp.z) < 0.01 and abs(gp.relative_alt) <= 10  # on the ground at home (mm)
    assert abs(gp.lat - units.deg_to_degE7(HOME.lat_deg)) <= 1 and abs(gp.alt - 488000) <= 10
    # the scripted truth is (1, 0, 0, 0) in NED/FRD: level, nose north
    assert abs(att.roll) < 1e-6 and abs(att.pitch) < 1e-6 and abs(att.yaw) < 1e-6
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx((1, 0, 0, 0), abs=1e-6)
    assert gp.hdg == 0
    assert imu.zacc == pytest.approx(-9.81) and imu.time_usec == b.T
    ext = b.of_type("EXTENDED_SYS_STATE")[-1]
    assert ext.landed_state == m.MAV_LANDED_STATE_ON_GROUND


def test_sys_status_reports_healthy_sensors_and_the_prearm_bit_only_with_a_simulator():
    b = Bench()
    b.advance_host(1_500_000)
    st = b.of_type("SYS_STATUS")[-1]
    assert st.onboard_control_sensors_present & m.MAV_SYS_STATUS_PREARM_CHECK
    assert not st.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert not st.onboard_control_sensors_health & m.MAV_SYS_STATUS_SENSOR_3D_GYRO
    b.connect_sim()
    b.step(300)
    st = b.of_type("SYS_STATUS")[-1]
    need = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_3D_MAG
            | m.MAV_SYS_STATUS_PREARM_CHECK)
    assert st.onboard_control_sensors_health & need == need
    assert st.voltage_battery == 11100


# ----------------------------------------------------------------------------- parameters
def test_param_list_covers_px4s_headless_parameters_with_bytewise_int32():
    b = Bench()
    b.send(m.MAVLink_param_request_list_message(1, 1))
    values = {x.param_id: x for x in b.of_type("PARAM_VALUE")}
    count = ParamStore().count
    assert len(values) == count and {x.param_count for x in values.values()} == {count}
    assert sorted(x.param_index for x in values.values()) == list(range(count))
    for name in ("COM_RC_IN_MODE", "COM_RCL_EXCEPT", "NAV_DLL_ACT", "NAV_RCL_ACT", "CBRK_SUPPLY_CHK",
                 "COM_OF_LOSS_T", "COM_OBL_ACT", "COM_OBL_RC_ACT", "COM_DISARM_PRFLT", "COM_DISARM_LAND",
                 "MIS_TAKEOFF_ALT", "MPC_XY_P", "MC_ROLLRATE_P", "MAV_SYS_ID"):
        assert name in values, name
    cb = values["CBRK_SUPPLY_CHK"]
    assert cb.param_type == MAV_PARAM_TYPE_INT32
    assert struct.pack("<f", cb.param_value) == struct.pack("<i", 894281)  # the int's bytes, not a cast
    assert decode_value(values["COM_RC_IN_MODE"].param_value, MAV_PARAM_TYPE_INT32) == 4
    assert values["COM_OF_LOSS_T"].param_type == MAV_PARAM_TYPE_REAL32
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)


def test_param_value_golden_bytes():
    """PARAM_VALUE for MAV_SYS_ID = 1 (INT32), exactly as PX4 packs it."""
    b = Bench()
    b.send(m.MAVLink_param_request_read_message(1, 1, b"MAV_SYS_ID", -1))
    pv = b.of_type("PARAM_VALUE")[0]
    frame = bytes(pv.get_msgbuf())
    assert frame[0] == 0xFD and frame[7:10] == b"\x16\x00\x00"  # MAVLink 2, message 22
    payload = frame[10:10 + frame[1]]
    # param_value (float bytes of int32 1), param_count, param_index, param_id, param_type
    assert payload[:4] == b"\x01\x00\x00\x00"
    assert payload[8:18] == b"MAV_SYS_ID"
    assert payload[-1] == MAV_PARAM_TYPE_INT32


def test_param_read_by_index_and_set_int_and_float():
    b = Bench()
    b.send(m.MAVLink_param_request_read_message(1, 1, b"", 0))
    first = b.of_type("PARAM_VALUE")[0]
    assert first.param_index == 0 and first.param_id == sorted(ParamStore().names)[0]
    wire = struct.unpack("<f", struct.pack("<i", 1))[0]
    b.send(m.MAVLink_param_set_message(1, 1, b"COM_OBL_ACT", wire, MAV_PARAM_TYPE_INT32))
    echo = b.of_type("PARAM_VALUE")[-1]
    assert echo.param_id == "COM_OBL_ACT" and decode_value(echo.param_value, echo.param_type) == 1
    assert b.ap.params.get("COM_OBL_ACT") == 1
    b.send(m.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 1.0, MAV_PARAM_TYPE_REAL32))
    assert b.ap.params.get("COM_OF_LOSS_T") == 1.0
    assert b.of_type("PARAM_VALUE")[-1].param_value == 1.0


def test_param_set_with_the_wrong_type_or_name_changes_nothing_and_says_why():
    b = Bench()
    n_before = len(b.of_type("PARAM_VALUE"))
    b.send(m.MAVLink_param_set_message(1, 1, b"COM_OBL_ACT", 1.0, MAV_PARAM_TYPE_REAL32))  # a cast, not bytes
    assert b.ap.params.get("COM_OBL_ACT") == 0
    stands = b.of_type("PARAM_VALUE")[n_before:]
    assert len(stands) == 1 and decode_value(stands[0].param_value, MAV_PARAM_TYPE_INT32) == 0
    assert "mismatch" in b.of_type("STATUSTEXT")[-1].text
    n_before = len(b.of_type("PARAM_VALUE"))
    b.send(m.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, MAV_PARAM_TYPE_REAL32))
    assert len(b.of_type("PARAM_VALUE")) == n_before
    b.send(m.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    assert len(b.of_type("PARAM_VALUE")) == n_before  # PX4 v1.13 stays silent


# ----------------------------------------------------------------------------- timesync / system time
def test_timesync_request_is_answered_with_our_clock_and_their_stamp():
    b = ready_bench()
    b.send(m.MAVLink_timesync_message(0, 123456789))
    ts = b.of_type("TIMESYNC")[-1]
    assert ts.ts1 == 123456789 and ts.tc1 == b.T * 1000  # lockstep: PX4's clock is the simulator's
    b.step(250)
    assert b.of_type("SYSTEM_TIME")


# ----------------------------------------------------------------------------- arming
def test_arming_is_refused_without_a_simulator_and_forced_arming_skips_the_checks():
    b = Bench()
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied" in b.of_type("STATUSTEXT")[-1].text
    assert not b.ap.armed
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, FORCE_MAGIC) == m.MAV_RESULT_ACCEPTED
    assert b.ap.armed
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m.MAV_RESULT_ACCEPTED
    assert not b.ap.armed


def test_arming_on_the_ground_with_a_valid_estimate_shows_in_the_heartbeat():
    b = ready_bench()
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    b.step(250)  # 1 s of vehicle time: in lockstep the HEARTBEAT follows the vehicle clock, as PX4's
    hb = b.of_type("HEARTBEAT")[-1]
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == m.MAV_STATE_ACTIVE


def test_in_lockstep_the_heartbeat_follows_the_vehicle_clock():
    """PX4 in lockstep SITL runs every timer on the simulator's clock: 1 Hz of vehicle time however fast the
    run goes, none while a running simulator pauses; host time again once it has stopped stepping."""
    b = ready_bench()
    n0 = len(b.of_type("HEARTBEAT"))
    b.step(1250)  # 5 s of vehicle time, as fast as the bench goes
    assert len(b.of_type("HEARTBEAT")) - n0 in (5, 6)
    n1 = len(b.of_type("HEARTBEAT"))
    b.advance_host(900_000)  # the simulator pauses (still running: within its idle bound)
    assert len(b.of_type("HEARTBEAT")) == n1
    b.advance_host(10_000_000)  # stopped: the autopilot is alive on the host clock
    assert len(b.of_type("HEARTBEAT")) > n1


def test_auto_disarm_after_com_disarm_prflt_without_takeoff():
    b = ready_bench(params=(("COM_DISARM_PRFLT", 2.0),))
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    b.step(490)  # 1.96 s of vehicle time
    assert b.ap.armed
    b.step(20)
    assert not b.ap.armed
    assert "preflight" in b.of_type("STATUSTEXT")[-1].text


def test_disarm_stays_when_the_simulator_pauses_in_lockstep():
    """Auto-disarm runs on vehicle time: with the simulator paused, nothing times out."""
    b = ready_bench(params=(("COM_DISARM_PRFLT", 2.0),))
    b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    b.advance_host(5_000_000)
    assert b.ap.armed


# ----------------------------------------------------------------------------- modes and offboard
def test_offboard_is_accepted_at_the_first_setpoint_as_px4_v1_13_does():
    # measured on PX4 v1.13.3 (docs/px4.md): the COM_OF_LOSS_T hysteresis delays only the loss
    b = ready_bench()
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint yet
    assert b.ap.mode == "HOLD"
    b.setpoint()
    b.step(1)
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_ACCEPTED
    assert b.ap.mode == "OFFBOARD"
    assert decode_px4_custom_mode(b.ap._msg_heartbeat().custom_mode) == (6, 0)  # what its next HEARTBEAT says


def test_offboard_is_refused_once_the_last_setpoint_is_older_than_com_of_loss_t():
    b = ready_bench()
    b.setpoint()
    loss_steps = int(b.ap.params.get("COM_OF_LOSS_T") * 250) + 5  # 4 ms steps
    b.step(loss_steps)
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_TEMPORARILY_REJECTED


def test_hold_and_land_are_selectable_and_manual_modes_are_refused():
    b = ready_bench()
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 4, 6) == m.MAV_RESULT_ACCEPTED
    assert b.ap.mode == "LAND"
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 4, 3) == m.MAV_RESULT_ACCEPTED
    assert b.ap.mode == "HOLD"
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 2, 0) == m.MAV_RESULT_TEMPORARILY_REJECTED  # ALTCTL needs RC
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 0, 4, 3) == m.MAV_RESULT_DENIED  # no custom-mode flag
    assert b.ap.mode == "HOLD"


def test_offboard_actuator_setpoints_reach_the_motors_through_px4s_mixer():
    b = ready_bench(airframe="quad_w")
    for _ in range(60):
        b.setpoint(0.0)
        b.step(5)
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_ACCEPTED
    controls = [0.05, -0.03, 0.02, 0.4]
    b.send(m.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, controls + [0, 0, 0, 0]))
    b.step(1)
    out = [x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"][-1]
    want = Px4Mixer("quad_w").mix(*controls)
    assert out.controls[:4] == pytest.approx(list(want), abs=1e-7)
    assert out.mode == m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED and out.flags == 1
    assert out.time_usec == b.T


# ----------------------------------------------------------------------------- lockstep
def test_each_hil_sensor_gets_exactly_one_actuator_message_with_its_time():
    b = Bench()
    b.connect_sim()
    b.step(30)
    acts = [x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert [a.time_usec for a in acts] == [STEP_US * k for k in range(1, 31)]
    assert all(a.controls[:4] == [0, 0, 0, 0] and a.mode == 1 for a in acts)  # disarmed: zeros


def test_a_frame_fed_one_byte_at_a_time_runs_the_cycle_only_when_the_step_is_complete():
    b = Bench()
    b.connect_sim()
    data = b.sensor_bytes(STEP_US)
    for i in range(len(data) - 1):
        b.ap.receive_hil(data[i:i + 1], b.now)
        b.drain()
        assert not [x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"], i
    b.ap.receive_hil(data[-1:], b.now)
    b.drain()
    acts = [x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert [a.time_usec for a in acts] == [STEP_US]


@pytest.mark.parametrize("ahead_us", [2**63 + 5, 2**53 + 1, 10_000_000], ids=["beyond-int64", "beyond-float64",
                                                                              "10-s-ahead"])
def test_a_ground_truth_stamped_far_ahead_never_holds_the_estimate(ahead_us):
    """One hostile HIL_STATE_QUATERNION stamped far ahead: dropped (beyond MAX_TIME_US) or superseded by the
    next step's truth. The estimate goes on following the simulator as that of a twin that never got it."""
    benches = [Bench(), Bench()]
    for k in range(120):  # a slow climb, 1 mm a step
        for j, b in enumerate(benches):
            if k == 0:
                b.connect_sim()
            b.T += STEP_US
            b.now += STEP_US
            b.ap.receive_hil(b.sensor_bytes(b.T, z_m=1e-3 * k), b.now)
            if k == 5 and j == 1:
                rejected = b.ap.statistics.rejected_out_of_range
                b.ap.receive_hil(b.sim.send(m.MAVLink_hil_state_quaternion_message(
                    b.T + ahead_us, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)), b.now)
                assert b.ap.statistics.rejected_out_of_range == rejected + (b.T + ahead_us > 2**53)
            b.timers()
            b.drain()
    twin, hit = (b.ap.estimate.position_m[2] for b in benches)
    assert twin == pytest.approx(0.119, abs=0.03)
    assert hit == pytest.approx(twin, abs=1e-3)


def test_missing_ground_truth_delays_a_step_by_at_most_the_bound():
    b = Bench(truth_wait_us=20_000)
    b.connect_sim()
    b.step(3)
    sensor_only = b.sim.send(m.MAVLink_hil_sensor_message(b.T + STEP_US, 0, 0, -9.81, 0, 0, 0, 0.2, 0, 0.4,
                                                          955, 0, 488, 20, 7167, 0))
    b.ap.receive_hil(sensor_only, b.now)
    b.drain()
    n = len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"])
    assert n == 3
    b.advance_host(19_000, tick_us=1000)
    assert len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == 3
    b.advance_host(2_000, tick_us=1000)
    assert len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == 4
    assert b.ap.statistics.truth_waits_timed_out == 1


def _odometry_stamps(b: Bench, since: int) -> list[int]:
    return [x.time_usec for x in b.api_log[since:] if x.get_type() == "ODOMETRY"]


def test_a_lockstep_companion_holds_each_step_until_its_matching_setpoint():
    b = ready_bench()
    b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, STEP_US)
    start = len(b.api_log)
    b.step(1)
    T = _odometry_stamps(b, start)[-1]
    b.setpoint(0.0, stamp=T)  # the echo makes us a lockstep companion
    start_h = len(b.hil_log)
    # next step: held until the companion answers this step's ODOMETRY
    b.T += STEP_US
    b.now += STEP_US
    b.ap.receive_hil(b.sensor_bytes(b.T), b.now)
    b.drain()
    acts = lambda: [x for x in b.hil_log[start_h:] if x.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert acts() == []
    b.setpoint(0.0, stamp=b.T - STEP_US)  # stale answer: still held
    assert acts() == []
    b.setpoint(0.0, stamp=b.T)
    assert [a.time_usec for a in acts()] == [b.T]
    assert b.ap.statistics.companion_matched == 1


def test_a_silent_companion_costs_one_bounded_wait_then_the_mock_runs_free():
    b = ready_bench(companion_wait_us=100_000)
    b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ODOMETRY, STEP_US)
    start = len(b.api_log)
    b.step(1)
    b.setpoint(0.0, stamp=_odometry_stamps(b, start)[-1])
    start_h = len(b.hil_log)
    b.T += STEP_US
    b.ap.receive_hil(b.sensor_bytes(b.T), b.now)
    b.advance_host(99_000, tick_us=1000)
    assert not [x for x in b.hil_log[start_h:] if x.get_type() == "HIL_ACTUATOR_CONTROLS"]
    b.advance_host(2_000, tick_us=1000)
    assert len([x for x in b.hil_log[start_h:] if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == 1
    assert b.ap.statistics.companion_timeouts == 1
    b.step(5)  # no longer waiting
    assert len([x for x in b.hil_log[start_h:] if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == 6


# ----------------------------------------------------------------------------- failsafe with real physics
class Flight:
    """The mock flying the real simulator in-process (HIL core <-> mock core, no sockets)."""

    def __init__(self, step_us: int = STEP_US, **cfg) -> None:
        p = VehicleParams()
        sc = SimConfig(rates=RatesConfig(esc_hz=2000.0, physics_hz=1000.0, controller_hz=1000.0),
                       esc=EscConfig(mode="open_loop"))
        self.sim = Simulator(p, sc, NoWind(), AeroParams(), SensorSuite(SensorConfig(), np.random.default_rng(1)),
                             None, np.random.default_rng(2))
        from sim.config import InitialState

        self.sim.reset(InitialState())
        self.step_us = step_us
        self.hil = HilSimulatorCore(self.sim, HilConfig.for_step(step_us))
        cfg.setdefault("esc_mode", "open_loop")
        self.b = Bench(**cfg)
        self.b.ap = MockAutopilot(AutopilotConfig(**cfg), p, now_us=0)
        self.b.capture_hil = False
        self.hil.on_connect()
        self.b.ap.hil_connected(0)

    def run(self, steps: int, thrust: float | None = None) -> None:
        b = self.b
        for _ in range(steps):
            b.now += self.step_us
            self.hil.receive_data(b.ap.data_to_send_hil())
            if self.hil.ready_to_step():
                self.hil.step()
            b.ap.receive_hil(self.hil.data_to_send(), b.now)
            if thrust is not None:
                b.ap.receive_mavlink(b.gcs.send(m.MAVLink_set_actuator_control_target_message(
                    0, 0, 1, 1, [0, 0, 0, thrust, 0, 0, 0, 0])), b.now, 0)
            b.timers()
            b.api_in.receive_data(b.ap.data_to_send(0))
            b.api_log += list(b.api_in.events())


def test_the_mock_follows_the_simulators_step_whatever_it_is():
    """A simulator stepping 1000 us (a 1 kHz controller): the mock learns the step from two HIL_SENSORs,
    asks its ground truth, ODOMETRY and ESC telemetry at that step, never waits out a missing truth,
    runs its PX4-style controller at 1 kHz and integrates the battery over the true time."""
    used = {}
    for step in (4000, 1000):
        f = Flight(step_us=step, params=(("MIS_TAKEOFF_ALT", 1.0),))
        b = f.b
        n = 1_000_000 // step
        f.run(n)
        assert b.ap.hil_step_us == step and b.ap.flight.rate_hz == 1e6 / step
        assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
        assert b.ack(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, *[float("nan")] * 4) == m.MAV_RESULT_ACCEPTED
        f.run(5 * n // 2)
        assert b.ap.mode == "HOLD" and f.sim.truth.position_m[2] == pytest.approx(1.0, abs=0.2)
        assert b.ap.flight.pid().rate_hz == 1e6 / step
        st = b.ap.statistics
        assert st.truth_waits_timed_out == 0 and st.cycles == f.hil.statistics.steps
        streams = {s.msg_id: s.interval_us for s in f.hil._streams}
        assert streams[m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION] == step
        assert streams[m.MAVLINK_MSG_ID_ODOMETRY] == step and streams[MAVLINK_MSG_ID_ESC_STATUS] == step
        used[step] = b.ap._battery_mah
    assert used[1000] == pytest.approx(used[4000], rel=0.05) and used[1000] > 0


def test_offboard_loss_triggers_hold_then_land_then_disarm():
    f = Flight(params=(("COM_FAIL_ACT_T", 1.0), ("COM_DISARM_LAND", 1.0)))
    b = f.b
    f.run(100)
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    f.run(300, thrust=0.0)
    assert b.ack(m.MAV_CMD_DO_SET_MODE, 1, 6, 0) == m.MAV_RESULT_ACCEPTED
    f.run(200, thrust=0.48)  # climb on raw thrust (hover is ~0.44), then about hover
    f.run(100, thrust=0.43)
    assert 0.5 < f.sim.truth.position_m[2] < 3.0 and not b.ap.landed
    # the companion goes silent: COM_OF_LOSS_T (0.5 s) later, HOLD
    f.run(120)
    assert b.ap.mode == "OFFBOARD"
    f.run(10)
    assert b.ap.mode == "HOLD" and b.ap.failsafe
    assert any("offboard" in x.text for x in b.of_type("STATUSTEXT"))
    # COM_FAIL_ACT_T (1 s) later, COM_OBL_ACT 0: LAND
    f.run(240)
    assert b.ap.mode == "HOLD"
    f.run(15)
    assert b.ap.mode == "LAND"
    f.run(2500)  # descend, detect the landing, disarm after COM_DISARM_LAND
    assert not b.ap.armed and b.ap.landed
    assert f.sim.truth.position_m[2] == pytest.approx(0.0, abs=0.05) and not f.sim.truth.crashed
    assert abs(f.sim.truth.position_m[0]) < 0.3 and abs(f.sim.truth.position_m[1]) < 0.3
    assert "landing detected" in b.of_type("STATUSTEXT")[-1].text


# ----------------------------------------------------------------------------- parameter encoding
def test_int32_parameters_round_trip_bytewise_through_a_float32():
    from hypothesis import given, strategies as st

    from bridge.mavlink.params import ParamError, encode_value

    @given(st.integers(min_value=-(2**31), max_value=2**31 - 1))
    def round_trip(v: int) -> None:
        try:
            wire = encode_value(v, MAV_PARAM_TYPE_INT32)
        except ParamError:
            # only the int32 patterns that are signalling NaNs as a float32 cannot ride on a Python float
            bits = v & 0xFFFFFFFF
            assert (bits & 0x7F800000) == 0x7F800000 and not bits & 0x00400000 and bits & 0x003FFFFF
            return
        assert struct.pack("<f", wire) == struct.pack("<i", v)
        assert decode_value(wire, MAV_PARAM_TYPE_INT32) == v

    round_trip()
    assert encode_value(-1, MAV_PARAM_TYPE_INT32) != encode_value(-1, MAV_PARAM_TYPE_INT32)  # a NaN, bytes kept
    assert struct.pack("<f", encode_value(-1, MAV_PARAM_TYPE_INT32)) == b"\xff\xff\xff\xff"


def test_parameter_table_defaults_are_px4s_headless_sitl_values():
    p = ParamStore()
    assert p.get("COM_RC_IN_MODE") == 4 and p.get("COM_RCL_EXCEPT") == 4
    assert p.get("NAV_DLL_ACT") == 0 and p.get("NAV_RCL_ACT") == 0 and p.get("CBRK_SUPPLY_CHK") == 894281
    assert p.get("COM_OF_LOSS_T") == 0.5 and p.get("COM_DISARM_PRFLT") == 10.0 and p.get("COM_DISARM_LAND") == 2.0
    assert list(p.names) == sorted(p.names)  # PX4 serves them in alphabetical order
    with pytest.raises(ValueError):
        p.set("COM_OBL_ACT", 99)  # outside [min, max]


# ----------------------------------------------------------------------------- the complementary filter
def test_the_complementary_filter_from_hil_sensor_and_gps_flies_takeoff_and_hold():
    from bridge.mavlink.estimator import EstimatorConfig

    f = Flight(estimator=EstimatorConfig(kind="complementary"), params=(("MIS_TAKEOFF_ALT", 2.0),))
    b = f.b
    f.run(300)  # 1.2 s: attitude from gravity and the magnetometer, position from GPS (10 Hz) and baro
    e, tr = b.ap.estimate, f.sim.truth
    assert e.attitude_valid and e.position_valid
    assert np.degrees(np.abs(e.euler_rad - tr.euler_rad)).max() < 1.5
    assert b.ack(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    assert b.ack(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, *[float("nan")] * 4) == m.MAV_RESULT_ACCEPTED
    att_err, pos_err = [], []
    for _ in range(12):
        f.run(125)
        att_err.append(np.degrees(np.abs(b.ap.estimate.euler_rad - tr.euler_rad)).max())
        pos_err.append(float(np.linalg.norm(b.ap.estimate.position_m - tr.position_m)))
    assert b.ap.mode == "HOLD" and not tr.crashed
    assert tr.position_m[2] == pytest.approx(2.0, abs=0.4)
    assert max(att_err) < 2.0 and max(pos_err) < 0.4


def test_the_ground_truth_estimate_has_the_configured_delay_and_noise():
    from bridge.mavlink.estimator import EstimatorConfig

    b = Bench(estimator=EstimatorConfig(delay_us=8000, dequantize_gain=0.0))
    b.connect_sim()
    for _ in range(40):  # climbing 1 mm per step in the scripted truth
        b.T += STEP_US
        b.now += STEP_US
        b.ap.receive_hil(b.sensor_bytes(b.T, z_m=b.T * 0.25e-6), b.now)
        b.drain()
    # the local origin is the first sample (T = 4000); the estimate is two steps old
    assert b.ap.estimate.position_m[2] == pytest.approx((b.T - 8000 - 4000) * 0.25e-6, abs=2e-4)
    assert b.ap.estimate.position_m[2] != pytest.approx((b.T - 4000) * 0.25e-6, abs=2e-4)
    noisy = Bench(estimator=EstimatorConfig(position_noise_m=0.1, attitude_noise_rad=0.01))
    noisy.connect_sim()
    zs, rolls = [], []
    for _ in range(400):
        noisy.step(1)
        zs.append(noisy.ap.estimate.position_m[2])
        rolls.append(noisy.ap.estimate.euler_rad[0])
    assert np.std(zs) == pytest.approx(0.1, rel=0.15) and abs(np.mean(zs)) < 0.02
    assert np.std(rolls) == pytest.approx(0.01, rel=0.2)


def test_heartbeat_golden_bytes():
    """The mock's first HEARTBEAT, byte for byte, from MAVLink 2's frame layout (disarmed, HOLD)."""
    from bridge.mavlink.core import crc_x25

    ap = MockAutopilot(AutopilotConfig(), now_us=0)
    ap.handle_timer(0)
    frame = ap.data_to_send(0)
    payload = struct.pack("<IBBBBB", (4 << 16) | (3 << 24), 2, 12, 1 | 4 | 8 | 16, 3, 3)  # PX4: AUTO.LOITER
    header = bytes([0xFD, len(payload), 0, 0, 0, 1, 1, 0, 0, 0])  # seq 0, system 1, component 1, msg 0
    crc = crc_x25(header[1:] + payload, 50)  # HEARTBEAT's CRC_EXTRA
    assert frame == header + payload + struct.pack("<H", crc)


def test_a_simulator_whose_clock_restarts_is_a_new_session_with_vehicle_time_kept_monotonic():
    """Over UDP a restarted simulator has no connect event: its clock going back says it."""
    b = ready_bench()
    b.step(250)
    t_before = b.ap.t_us
    b.T = 0  # the simulator restarted
    b.step(10)
    assert "Simulator restarted" in [x.text for x in b.of_type("STATUSTEXT")]
    acts = [x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert acts[-1].time_usec == b.T  # lockstep answers carry the new simulator's clock
    assert b.ap.t_us > t_before  # while PX4-side time never goes back
    assert b.ap.estimate.valid


def test_odometry_from_the_simulator_gives_the_estimate_float_precision():
    """A simulator may also send ODOMETRY (local NED, float32; PX4 takes it as vision/mocap odometry):
    the ground-truth estimate then takes position and velocity from it, free of the 1e-7 deg / mm
    quantization of HIL_STATE_QUATERNION, and the cycle waits for both messages of the step."""
    b = Bench()
    b.connect_sim()
    odo = MavlinkConnection(1, 52)
    nan21 = [float("nan")] + [0.0] * 20

    def odometry(T: int, y_east: float) -> bytes:
        return odo.send(m.MAVLink_odometry_message(T, 1, 1, 0.0, y_east, 0.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                                   nan21, nan21, 0, 0, 100))

    for k in range(5):
        b.T += STEP_US
        b.ap.receive_hil(b.sensor_bytes(b.T) + odometry(b.T, 0.0), b.now)
    b.drain()
    n_acts = len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"])
    b.T += STEP_US
    b.ap.receive_hil(b.sensor_bytes(b.T), b.now)  # the step's truth, but not yet its ODOMETRY
    b.drain()
    assert len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == n_acts
    b.ap.receive_hil(odometry(b.T, 0.001234), b.now)
    b.drain()
    assert len([x for x in b.hil_log if x.get_type() == "HIL_ACTUATOR_CONTROLS"]) == n_acts + 1
    assert b.ap.estimate.position_m[0] == pytest.approx(0.001234, abs=1e-7)  # east, below 1e-7 deg


def test_odometry_can_come_at_px4s_cadence_whatever_is_asked():
    # PX4 SITL in lockstep gave ODOMETRY every 8 ms when asked for 4 ms (docs/px4.md)
    b = ready_bench(api_odometry_min_interval_us=8000)
    assert b.ack(m.MAV_CMD_SET_MESSAGE_INTERVAL, float(m.MAVLINK_MSG_ID_ODOMETRY), 4000.0) == m.MAV_RESULT_ACCEPTED
    start = len(b.api_log)
    b.step(100)  # 0.4 s of 4 ms steps
    stamps = [o.time_usec for o in b.of_type("ODOMETRY", start)]
    assert len(stamps) > 10 and min(np.diff(stamps)) >= 8000
