"""A mock PX4 autopilot without sockets or clocks (sans-IO): bytes in, bytes out, ``now_us`` passed in.

How it works. ``MockAutopilot`` has one HIL link (to the simulator, which it
connects to as PX4's ``simulator_mavlink`` does) and one or more MAVLink API
links (companion on 14540, ground station on 14550). The transport feeds
received bytes with ``receive_hil(data, now_us)`` / ``receive_mavlink(data,
now_us, link)``, sends what ``data_to_send_hil()`` / ``data_to_send(link)``
return, and calls ``handle_timer(now_us)`` when ``get_timer()`` says.

Two clocks, as in PX4 SITL:

- **Vehicle time** ``t_us``: in lockstep it is the simulator's, set by each
  HIL_SENSOR.time_usec (PX4's clock in lockstep); free-running (``lockstep``
  off) it is the host clock since boot. Control, failsafe timers, the
  offboard-stream rules, the land detector and every telemetry stream run on
  it, so in lockstep nothing happens while the simulator pauses.
- **Host time** ``now_us``: heartbeats (1 Hz, also before a simulator is
  there, so clients discover the system), the bounds on lockstep waits, and
  status messages while no simulator runs.

One HIL step (PX4's cycle). HIL_SENSOR(T) opens a step; the simulator then
sends the rest of that step (HIL_GPS, HIL_STATE_QUATERNION, ESC_STATUS, ...).
The cycle runs on a message, never on how the bytes were chunked: on
HIL_STATE_QUATERNION(T) when the ground-truth estimator gets the truth every
step (and on the later of it and ODOMETRY(T) when the simulator also sends
that float-precision pose), else on HIL_SENSOR(T) itself (as PX4 runs on the
IMU sample); what follows the trigger in the step (ESC_STATUS, GPS) is used
at the next step.
The step is the simulator's, whatever it is (PX4 SITL's 4000 us, or 1000 us
for a 1 kHz controller): learnt from the first two HIL_SENSORs, it sets the
intervals asked of the simulator (HIL_STATE_QUATERNION, ODOMETRY, ESC_STATUS
at every step) and the rate of the mock's own PX4-style controller; battery
use is integrated over vehicle time.
A missing truth costs at most ``truth_wait_us`` of host time. A cycle:
estimate -> commander (offboard stream checks, failsafe, land detector,
auto-disarm) -> telemetry due at t -> motor outputs -> one
HIL_ACTUATOR_CONTROLS carrying T (lockstep flag set).

The step is lean (one HIL step every millisecond in ``--mode mock``): the
step's messages and the companion's actuator setpoint come from the parser as
payload tuples (``core.set_lean``; what the mock never reads is counted and
dropped undecoded), the estimator works on floats, the parameters the
commander reads every step are derived once per change (``_CommanderLimits``),
the per-step and 30-100 Hz streams are packed straight into their wire layout
(``_FAST_STREAMS``), and the offboard actuator path's PX4 mixer runs compiled
(``controllers.px4_mixer_kernel``, loaded by ``warm_up_compiled_baseline``). Every one of them
computes the floats and bytes of the formulation it replaces (numpy's matrix
products are kept where they round their own way); tests/test_autopilot_lean.py
and tests/test_lean_endpoints.py compare them.

Lockstep through the companion. A companion that echoes the ``time_usec``
of the ODOMETRY it used in its SET_ACTUATOR_CONTROL_TARGET.time_usec (or
``time_boot_ms`` of SET_ATTITUDE_TARGET) is detected as a lockstep companion.
From then on, on every step where ODOMETRY went to it, the step's
HIL_ACTUATOR_CONTROLS waits until the setpoint answering that ODOMETRY has
arrived, so the whole chain is deterministic. The wait is bounded by
``companion_wait_us`` of host time: then the last setpoint (or the failsafe)
is used, the miss is counted and the companion is treated as free-running
until it echoes again. Without such a companion nothing waits.
``companion_gate_us`` (``--wait-companion``) also holds one early step (the
first at vehicle time >= ``companion_gate_start_us``, 0.2 s, by which the
simulator has left its free-running boot) until a companion echoes its
ODOMETRY, re-sending the step's HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE and
ODOMETRY every 50 ms; the API links stay silent before that step. So the
simulator does not run ahead while the companion starts, and with the
companion sending its commands together with its setpoints (offboard.py) a
mock run is deterministic, over sockets too (byte-identical logs).

Commander, as PX4 v1.13 (differences in docs below):
- Arming (MAV_CMD_COMPONENT_ARM_DISARM 400, force 21196 skips checks) needs a
  simulator, a valid estimate, the vehicle landed, and an armable mode (HOLD,
  LAND, TAKEOFF, or OFFBOARD with its setpoint stream available). Denied ->
  MAV_RESULT_TEMPORARILY_REJECTED and a STATUSTEXT, as PX4. Disarming in the
  air needs the force value. Auto-disarm: COM_DISARM_PRFLT after arming
  without takeoff, COM_DISARM_LAND after landing.
- Modes (DO_SET_MODE 176 with PX4's custom mode, or SET_MODE): HOLD
  (AUTO.LOITER), LAND (AUTO.LAND), TAKEOFF (AUTO.TAKEOFF, then HOLD), OFFBOARD.
  OFFBOARD is accepted only when setpoints have streamed above 2 Hz for at
  least 1 s. Manual modes are refused (the mock has no RC).
- Offboard: SET_ACTUATOR_CONTROL_TARGET group 0 (roll, pitch, yaw, thrust)
  through the airframe's PX4 mixer (quad_x, or quad_w as PX4's iris) straight
  to the motor outputs; SET_ATTITUDE_TARGET (body rates + thrust, or attitude
  + thrust) through the PX4-style rate/attitude controller; and
  SET_POSITION_TARGET_LOCAL_NED (position) through the position controller.
- Offboard loss longer than COM_OF_LOSS_T while armed in OFFBOARD: failsafe.
  HOLD for COM_FAIL_ACT_T, then COM_OBL_ACT (0 land, 1 hold, 2 return = land
  here), then the landing ends with the auto-disarm. The failsafe modes are
  flown by ``controllers.px4_pid``.

Hostile input (checked at this boundary; nothing from a peer can raise or reach a controller):
- A setpoint whose *used* fields (by its type_mask) are not finite is dropped
  and counted (``rejected_non_finite``); one with a finite value beyond the
  mock's bounds (position ``MAX_SETPOINT_POSITION_M``, velocity
  ``MAX_SETPOINT_SPEED_M_S``, body rate ``MAX_SETPOINT_RATE_RAD_S``) likewise
  (``rejected_out_of_range``). A dropped setpoint does not feed the stream:
  the previous one holds and, if they continue, COM_OF_LOSS_T's failsafe
  takes over, as PX4's offboard timeout does.
- A COMMAND_LONG/INT with a parameter it uses non-finite or out of range
  (arm: param1 0/1, param2 finite or NaN = not set; set mode: param1..3 in 0..255;
  takeoff: param7 NaN (default) or a finite altitude within
  ``MAX_ALTITUDE_M``; message interval: param2 finite, <= ``MAX_INTERVAL_US``)
  is answered MAV_RESULT_DENIED and counted (``commands_denied``).
- HIL messages from the simulator with non-finite fields, a non-unit
  quaternion or latitude/longitude outside +-90/+-180 deg are not given to
  the estimator (counted as above); a HIL_SENSOR still clocks its step (so
  lockstep goes on), the estimate holds. A HIL_SENSOR, HIL_STATE_QUATERNION
  or ODOMETRY time beyond ``MAX_TIME_US`` is dropped; a HIL_SENSOR one more
  than ``MAX_HIL_JUMP_US`` ahead of the last starts a new session, as one
  that goes back by more than 1 s does; a truth sample stamped before the
  newest one drops the newer ones (a clock that went back), so no stray time
  ahead holds the estimate.
- Who may change the vehicle's state: only system ids in
  ``trusted_system_ids`` (empty: any system id but 0, MAVLink's broadcast id,
  which no sender may use). From any other system, a command that changes
  state (arm, mode, take-off, land, message intervals: every COMMAND_LONG/INT
  but the read-only ones in ``READ_ONLY_COMMANDS``) is answered
  MAV_RESULT_DENIED and counted (``untrusted_commands``), and setpoints,
  PARAM_SET and SET_MODE are dropped and counted (``untrusted_dropped``).
  Telemetry requests, parameter reads and TIMESYNC are answered to anyone on
  the link. Which *address* is the link's peer is the transport's business
  (``autopilot_server.UdpLink``: the configured remote only).
- Signing (``signing``, a ``core.SigningConfig``): every API link signs what it
  sends (link id = the link's index) and takes only frames signed with the key;
  unsigned, wrongly signed and replayed frames are dropped and counted in the
  link's statistics (core.py, "Signing").
- API datagrams longer than ``max_datagram_bytes`` are dropped whole
  (``oversized_datagrams``): the parser's cost is per byte, so this bounds the
  cost of one datagram.
- A controller whose state or output goes non-finite (position/rate control,
  mixer) is reset, counted (``controller_resets``) and the vehicle enters the
  failsafe (HOLD, then COM_OBL_ACT), flown by the freshly reset baseline; an
  estimate that goes non-finite resets the estimator (``estimator_resets``).

Where the mock differs from PX4:
- it answers from the first HIL step (PX4 boots for ~0.5 s of sim time) and
  sends heartbeats on the host clock, also before a simulator is there
  (unless the startup gate is on; PX4 lockstep SITL is silent until then);
- it accepts SET_ACTUATOR_CONTROL_TARGET in lockstep (PX4 v1.13's lockstep
  build refuses it; only ``px4_sitl_nolockstep`` takes it);
- the state estimate is the simulator's ground truth (with optional noise and
  delay) or a complementary filter, not EKF2; the land detector is PX4's
  simplified (throttle / vertical and horizontal movement / LNDMC_TRIG_TIME);
- the failsafe holds for COM_FAIL_ACT_T (v1.14's parameter) before
  COM_OBL_ACT, and latches until a mode is selected again (v1.14); RETURN is
  flown as LAND; HOLD holds the position where it was entered (PX4 brakes to
  a stop first);
- the baseline flying HOLD/LAND/TAKEOFF is ``controllers.px4_pid`` with its
  thrust scaled to the simulator's ESC (THR_MDL_FAC 1 behind a speed-loop
  ESC), while offboard actuator setpoints go through the THR_MDL_FAC
  parameter's mixer (0 by default, as PX4);
- no mission, RC, geofence, calibration, logging or MAVLink FTP;
  ``_HASH_CHECK`` is not sent; parameters are range-checked on PARAM_SET
  (PX4 accepts any value).
"""

from __future__ import annotations

import math
import struct
from collections import deque, namedtuple
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from controllers.types import FlatReference, FrameMeasurement
from sim.frames import wrap_angle
from sim.params import VehicleParams

from . import units
from .battery_kernel import consumed_mah
from .core import (MAVLINK_MSG_ID_ESC_STATUS, MAVLink_esc_status_message, MavlinkConnection, MavlinkLocalError,
                   SigningConfig, mavlink2)
from .estimator import EstimatorConfig, StateEstimate, estimate_finite, make_estimator
from .params import ParamError, ParamStore, param_id_str

m = mavlink2

__all__ = [
    "AIRFRAME_TUNING", "AutopilotConfig", "MockAutopilot", "AutopilotStatistics", "px4_custom_mode", "decode_px4_custom_mode",
    "MODE_CODES", "PX4_MAIN_OFFBOARD", "PX4_MAIN_AUTO", "PX4_SUB_LOITER", "PX4_SUB_LAND", "PX4_SUB_TAKEOFF",
    "FORCE_MAGIC", "DEFAULT_ONBOARD_RATES_HZ", "DEFAULT_NORMAL_RATES_HZ",
    "MAX_SETPOINT_POSITION_M", "MAX_SETPOINT_SPEED_M_S", "MAX_SETPOINT_RATE_RAD_S", "MAX_ALTITUDE_M",
    "MAX_INTERVAL_US", "MAX_TIME_US", "MAX_HIL_JUMP_US", "READ_ONLY_COMMANDS", "warm_up_compiled_baseline",
]

# ----------------------------------------------------------------------------- PX4 modes
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 5, 6, 7, 8
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION = 1, 2, 3, 4
PX4_SUB_RTL, PX4_SUB_LAND = 5, 6
FORCE_MAGIC = 21196

Mode = Literal["HOLD", "LAND", "TAKEOFF", "OFFBOARD"]
MODE_CODES: dict[str, tuple[int, int]] = {
    "HOLD": (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    "LAND": (PX4_MAIN_AUTO, PX4_SUB_LAND),
    "TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
    "OFFBOARD": (PX4_MAIN_OFFBOARD, 0),
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: main mode in byte 2, sub mode in byte 3."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def _mode_from_codes(main: int, sub: int) -> str | None:
    if main == PX4_MAIN_OFFBOARD:
        return "OFFBOARD"
    if main == PX4_MAIN_AUTO:
        return {PX4_SUB_LOITER: "HOLD", PX4_SUB_LAND: "LAND", PX4_SUB_TAKEOFF: "TAKEOFF",
                PX4_SUB_RTL: "RTL", PX4_SUB_MISSION: "MISSION", PX4_SUB_READY: "READY"}.get(sub, "AUTO?")
    return {PX4_MAIN_MANUAL: "MANUAL", PX4_MAIN_ALTCTL: "ALTCTL", PX4_MAIN_POSCTL: "POSCTL",
            PX4_MAIN_ACRO: "ACRO", PX4_MAIN_STABILIZED: "STABILIZED", PX4_MAIN_RATTITUDE: "RATTITUDE"}.get(main)


# ----------------------------------------------------------------------------- telemetry
MSG_IDS: dict[str, int] = {
    "SYS_STATUS": m.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": m.MAVLINK_MSG_ID_SYSTEM_TIME,
    "GPS_RAW_INT": m.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": m.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": m.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HIGHRES_IMU": m.MAVLINK_MSG_ID_HIGHRES_IMU,
    "BATTERY_STATUS": m.MAVLINK_MSG_ID_BATTERY_STATUS,
    "HOME_POSITION": m.MAVLINK_MSG_ID_HOME_POSITION,
    "EXTENDED_SYS_STATE": m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "ESC_STATUS": MAVLINK_MSG_ID_ESC_STATUS,
    "GPS_GLOBAL_ORIGIN": m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "ODOMETRY": m.MAVLINK_MSG_ID_ODOMETRY,
    "ACTUATOR_OUTPUT_STATUS": m.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    "SERVO_OUTPUT_RAW": m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "VFR_HUD": m.MAVLINK_MSG_ID_VFR_HUD,
}
_NAME_OF = {v: k for k, v in MSG_IDS.items()}
_ID_ODOMETRY = m.MAVLINK_MSG_ID_ODOMETRY
_ID_HIL_SENSOR = m.MAVLINK_MSG_ID_HIL_SENSOR
_ID_HIL_STATE_QUATERNION = m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
_ID_SET_ACTUATOR_CONTROL_TARGET = m.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
# Decoding only what is read (core.set_lean). From the simulator, each step's messages as payload tuples,
# the slow ones (GPS, battery, commands) as messages, the rest counted and dropped; from a companion, its
# per-step setpoint as a tuple, what _on_api_message handles as messages, the rest counted and dropped.
_HIL_LEAN = (_ID_HIL_SENSOR, _ID_HIL_STATE_QUATERNION, MAVLINK_MSG_ID_ESC_STATUS, _ID_ODOMETRY)
_HIL_READ = frozenset(_HIL_LEAN + (m.MAVLINK_MSG_ID_HIL_GPS, m.MAVLINK_MSG_ID_BATTERY_STATUS,
                                   m.MAVLINK_MSG_ID_COMMAND_LONG))
_API_LEAN = (_ID_SET_ACTUATOR_CONTROL_TARGET,)
_API_READ = frozenset(_API_LEAN + (
    m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_COMMAND_LONG, m.MAVLINK_MSG_ID_COMMAND_INT,
    m.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, m.MAVLINK_MSG_ID_PARAM_REQUEST_READ, m.MAVLINK_MSG_ID_PARAM_SET,
    m.MAVLINK_MSG_ID_SET_MODE, m.MAVLINK_MSG_ID_TIMESYNC))


def _payload_fields(msg: Any) -> tuple:
    """A pymavlink message's fields as core.set_lean hands them out: wire order, arrays spread."""
    out: list = []
    for name in msg.ordered_fieldnames:
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)):
            out += v
        else:
            out.append(v)
    return tuple(out)


def _hil_skip_ids() -> tuple[int, ...]:
    return tuple(mid for mid in m.mavlink_map if mid not in _HIL_READ)


def _api_skip_ids() -> tuple[int, ...]:
    return tuple(mid for mid in m.mavlink_map if mid not in _API_READ)


# HIL_SENSOR's payload with its field names, for an estimator that reads it (on_sensor) and HIGHRES_IMU
_HilSensorView = namedtuple("_HilSensorView", m.MAVLink_hil_sensor_message.ordered_fieldnames)  # type: ignore[misc]
# what the per-step messages are packed with (send_fields)
_ODOMETRY = m.MAVLink_odometry_message
_EXTENDED_SYS_STATE = m.MAVLink_extended_sys_state_message
_HIL_ACTUATOR_CONTROLS = m.MAVLink_hil_actuator_controls_message
_FRAME_LOCAL_NED, _FRAME_BODY_FRD = m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD
_S_HALF = math.sqrt(0.5)  # units._swap_quat's s
# (estimator._PUT9's in-place fill of a float64 array)
_PUT3, _PUT4, _PUT9 = struct.Struct("3d").pack_into, struct.Struct("4d").pack_into, struct.Struct("9d").pack_into
# ... and read back from float64 arrays of our own (struct is at work every step anyway; numpy's tolist
# path would be one more to bring into the cache each step): the same floats as .tolist()
_GET3, _GET4 = struct.Struct("3d").unpack_from, struct.Struct("4d").unpack_from
_GET16 = struct.Struct("16d").unpack_from
# ODOMETRY's wire layout (<Qfff4fffffff21f21fBBBBb) in two parts: what changes every step, the rest
_ODOMETRY_HEAD = struct.Struct("<Q13f")
_ODOMETRY_TAIL = struct.Struct("<21f21fBBBBb")
assert _ODOMETRY_HEAD.size + _ODOMETRY_TAIL.size == _ODOMETRY.unpacker.size
_NAN21 = (float("nan"),) + (0.0,) * 20  # covariance unknown (MAVLink: NaN in the first element)
_MODE_DISARMED = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_MODE_ARMED = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED
# HIL_ACTUATOR_CONTROLS (<QQ16fB): time_usec, flags, controls[0:4]; then controls[4:16] = 0 and mode
_ID_HIL_ACTUATOR_CONTROLS = _HIL_ACTUATOR_CONTROLS.id
_HIL_AC_HEAD = struct.Struct("<QQ4f")
_HIL_AC_TAIL = {mode: bytes(48) + bytes((mode,)) for mode in (_MODE_DISARMED, _MODE_ARMED)}
assert _HIL_AC_HEAD.size + 49 == _HIL_ACTUATOR_CONTROLS.unpacker.size
_ID_EXTENDED_SYS_STATE = _EXTENDED_SYS_STATE.id
_ESC_PACK, _ESC_CRC_EXTRA = MAVLink_esc_status_message.unpacker.pack, MAVLink_esc_status_message.crc_extra
_EXT_STATE_PAYLOAD = {code: _EXTENDED_SYS_STATE.unpacker.pack(m.MAV_VTOL_STATE_UNDEFINED, code)
                      for code in range(5)}  # MAV_LANDED_STATE 0..4
_DEFAULT_STEP_US = 4000  # PX4 SITL's 250 Hz, until the simulator's own step is known

# PX4 v1.13's "onboard" (companion, 14540) and "normal" (GCS, 14550) stream sets, approximately.
DEFAULT_ONBOARD_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("SYS_STATUS", 5.0), ("SYSTEM_TIME", 1.0), ("GPS_RAW_INT", 5.0), ("ATTITUDE", 100.0),
    ("ATTITUDE_QUATERNION", 50.0), ("LOCAL_POSITION_NED", 30.0), ("GLOBAL_POSITION_INT", 50.0),
    ("HIGHRES_IMU", 50.0), ("BATTERY_STATUS", 1.0), ("HOME_POSITION", 0.5), ("EXTENDED_SYS_STATE", 5.0),
    ("ESC_STATUS", 10.0), ("ODOMETRY", 30.0), ("ACTUATOR_OUTPUT_STATUS", 10.0), ("VFR_HUD", 10.0),
)
DEFAULT_NORMAL_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("SYS_STATUS", 1.0), ("SYSTEM_TIME", 1.0), ("GPS_RAW_INT", 1.0), ("ATTITUDE", 15.0),
    ("ATTITUDE_QUATERNION", 10.0), ("LOCAL_POSITION_NED", 1.0), ("GLOBAL_POSITION_INT", 5.0),
    ("BATTERY_STATUS", 0.5), ("HOME_POSITION", 0.5), ("EXTENDED_SYS_STATE", 1.0), ("VFR_HUD", 4.0),
    ("SERVO_OUTPUT_RAW", 1.0), ("ESC_STATUS", 1.0),
)
_PROFILES = {"onboard": DEFAULT_ONBOARD_RATES_HZ, "normal": DEFAULT_NORMAL_RATES_HZ}

_SENSOR_BITS = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | m.MAV_SYS_STATUS_SENSOR_3D_MAG | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | m.MAV_SYS_STATUS_SENSOR_GPS)
_CONTROL_BITS = (m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                 | m.MAV_SYS_STATUS_SENSOR_YAW_POSITION | m.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                 | m.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
_AHRS = m.MAV_SYS_STATUS_AHRS
_PREARM = m.MAV_SYS_STATUS_PREARM_CHECK

_ACK_ACCEPTED = m.MAV_RESULT_ACCEPTED
_ACK_TEMP_REJECTED = m.MAV_RESULT_TEMPORARILY_REJECTED
_ACK_DENIED = m.MAV_RESULT_DENIED
_ACK_UNSUPPORTED = m.MAV_RESULT_UNSUPPORTED
_ACK_FAILED = m.MAV_RESULT_FAILED

_UINT16_MAX = 65535
_INT16_MAX = 32767

# Commands that change nothing: answered to any system on the link (every other one needs a trusted sender).
READ_ONLY_COMMANDS = frozenset({m.MAV_CMD_GET_MESSAGE_INTERVAL, m.MAV_CMD_REQUEST_MESSAGE,
                                m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, m.MAV_CMD_GET_HOME_POSITION,
                                m.MAV_CMD_REQUEST_PROTOCOL_VERSION})

# Bounds on what a peer may ask (beyond them a value is "out of range": dropped or DENIED, counted).
MAX_SETPOINT_POSITION_M = 100_000.0  # local NED position setpoints: 100 km about the origin
MAX_SETPOINT_SPEED_M_S = 100.0  # velocity feed-forward
MAX_SETPOINT_RATE_RAD_S = 100.0  # body rates (PX4's MC_*RATE_MAX tops out at 1800 deg/s = 31 rad/s)
MAX_ALTITUDE_M = 100_000.0  # |takeoff altitude AMSL|
MAX_INTERVAL_US = 2**31 - 1  # PX4 keeps message intervals in an int32 of microseconds
MAX_TIME_US = 2**53  # HIL time_usec: 285 years, exact in a float64 (controllers take t * 1e-6)
MAX_HIL_JUMP_US = 10_000_000  # a simulator clock jumping further ahead than this is a new session
_MAX_DEGE7_LAT, _MAX_DEGE7_LON = 900_000_000, 1_800_000_000
_isfinite = math.isfinite
_FLIGHT_SW_VERSION = (1 << 24) | (13 << 16) | (3 << 8) | 255  # "v1.13.3, official" as PX4 encodes it
_CAPABILITIES = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                 | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT)


# Per-airframe parameter defaults, as PX4's airframe start-up files set them: quad_x is the paper's
# vehicle with the values of quadlink's own PX4 airframe (bridge/px4/airframes/v1.13/4901_quadlink_x,
# which real PX4 boots with: rate gains fitted to its inertia and thrust, docs/px4.md); quad_w is
# PX4's iris (10016): PX4's defaults.
def _airframe_tuning() -> dict[str, dict[str, float]]:
    from bridge.px4_sitl import airframe_defaults

    from .params import PX4_PARAMS

    known = {p.name for p in PX4_PARAMS}
    quad_x = {k: v for k, v in airframe_defaults("v1.13").items() if k in known}
    return {"quad_x": {**quad_x, "SYS_AUTOSTART": 4901.0}, "quad_w": {}}


AIRFRAME_TUNING: dict[str, dict[str, float]] = _airframe_tuning()


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class AutopilotConfig:
    """The mock autopilot's settings. Times in microseconds; rates in Hz of vehicle time.

    ``links`` names the stream profile of each MAVLink API link ("onboard" as
    PX4's 14540 instance, "normal" as its 14550 GCS instance). ``params`` are
    PARAM overrides at boot (name, value), e.g. (("COM_FAIL_ACT_T", 1.0),).
    """

    system_id: int = 1
    component_id: int = 1
    airframe: Literal["quad_x", "quad_w"] = "quad_x"
    lockstep: bool = True
    companion_lockstep: bool = True
    companion_wait_us: int = 100_000  # host time: bound on waiting for a lockstep companion's setpoint
    companion_gate_us: int = 0  # host time: hold a step until a lockstep companion echoes (0: off)
    companion_gate_start_us: int = 200_000  # vehicle time of the gate's step (the simulator is in lockstep by then)
    truth_wait_us: int = 20_000  # host time: bound on waiting for a step's ground truth
    hil_state_interval_us: int = 4000  # asked of the simulator at connect (PX4 asks 5000) ...
    hil_esc_interval_us: int = 4000  # ... and ESC_STATUS (rotor speeds for the companion); these two, and
    hil_odometry_interval_us: int = 4000  # ODOMETRY (float pose, which the estimator prefers; 0: never asked),
    # are asked at the simulator's own step once two HIL_SENSORs show it (at most this interval; e.g. 1000 us
    # for a 1 kHz loop), and the mock's own cycle (failsafe controller, battery) follows that step
    hil_battery_interval_us: int = 1_000_000
    # The shortest ODOMETRY interval a companion gets, whatever it asks: PX4 SITL gave 8000 us (125 Hz)
    # in lockstep to a request for 4000 (docs/px4.md); 0 = the interval asked (the mock's default, so
    # that a 1 kHz companion flies at 1 kHz as in process).
    api_odometry_min_interval_us: int = 0
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    links: tuple[str, ...] = ("onboard",)
    params: tuple[tuple[str, float], ...] = ()
    heartbeat_interval_us: int = 1_000_000
    idle_status_interval_us: int = 1_000_000  # SYS_STATUS/EXTENDED_SYS_STATE on host time while no sim runs
    takeoff_reached_m: float = 0.15  # TAKEOFF ends within this of the target altitude
    esc_mode: Literal["speed_loop", "open_loop"] = "speed_loop"  # the simulator's ESC: scales the baseline's thrust
    max_datagram_bytes: int = 8192  # an API datagram longer than this is dropped whole (0: no limit)
    # system ids whose commands, setpoints and parameter writes are taken (the companion's, the GCS's);
    # empty: any system id but 0 (the broadcast id no sender may use)
    trusted_system_ids: tuple[int, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if self.esc_mode not in ("speed_loop", "open_loop"):
            raise ValueError(f"esc_mode: expected speed_loop | open_loop, found {self.esc_mode!r}")
        if self.airframe not in ("quad_x", "quad_w"):
            raise ValueError(f"airframe: expected quad_x | quad_w, found {self.airframe!r}")
        if not (1 <= self.system_id <= 255 and 0 <= self.component_id <= 255):
            raise ValueError("system_id must be 1..255 and component_id 0..255")
        for name in ("companion_wait_us", "companion_gate_us", "companion_gate_start_us", "truth_wait_us",
                     "hil_state_interval_us", "hil_esc_interval_us", "hil_odometry_interval_us",
                     "hil_battery_interval_us", "heartbeat_interval_us", "idle_status_interval_us",
                     "max_datagram_bytes", "api_odometry_min_interval_us"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}: expected an integer >= 0, found {v!r}")
        for sid in self.trusted_system_ids:
            if isinstance(sid, bool) or not isinstance(sid, int) or not 1 <= sid <= 255:
                raise ValueError(f"trusted_system_ids: expected system ids 1..255, found {sid!r}")
        if not self.links:
            raise ValueError("links: at least one MAVLink link")
        for p in self.links:
            if p not in _PROFILES:
                raise ValueError(f"links: expected onboard | normal, found {p!r}")


@dataclass(slots=True)
class AutopilotStatistics:
    """Counters of the mock's own behaviour (link counters are in each MavlinkConnection)."""

    cycles: int = 0
    hil_sensor_in: int = 0
    hil_out_of_order: int = 0
    actuator_out: int = 0
    truth_waits_timed_out: int = 0
    companion_waits: int = 0
    companion_matched: int = 0
    companion_timeouts: int = 0
    gate_timeouts: int = 0
    companion_wait_total_us: int = 0  # host time from ODOMETRY out to the matching setpoint in
    companion_wait_max_us: int = 0
    setpoints_in: int = 0
    setpoints_rejected: int = 0  # a frame or type_mask the mock does not fly, or a degenerate quaternion
    rejected_non_finite: int = 0  # setpoints and HIL messages dropped: a used field NaN or +-inf
    rejected_out_of_range: int = 0  # ... a used field finite but beyond the bounds (module docstring)
    commands_in: int = 0
    commands_unsupported: int = 0
    commands_denied: int = 0  # answered MAV_RESULT_DENIED: a used parameter non-finite, out of range or invalid
    oversized_datagrams: int = 0  # API datagrams longer than max_datagram_bytes, dropped unparsed
    untrusted_commands: int = 0  # state-changing COMMAND_LONG/INT from an untrusted system: DENIED
    untrusted_dropped: int = 0  # setpoints, PARAM_SET, SET_MODE from an untrusted system: dropped
    controller_resets: int = 0  # position/rate control or mixer state went non-finite: reset, failsafe
    estimator_resets: int = 0  # the estimate went non-finite: estimator reset
    failsafes: int = 0
    arms: int = 0
    disarms: int = 0
    mixer_saturations: int = 0
    streams_unpackable: int = 0  # stream messages not sent: a field beyond what its MAVLink type holds

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]


class _CommanderLimits:
    """The parameter-derived limits the commander and the land detector use every step, recomputed on
    every parameter change (the expressions they replace, so the same floats)."""

    __slots__ = ("of_loss_us", "fail_act_us", "max_climb", "xy_vel_max", "low_throttle", "trig_us")

    def __init__(self, params: ParamStore) -> None:
        self.refresh(params)

    def refresh(self, p: ParamStore) -> None:
        self.of_loss_us = int(p.get("COM_OF_LOSS_T") * 1e6)
        self.fail_act_us = int(p.get("COM_FAIL_ACT_T") * 1e6)
        self.max_climb = min(0.5 * 0.9 * max(p.get("MPC_LAND_SPEED"), 0.1), p.get("LNDMC_Z_VEL_MAX"))
        self.xy_vel_max = p.get("LNDMC_XY_VEL_MAX")
        t_min, t_hover = p.get("MPC_THR_MIN"), p.get("MPC_THR_HOVER")
        self.low_throttle = t_min + 0.3 * (t_hover - t_min)
        self.trig_us = int(p.get("LNDMC_TRIG_TIME") * 1e6)


@dataclass(slots=True)
class _Stream:
    interval_us: int  # 0 = off
    next_due_us: int = 0
    once: bool = False


class _ApiLink:
    """One MAVLink API link: its connection, streams, peers and output buffer."""

    def __init__(self, index: int, profile: str, system_id: int, component_id: int,
                 signing: SigningConfig | None = None) -> None:
        self.index, self.profile = index, profile
        self.conn = MavlinkConnection(system_id, component_id, signing=signing)
        # the companion's per-step setpoint as a payload tuple; what the mock never reads, counted only
        self.conn.set_lean(decode=_API_LEAN, skip=_api_skip_ids())
        self.out: list[bytes] = []
        self.default_us: dict[int, int] = {MSG_IDS[n]: _interval_us(hz) for n, hz in _PROFILES[profile]}
        self.streams: dict[int, _Stream] = {mid: _Stream(iv) for mid, iv in self.default_us.items()}
        self.plan: list[tuple[_Stream, int, Any]] = []  # (stream, id, fast packer or None): the live streams
        self.replan()
        self.peers: dict[tuple[int, int], int] = {}  # (sys, comp) -> host time of last heartbeat
        self.lockstep_peer = False
        self.recent_odometry: deque[int] = deque(maxlen=64)  # time_usec of ODOMETRY sent here
        self.param_queue: deque[int] = deque()

    def replan(self) -> None:
        """The streams _emit_streams looks at (interval set, or a one-off), in ``streams`` order: rebuilt
        whenever a stream is added or its interval changes (_set_interval)."""
        self.plan = [(st, mid, _FAST_STREAMS.get(mid)) for mid, st in self.streams.items()
                     if st.interval_us or st.once]

    def send(self, msg: Any) -> None:
        self.out.append(self.conn.send(msg))

    def send_fields(self, cls: Any, *fields: Any) -> None:
        """``send(cls(...))`` without the message object (core.send_fields: the same bytes), for the
        messages sent every HIL step."""
        self.out.append(self.conn.send_fields(cls, *fields))


def _interval_us(rate_hz: float) -> int:
    return 0 if rate_hz <= 0 else int(round(1e6 / rate_hz))


# ----------------------------------------------------------------------------- setpoints
@dataclass(slots=True)
class _Setpoint:
    """The newest offboard setpoint: its kind and content, PX4 conventions (FRD/NED, normalised)."""

    kind: str = "none"  # "actuator" | "rates" | "attitude" | "position"
    controls: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # roll, pitch, yaw, thrust
    rates_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s
    q_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    thrust: float = 0.0  # 0..1
    position_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_ned: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    stamp_us: int = 0  # the companion's time_usec (or time_boot_ms * 1000)


# ----------------------------------------------------------------------------- the autopilot
class MockAutopilot:
    """The PX4 stand-in. See the module docstring for the protocol and its rules."""

    def __init__(self, config: AutopilotConfig | None = None, nominal: VehicleParams | None = None,
                 now_us: int = 0, rng: np.random.Generator | None = None,
                 signing: SigningConfig | None = None) -> None:
        """``signing``: sign and check every API link (each with its index as link id); None: unsigned."""
        self.config = cfg = config if config is not None else AutopilotConfig()
        self.nominal = nominal if nominal is not None else VehicleParams()
        self.rng = rng if rng is not None else np.random.default_rng(cfg.seed)
        overrides = {**AIRFRAME_TUNING[cfg.airframe], **dict(cfg.params)}
        overrides.setdefault("MAV_SYS_ID", cfg.system_id)
        overrides.setdefault("MAV_COMP_ID", cfg.component_id)
        self.params = ParamStore(overrides=overrides)
        self.statistics = AutopilotStatistics()
        self.hil = MavlinkConnection(cfg.system_id, cfg.component_id)
        # the step's messages as payload tuples (core.set_lean); what the mock never reads, counted only
        self.hil.set_lean(decode=_HIL_LEAN, skip=_hil_skip_ids())
        self._hil_out: list[bytes] = []
        self.links = [_ApiLink(i, p, cfg.system_id, cfg.component_id,
                               None if signing is None else replace(signing, link_id=i))
                      for i, p in enumerate(cfg.links)]
        self._trusted_ids = frozenset(cfg.trusted_system_ids)
        self.estimator = make_estimator(cfg.estimator, self.rng, self.nominal.airframe.gravity_m_s2)
        self._groundtruth = cfg.estimator.kind == "groundtruth"
        self._est_reads_sensor = self.estimator.reads_sensor
        R = np.empty((3, 3))  # _odometry_values' rotation, filled in place; numpy's product on its transpose
        self._R9, self._RT, self._v3 = R.reshape(9), R.T, np.empty(3)
        # ODOMETRY's payload after its pose and twist: covariances unknown, frames, reset counter, estimator
        # type, quality (constant for this configuration: packed once)
        self._odometry_tail = _ODOMETRY_TAIL.pack(*_NAN21, *_NAN21, _FRAME_LOCAL_NED, _FRAME_BODY_FRD, 0,
                                                  self._odometry_estimator_type(), 100)
        self.flight = _FlightControl(self.nominal, cfg.airframe, self.params, cfg.esc_mode)
        self._limits = _CommanderLimits(self.params)
        self.params.on_change(lambda _name, _value: self._limits.refresh(self.params))
        self._boot_host_us = now_us
        self._host_us = now_us  # the newest host time passed in
        self._next_heartbeat_us = now_us
        # In lockstep, while the simulator steps, the API links' HEARTBEAT follows the vehicle clock (as
        # PX4's in lockstep SITL, whose every timer is the simulator's): _emit_streams. None: not yet.
        self._next_vehicle_heartbeat_us: int | None = None
        self._next_idle_status_us = now_us + cfg.idle_status_interval_us
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=64)  # (severity, text), newest last
        self.statustexts_total = 0
        self._reset_vehicle()
        self._hil_connected = False
        self._hil_offset_us = 0
        self._last_hil_t = -1
        self._last_cycle_host_us: int | None = None
        self._truth_per_step = cfg.estimator.kind == "groundtruth"
        self._odom_per_step = False  # learnt: the simulator sends ODOMETRY every step
        self._last_odom_t = -1
        self._hil_step_us: int | None = None  # learnt from the simulator's first two HIL_SENSORs
        self._truth_due_T = 0  # steps before this one run on HIL_SENSOR (their truth may not come)
        self._gate_open = cfg.companion_gate_us == 0 or not cfg.lockstep
        self._api_silent = not self._gate_open  # until the gate step (see _run_cycle)
        # the compiled steady step (bridge.mavlink.autopilot_fast.attach; None: the Python path only): it takes
        # the steady inputs of receive_hil / receive_mavlink whole, or declines them having changed nothing
        self._steady: Any = None

    # ------------------------------------------------------------------ state
    def _reset_vehicle(self) -> None:
        self._next_vehicle_heartbeat_us = None  # a new vehicle clock
        self.armed = False
        self.mode: str = "HOLD"
        self.failsafe = False
        self._failsafe_t: int | None = None
        self._failsafe_phase = ""
        self.landed = True
        self._landed_since: int | None = None
        self._took_off = False
        self._arm_t = 0
        self._landed_t = 0
        self.t_us = 0
        self.estimate: StateEstimate = self.estimator.estimate
        self._home_enu: np.ndarray | None = None
        self._home_geo: tuple[float, float, float] | None = None
        self._home_yaw = 0.0
        self._setpoint = _Setpoint()
        self._sp_last_t: int | None = None  # vehicle time of the last setpoint
        self._sp_stream_start: int | None = None
        self._sp_link: int | None = None
        self._hold_pos = np.zeros(3)
        self._hold_yaw = 0.0
        self._mode_t0 = 0
        self._mode_z0 = 0.0
        self._takeoff_target_z = 0.0
        self._u = np.zeros(4)
        self._controls = (0.0, 0.0, 0.0, 0.0)
        self._last_sensor: Any = None
        self._last_gps: Any = None
        self._last_truth_t = -1
        self._esc: Any = None
        self._battery_v = self.nominal.battery.voltage_V
        self._battery_a = 0.0
        self._battery_mah = 0.0
        self._battery_t_us: int | None = None
        self._pending_T: int | None = None
        self._pending_host_us = 0
        self._wait_T: int | None = None  # a step whose actuators wait for the companion
        self._wait_start_us = 0
        self._wait_deadline_us = 0
        self._wait_gate = False  # the wait is the startup gate (no companion yet)
        self._next_gate_odometry_us = 0
        self._step_T = 0
        self.flight.reset()

    @property
    def custom_mode(self) -> int:
        main, sub = MODE_CODES[self.mode]
        return px4_custom_mode(main, sub)

    @property
    def simulator_connected(self) -> bool:
        return self._hil_connected

    @property
    def motor_outputs(self) -> np.ndarray:
        """The last motor outputs sent (ESC inputs in [0, 1])."""
        return self._u.copy()

    def link_statistics(self) -> dict[str, Any]:
        out = {"hil": self.hil.statistics.as_dict()}
        for ln in self.links:
            out[f"mavlink{ln.index}"] = ln.conn.statistics.as_dict()
        out["autopilot"] = self.statistics.as_dict()
        return out

    # ------------------------------------------------------------------ outputs / timers
    def data_to_send_hil(self) -> bytes:
        if not self._hil_out:
            return b""
        data = b"".join(self._hil_out)
        self._hil_out.clear()
        return data

    def data_to_send(self, link: int = 0) -> bytes:
        ln = self.links[link]
        if not ln.out:
            return b""
        data = b"".join(ln.out)
        ln.out.clear()
        return data

    def get_timer(self) -> int | None:
        """Host time of the next deadline (heartbeat, a bounded wait, idle status)."""
        t = self._next_heartbeat_us
        if self._pending_T is not None:
            t = min(t, self._pending_host_us + self.config.truth_wait_us)
        if self._wait_T is not None:
            t = min(t, self._wait_deadline_us)
            if self._wait_gate:
                t = min(t, self._next_gate_odometry_us)
        # (_sim_running(self._next_idle_status_us), inline: the server asks after every event)
        idle = self._next_idle_status_us
        last = self._last_cycle_host_us
        if (not self._hil_connected or last is None
                or (self._wait_T is None and idle - last >= 2 * self.config.idle_status_interval_us)):
            t = min(t, idle)
        return t

    def handle_timer(self, now_us: int) -> None:
        if self._steady is not None:
            self._steady.dirty = True  # (a cycle run here moves the stream schedule)
        cfg = self.config
        self._host_us = now_us
        if not cfg.lockstep:
            self.t_us = now_us - self._boot_host_us
        if self._pending_T is not None and now_us >= self._pending_host_us + cfg.truth_wait_us:
            self.statistics.truth_waits_timed_out += 1
            if self._last_truth_t != self._pending_T:
                self._truth_per_step = False
            else:
                self._odom_per_step = False
            self._run_cycle(now_us)
        if self._wait_T is not None and self._wait_gate:
            if now_us >= self._wait_deadline_us:
                self.statistics.gate_timeouts += 1
                self._gate_open = True
                self._finish_step(now_us)
            else:
                self._gate_odometry(now_us)
        if self._wait_T is not None and now_us >= self._wait_deadline_us:
            self.statistics.companion_timeouts += 1
            for ln in self.links:
                ln.lockstep_peer = False
            self._finish_step(now_us)
        silent = self._silent_before_simulator()
        if now_us >= self._next_heartbeat_us:
            if silent:
                pass
            elif cfg.lockstep and self._sim_running(now_us):
                if self._hil_connected:  # the API links' come on the vehicle clock (_emit_streams)
                    self._hil_send(self._msg_heartbeat())
            else:
                self._send_heartbeats()
            self._next_heartbeat_us = max(self._next_heartbeat_us + cfg.heartbeat_interval_us, now_us + 1)
        if now_us >= self._next_idle_status_us:
            self._next_idle_status_us = now_us + cfg.idle_status_interval_us
            if not self._sim_running(now_us) and not silent:
                for ln in self.links:
                    ln.send(self._msg_sys_status())
                    ln.send(self._msg_extended_sys_state())
        for ln in self.links:
            self._drain_params(ln)

    def _silent_before_simulator(self) -> bool:
        """With the startup gate, the API links stay silent until the gate's step (PX4 lockstep SITL
        starts its MAVLink instances only once the simulator runs), so a companion can only start
        its sequence at the step the gate holds."""
        return self._api_silent

    def _sim_running(self, now_us: int) -> bool:
        """A simulator is connected and stepping (or waiting on us: a held step counts as running)."""
        if not self._hil_connected or self._last_cycle_host_us is None:
            return False
        return self._wait_T is not None or now_us - self._last_cycle_host_us < 2 * self.config.idle_status_interval_us

    # ------------------------------------------------------------------ statustext
    def _statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text))
        self.statustexts_total += 1
        msg = m.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"), 0, 0)
        for ln in self.links:
            ln.send(msg)

    # ------------------------------------------------------------------ HIL link
    def hil_connected(self, now_us: int) -> None:
        """The transport connected to the simulator: greet it as PX4 does."""
        cfg = self.config
        self.hil.reset()
        self._hil_connected = True
        if self._last_hil_t >= 0:
            # a new simulator session: its clock restarts; keep vehicle time monotonic (unless that
            # would outgrow the telemetry's uint64 time fields after hostile restarts: then start over)
            self._hil_offset_us = self.t_us + (self._hil_step_us or _DEFAULT_STEP_US)
            if self._hil_offset_us > 2**62:
                self._hil_offset_us = 0
            self._last_hil_t = -1
        self.estimator.reset()
        self._reset_vehicle_keep_time()
        self._odom_per_step = False
        self._last_odom_t = -1
        self._hil_send(self._msg_heartbeat())
        for mid, iv in ((m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, cfg.hil_state_interval_us),
                        (MAVLINK_MSG_ID_ESC_STATUS, cfg.hil_esc_interval_us),
                        (m.MAVLINK_MSG_ID_BATTERY_STATUS, cfg.hil_battery_interval_us)):
            if iv:
                self._hil_send(m.MAVLink_command_long_message(
                    0, 0, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), float(iv), 0, 0, 0, 0, 0))
        self._hil_step_us = None
        self._truth_due_T = 0

    def _odometry_interval_us(self) -> int:
        est = self.config.estimator
        return self.config.hil_odometry_interval_us if est.kind == "groundtruth" and est.prefer_odometry else 0

    @property
    def hil_step_us(self) -> int | None:
        """The simulator's HIL step as learnt from its first two HIL_SENSORs (None before)."""
        return self._hil_step_us

    def _learn_hil_step(self, T: int) -> None:
        """The simulator's step from two HIL_SENSORs: ground truth and ESC telemetry at every step,
        and the mock's own loops (PX4-style controller, battery) at that rate."""
        if self._hil_step_us is not None or self._last_hil_t < 0:
            return
        step = T - self._last_hil_t
        if not 0 < step <= 100_000:
            return  # not a step (a gap or a restart): learn from the next pair
        self._hil_step_us = step
        cfg = self.config
        if cfg.hil_state_interval_us > step:
            # what was asked at connect skips steps of this simulator; the request below goes out with
            # this step's answer, so the next step is the first whose ground truth surely comes with it:
            # this one runs on its HIL_SENSOR instead of waiting (truth_wait_us) for a truth never sent
            self._truth_due_T = T + step
        self.flight.set_rate_hz(1e6 / step)
        for mid, iv in ((m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, cfg.hil_state_interval_us),
                        (MAVLINK_MSG_ID_ESC_STATUS, cfg.hil_esc_interval_us),
                        (_ID_ODOMETRY, self._odometry_interval_us())):
            if iv and (iv != step or mid == _ID_ODOMETRY):
                self._hil_send(m.MAVLink_command_long_message(
                    0, 0, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), float(min(iv, step)), 0, 0, 0, 0, 0))

    def _reset_vehicle_keep_time(self) -> None:
        t = self.t_us
        self._reset_vehicle()
        self.t_us = t

    def hil_disconnected(self, now_us: int) -> None:
        """The simulator went away: no sensors, so no flight. Disarm, as PX4 would lose its estimate."""
        self._hil_connected = False
        if self.armed:
            self._disarm("simulator lost")
        self._pending_T = None
        self._wait_T = None
        self.hil.reset()

    def _hil_send(self, msg: Any) -> None:
        self._hil_out.append(self.hil.send(msg))

    def receive_hil(self, data: bytes, now_us: int) -> None:
        """Bytes from the simulator. A complete step runs its cycle before this returns."""
        if self._steady is not None and self._steady.hil(data, now_us):
            return  # (autopilot_fast: the steady chunk, compiled)
        self._host_us = now_us
        if not self._hil_connected:
            self._hil_connected = True  # a UDP simulator has no connect event
        self.hil.receive_data(data)
        ev = self.hil._events  # (a restart inside a message's handling clears it: the rest is dropped)
        on_fields = self._on_hil_fields
        while ev:
            msg = ev.popleft()
            if type(msg) is tuple:
                on_fields(msg[0], msg[1], now_us)
            else:
                self._on_hil_message(msg, now_us)

    def _reject(self, out_of_range: bool) -> None:
        st = self.statistics
        if out_of_range:
            st.rejected_out_of_range += 1
        else:
            st.rejected_non_finite += 1

    def _on_hil_fields(self, mid: int, f: tuple, now_us: int) -> None:
        """The step's hot messages from the simulator, as payload tuples (wire order: see _HIL_LEAN)."""
        if mid == _ID_HIL_SENSOR:
            if f[15] != 0:
                return  # only the primary IMU drives the cycle (PX4 v1.14+)
            T = f[0]
            if T > MAX_TIME_US:
                self._reject(True)
                return  # not a clock we can keep
            if self._last_hil_t >= 0 and (T < self._last_hil_t - 1_000_000
                                          or T > self._last_hil_t + MAX_HIL_JUMP_US):
                # the simulator's clock went back by more than a second (or leapt ahead by more than
                # MAX_HIL_JUMP_US): a restarted simulator (over UDP there is no connect event); start a
                # new session, as on a TCP reconnect
                self._statustext(m.MAV_SEVERITY_WARNING, "Simulator restarted")
                self.hil_disconnected(now_us)
                self.hil_connected(now_us)
            if T <= self._last_hil_t:
                self.statistics.hil_out_of_order += 1
                return
            if self._pending_T is not None:
                self._run_cycle(now_us)  # the previous step is over
            if self._wait_T is not None:
                self._finish_step(now_us)
            self.statistics.hil_sensor_in += 1
            if self._hil_step_us is None:
                self._learn_hil_step(T)
            self._last_hil_t = T
            if _isfinite(sum(f[1:14])):  # xacc .. temperature (float32: their sum cannot overflow)
                self._last_sensor = f
                if self._est_reads_sensor:
                    self.estimator.on_sensor(_HilSensorView._make(f))
            else:
                self._reject(False)  # the step still runs (lockstep), on the estimate it had
            self._pending_T = T
            self._pending_host_us = now_us
            if not self._truth_per_step or T < self._truth_due_T:
                self._run_cycle(now_us)  # PX4 runs on the IMU sample; the rest of the step is used next step
        elif mid == _ID_HIL_STATE_QUATERNION:
            # usable: a time we can keep, rates and quaternion finite, the quaternion near unit, lat/lon in range
            if f[0] > MAX_TIME_US:
                self._reject(True)
                return
            w, x, y, z = f[1], f[2], f[3], f[4]
            if not _isfinite(f[5] + f[6] + f[7]) or not _isfinite(w + x + y + z):
                self._reject(False)  # still the step's truth for the cycle's trigger: the estimate holds
            elif not (0.25 < w * w + x * x + y * y + z * z < 2.25) or (
                    abs(f[8]) > _MAX_DEGE7_LAT or abs(f[9]) > _MAX_DEGE7_LON):
                self._reject(True)
            else:
                self.estimator.on_truth_fields(f)
            self._last_truth_t = f[0]
            if self._last_truth_t == self._last_hil_t and self._groundtruth:
                self._truth_per_step = True  # (again, after a step without it)
                self._maybe_run_truth_cycle(now_us)
        elif mid == _ID_ODOMETRY:
            # usable: a time we can keep, x, y, z, vx, vy, vz and q finite, q near unit
            if f[0] > MAX_TIME_US:
                self._reject(True)
                return
            w, x, y, z = f[4], f[5], f[6], f[7]
            if not _isfinite(f[1] + f[2] + f[3] + f[8] + f[9] + f[10]) or not _isfinite(w + x + y + z):
                self._reject(False)
            elif not (0.25 < w * w + x * x + y * y + z * z < 2.25):
                self._reject(True)
            else:
                self.estimator.on_odometry_fields(f)
            self._last_odom_t = f[0]
            if self._last_odom_t == self._last_hil_t and self._groundtruth:
                self._odom_per_step = True  # from now on a step's truth includes its ODOMETRY
                self._maybe_run_truth_cycle(now_us)
        elif mid == MAVLINK_MSG_ID_ESC_STATUS:
            if f[13] == 0:  # index: the first four ESCs
                if _isfinite(sum(f[5:13])):  # voltage[4], current[4] (float32)
                    self._esc = f
                else:
                    self._reject(False)

    def _on_hil_message(self, msg: Any, now_us: int) -> None:
        """The simulator's other messages (pymavlink objects)."""
        mid = msg.get_msgId()
        if mid in _HIL_LEAN:  # (a link without set_lean): the tuple's path
            self._on_hil_fields(mid, _payload_fields(msg), now_us)
        elif mid == m.MAVLINK_MSG_ID_HIL_GPS:
            if abs(msg.lat) > _MAX_DEGE7_LAT or abs(msg.lon) > _MAX_DEGE7_LON:
                self._reject(True)
                return
            self._last_gps = msg
            self.estimator.on_gps(msg)
        elif mid == m.MAVLINK_MSG_ID_BATTERY_STATUS:
            v = [x for x in msg.voltages if x != _UINT16_MAX]
            if v:
                self._battery_v = sum(v) * 1e-3
            if msg.current_battery >= 0:
                self._battery_a = msg.current_battery * 0.01
        elif mid == m.MAVLINK_MSG_ID_COMMAND_LONG:
            self._hil_send(m.MAVLink_command_ack_message(msg.command, _ACK_UNSUPPORTED, 0, 0,
                                                         msg.get_srcSystem(), msg.get_srcComponent()))

    def _maybe_run_truth_cycle(self, now_us: int) -> None:
        """The step's ground truth is complete: HIL_STATE_QUATERNION and, from a simulator that sends it
        (float position; PX4 takes it as vision/mocap odometry), ODOMETRY of the same time, in any order."""
        T = self._pending_T
        if T is None or self._last_truth_t != T:
            return
        if self._odom_per_step and self._last_odom_t != T:
            return
        self._run_cycle(now_us)

    # ------------------------------------------------------------------ the cycle
    def _run_cycle(self, now_us: int) -> None:
        T = self._pending_T
        self._pending_T = None
        if T is None:
            return
        cfg = self.config
        self.t_us = T + self._hil_offset_us if cfg.lockstep else now_us - self._boot_host_us
        t = self.t_us
        self.statistics.cycles += 1
        self._last_cycle_host_us = now_us
        self.estimate, finite = self.estimator.update_checked(t)
        if not finite:
            self._estimator_fault(t)
        self._commander(t)
        self._step_T = T
        if self._api_silent:
            if t < cfg.companion_gate_start_us:
                # the gate's boot: a simulator runs freely until our first actuator message reaches it,
                # so the gate waits for a vehicle time by which it surely runs in lockstep; the API
                # links stay silent (as PX4's before it boots), so no companion starts early
                self._finish_step(now_us)
                return
            self._api_silent = False
            for ln in self.links:  # the heartbeats held back until now
                ln.send(self._msg_heartbeat())
        waiting_links = self._emit_streams(t)
        if not self._gate_open:
            # the startup gate: hold this step until a companion answers an ODOMETRY (or the bound)
            self._wait_T = T
            self._wait_gate = True
            self._wait_start_us = now_us
            self._wait_deadline_us = now_us + cfg.companion_gate_us
            self._next_gate_odometry_us = now_us
            self._gate_odometry(now_us)
            return
        if cfg.lockstep and cfg.companion_lockstep and waiting_links:
            self._wait_T = T
            self._wait_start_us = now_us
            self._wait_deadline_us = now_us + cfg.companion_wait_us
            self.statistics.companion_waits += 1
            return
        self._finish_step(now_us)

    def _gate_odometry(self, now_us: int) -> None:
        """While the startup gate holds a step: every 50 ms, the state a companion starts from (HEARTBEAT,
        SYS_STATUS, EXTENDED_SYS_STATE) and the step's ODOMETRY, last, for it to answer. A companion that
        starts late then sees exactly what an early one saw."""
        if now_us < self._next_gate_odometry_us:
            return
        self._next_gate_odometry_us = now_us + 50_000
        odo = self._msg_odometry(self.t_us)
        msgs = [self._msg_heartbeat(), self._msg_sys_status(), self._msg_extended_sys_state()]
        for ln in self.links:
            for msg in msgs:
                ln.send(msg)
            if odo is not None:
                ln.send(odo)
                ln.recent_odometry.append(self.t_us)

    def _finish_step(self, now_us: int) -> None:
        """Compute the motor outputs for the current step and send HIL_ACTUATOR_CONTROLS."""
        self._wait_T = None
        self._wait_gate = False
        t = self.t_us
        u = self.flight.outputs(self, t) if self.armed else None
        if self.armed and not self.flight.healthy(u):
            u = self._controller_fault(t)
        uu = self._u
        if u is None:
            uu[:] = 0.0
            u0 = u1 = u2 = u3 = 0.0
        elif type(u) is tuple:  # four floats (_mix_actuator)
            u0, u1, u2, u3 = u
            _PUT4(uu, 0, u0, u1, u2, u3)  # uu[:] = u
        else:
            uu[:] = u
            u0, u1, u2, u3 = uu.tolist()
        mode = _MODE_ARMED if self.armed else _MODE_DISARMED
        # packed straight into the wire layout (time_usec, flags, controls[16], mode): the bytes of
        # send(MAVLink_hil_actuator_controls_message(T, controls, mode, flags)), tests/test_lean_endpoints.py;
        # controls[4:16] (zero) and mode are a constant tail
        try:
            head = _HIL_AC_HEAD.pack(self._step_T, 1 if self.config.lockstep else 0, u0, u1, u2, u3)
        except struct.error as e:
            raise MavlinkLocalError(f"cannot pack HIL_ACTUATOR_CONTROLS: {e}") from e
        self._hil_out.append(self.hil.send_payload(_ID_HIL_ACTUATOR_CONTROLS, _HIL_ACTUATOR_CONTROLS.crc_extra,
                                                   head + _HIL_AC_TAIL[mode], "HIL_ACTUATOR_CONTROLS"))
        self.statistics.actuator_out += 1
        # consumed charge over the vehicle time since the last step, whatever the step
        bt = self._battery_t_us
        self._battery_mah = consumed_mah(self._battery_mah, self._battery_a, t, -1 if bt is None else bt)
        self._battery_t_us = t

    def _controller_fault(self, t: int) -> np.ndarray | None:
        """A controller's state or output went non-finite: reset it and fail safe (PX4 takes its failsafe).

        The failsafe mode is flown at once by the reset baseline; if that too is not finite
        (no usable estimate), the outputs are zero for this step.
        """
        self.statistics.controller_resets += 1
        self.flight.reset(hard=True)
        self._statustext(m.MAV_SEVERITY_CRITICAL, "Controller state not finite: reset")
        if not self.failsafe:
            self._begin_failsafe(t, "controller fault")
        elif self.mode != "LAND":
            self._set_mode("LAND", t, keep_failsafe=True)
        u = self.flight.outputs(self, t)
        if not self.flight.healthy(u):
            self.flight.reset(hard=True)
            return None
        return u

    def _estimator_fault(self, t: int) -> None:
        """The estimate went non-finite: start the estimator over (invalid until it converges again)."""
        self.statistics.estimator_resets += 1
        self.estimator.reset()
        self.estimate = self.estimator.update(t)
        self._statustext(m.MAV_SEVERITY_CRITICAL, "Estimate not finite: estimator reset")
        if self.armed and not self.failsafe:
            self._begin_failsafe(t, "estimator fault")

    # ------------------------------------------------------------------ commander
    def _height(self) -> float:
        """Estimated height above home [m] (up)."""
        if self._home_enu is None:
            return float(self.estimate.position_m[2])
        return float(self.estimate.position_m[2] - self._home_enu[2])

    def _commander(self, t: int) -> None:
        est = self.estimate
        p = self.params
        lim = self._limits
        if self._home_enu is None and est.valid:
            self._set_home()
        # offboard stream health
        loss_us = lim.of_loss_us
        sp_alive = self._sp_last_t is not None and t - self._sp_last_t <= loss_us
        if self._sp_last_t is not None and t - self._sp_last_t > 500_000:
            self._sp_stream_start = None  # below 2 Hz: the stream has to start over
        if self.mode == "OFFBOARD" and not sp_alive:
            if self.armed:
                self._begin_failsafe(t, "offboard signal lost")
            else:
                self._set_mode("HOLD", t)
        # failsafe progression: hold for COM_FAIL_ACT_T, then the action
        if self.failsafe and self._failsafe_phase == "hold" and self._failsafe_t is not None:
            if t - self._failsafe_t >= lim.fail_act_us:
                act = p.get_int("COM_OBL_ACT")
                if act == 1:
                    self._failsafe_phase = "action"  # hold it is
                else:
                    self._failsafe_phase = "action"
                    self._set_mode("LAND", t)
                    self._statustext(m.MAV_SEVERITY_CRITICAL, "Failsafe: landing")
        # takeoff completion
        if self.mode == "TAKEOFF" and self.armed and est.valid:
            if abs(float(est.position_m[2]) - self._takeoff_target_z) < self.config.takeoff_reached_m:
                self._set_mode("HOLD", t)
                self._statustext(m.MAV_SEVERITY_INFO, "Takeoff complete, holding")
        self._land_detector(t)
        # auto-disarm
        if self.armed and self.landed:
            if not self._took_off:
                after = p.get("COM_DISARM_PRFLT")
                if after > 0 and t - self._arm_t >= int(after * 1e6):
                    self._disarm("auto preflight disarming")
            else:
                after = p.get("COM_DISARM_LAND")
                if after > 0 and t - self._landed_t >= int(after * 1e6):
                    self._disarm("landing detected")

    def _land_detector(self, t: int) -> None:
        """PX4 v1.13's multicopter land detector, simplified (MulticopterLandDetector).

        Ground contact: low throttle (mean output <= MPC_THR_MIN + 0.3 (MPC_THR_HOVER
        - MPC_THR_MIN)) or, descending in LAND, no vertical movement; and no
        horizontal (> LNDMC_XY_VEL_MAX) or vertical (> min(0.45 MPC_LAND_SPEED,
        LNDMC_Z_VEL_MAX)) movement. Losing ground contact is "in air" at once;
        regaining it for LNDMC_TRIG_TIME is "landed". Disarmed is landed.
        """
        if not self.armed:
            self.landed = True
            self._landed_since = None
            return
        lim = self._limits
        est = self.estimate
        buf = getattr(self.estimator, "_est16", None)
        if buf is not None and est.position_m.base is buf:  # (the ground truth's own float64 buffer)
            v0, v1, v2 = _GET3(est.velocity_m_s)
        else:
            v0, v1, v2 = est.velocity_m_s.tolist()
        vertical = abs(v2) > lim.max_climb
        horizontal = math.hypot(v0, v1) > lim.xy_vel_max
        u0, u1, u2, u3 = _GET4(self._u)
        low_throttle = (((u0 + u1) + u2) + u3) / 4 <= lim.low_throttle  # numpy's mean of 4, bit for bit
        hit_ground = self.mode == "LAND" and not vertical
        contact = (low_throttle or hit_ground) and not horizontal and not vertical
        if self.landed:
            if not contact:
                self.landed = False
                self._took_off = True
            return
        if not contact:
            self._landed_since = None
            return
        if self._landed_since is None:
            self._landed_since = t
        if t - self._landed_since >= lim.trig_us:
            self.landed = True
            self._landed_t = t
            self._landed_since = None

    def _set_home(self) -> None:
        est = self.estimate
        self._home_enu = est.position_m.copy()
        self._home_yaw = float(est.euler_rad[2])
        try:
            self._home_geo = self.estimator.geodetic(self._home_enu)
        except RuntimeError:
            self._home_geo = None

    def _begin_failsafe(self, t: int, reason: str) -> None:
        self.failsafe = True
        self._failsafe_t = t
        self._failsafe_phase = "hold"
        self.statistics.failsafes += 1
        self._set_mode("HOLD", t, keep_failsafe=True)
        self._statustext(m.MAV_SEVERITY_CRITICAL, f"Failsafe activated: {reason}")

    def _set_mode(self, mode: str, t: int, keep_failsafe: bool = False) -> None:
        if not keep_failsafe:
            self.failsafe = False
            self._failsafe_phase = ""
        est = self.estimate
        self._hold_pos = est.position_m.copy()
        self._hold_yaw = float(est.euler_rad[2])
        self._mode_t0 = t
        self._mode_z0 = float(est.position_m[2])
        if mode != self.mode:
            self.flight.on_mode_change(mode)
        self.mode = mode

    def _offboard_available(self, t: int) -> bool:
        """PX4 v1.13.3's rule, as measured: one setpoint is enough, the newest within COM_OF_LOSS_T.

        PX4's documentation asks for a stream above 2 Hz for 1 s, but its
        commander (offboard_control_update) takes OFFBOARD at the first
        setpoint: the COM_OF_LOSS_T hysteresis delays only the loss, so
        MAVSDK's "one setpoint, then offboard.start()" works (docs/px4.md).
        """
        if self._sp_last_t is None or self._sp_stream_start is None:
            return False
        if t - self._sp_last_t > self._limits.of_loss_us:
            return False
        return self._setpoint.kind != "none"

    def _prearm_failure(self) -> str | None:
        if not self._sim_running(self._host_us):
            return "no simulator (sensors missing)"
        if not self.estimate.attitude_valid:
            return "attitude estimate invalid"
        if not self.estimate.position_valid:
            return "position estimate invalid"
        if not self.landed:
            return "vehicle not landed"
        if self.mode == "OFFBOARD" and not self._offboard_available(self.t_us):
            return "offboard signal not available"
        return None

    def _arm(self, forced: bool) -> tuple[int, str]:
        if self.armed:
            return _ACK_ACCEPTED, ""
        if not forced:
            why = self._prearm_failure()
            if why is not None:
                self._statustext(m.MAV_SEVERITY_CRITICAL, f"Arming denied: {why}")
                return _ACK_TEMP_REJECTED, why
        self.armed = True
        self.statistics.arms += 1
        self._arm_t = self.t_us
        self._took_off = False
        self.landed = True
        if self.estimate.valid:
            self._set_home()  # PX4 sets home on arming
        self.flight.reset()
        est = self.estimate
        self._hold_pos = est.position_m.copy()
        self._hold_yaw = float(est.euler_rad[2])
        self._mode_t0 = self.t_us
        self._mode_z0 = float(est.position_m[2])
        if self.mode == "TAKEOFF":
            self._start_takeoff(None)
        self._statustext(m.MAV_SEVERITY_INFO, "Armed by external command")
        return _ACK_ACCEPTED, ""

    def _disarm(self, reason: str, forced: bool = True) -> int:
        if not self.armed:
            return _ACK_ACCEPTED
        if not forced and not self.landed:
            self._statustext(m.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return _ACK_TEMP_REJECTED
        self.armed = False
        self.statistics.disarms += 1
        self.failsafe = False
        self._failsafe_phase = ""
        self.landed = True
        self._u[:] = 0.0
        self.flight.reset()
        self._statustext(m.MAV_SEVERITY_INFO, f"Disarmed: {reason}")
        return _ACK_ACCEPTED

    def _start_takeoff(self, target_amsl_m: float | None) -> None:
        home_z = float(self._home_enu[2]) if self._home_enu is not None else 0.0
        if target_amsl_m is not None and math.isfinite(target_amsl_m) and self._home_geo is not None:
            self._takeoff_target_z = home_z + (target_amsl_m - self._home_geo[2])
        else:
            self._takeoff_target_z = home_z + self.params.get("MIS_TAKEOFF_ALT")

    # ------------------------------------------------------------------ MAVLink API links
    def receive_mavlink(self, data: bytes, now_us: int, link: int = 0) -> None:
        """One datagram from a companion or ground station on API link ``link`` (UDP, as PX4's)."""
        if self._steady is not None and self._steady.api(data, now_us, link):
            return  # (autopilot_fast: the steady setpoint, compiled)
        self._host_us = now_us
        if not self.config.lockstep:
            self.t_us = now_us - self._boot_host_us
        ln = self.links[link]
        cap = self.config.max_datagram_bytes
        if cap and len(data) > cap:
            self.statistics.oversized_datagrams += 1
            ln.conn.statistics.bytes_in += len(data)
            ln.conn.statistics.garbage_bytes += len(data)
            return
        ln.conn.receive_datagram(data)  # one UDP datagram: whole frames only (a cut-off tail holds nothing back)
        ev = ln.conn._events
        while ev:
            msg = ev.popleft()
            if type(msg) is tuple:  # (msgid, payload, system id, component id): SET_ACTUATOR_CONTROL_TARGET
                self._on_actuator_fields(ln, msg[1], msg[2])
            else:
                self._on_api_message(ln, msg, now_us)
        if ln.param_queue:
            self._drain_params(ln)

    def _targets_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _trusted(self, msg: Any) -> bool:
        """May this message's sender change the vehicle's state (module docstring)?"""
        sid = msg.get_srcSystem()
        return sid != 0 and (not self._trusted_ids or sid in self._trusted_ids)

    def _untrusted_drop(self) -> None:
        self.statistics.untrusted_dropped += 1

    def _on_api_message(self, ln: _ApiLink, msg: Any, now_us: int) -> None:
        mid = msg.get_msgId()
        if mid == _ID_SET_ACTUATOR_CONTROL_TARGET:  # (a link without set_lean): the tuple's path
            self._on_actuator_fields(ln, _payload_fields(msg), msg.get_srcSystem())
        elif mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            ln.peers[(msg.get_srcSystem(), msg.get_srcComponent())] = now_us
        elif mid == m.MAVLINK_MSG_ID_COMMAND_LONG or mid == m.MAVLINK_MSG_ID_COMMAND_INT:
            if self._targets_us(msg):
                if int(msg.command) in READ_ONLY_COMMANDS or self._trusted(msg):
                    self._on_command(ln, msg)
                else:
                    self.statistics.untrusted_commands += 1
                    ln.send(m.MAVLink_command_ack_message(int(msg.command), _ACK_DENIED, 0, 0,
                                                          msg.get_srcSystem(), msg.get_srcComponent()))
        elif mid == m.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if self._targets_us(msg):
                if self._trusted(msg):
                    self._on_attitude_target(ln, msg, now_us)
                else:
                    self._untrusted_drop()
        elif mid == m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            if self._targets_us(msg):
                if self._trusted(msg):
                    self._on_position_target(ln, msg, now_us)
                else:
                    self._untrusted_drop()
        elif mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._targets_us(msg):
                ln.param_queue.extend(range(self.params.count))
        elif mid == m.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._targets_us(msg):
                self._on_param_read(ln, msg)
        elif mid == m.MAVLINK_MSG_ID_PARAM_SET:
            if self._targets_us(msg):
                if self._trusted(msg):
                    self._on_param_set(ln, msg)
                else:
                    self._untrusted_drop()
        elif mid == m.MAVLINK_MSG_ID_SET_MODE:
            if msg.target_system in (0, self.config.system_id) and not self._trusted(msg):
                self._untrusted_drop()
            elif msg.target_system in (0, self.config.system_id):
                main, sub = decode_px4_custom_mode(msg.custom_mode)
                res = self._request_mode(main, sub)
                ln.send(m.MAVLink_command_ack_message(m.MAV_CMD_DO_SET_MODE, res, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent()))
        elif mid == m.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                ln.send(m.MAVLink_timesync_message(self._time_ns(now_us), msg.ts1))

    def _time_ns(self, now_us: int) -> int:
        if self.config.lockstep and self._last_cycle_host_us is not None:
            return self.t_us * 1000
        return (now_us - self._boot_host_us) * 1000

    def _time_boot_ms(self) -> int:
        return (self.t_us // 1000) & 0xFFFFFFFF

    # ---- setpoints
    def _note_setpoint(self, ln: _ApiLink, stamp_us: int, stamp_ms: bool) -> None:
        """Stream bookkeeping (vehicle time) and lockstep matching for one setpoint."""
        t = self.t_us
        st = self.statistics
        st.setpoints_in += 1
        if self._sp_last_t is None or t - self._sp_last_t > 500_000 or self._sp_stream_start is None:
            self._sp_stream_start = t
        self._sp_last_t = t
        self._sp_link = ln.index
        sent = ln.recent_odometry
        if stamp_ms:
            matched = any(s // 1000 == stamp_us // 1000 for s in sent)
        else:
            matched = (bool(sent) and sent[-1] == stamp_us) or stamp_us in sent  # the newest first
        if matched and self.config.companion_lockstep:
            ln.lockstep_peer = True
        if self._wait_T is not None and matched:
            want = self.t_us
            ok = (stamp_us // 1000 == want // 1000) if stamp_ms else (stamp_us == want)
            if ok:
                if self._wait_gate:
                    self._gate_open = True
                st.companion_matched += 1
                waited = self._host_us - self._wait_start_us
                st.companion_wait_total_us += waited
                st.companion_wait_max_us = max(st.companion_wait_max_us, waited)
                self._finish_step(self._host_us)

    def _on_actuator_fields(self, ln: _ApiLink, f: tuple, sysid: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET's payload (time_usec, controls[8], group_mlx, target_system,
        target_component) from system ``sysid``: as _on_api_message takes a setpoint (target, trust)."""
        cfg = self.config
        ts, tc = f[10], f[11]
        if not ((ts == 0 or ts == cfg.system_id) and (tc == 0 or tc == cfg.component_id)):
            return  # not for us (_targets_us)
        if sysid == 0 or (self._trusted_ids and sysid not in self._trusted_ids):
            self._untrusted_drop()  # (_trusted)
            return
        if f[9] != 0:
            return  # PX4's multicopter mixers take group 0 only
        c0, c1, c2, c3 = f[1], f[2], f[3], f[4]
        if not _isfinite(c0 + c1 + c2 + c3):  # float32 controls: the sum is finite iff each is
            self._reject(False)  # PX4 ignores it: the previous setpoint holds, the stream may time out
            return
        sp = self._setpoint
        sp.kind = "actuator"
        # PX4 clamps: roll/pitch/yaw to [-1, 1], thrust to [0, 1] (multicopter)
        sp.controls = (-1.0 if c0 < -1.0 else 1.0 if c0 > 1.0 else c0, -1.0 if c1 < -1.0 else 1.0 if c1 > 1.0 else c1,
                       -1.0 if c2 < -1.0 else 1.0 if c2 > 1.0 else c2, 0.0 if c3 < 0.0 else 1.0 if c3 > 1.0 else c3)
        sp.stamp_us = f[0]
        self._note_setpoint(ln, f[0], stamp_ms=False)

    def _on_attitude_target(self, ln: _ApiLink, msg: Any, now_us: int) -> None:
        tm = int(msg.type_mask)
        sp = self._setpoint
        rates = [0.0 if (tm & b) else float(v) for b, v in
                 ((1, msg.body_roll_rate), (2, msg.body_pitch_rate), (4, msg.body_yaw_rate))]
        thrust = sp.thrust if (tm & 64) else float(msg.thrust)
        used = rates + [thrust] + ([] if (tm & 128) else [float(x) for x in msg.q])
        if not _all_finite(used):
            self._reject(False)
            return
        if max(abs(r) for r in rates) > MAX_SETPOINT_RATE_RAD_S:
            self._reject(True)
            return
        if tm & 128:  # attitude ignored: body rates (ignored rates are 0)
            sp.kind = "rates"
            sp.rates_frd = (rates[0], rates[1], rates[2])
        else:
            q = [float(x) for x in msg.q]
            n = math.sqrt(sum(x * x for x in q))
            if not (n > 0.5):
                self.statistics.setpoints_rejected += 1
                return
            sp.kind = "attitude"
            sp.q_ned_frd = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
            sp.rates_frd = (rates[0], rates[1], rates[2])
        sp.thrust = _clip(thrust, 0.0, 1.0)
        sp.stamp_us = int(msg.time_boot_ms) * 1000
        self._note_setpoint(ln, sp.stamp_us, stamp_ms=True)

    def _on_position_target(self, ln: _ApiLink, msg: Any, now_us: int) -> None:
        tm = int(msg.type_mask)
        if msg.coordinate_frame != m.MAV_FRAME_LOCAL_NED or (tm & 7):
            self.statistics.setpoints_rejected += 1  # the mock takes local NED positions only
            return
        pos = (float(msg.x), float(msg.y), float(msg.z))
        # a velocity component whose bit is set is not controlled: 0 feed-forward (its field may be NaN)
        vel = None if (tm & 56) == 56 else tuple(0.0 if (tm & b) else float(v) for b, v in
                                                  ((8, msg.vx), (16, msg.vy), (32, msg.vz)))
        yaw = None if (tm & 1024) else float(msg.yaw)
        used = pos + (vel or ()) + ((yaw,) if yaw is not None else ())
        if not _all_finite(used):
            self._reject(False)
            return
        if (max(abs(x) for x in pos) > MAX_SETPOINT_POSITION_M
                or (vel is not None and max(abs(v) for v in vel) > MAX_SETPOINT_SPEED_M_S)):
            self._reject(True)
            return
        sp = self._setpoint
        sp.kind = "position"
        sp.position_ned = pos
        sp.velocity_ned = vel  # type: ignore[assignment]
        sp.yaw_rad = yaw
        sp.stamp_us = int(msg.time_boot_ms) * 1000
        self._note_setpoint(ln, sp.stamp_us, stamp_ms=True)

    # ---- commands
    def _on_command(self, ln: _ApiLink, msg: Any) -> None:
        st = self.statistics
        st.commands_in += 1
        cmd = int(msg.command)
        is_int = msg.get_msgId() == m.MAVLINK_MSG_ID_COMMAND_INT
        p1, p2, p3, p4 = msg.param1, msg.param2, msg.param3, msg.param4
        p7 = msg.z if is_int else msg.param7
        result, after = _ACK_UNSUPPORTED, None
        if cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            # param2 is optional: NaN is "not set" (MAVSDK sends NaN for parameters it leaves out; PX4
            # reads it as not forced); +-inf is no value at all
            if not _isfinite(p1) or (p2 == p2 and not _isfinite(p2)):
                result = _ACK_DENIED
            else:
                forced = p2 == p2 and int(round(p2)) == FORCE_MAGIC
                if int(round(p1)) == 1:
                    result, _ = self._arm(forced)
                elif int(round(p1)) == 0:
                    result = self._disarm("by external command", forced=forced)
                else:
                    result = _ACK_DENIED
        elif cmd == m.MAV_CMD_DO_SET_MODE:
            if not all(_isfinite(x) and 0.0 <= x < 256.0 for x in (p1, p2, p3)):
                result = _ACK_DENIED  # base mode, PX4 main and sub mode are uint8
            elif not (int(p1) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                result = _ACK_DENIED
            else:
                result = self._request_mode(int(round(p2)) & 0xFF, int(round(p3)) & 0xFF)
        elif cmd == m.MAV_CMD_NAV_TAKEOFF:
            if p7 == p7 and not (_isfinite(p7) and abs(p7) <= MAX_ALTITUDE_M):
                result = _ACK_DENIED  # NaN is MAVLink's "default altitude"; +-inf or beyond the bound is not
            else:
                result = self._request_takeoff(p7)
        elif cmd == m.MAV_CMD_NAV_LAND:
            result = self._request_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)
        elif cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(ln, p1, p2)
        elif cmd == m.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _as_id(p1)
            if mid < 0:
                result = _ACK_DENIED
            else:
                result = _ACK_ACCEPTED
                s = ln.streams.get(mid)
                iv = 1_000_000 if mid == 0 else (s.interval_us if s is not None and s.interval_us else -1)
                after = [m.MAVLink_message_interval_message(mid, iv)]
        elif cmd == m.MAV_CMD_REQUEST_MESSAGE:
            mid = _as_id(p1)
            built = self._build(mid, self.t_us) if mid >= 0 else None
            if built is None:
                result = _ACK_DENIED
            else:
                result, after = _ACK_ACCEPTED, built
        elif cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = _ACK_ACCEPTED, [self._msg_autopilot_version()]
        elif cmd == m.MAV_CMD_GET_HOME_POSITION:
            hp = self._msg_home_position()
            result, after = (_ACK_ACCEPTED, [hp]) if hp is not None else (_ACK_TEMP_REJECTED, None)
        if result == _ACK_UNSUPPORTED:
            st.commands_unsupported += 1
        elif result == _ACK_DENIED:
            st.commands_denied += 1
        ln.send(m.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for a in after or ():
            ln.send(a)

    def _request_mode(self, main: int, sub: int) -> int:
        name = _mode_from_codes(main, sub)
        t = self.t_us
        if name == "OFFBOARD":
            if not self._offboard_available(t):
                self._statustext(m.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return _ACK_TEMP_REJECTED
            self._set_mode("OFFBOARD", t)
            return _ACK_ACCEPTED
        if name in ("HOLD", "LAND"):
            if self.armed and not self.estimate.valid:
                return _ACK_TEMP_REJECTED
            self._set_mode(name, t)
            return _ACK_ACCEPTED
        if name == "TAKEOFF":
            return self._request_takeoff(float("nan"))
        if name == "RTL":
            self._statustext(m.MAV_SEVERITY_CRITICAL, "Return mode not available in the mock: landing")
            self._set_mode("LAND", t)
            return _ACK_ACCEPTED
        self._statustext(m.MAV_SEVERITY_CRITICAL, f"Mode {name or (main, sub)} not available (no RC)")
        return _ACK_TEMP_REJECTED

    def _request_takeoff(self, alt_amsl_m: float) -> int:
        if not self.estimate.valid:
            return _ACK_TEMP_REJECTED
        if self.mode == "TAKEOFF":
            return _ACK_ACCEPTED
        if self.armed and not self.landed:
            self._statustext(m.MAV_SEVERITY_CRITICAL, "Takeoff denied! Please disarm and retry")
            return _ACK_TEMP_REJECTED
        self._set_mode("TAKEOFF", self.t_us)
        self._start_takeoff(alt_amsl_m if alt_amsl_m == alt_amsl_m else None)
        return _ACK_ACCEPTED

    def _set_interval(self, ln: _ApiLink, p1: float, p2: float) -> int:
        mid = _as_id(p1)
        if mid == 0:
            return _ACK_ACCEPTED  # heartbeat stays at 1 Hz
        if mid < 0 or not _isfinite(p2) or p2 > MAX_INTERVAL_US:
            return _ACK_DENIED  # NaN, +-inf or beyond PX4's int32 microseconds: not an interval
        if mid not in _NAME_OF:
            return _ACK_FAILED  # no such stream here (PX4 v1.15.2 answered so for MISSION_CURRENT)
        s = ln.streams.get(mid)
        if s is None:
            s = ln.streams[mid] = _Stream(0)
        if p2 < 0:
            s.interval_us = 0
        elif p2 == 0:
            s.interval_us = ln.default_us.get(mid, 0)
        else:
            s.interval_us = max(1, int(round(p2)))
        if mid == _ID_ODOMETRY and s.interval_us > 0:
            s.interval_us = max(s.interval_us, self.config.api_odometry_min_interval_us)
        s.next_due_us = -1  # due at the next cycle, then every interval from there
        ln.replan()
        return _ACK_ACCEPTED

    # ---- parameters
    def _send_param(self, ln: _ApiLink, pv: Any) -> None:
        ln.send(m.MAVLink_param_value_message(pv.name.encode("ascii"), pv.wire_value, pv.mav_type,
                                              pv.count, pv.index))

    def _drain_params(self, ln: _ApiLink) -> None:
        q = ln.param_queue
        while q:
            self._send_param(ln, self.params.value_by_index(q.popleft()))

    def _on_param_read(self, ln: _ApiLink, msg: Any) -> None:
        try:
            if msg.param_index >= 0:
                pv = self.params.value_by_index(int(msg.param_index))
            else:
                pv = self.params.value_message(param_id_str(msg.param_id))
        except ParamError:
            return  # PX4 v1.13 stays silent on an unknown parameter
        self._send_param(ln, pv)

    def _on_param_set(self, ln: _ApiLink, msg: Any) -> None:
        name = param_id_str(msg.param_id)
        try:
            pv = self.params.handle_set(name, msg.param_value, int(msg.param_type))
        except ParamError as e:
            self._statustext(m.MAV_SEVERITY_ERROR, f"[pm] {e}"[:50])
            if name in self.params:
                self._send_param(ln, self.params.value_message(name))  # the value that stands
            return
        for other in self.links:  # PX4 announces a change on every link
            self._send_param(other, pv)

    # ------------------------------------------------------------------ telemetry
    def _send_heartbeats(self) -> None:
        hb = self._msg_heartbeat()
        for ln in self.links:
            ln.send(hb)
        if self._hil_connected:
            self._hil_send(hb)

    def _emit_streams(self, t: int) -> list[_ApiLink]:
        """Send every stream due at vehicle time t; the links that got ODOMETRY from a lockstep peer."""
        if self.config.lockstep:  # the HEARTBEAT on the vehicle clock (see __init__)
            nh = self._next_vehicle_heartbeat_us
            if nh is None or t >= nh:
                hb = self._msg_heartbeat()
                for ln in self.links:
                    ln.send(hb)
                iv = self.config.heartbeat_interval_us
                self._next_vehicle_heartbeat_us = nh + iv if nh is not None and nh + iv > t else t + iv
        waiting = []
        for ln in self.links:
            for s, mid, fast in ln.plan:  # ln.streams with an interval (or a one-off), in its order
                iv = s.interval_us
                if iv and t >= s.next_due_us:  # due: the next one an interval on (or from now, if behind)
                    nd = s.next_due_us + iv
                    s.next_due_us = nd if nd > t else t + iv
                elif not s.once:
                    continue
                s.once = False
                try:
                    if fast is not None:
                        if not fast(self, ln, t):
                            continue
                    else:
                        msgs = self._build(mid, t)
                        if not msgs:
                            continue
                        for msg in msgs:
                            ln.send(msg)
                except (MavlinkLocalError, OverflowError):
                    # a value no MAVLink field can hold (a finite float beyond float32, from a hostile
                    # simulator's numbers): this message is not sent, the autopilot flies on
                    self.statistics.streams_unpackable += 1
                    continue
                if mid == _ID_ODOMETRY:
                    ln.recent_odometry.append(t)
                    if ln.lockstep_peer:
                        waiting.append(ln)
        return waiting

    def _build(self, mid: int, t: int) -> list[Any] | None:
        """The message(s) of id ``mid`` at vehicle time t, or None if the mock cannot produce it."""
        b = _BUILDERS.get(mid)
        if b is None:
            if mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return [self._msg_autopilot_version()]
            if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
                return [self._msg_heartbeat()]
            return None
        msg = b(self, t)
        if msg is None:
            return None
        return msg if isinstance(msg, list) else [msg]

    def _msg_heartbeat(self) -> Any:
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in ("HOLD", "LAND", "TAKEOFF"):
            base |= (m.MAV_MODE_FLAG_AUTO_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | m.MAV_MODE_FLAG_GUIDED_ENABLED)
        elif self.mode == "OFFBOARD" and self._setpoint.kind in ("attitude", "position"):
            base |= m.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            status = m.MAV_STATE_CRITICAL if self.failsafe else m.MAV_STATE_ACTIVE
        else:
            status = m.MAV_STATE_STANDBY
        return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, self.custom_mode,
                                           status, 3)

    def _msg_autopilot_version(self) -> Any:
        uid = 0x5155_4144_4C49_4E4B  # "QUADLINK"
        return m.MAVLink_autopilot_version_message(
            _CAPABILITIES, _FLIGHT_SW_VERSION, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, uid, bytes(18))

    def _sys_health(self) -> tuple[int, int, int]:
        """SYS_STATUS sensor bits: present/enabled always; healthy while a simulator feeds them."""
        est = self.estimate
        present = _SENSOR_BITS | _CONTROL_BITS | _AHRS | _PREARM
        health = 0
        if self._sim_running(self._host_us) and self._last_sensor is not None:
            health |= (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | m.MAV_SYS_STATUS_SENSOR_3D_MAG | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _CONTROL_BITS)
            if (self._last_gps is not None and self._last_gps.fix_type >= 3) or est.position_valid:
                health |= m.MAV_SYS_STATUS_SENSOR_GPS
            if est.attitude_valid:
                health |= _AHRS
        if self.armed or self._prearm_failure() is None:
            health |= _PREARM  # MAVSDK's is_armable
        return present, present, health

    def _msg_sys_status(self, t: int = 0) -> Any:
        present, enabled, health = self._sys_health()
        mv = units.saturate_int(self._battery_v * 1000.0, units.UINT16, nan_value=_UINT16_MAX)
        ca = units.saturate_int(self._battery_a * 100.0, units.INT16, nan_value=-1)
        return m.MAVLink_sys_status_message(present, enabled, health, 0, mv, ca, self._battery_remaining(),
                                            0, 0, 0, 0, 0, 0)

    def _battery_remaining(self) -> int:
        n = self.params.get("BAT1_N_CELLS")
        v_full, v_empty = self.params.get("BAT1_V_CHARGED"), self.params.get("BAT1_V_EMPTY")
        frac = (self._battery_v / n - v_empty) / max(v_full - v_empty, 1e-3)
        return int(round(100.0 * min(1.0, max(0.0, frac))))

    def _msg_system_time(self, t: int) -> Any:
        epoch = 0
        g = self._last_gps
        if g is not None and g.time_usec > 1_000_000_000_000_000:
            epoch = int(g.time_usec)
        return m.MAVLink_system_time_message(epoch, self._time_boot_ms())

    def _msg_gps_raw(self, t: int) -> Any:
        g = self._last_gps
        if g is None:
            return m.MAVLink_gps_raw_int_message(t, 0, 0, 0, 0, _UINT16_MAX, _UINT16_MAX, _UINT16_MAX,
                                                 _UINT16_MAX, 0, 0, 0, 0, 0, 0, 0)
        # HIL_GPS eph/epv are cm (PX4 reads them so); GPS_RAW_INT's are dilution * 100: pass as PX4 does
        h_acc = units.saturate_int(g.eph * 10.0, (0, 2**32 - 1))
        v_acc = units.saturate_int(g.epv * 10.0, (0, 2**32 - 1))
        return m.MAVLink_gps_raw_int_message(t, g.fix_type, g.lat, g.lon, g.alt, g.eph, g.epv, g.vel, g.cog,
                                             g.satellites_visible, g.alt, h_acc, v_acc, 0, 0, 0)

    def _q_ned_frd(self) -> tuple[float, float, float, float]:
        """The estimate's attitude as body FRD -> world NED: units.q_ned_frd_from_q_enu_flu on floats."""
        qw, qx, qy, qz = self.estimate.quaternion.tolist()
        s = _S_HALF
        w, x, y, z = s * (qw + qz), s * (qx + qy), s * (qx - qy), s * (qw - qz)
        if w < 0.0:
            return -w, -x, -y, -z
        return w, x, y, z

    def _euler_ned(self) -> tuple[float, float, float]:
        # ZYX Euler of the NED/FRD attitude: roll = phi, pitch = -theta, yaw = pi/2 - psi (wrapped);
        # sim.frames.quat_to_euler on floats (the same operations)
        w, x, y, z = self._q_ned_frd()
        sn = 2 * (w * y - z * x)
        return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                math.asin(1.0 if sn > 1.0 else (-1.0 if sn < -1.0 else sn)),
                math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    # The 30-100 Hz streams: their fields in wire order (arrays spread), packed by the _FAST_STREAMS packers
    # (core.send_fields) or given to the message class by _msg_* (REQUEST_MESSAGE): the same bytes. On
    # floats: units.flu_to_frd / enu_to_ned are sign flips and swaps.
    def _attitude_fields(self, t: int) -> tuple | None:
        r, p, y = self._euler_ned()
        w0, w1, w2 = self.estimate.body_rates_rad_s.tolist()
        return (self._time_boot_ms(), r, p, y, w0, -w1, -w2)

    def _msg_attitude(self, t: int) -> Any:
        return m.MAVLink_attitude_message(*self._attitude_fields(t))  # type: ignore[misc]

    def _attitude_quaternion_fields(self, t: int) -> tuple | None:
        q0, q1, q2, q3 = self._q_ned_frd()
        w0, w1, w2 = self.estimate.body_rates_rad_s.tolist()
        return (self._time_boot_ms(), q0, q1, q2, q3, w0, -w1, -w2, 0.0, 0.0, 0.0, 0.0)

    def _msg_attitude_quaternion(self, t: int) -> Any:
        f = self._attitude_quaternion_fields(t)
        return m.MAVLink_attitude_quaternion_message(*f[:8], list(f[8:12]))  # type: ignore[index]

    def _local_position_fields(self, t: int) -> tuple | None:
        est = self.estimate
        if not est.position_valid:
            return None
        p0, p1, p2 = est.position_m.tolist()
        v0, v1, v2 = est.velocity_m_s.tolist()
        return (self._time_boot_ms(), p1, p0, -p2, v1, v0, -v2)

    def _msg_local_position(self, t: int) -> Any:
        f = self._local_position_fields(t)
        return None if f is None else m.MAVLink_local_position_ned_message(*f)

    def _global_position_fields(self, t: int) -> tuple | None:
        est = self.estimate
        if not est.position_valid or self.estimator.origin is None:
            return None
        lat, lon, alt = self.estimator.geodetic(est.position_m)
        rel = self._height()
        v0, v1, v2 = est.velocity_m_s.tolist()
        _, _, yaw = self._euler_ned()
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        cm = units.m_s_to_cm_s
        return (self._time_boot_ms(), units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt),
                units.m_to_mm(rel), cm(v1), cm(v0), cm(-v2), hdg)

    def _msg_global_position(self, t: int) -> Any:
        f = self._global_position_fields(t)
        return None if f is None else m.MAVLink_global_position_int_message(*f)

    def _highres_imu_fields(self, t: int) -> tuple | None:
        s = self._last_sensor  # HIL_SENSOR's payload: time_usec, xacc .. temperature, fields_updated, id
        if s is None:
            return None
        return (t, *s[1:14], int(s[14]) & 0xFFFF, 0)

    def _msg_highres_imu(self, t: int) -> Any:
        f = self._highres_imu_fields(t)
        return None if f is None else m.MAVLink_highres_imu_message(*f)

    def _msg_battery(self, t: int) -> Any:
        mv = units.saturate_int(self._battery_v * 1000.0, units.UINT16, nan_value=_UINT16_MAX)
        cells = [mv] + [_UINT16_MAX] * 9  # the pack voltage in the first cell, as PX4 without cell data
        ca = units.saturate_int(self._battery_a * 100.0, units.INT16, nan_value=-1)
        return m.MAVLink_battery_status_message(
            0, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO, _INT16_MAX, cells, ca,
            units.saturate_int(self._battery_mah, units.INT32), -1, self._battery_remaining(), 0,
            m.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0)

    def _msg_home_position(self, t: int = 0) -> Any:
        if self._home_enu is None or self._home_geo is None:
            return None
        lat, lon, alt = self._home_geo
        p = units.enu_to_ned(self._home_enu)
        yaw_ned = wrap_angle(math.pi / 2 - self._home_yaw)
        q = [math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2)]
        return m.MAVLink_home_position_message(units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt),
                                               float(p[0]), float(p[1]), float(p[2]), q, 0.0, 0.0, 0.0, t)

    def _msg_gps_global_origin(self, t: int = 0) -> Any:
        """The local frame's geodetic origin (PX4's EKF origin), to the unit the origin was taken in."""
        o = self.estimator.origin
        if o is None:
            return None
        return m.MAVLink_gps_global_origin_message(units.deg_to_degE7(o.lat_deg), units.deg_to_degE7(o.lon_deg),
                                                   units.m_to_mm(o.alt_m), t)

    def _landed_state_code(self) -> int:
        if self.landed:
            return m.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "TAKEOFF":
            return m.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "LAND":
            return m.MAV_LANDED_STATE_LANDING
        return m.MAV_LANDED_STATE_IN_AIR

    def _msg_extended_sys_state(self, t: int = 0) -> Any:
        return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, self._landed_state_code())

    def _msg_esc_status(self, t: int) -> Any:
        e = self._esc  # the simulator's ESC_STATUS payload: time_usec, rpm[4], voltage[4], current[4], index
        if e is None:
            return None
        return MAVLink_esc_status_message(0, t, list(e[1:5]), list(e[5:9]), list(e[9:13]))

    def _odometry_values(self) -> tuple[float, ...] | None:
        """ODOMETRY's x, y, z (local NED), q (FRD -> NED), vx, vy, vz (body FRD), rollspeed, pitchspeed,
        yawspeed from the estimate; None without a valid estimate."""
        est = self.estimate
        if not est.valid:
            return None
        # on floats, the operations of units.enu_to_ned / q_ned_frd_from_q_enu_flu / flu_to_frd and
        # sim.frames.quat_to_rotation; the body twist is numpy's R.T @ v (OpenBLAS's rounding)
        buf = getattr(self.estimator, "_est16", None)
        if buf is not None and est.position_m.base is buf:  # the ground truth's estimate: one buffer, one read
            px, py, pz, vx, vy, vz, qw, qx, qy, qz, _e0, _e1, _e2, r0, r1, r2 = _GET16(buf)
        else:
            px, py, pz = est.position_m.tolist()
            vx, vy, vz = est.velocity_m_s.tolist()
            qw, qx, qy, qz = est.quaternion.tolist()
            r0, r1, r2 = est.body_rates_rad_s.tolist()
        s = _S_HALF
        w, x, y, z = s * (qw + qz), s * (qx + qy), s * (qx - qy), s * (qw - qz)
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        # (filled in place as the estimator fills its own: the doubles of ``a[:] = (...)``)
        _PUT9(self._R9, 0, 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
              2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
              2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))  # FRD -> NED
        v = self._v3
        _PUT3(v, 0, vy, vx, -vz)
        b0, b1, b2 = _GET3(np.dot(self._RT, v))  # R.T @ v (the same BLAS gemv on the same transposed view)
        return (py, px, -pz, w, x, y, z, b0, b1, b2, r0, -r1, -r2)

    def _odometry_estimator_type(self) -> int:
        return m.MAV_ESTIMATOR_TYPE_NAIVE if self.config.estimator.kind == "groundtruth" else m.MAV_ESTIMATOR_TYPE_VIO

    def _msg_odometry(self, t: int) -> Any:
        """ODOMETRY as PX4 v1.13 sends it: pose in local NED, twist in body FRD (child frame)."""
        v = self._odometry_values()
        if v is None:
            return None
        nan21 = [float("nan")] + [0.0] * 20
        return m.MAVLink_odometry_message(
            t, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, v[0], v[1], v[2], [v[3], v[4], v[5], v[6]],
            v[7], v[8], v[9], v[10], v[11], v[12], nan21, nan21, 0, self._odometry_estimator_type(), 100)

    # ---- the streams sent every HIL step, packed straight into their wire layout (core.send_fields; the
    # bytes of ln.send(self._msg_...(t)), tests/test_lean_endpoints.py): True when sent
    def _fast_odometry(self, ln: _ApiLink, t: int) -> bool:
        v = self._odometry_values()
        if v is None:
            return False
        # wire order: time_usec, x, y, z, q[4], vx, vy, vz, rates[3], then the constant tail:
        # pose_covariance[21], velocity_covariance[21], frame_id, child_frame_id, reset_counter,
        # estimator_type, quality (its last byte is not zero: nothing of it is truncated)
        try:
            head = _ODOMETRY_HEAD.pack(t, *v)
        except struct.error as e:
            raise MavlinkLocalError(f"cannot pack ODOMETRY: {e}") from e
        ln.out.append(ln.conn.send_payload(_ID_ODOMETRY, _ODOMETRY.crc_extra, head + self._odometry_tail,
                                           "ODOMETRY"))
        return True

    def _fast_esc_status(self, ln: _ApiLink, t: int) -> bool:
        e = self._esc
        if e is None:
            return False
        # send_fields(MAVLink_esc_status_message, t, *e[1:13], 0) without its two calls: the same bytes
        try:
            payload = _ESC_PACK(t, e[1], e[2], e[3], e[4], e[5], e[6], e[7], e[8], e[9], e[10], e[11], e[12], 0)
        except struct.error as ex:
            raise MavlinkLocalError(f"cannot pack ESC_STATUS: {ex}") from ex
        ln.out.append(ln.conn.send_payload(MAVLINK_MSG_ID_ESC_STATUS, _ESC_CRC_EXTRA, payload, "ESC_STATUS"))
        return True

    def _fast_extended_sys_state(self, ln: _ApiLink, t: int) -> bool:
        # the payload (vtol_state, landed_state) of each landed state, packed once
        ln.out.append(ln.conn.send_payload(_ID_EXTENDED_SYS_STATE, _EXTENDED_SYS_STATE.crc_extra,
                                           _EXT_STATE_PAYLOAD[self._landed_state_code()], "EXTENDED_SYS_STATE"))
        return True

    def _msg_actuator_output_status(self, t: int) -> Any:
        # PX4 reports its outputs as PWM [us]: 900 disarmed (PWM_MAIN_DISARM), 1000 + 1000 u armed
        out = [0.0] * 32
        for i in range(4):
            out[i] = 1000.0 + 1000.0 * float(self._u[i]) if self.armed else 900.0
        return m.MAVLink_actuator_output_status_message(t, 0b1111, out)

    def _msg_servo_output_raw(self, t: int) -> Any:
        pwm = [int(round(1000 + 1000 * float(self._u[i]))) if self.armed else 900 for i in range(4)]
        return m.MAVLink_servo_output_raw_message(t & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def _msg_vfr_hud(self, t: int) -> Any:
        est = self.estimate
        v = est.velocity_m_s
        gs = math.hypot(float(v[0]), float(v[1]))
        _, _, yaw = self._euler_ned()
        hdg = int(round(math.degrees(yaw))) % 360
        alt = self.estimator.geodetic(est.position_m)[2] if self.estimator.origin is not None else 0.0
        thr = int(round(100 * float(np.mean(self._u))))
        return m.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt, float(v[2]))


# The baseline's state vectors (controllers.px4_pid): what a non-finite value would poison for good.
_PID_STATE = ("_v_prev", "_w_prev", "_vel_dot", "_vel_int", "_rate_int")
# ... and where the compiled baseline keeps them (controllers.px4_pid_kernel's S layout)
_K_STARTED, _K_T_PREV = 0, 1
_K_PID_STATE = (2, 5, 8, 11, 14)
_K_SAT_POS, _K_SAT_NEG, _K_LP_D1, _K_LP_D2 = 17, 20, 23, 26

# The compiled baseline: controllers.px4_pid_kernel once warm_up_compiled_baseline() has loaded it (the
# autopilot program does at start-up: loading numba and the kernel takes ~0.4 s, compiling it much longer,
# which must not stall a lockstep step). None: the class's own step (bit-identical, ~100x slower).
_KERNEL: Any = None
# ... and the offboard actuator path's mixer (controllers.px4_mixer_kernel), loaded with it. None: Px4Mixer's own.
_MIXER_KERNEL: Any = None
from controllers import kernel_layout as _KL  # noqa: E402


def warm_up_compiled_baseline() -> bool:
    """Load (compile if needed) the PX4-style baseline's kernel and fly it from now on; False when the JIT
    is off or the kernel is not available (the class's step then flies, with the same results)."""
    global _KERNEL, _MIXER_KERNEL
    if _KERNEL is not None:
        return True
    try:
        from sim.jit import JIT_ENABLED
        if not JIT_ENABLED:
            return False
        from controllers import px4_pid_kernel as K

        pid = _make_pid(VehicleParams(), ParamStore(), "speed_loop", 1000.0)
        P, S, cmd_a, tel = K.make_px4_pid_arrays(pid)
        K.px4_pid_step(P, S, np.zeros(_KL.MEAS_SIZE + pid.n), np.zeros(_KL.REF_SIZE), 0.0, cmd_a, tel)
        from controllers import px4_mixer_kernel as MK

        MK.mix4(MK.mix4_arrays(_make_mixer("quad_x")), 0.0, 0.0, 0.0, 0.5)
    except Exception:  # noqa: BLE001 - no numba, a kernel that does not build: the class flies
        return False
    _KERNEL, _MIXER_KERNEL = K, MK
    return True


def _kernel_ok(pid: Any) -> bool:
    """Does the kernel run this controller's algorithm (pack_px4_pid's conditions)?"""
    try:
        _KERNEL.pack_px4_pid(pid)
    except NotImplementedError:
        return False
    return True


def _all_finite(values: Any) -> bool:
    for v in values:
        if not _isfinite(v):
            return False
    return True


# The HIL payloads are float32 fields: a sum of a few of them is finite exactly when every one is (no
# finite float32 values overflow a double sum; NaN and +-inf carry through it), so _on_hil_fields checks
# a message's fields with one sum, and a quaternion is usable when it is also near unit (0.25 < |q|^2 < 2.25).


def _as_id(param: float) -> int:
    if param != param or param < 0 or param > 0xFFFFFF:
        return -1
    return int(round(param))


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


_BUILDERS = {
    m.MAVLINK_MSG_ID_SYS_STATUS: MockAutopilot._msg_sys_status,
    m.MAVLINK_MSG_ID_SYSTEM_TIME: MockAutopilot._msg_system_time,
    m.MAVLINK_MSG_ID_GPS_RAW_INT: MockAutopilot._msg_gps_raw,
    m.MAVLINK_MSG_ID_ATTITUDE: MockAutopilot._msg_attitude,
    m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: MockAutopilot._msg_attitude_quaternion,
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: MockAutopilot._msg_local_position,
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: MockAutopilot._msg_global_position,
    m.MAVLINK_MSG_ID_HIGHRES_IMU: MockAutopilot._msg_highres_imu,
    m.MAVLINK_MSG_ID_BATTERY_STATUS: MockAutopilot._msg_battery,
    m.MAVLINK_MSG_ID_HOME_POSITION: MockAutopilot._msg_home_position,
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: MockAutopilot._msg_extended_sys_state,
    m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: MockAutopilot._msg_gps_global_origin,
    MAVLINK_MSG_ID_ESC_STATUS: MockAutopilot._msg_esc_status,
    m.MAVLINK_MSG_ID_ODOMETRY: MockAutopilot._msg_odometry,
    m.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: MockAutopilot._msg_actuator_output_status,
    m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: MockAutopilot._msg_servo_output_raw,
    m.MAVLINK_MSG_ID_VFR_HUD: MockAutopilot._msg_vfr_hud,
}


# The streams a lockstep companion gets every HIL step, packed without message objects (same bytes).
def _fast_from(cls: Any, fields: Any) -> Any:
    """A _FAST_STREAMS packer from a method giving ``cls``'s fields in wire order (None: nothing to send)."""
    def fast(ap: MockAutopilot, ln: _ApiLink, t: int) -> bool:
        f = fields(ap, t)
        if f is None:
            return False
        ln.out.append(ln.conn.send_fields(cls, *f))
        return True
    return fast


_FAST_STREAMS = {
    _ID_ODOMETRY: MockAutopilot._fast_odometry,
    MAVLINK_MSG_ID_ESC_STATUS: MockAutopilot._fast_esc_status,
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: MockAutopilot._fast_extended_sys_state,
    m.MAVLINK_MSG_ID_ATTITUDE: _fast_from(m.MAVLink_attitude_message, MockAutopilot._attitude_fields),
    m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _fast_from(m.MAVLink_attitude_quaternion_message,
                                                     MockAutopilot._attitude_quaternion_fields),
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _fast_from(m.MAVLink_local_position_ned_message,
                                                    MockAutopilot._local_position_fields),
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _fast_from(m.MAVLink_global_position_int_message,
                                                     MockAutopilot._global_position_fields),
    m.MAVLINK_MSG_ID_HIGHRES_IMU: _fast_from(m.MAVLink_highres_imu_message, MockAutopilot._highres_imu_fields),
}


# ----------------------------------------------------------------------------- flight control
class _FlightControl:
    """What flies the vehicle inside the mock: PX4's mixer for offboard actuator setpoints,
    the PX4-style baseline (controllers.px4_pid) for rates/attitude/position and the failsafes.
    """

    def __init__(self, nominal: VehicleParams, airframe: str, params: ParamStore, esc_mode: str,
                 rate_hz: float = 1e6 / 4000) -> None:
        self.nominal, self.airframe, self.params = nominal, airframe, params
        self.esc_mode, self.rate_hz = esc_mode, rate_hz
        self._mixer: Any = None
        self._pid: Any = None
        # the compiled baseline (controllers.px4_pid_kernel, bit-identical to the class): (P, S, meas, ref,
        # cmd, tel) while it owns the baseline's state, else None; the class's object is brought up to date
        # (_sync_pid) before anything else reads or steps it
        self._k: tuple[np.ndarray, ...] | None = None
        self._rate_t_prev: float | None = None
        self._meas = FrameMeasurement()
        self._ref = FlatReference()
        self._mix_k: tuple | None = None  # (the mixer, its columns for _MIXER_KERNEL, its mix method): _mix_actuator
        self._pid_finite = False  # healthy() found the baseline's memories finite and nothing has stepped it since
        params.on_change(self._param_changed)

    def set_rate_hz(self, rate_hz: float) -> None:
        """The cycle's rate (the simulator's HIL step): the baseline is rebuilt for it at its next use."""
        if rate_hz != self.rate_hz:
            self.rate_hz = rate_hz
            self._pid = None
            self._k = None
            self._pid_finite = False

    def _param_changed(self, name: str, value: float) -> None:
        if name.startswith(("MPC_", "MC_")):
            self._pid = None  # rebuilt with the new gains at the next use
            self._k = None
            self._pid_finite = False
        elif name == "THR_MDL_FAC":
            self._mixer = None

    def reset(self, hard: bool = False) -> None:
        """Integrators and filter memories to zero; ``hard`` also rebuilds the baseline and mixer
        at their next use (after a fault nothing of their state is trusted)."""
        self._k = None  # repacked from the reset object at its next use
        self._pid_finite = False
        if self._pid is not None:
            self._pid.reset()
        if hard:
            self._pid = None
            self._mixer = None
        self._rate_t_prev = None

    def healthy(self, u: np.ndarray | None) -> bool:
        """The outputs (None: idle) and the baseline's memories (integrators, filters) are finite."""
        if u is not None:
            if type(u) is tuple:  # four floats (_mix_actuator): finite squares far from overflow need no numpy
                a, b, c, d = u
                if not (a * a + b * b + c * c + d * d < 1e300):
                    v = np.asarray(u, dtype=float)
                    if not math.isfinite(float(v @ v)):
                        return False
            else:
                u = np.asarray(u, dtype=float)
                if not math.isfinite(float(u @ u)):
                    return False
        pid = self._pid
        if pid is None or self._pid_finite:
            return True  # (nothing has stepped, reset or handed out the baseline since it was found finite)
        acc = 0.0
        k = self._k
        if k is not None:  # the compiled baseline's state: the same vectors, in the same order
            S = k[1]
            for off in _K_PID_STATE:
                a = S[off:off + 3]
                acc += float(a @ a)
            if getattr(pid, "_dgyro", None) is not None:
                d1, d2 = S[_K_LP_D1:_K_LP_D1 + 3], S[_K_LP_D2:_K_LP_D2 + 3]
                acc += float(d1 @ d1) + float(d2 @ d2)
            self._pid_finite = ok = math.isfinite(acc)
            return ok
        for name in _PID_STATE:
            a = getattr(pid, name, None)
            if a is not None:
                acc += float(a @ a)
        f = getattr(pid, "_dgyro", None)
        if f is not None:
            acc += float(f.d1 @ f.d1) + float(f.d2 @ f.d2)
        self._pid_finite = ok = math.isfinite(acc)
        return ok

    def on_mode_change(self, mode: str) -> None:
        # a new controller takes over: start its integrators from zero (PX4 resets on mode switches)
        self.reset()

    # the adapters to controllers.px4_mixer / px4_pid are filled in below
    def mixer(self) -> Any:
        if self._mixer is None:
            self._mixer = _make_mixer(self.airframe, self.params.get("THR_MDL_FAC"))
        return self._mixer

    def pid(self) -> Any:
        """The baseline's object, with the state the compiled baseline has flown it to (if it has)."""
        if self._pid is None:
            self._pid = _make_pid(self.nominal, self.params, self.esc_mode, self.rate_hz)
        if self._k is not None:
            self._sync_pid()
        self._pid_finite = False  # the caller may step or change it
        return self._pid

    def _sync_pid(self) -> None:
        """Write the compiled baseline's state into the object (pack_px4_pid's S layout) and hand the state
        back to it: its next position step repacks."""
        k, pid = self._k, self._pid
        self._k = None
        if k is None or pid is None:
            return
        S = k[1]
        pid._t_prev = float(S[_K_T_PREV]) if S[_K_STARTED] != 0.0 else None
        for name, off in zip(_PID_STATE, _K_PID_STATE):
            setattr(pid, name, S[off:off + 3].copy())
        pid._sat_pos[:] = S[_K_SAT_POS:_K_SAT_POS + 3] != 0.0
        pid._sat_neg[:] = S[_K_SAT_NEG:_K_SAT_NEG + 3] != 0.0
        lp = pid._dgyro
        lp.d1 = S[_K_LP_D1:_K_LP_D1 + 3].copy()
        lp.d2 = S[_K_LP_D2:_K_LP_D2 + 3].copy()

    def _position_step(self, ref: FlatReference, t_s: float) -> np.ndarray:
        """The baseline's step on self._meas and ref: the motor outputs. On the compiled kernel when it is
        loaded (warm_up_compiled_baseline) and takes this controller, else the class's own step."""
        self._pid_finite = False
        if self._k is None:
            pid = self.pid()
            if _KERNEL is None or not _kernel_ok(pid):
                cmd = pid.step(self._meas, ref, t_s)
                return np.asarray(cmd.u, dtype=float)[:4]
            P, S, cmd_a, tel = _KERNEL.make_px4_pid_arrays(pid)
            self._k = (P, S, np.zeros(_KL.MEAS_SIZE + pid.n), np.zeros(_KL.REF_SIZE), cmd_a, tel)
        P, S, meas, r, cmd_a, tel = self._k
        mm = self._meas
        meas[_KL.M_POS:_KL.M_POS + 3] = mm.position_m
        meas[_KL.M_VEL:_KL.M_VEL + 3] = mm.velocity_m_s
        meas[_KL.M_EUL:_KL.M_EUL + 3] = mm.euler_rad
        meas[_KL.M_RATES:_KL.M_RATES + 3] = mm.body_rates_rad_s
        r[_KL.R_POS:_KL.R_POS + 3] = ref.position_m
        r[_KL.R_VEL:_KL.R_VEL + 3] = ref.velocity_m_s
        r[_KL.R_ACC:_KL.R_ACC + 3] = ref.acceleration_m_s2
        r[_KL.R_JERK:_KL.R_JERK + 3] = ref.jerk_m_s3
        r[_KL.R_YAW] = ref.yaw_rad
        r[_KL.R_YAW_RATE] = ref.yaw_rate_rad_s
        r[_KL.R_YAW_ACC] = ref.yaw_acceleration_rad_s2
        _KERNEL.px4_pid_step(P, S, meas, r, t_s, cmd_a, tel)
        return cmd_a[:4].copy()

    def outputs(self, ap: MockAutopilot, t: int) -> np.ndarray | None:
        """Motor outputs in [0, 1] for the current mode, or None (zero: landed idle)."""
        mode = ap.mode
        sp = ap._setpoint
        if mode == "OFFBOARD" and sp.kind == "actuator":
            u, saturated = self._mix_actuator(sp.controls)
            if saturated:
                ap.statistics.mixer_saturations += 1
            ap._controls = sp.controls
            return u
        est = ap.estimate
        if not est.valid:
            return None
        if mode in ("HOLD", "LAND") and ap.landed:
            return None  # PX4 idles on the ground (spool-up is the ESC's business)
        self._fill_measurement(est)
        t_s = t * 1e-6
        if mode == "OFFBOARD" and sp.kind in ("rates", "attitude"):
            return _rate_control(self, ap, est, sp, t_s)
        ref = self._ref
        ref.velocity_m_s[:] = 0.0
        ref.acceleration_m_s2[:] = 0.0
        ref.jerk_m_s3[:] = 0.0
        ref.yaw_rate_rad_s = 0.0
        ref.position_m[:] = ap._hold_pos
        ref.yaw_rad = ap._hold_yaw
        p = self.params
        dt_mode = (t - ap._mode_t0) * 1e-6
        if mode == "OFFBOARD" and sp.kind == "position":
            ref.position_m[:] = units.ned_to_enu(sp.position_ned)
            if sp.velocity_ned is not None:
                ref.velocity_m_s[:] = units.ned_to_enu(sp.velocity_ned)
            if sp.yaw_rad is not None:
                ref.yaw_rad = wrap_angle(math.pi / 2 - sp.yaw_rad)
        elif mode == "LAND":
            v = p.get("MPC_LAND_SPEED")
            floor = (ap._home_enu[2] if ap._home_enu is not None else 0.0) - 1.0
            z = ap._mode_z0 - v * dt_mode
            if z > floor:
                ref.position_m[2] = z
                ref.velocity_m_s[2] = -v
            else:
                ref.position_m[2] = floor
        elif mode == "TAKEOFF":
            v = p.get("MPC_TKO_SPEED")
            z = ap._mode_z0 + v * dt_mode
            if z < ap._takeoff_target_z:
                ref.position_m[2] = z
                ref.velocity_m_s[2] = v
            else:
                ref.position_m[2] = ap._takeoff_target_z
        return self._position_step(ref, t_s)

    def _mix_actuator(self, controls: tuple[float, float, float, float]) -> tuple[Any, bool]:
        """``_mix(self.mixer(), controls)``: on the compiled mixer (_MIXER_KERNEL, bit for bit Px4Mixer's outputs)
        when it is loaded and the mixer is Px4Mixer's own for four motors, the outputs then as four floats."""
        mixer = self.mixer()
        mk = self._mix_k
        if mk is None or mk[0] is not mixer or type(mixer).mix_with_status is not mk[2]:
            mk = self._mix_k = (mixer, None if _MIXER_KERNEL is None else _MIXER_KERNEL.mix4_arrays(mixer),
                                type(mixer).mix_with_status)
        M = mk[1]
        if M is None:
            return _mix(mixer, controls)
        u0, u1, u2, u3, d = _MIXER_KERNEL.mix4(M, *controls)
        u = (u0, u1, u2, u3)
        # desaturated: the output differs from the plain linear mix (beyond float rounding). d is that
        # difference with the kernel's own sum; numpy's table @ controls rounds its own way, a few ulps
        # away, so only near the bound (or for NaN) is it numpy's difference that decides
        if 0.5e-9 < d < 2e-9 or d != d:
            return u, bool(np.abs(np.asarray(u) - mixer.table @ np.asarray(controls, dtype=float)).max() > 1e-9)
        return u, d > 1e-9

    def _fill_measurement(self, est: StateEstimate) -> None:
        mm = self._meas
        mm.position_m[:] = est.position_m
        mm.velocity_m_s[:] = est.velocity_m_s
        mm.euler_rad[:] = est.euler_rad
        mm.body_rates_rad_s[:] = est.body_rates_rad_s


def _make_mixer(airframe: str, thrust_model_factor: float = 0.0) -> Any:
    from controllers.px4_mixer import Px4Mixer

    return Px4Mixer(airframe, thrust_model_factor)  # type: ignore[arg-type]


def _mix(mixer: Any, controls: tuple[float, float, float, float]) -> tuple[np.ndarray, bool]:
    """PX4's mix of (roll, pitch, yaw, thrust); True when PX4 desaturated (changed what was asked)."""
    u, _sat, _changed = mixer.mix_with_status(*controls)
    # desaturated: the output differs from the plain linear mix (beyond float rounding)
    linear = mixer.table @ np.asarray(controls, dtype=float)
    return u, bool(np.abs(u - linear).max() > 1e-9)


_PID_PARAMS = {
    "mpc_xy_p": "MPC_XY_P", "mpc_z_p": "MPC_Z_P", "mpc_xy_vel_p_acc": "MPC_XY_VEL_P_ACC",
    "mpc_xy_vel_i_acc": "MPC_XY_VEL_I_ACC", "mpc_xy_vel_d_acc": "MPC_XY_VEL_D_ACC",
    "mpc_z_vel_p_acc": "MPC_Z_VEL_P_ACC", "mpc_z_vel_i_acc": "MPC_Z_VEL_I_ACC", "mpc_z_vel_d_acc": "MPC_Z_VEL_D_ACC",
    "mpc_xy_vel_max": "MPC_XY_VEL_MAX", "mpc_z_vel_max_up": "MPC_Z_VEL_MAX_UP", "mpc_z_vel_max_dn": "MPC_Z_VEL_MAX_DN",
    "mpc_tiltmax_air": "MPC_TILTMAX_AIR", "mpc_thr_min": "MPC_THR_MIN", "mpc_thr_max": "MPC_THR_MAX",
    "mc_roll_p": "MC_ROLL_P", "mc_pitch_p": "MC_PITCH_P", "mc_yaw_p": "MC_YAW_P",
    "mc_rollrate_p": "MC_ROLLRATE_P", "mc_rollrate_i": "MC_ROLLRATE_I", "mc_rollrate_d": "MC_ROLLRATE_D",
    "mc_pitchrate_p": "MC_PITCHRATE_P", "mc_pitchrate_i": "MC_PITCHRATE_I", "mc_pitchrate_d": "MC_PITCHRATE_D",
    "mc_yawrate_p": "MC_YAWRATE_P", "mc_yawrate_i": "MC_YAWRATE_I", "mc_yawrate_d": "MC_YAWRATE_D",
    "mc_rollrate_max": "MC_ROLLRATE_MAX", "mc_pitchrate_max": "MC_PITCHRATE_MAX", "mc_yawrate_max": "MC_YAWRATE_MAX",
}


def _make_pid(nominal: VehicleParams, params: ParamStore, esc_mode: str, rate_hz: float) -> Any:
    """controllers.px4_pid with the gains of the parameter table.

    The baseline scales PX4's normalised thrust for an open-loop ESC; behind a
    speed-loop ESC (omega = u omega_max, thrust ~ u^2) the matching thrust
    model is THR_MDL_FAC = 1 with hover thrust m g / (n kappa_b omega_max^2).
    """
    from dataclasses import replace as _replace

    from controllers.px4_pid import Px4Gains, make_px4_pid

    kw = {k: params.get(v) for k, v in _PID_PARAMS.items()}
    for ax, kname in (("roll", "MC_ROLLRATE_K"), ("pitch", "MC_PITCHRATE_K"), ("yaw", "MC_YAWRATE_K")):
        k = params.get(kname)
        for t in ("p", "i", "d"):
            kw[f"mc_{ax}rate_{t}"] *= k  # PX4's MC_*RATE_K multiplies P, I and D
    gains = Px4Gains(**kw)
    if esc_mode == "speed_loop":
        af = nominal.airframe
        hover = af.mass_kg * af.gravity_m_s2 / (af.n_rotors * af.kappa_b * nominal.motor.omega_max_rad_s ** 2)
        gains = _replace(gains, thr_mdl_fac=1.0, mpc_thr_hover=min(max(hover, 0.05), 0.95))
    return make_px4_pid(nominal, gains, rate_hz)


def _rate_control(fc: "_FlightControl", ap: MockAutopilot, est: StateEstimate, sp: _Setpoint, t_s: float) -> np.ndarray:
    """SET_ATTITUDE_TARGET: (attitude ->) body-rate setpoint -> the baseline's rate PID -> the airframe mixer.

    Uses the rate and attitude loops of controllers.px4_pid (its ``_rates`` /
    ``_attitude``: PX4's RateControl / AttitudeControl) and the mixer the
    offboard actuator path uses, as PX4 feeds its rate controller's output to
    its mixer.
    """
    pid = fc.pid()
    first = fc._rate_t_prev is None
    dt = 1.0 / fc.rate_hz if first else min(max(t_s - fc._rate_t_prev, 0.000125), 0.02)
    fc._rate_t_prev = t_s
    if sp.kind == "attitude":
        q = est.quaternion
        qd = units.q_enu_flu_from_q_ned_frd(sp.q_ned_frd)
        ff = units.frd_to_flu(sp.rates_frd)
        rate_sp = pid._attitude(q, qd, 0.0) + ff
    else:
        rate_sp = units.frd_to_flu(sp.rates_frd)
    fc._pid_finite = False
    tau = pid._rates(np.asarray(est.body_rates_rad_s, dtype=float), rate_sp, dt, first)
    u, sat, changed = fc.mixer().mix_with_status(float(tau[0]), -float(tau[1]), -float(tau[2]), sp.thrust)
    pid._sat_pos[:] = (sat.roll_pos, sat.pitch_neg, sat.yaw_neg)
    pid._sat_neg[:] = (sat.roll_neg, sat.pitch_pos, sat.yaw_pos)
    if changed.any():
        ap.statistics.mixer_saturations += 1
    ap._controls = (float(tau[0]), -float(tau[1]), -float(tau[2]), sp.thrust)
    return u
