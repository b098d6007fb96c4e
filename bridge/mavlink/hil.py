"""The HIL simulator endpoint's logic, without sockets or clocks (sans-IO).

How it works. ``HilSimulatorCore`` sits between a ``Simulator`` and the bytes
of one autopilot link (PX4's ``simulator_mavlink``, or quadlink's mock). The
transport feeds it received bytes (``receive_data``), asks whether a HIL step
may run now (``ready_to_step``), runs it (``step``) and sends what
``data_to_send`` returns. Time is the simulator's integer microsecond clock;
nothing here reads a wall clock or blocks.

The handshake, as PX4 v1.13/v1.14 SITL expects (docs: ../shared/px4-interfaces.md):

1. Nothing is stepped until the autopilot is heard (HEARTBEAT, or any
   HIL_ACTUATOR_CONTROLS), unless ``wait_for_heartbeat`` is off.
2. COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511) is acknowledged (COMMAND_ACK)
   and honoured for the streams this end produces (HEARTBEAT,
   HIL_STATE_QUATERNION, RAW_RPM, ESC_INFO, ESC_STATUS, BATTERY_STATUS, ODOMETRY);
   MAV_CMD_REQUEST_MESSAGE (512) sends one of them at the next step. Every other
   command gets MAV_RESULT_UNSUPPORTED, so no client waits for a retry timeout.
   A parameter the command uses that is non-finite or out of range (an interval
   above ``MAX_INTERVAL_US``, a message id we do not produce) is answered
   MAV_RESULT_DENIED and counted (``commands_denied``); nothing from the peer
   can raise.
3. **Boot**: before the first HIL_ACTUATOR_CONTROLS, steps run freely (PX4
   needs ~125 sensor steps to boot before it answers) up to ``boot_steps``;
   then the core waits. It never invents motor commands and never zeroes them.
4. **Lockstep**: each HIL_ACTUATOR_CONTROLS that answers the newest HIL_SENSOR
   (``time_usec`` >= the last one sent; PX4 echoes its clock, which the
   HIL_SENSOR set) grants exactly one step of ``step_us`` (4000 us = PX4's
   250 Hz). Replies to older sensor messages (queued during boot) only update
   the motor outputs (``stale_actuator_messages``), so the autopilot never
   controls a vehicle steps ahead of what it has seen. Duplicates do not stack.
   ``match_time_usec=False`` turns the matching off (every reply steps);
   ``time_usec == 0`` always counts as a reply to the newest sensor.
5. **Free run** (``lockstep=False``, for ``px4_sitl_nolockstep``): once the
   autopilot is heard, every call to ``step`` (the transport's real-time tick)
   advances; actuator messages only update outputs.
6. **One peer, and a safe vehicle between peers.** When the autopilot leaves
   (``on_disconnect``) its ESC signal is gone: the motors are stopped through
   the disarmed ESC (``set_actuators(0, armed=False)``: freewheeling or braked,
   never reversed) and the core is ``safing``: ``safe_step`` advances the
   simulator with nothing sent until the vehicle is on the ground (contact) or
   crashed, or ``safe_timeout_us`` of simulator time has passed. Only then
   may the transport take the next autopilot (``sim_server`` calls
   ``accept_peers()``), which so never inherits a vehicle in the air.

Per step the core sends, in this order: one HIL_SENSOR (``id`` 0,
``time_usec`` = simulator time; body FRD specific force and rates from the
newest IMU sample with ``fields_updated`` 7|56; the magnetometer's 448 only
when a mag sample is new; the barometer's 6656 only when a baro sample is new;
temperature is always the last baro temperature), one HIL_GPS per new GPS
sample (time_usec = ``start_epoch_us`` + simulator time: PX4 takes it as UTC),
then the interval streams that are due, in ``STREAM_IDS`` order: HEARTBEAT,
HIL_STATE_QUATERNION, RAW_RPM, ESC_STATUS, ESC_INFO, BATTERY_STATUS and
ODOMETRY last (so a step's ODOMETRY closes it).

The messages of every step (HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION,
ODOMETRY, ESC_STATUS) are packed straight into their wire layout
(``MavlinkConnection.send_fields``) from floats, without pymavlink's message
objects: the same bytes (tests/test_lean_step.py), at ~1.5-5 us a message. On
a compiled plant one kernel (``bridge.mavlink.hil_kernel``) frames the whole
step, up to the first stream it does not pack (HEARTBEAT, ESC_INFO,
BATTERY_STATUS: 1 Hz at most), and decodes a lone HIL_ACTUATOR_CONTROLS; the
same bytes again, and the same statistics. ``step_on_answer`` is the steady
lockstep's turn in one call (sim_server's fast path): the answer, from a
receive buffer the transport reuses, taken as ``receive_data`` takes it, then
the step it grants and its bytes; exactly ``receive_data``, ``step``,
``data_to_send`` (tests/test_lean_step.py).
What PX4 reads of them (v1.13 ``simulator_mavlink``): HIL_SENSOR and HIL_GPS
(its sensors), ODOMETRY (vision/mocap odometry by ``estimator_type``),
HIL_STATE_QUATERNION (ground truth for its log, at the interval it asks:
5000 us); RAW_RPM becomes its ``rpm`` topic; ESC_STATUS, ESC_INFO and
BATTERY_STATUS it ignores (they go at 10 Hz / 1 Hz / off unless asked; the
mock autopilot asks for ESC_STATUS every step and passes it on). A simulator
that offers ``sensor_block()`` (``bridge.mavlink.plant``) hands its sensors
over as one flat array instead of sample objects.

Actuators. ``controls[0..n-1]`` are the n ESC inputs in [0, 1], motor i =
``controls[i-1]`` (PX4's numbering = ours). A non-finite value (NaN, as PX4
sends for a stopped output, or +-inf from a broken peer) becomes 0, never full
thrust; finite values outside [0, 1] are clamped; both are counted. ``mode & 128`` (armed) gates them: a
disarmed message sets ``set_actuators(0, armed=False)``. The simulator time
of the first armed message with a non-zero motor output is kept as
``first_thrust_us`` (the take-off: ``sim_server``'s ``--wind-clock takeoff``
starts the scenario's wind there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.frames import quat_to_rotation
from sim.params import ParamError

from . import units
from .core import (
    ESC_CONNECTION_TYPE_DSHOT, ESC_FAILURE_NONE, ESC_FAILURE_OVER_CURRENT, MAVLINK_MSG_ID_ESC_INFO,
    MAVLINK_MSG_ID_ESC_STATUS, MavlinkConnection, MAVLink_esc_info_message, MAVLink_esc_status_message,
    mavlink2,
)

__all__ = ["HilConfig", "HilStatistics", "HilSimulatorCore", "FIELDS_ACCEL", "FIELDS_GYRO",
           "FIELDS_MAG", "FIELDS_BARO", "STREAM_IDS", "MAX_INTERVAL_US"]

# HIL_SENSOR fields_updated groups: PX4 takes a group only when all its bits are set.
FIELDS_ACCEL = 1 | 2 | 4
FIELDS_GYRO = 8 | 16 | 32
FIELDS_MAG = 64 | 128 | 256
FIELDS_BARO = 512 | 2048 | 4096  # abs_pressure, pressure_alt, temperature (6656)

MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT  # 0
MSG_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION  # 115
MSG_RAW_RPM = mavlink2.MAVLINK_MSG_ID_RAW_RPM  # 339
MSG_BATTERY_STATUS = mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS  # 147
MSG_ODOMETRY = mavlink2.MAVLINK_MSG_ID_ODOMETRY  # 331
# Sent in this order within a step. ODOMETRY comes last: an autopilot that runs its cycle on the
# step's complete ground truth (the mock) then also has the step's ESC telemetry.
STREAM_IDS = (MSG_HEARTBEAT, MSG_HIL_STATE_QUATERNION, MSG_RAW_RPM, MAVLINK_MSG_ID_ESC_STATUS,
              MAVLINK_MSG_ID_ESC_INFO, MSG_BATTERY_STATUS, MSG_ODOMETRY)

_MODE_FLAG_ARMED = 128
_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
_CMD_REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE  # 512
_RESULT_ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
_RESULT_DENIED = mavlink2.MAV_RESULT_DENIED
_RESULT_UNSUPPORTED = mavlink2.MAV_RESULT_UNSUPPORTED
_INT16_MAX = 32767
# The longest stream interval a peer may ask for: PX4 keeps intervals in an int32 of microseconds.
MAX_INTERVAL_US = 2**31 - 1
_INF = float("inf")
_NAN_COVARIANCE = [float("nan")] + [0.0] * 20  # MAVLink: NaN in the first element = covariance unknown
# The messages sent every step, packed straight into their wire layout (MavlinkConnection.send_fields).
_HIL_SENSOR = mavlink2.MAVLink_hil_sensor_message
_HIL_GPS = mavlink2.MAVLink_hil_gps_message
_HIL_STATE_QUATERNION = mavlink2.MAVLink_hil_state_quaternion_message
_ODOMETRY = mavlink2.MAVLink_odometry_message
_S = math.sqrt(0.5)  # units.q_ned_frd_from_q_enu_flu
_TWO_PI = 2.0 * math.pi  # units.rad_s_to_rpm: w * 60 / (2 pi), in that order
_MG_PER_M_S2 = units.G0_M_S2  # units.m_s2_to_mG: a / G0 * 1000


@dataclass(frozen=True)
class HilConfig:
    """The HIL endpoint's settings. Intervals in simulator microseconds; 0 = stream off.

    Intervals shorter than a step send once per step. The defaults are PX4's
    and jMAVSim's/Gazebo's: 250 Hz steps, ground truth every step, heartbeat at
    1 Hz, rotor and ESC telemetry at 10 Hz, ESC_INFO at 1 Hz, no battery.
    ODOMETRY (float32 local NED pose, body FRD twist: what PX4's
    simulator_mavlink publishes as vehicle_visual_odometry) also every step:
    HIL_STATE_QUATERNION's 1e-7 deg / cm/s fields quantise position to ~1 cm.
    ``for_step(step_us)`` keeps both ground-truth streams at every step for
    another step length (e.g. 1000 us for a 1 kHz controller).
    """

    step_us: int = 4000  # one HIL step (PX4 SITL runs at 250 Hz)
    lockstep: bool = True
    boot_steps: int = 1250  # free steps before the first actuator message (PX4 needs ~125), then wait
    wait_for_heartbeat: bool = True  # start stepping only once the autopilot is heard
    match_time_usec: bool = True  # only a reply to the newest HIL_SENSOR grants a step
    system_id: int = 1  # jMAVSim's: the simulator shares the vehicle's system id
    component_id: int = 51
    sensor_id: int = 0  # HIL_SENSOR.id; 0 is the primary IMU and drives PX4's lockstep
    heartbeat_interval_us: int = 1_000_000
    state_interval_us: int = 4000  # HIL_STATE_QUATERNION (ground truth); PX4 asks for 5000
    raw_rpm_interval_us: int = 100_000
    esc_status_interval_us: int = 100_000
    esc_info_interval_us: int = 1_000_000
    battery_interval_us: int = 0  # BATTERY_STATUS (PX4 ignores it; the mock autopilot may ask)
    odometry_interval_us: int = 4000  # ODOMETRY: float ground-truth pose
    # ODOMETRY's estimator_type: PX4's simulator module publishes MOCAP as vehicle_mocap_odometry, which
    # EKF2 v1.13 does not fuse, and VISION as vehicle_visual_odometry, which EKF2 fuses when its
    # parameters ask for vision (bridge/px4/airframes, QUADLINK_EKF2_VISION)
    odometry_estimator_type: int = mavlink2.MAV_ESTIMATOR_TYPE_MOCAP
    start_epoch_us: int = 1_700_000_000_000_000  # UTC of simulator time 0 (fixed: runs stay deterministic)
    mav_type: int = mavlink2.MAV_TYPE_GENERIC  # our HEARTBEAT: not a vehicle,
    mav_autopilot: int = mavlink2.MAV_AUTOPILOT_INVALID  # and not an autopilot (as jMAVSim)
    # after the autopilot leaves: at most this much simulator time with disarmed ESCs before the next
    # autopilot may connect, when the vehicle has not reached the ground (a fall from 240 m: ~7 s)
    safe_timeout_us: int = 10_000_000

    def __post_init__(self) -> None:
        ints = ("step_us", "boot_steps", "system_id", "component_id", "sensor_id", "heartbeat_interval_us",
                "state_interval_us", "raw_rpm_interval_us", "esc_status_interval_us", "esc_info_interval_us",
                "battery_interval_us", "odometry_interval_us", "start_epoch_us", "mav_type", "mav_autopilot",
                "odometry_estimator_type", "safe_timeout_us")
        for name in ints:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ParamError(name, "an integer >= 0", v)
        if self.step_us == 0:
            raise ParamError("step_us", "an integer number of microseconds > 0", self.step_us)
        for name in ("system_id", "component_id", "sensor_id", "mav_type", "mav_autopilot", "odometry_estimator_type"):
            if getattr(self, name) > 255:
                raise ParamError(name, "an integer in 0..255", getattr(self, name))

    def default_interval_us(self, msg_id: int) -> int:
        return {
            MSG_HEARTBEAT: self.heartbeat_interval_us,
            MSG_HIL_STATE_QUATERNION: self.state_interval_us,
            MSG_RAW_RPM: self.raw_rpm_interval_us,
            MAVLINK_MSG_ID_ESC_STATUS: self.esc_status_interval_us,
            MAVLINK_MSG_ID_ESC_INFO: self.esc_info_interval_us,
            MSG_BATTERY_STATUS: self.battery_interval_us,
            MSG_ODOMETRY: self.odometry_interval_us,
        }[msg_id]

    @classmethod
    def for_step(cls, step_us: int, **kw: Any) -> "HilConfig":
        """A config for HIL steps of ``step_us``: ground truth (HIL_STATE_QUATERNION, ODOMETRY) every step."""
        kw.setdefault("state_interval_us", step_us)
        kw.setdefault("odometry_interval_us", step_us)
        return cls(step_us=step_us, **kw)


@dataclass(slots=True)
class HilStatistics:
    """What happened on the HIL link, for run summaries."""

    steps: int = 0
    boot_steps: int = 0  # steps run before the first actuator message
    actuator_messages: int = 0
    stale_actuator_messages: int = 0  # replies to an older HIL_SENSOR (no step granted)
    disarmed_actuator_messages: int = 0
    nan_controls: int = 0  # motor channel values that were not finite (NaN, +-inf: set to 0)
    clamped_controls: int = 0  # motor channel values outside [0, 1] (clamped)
    heartbeats_received: int = 0
    commands_received: int = 0
    commands_denied: int = 0  # a used parameter non-finite or out of range (MAV_RESULT_DENIED)
    hil_sensor_sent: int = 0
    hil_gps_sent: int = 0
    boot_bound_reached: bool = False  # the autopilot never answered within boot_steps
    autopilot_lockstep_flag: bool | None = None  # HIL_ACTUATOR_CONTROLS.flags bit 0 as last seen
    connects: int = 0
    disconnects: int = 0
    safing_steps: int = 0  # steps run with disarmed ESCs and no peer, making the vehicle safe
    made_safe: int = 0  # times the vehicle was made safe after a disconnect
    safe_reason: str = ""  # the last time: "on the ground", "crashed", "time bound" (or "no contact flag")
    first_thrust_us: int | None = None  # simulator time of the first armed, non-zero motor output
    # HIL_ACTUATOR_CONTROLS.time_usec minus the simulator's time at its arrival, last seen: 0 in lockstep,
    # the autopilot's clock offset without it (PX4 nolockstep stamps its host monotonic clock)
    autopilot_clock_offset_us: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {f: getattr(self, f) for f in self.__slots__}  # type: ignore[attr-defined]


@dataclass(slots=True)
class _Stream:
    msg_id: int
    interval_us: int
    next_due_us: int = 0
    once: bool = False  # MAV_CMD_REQUEST_MESSAGE: send at the next step regardless of interval


@dataclass(slots=True)
class _SensorState:
    accel_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    abs_pressure_hpa: float = 0.0
    pressure_alt_m: float = 0.0
    temperature_C: float = 0.0
    gps: Any = None  # newest unsent GpsSample
    new_imu: bool = False
    new_mag: bool = False
    new_baro: bool = False


class HilSimulatorCore:
    """Lockstep HIL endpoint over one ``Simulator``; see the module docstring.

    ``sim`` needs ``set_actuators(u, armed=...)``, ``advance(us)``, ``t_us``,
    ``truth`` and ``sensor_samples()`` (docs/architecture.md). ``home`` is the
    geodetic origin (``sim.sensors.HomeConfig``) of the ground-truth position in
    HIL_STATE_QUATERNION; None takes the simulator's sensor suite's home (and
    without one, lat/lon/alt are sent as 0).
    """

    def __init__(self, sim: Any, config: HilConfig | None = None, home: Any = None,
                 n_motors: int | None = None) -> None:
        self.sim = sim
        self.config = cfg = config if config is not None else HilConfig()
        if home is None:
            home = getattr(getattr(getattr(sim, "sensors", None), "config", None), "home", None)
        self.home = home
        phys = getattr(sim, "physics_period_us", None)
        if phys and cfg.step_us % phys:
            raise ParamError("step_us", f"a multiple of the simulator's physics period ({phys} us)", cfg.step_us)
        self.n_motors = int(n_motors if n_motors is not None else len(sim.truth.rotor_speed_rad_s))
        self.conn = MavlinkConnection(cfg.system_id, cfg.component_id)
        self.statistics = HilStatistics()
        self._out: list[bytes] = []
        self._u = [0.0] * self.n_motors
        self._zeros = [0.0] * self.n_motors
        self._sensors = _SensorState()
        self._esc_info_counter = 0
        self._kind_of: dict[type, str] = {}
        # a compiled plant (bridge.mavlink.plant) hands its sensors over as one flat block, not as objects
        self._sensor_block = getattr(sim, "sensor_block", None)
        self._streams = [_Stream(mid, cfg.default_interval_us(mid)) for mid in STREAM_IDS]
        self._stream_by_id = {s.msg_id: s for s in self._streams}
        # on a compiled plant, a step's frames are packed by one kernel (bridge.mavlink.hil_kernel)
        self._lean = None
        if getattr(sim, "packed", None) is not None and self._sensor_block is not None:
            from .hil_kernel import LeanHilStep

            try:
                self._lean = LeanHilStep(sim, self.conn, cfg, home, self.n_motors)
            except NotImplementedError:
                self._lean = None
        self.safing = False  # between peers: the vehicle is being made safe (no peer may connect yet)
        self._safe_deadline_us = 0
        self._reset_link_state()

    @property
    def first_thrust_us(self) -> int | None:
        """Simulator time of the first armed HIL_ACTUATOR_CONTROLS with a motor output > 0 (None: not yet)."""
        return self.statistics.first_thrust_us

    # ------------------------------------------------------------------ link state
    def _reset_link_state(self) -> None:
        self.autopilot_seen = not self.config.wait_for_heartbeat
        self.autopilot_address: tuple[int, int] | None = None  # (system, component) of the autopilot
        self.autopilot_armed = False
        self.actuator_seen = False
        self._credit = False
        self._boot_left = self.config.boot_steps
        self._last_sensor_time_us = 0
        t = self.sim.t_us
        for s in self._streams:
            s.interval_us = self.config.default_interval_us(s.msg_id)
            s.next_due_us = t  # due at the first step
            s.once = False

    def on_connect(self) -> None:
        """A new autopilot connection (the transport accepted a client): start the handshake over."""
        self.conn.reset()
        self._reset_link_state()
        self.statistics.connects += 1

    def on_disconnect(self) -> None:
        """The autopilot left: its ESC signal is gone, so the motors stop (explicitly, not silently), and
        the vehicle is made safe before another autopilot may take it (``safing``, ``safe_step``)."""
        self.statistics.disconnects += 1
        self.sim.set_actuators(self._zeros, armed=False)
        self.conn.reset()
        self._reset_link_state()
        self.autopilot_seen = False
        self.safing = True
        self._safe_deadline_us = self.sim.t_us + self.config.safe_timeout_us
        self._check_safe()

    def _check_safe(self) -> None:
        tr = self.sim.truth
        landed = getattr(tr, "landed", None)
        if getattr(tr, "crashed", False):
            reason = "crashed"
        elif landed is None:
            reason = "no contact flag"  # a stand-in simulator without Truth.landed: nothing to wait for
        elif landed:
            reason = "on the ground"
        elif self.sim.t_us >= self._safe_deadline_us:
            reason = "time bound"
        else:
            return
        self.safing = False
        self.statistics.made_safe += 1
        self.statistics.safe_reason = reason

    def safe_step(self) -> None:
        """While ``safing``: one step of the simulator with the ESCs disarmed and nothing sent (no peer)."""
        if not self.safing:
            return
        self.sim.set_actuators(self._zeros, armed=False)
        self.sim.advance(self.config.step_us)
        self.statistics.safing_steps += 1
        if self._lean is not None:  # keep the sensor state current, send nothing
            self._lean.absorb_only()
        else:
            self._absorb()
        self._sensors.gps = None
        self._check_safe()

    # ------------------------------------------------------------------ input
    def receive_data(self, data: bytes) -> None:
        """Bytes from the autopilot. Never raises on bad input (counted in ``conn.statistics``)."""
        lean = self._lean
        if lean is not None and not self.conn.pending_bytes:
            # the step's answer alone (PX4 sends it in a segment of its own): decoded by the kernel
            act = lean.actuators(data)
            if act is not None:
                self._actuators(*act)
                return
        self._parse(data)

    def _parse(self, data: bytes) -> None:
        """Bytes through the general parser (which drops and counts anything malformed)."""
        self.conn.receive_data(data)
        for msg in self.conn.events():
            self.on_message(msg)

    def on_message(self, msg: Any) -> None:
        """Handle one decoded message from the autopilot."""
        mid = msg.get_msgId()
        if mid == mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
            self._on_actuators(msg)
        elif mid == MSG_HEARTBEAT:
            self.statistics.heartbeats_received += 1
            if msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                self.autopilot_seen = True
                self.autopilot_address = (msg.get_srcSystem(), msg.get_srcComponent())
                self.autopilot_armed = bool(msg.base_mode & _MODE_FLAG_ARMED)
        elif mid == mavlink2.MAVLINK_MSG_ID_COMMAND_LONG:
            self._on_command(msg)

    def _on_actuators(self, msg: Any) -> None:
        self._actuators(msg.time_usec, msg.flags, msg.mode, msg.controls)

    def _actuators(self, time_usec: int, flags: int, mode: int, controls: Any) -> None:
        """HIL_ACTUATOR_CONTROLS' fields (module docstring, "Actuators")."""
        st = self.statistics
        st.actuator_messages += 1
        self.autopilot_seen = True
        st.autopilot_lockstep_flag = bool(flags & 1)
        if time_usec:
            st.autopilot_clock_offset_us = int(time_usec) - int(self.sim.t_us)
        armed = bool(mode & _MODE_FLAG_ARMED)
        u = self._u
        nan = clamped = 0
        nc = len(controls)
        for k in range(self.n_motors):
            v = controls[k] if k < nc else 0.0
            if not (0.0 <= v <= 1.0):  # the rare case (NaN fails every comparison)
                if v != v or v == _INF or v == -_INF:
                    nan += 1
                    v = 0.0
                elif v < 0.0:
                    clamped += 1
                    v = 0.0
                else:
                    clamped += 1
                    v = 1.0
            u[k] = v if armed else 0.0
        if nan:
            st.nan_controls += nan
        if clamped:
            st.clamped_controls += clamped
        if not armed:
            st.disarmed_actuator_messages += 1
        self.sim.set_actuators(u, armed=armed)
        if st.first_thrust_us is None and armed and max(u) > 0.0:
            st.first_thrust_us = self.sim.t_us
        if not self.actuator_seen:
            self.actuator_seen = True
        if self.config.lockstep:
            t = time_usec
            if (not self.config.match_time_usec or t == 0 or self._last_sensor_time_us == 0
                    or t >= self._last_sensor_time_us):
                self._credit = True
            else:
                st.stale_actuator_messages += 1

    def _on_command(self, msg: Any) -> None:
        self.statistics.commands_received += 1
        cmd = msg.command
        result = _RESULT_UNSUPPORTED
        if cmd == _CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(msg.param1, msg.param2)
        elif cmd == _CMD_REQUEST_MESSAGE:
            s = self._stream_by_id.get(_as_msg_id(msg.param1))
            if s is not None:
                s.once = True
                result = _RESULT_ACCEPTED
            else:
                result = _RESULT_DENIED
        if result == _RESULT_DENIED:
            self.statistics.commands_denied += 1
        ack = mavlink2.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._out.append(self.conn.send(ack))

    def _set_interval(self, param1: float, param2: float) -> int:
        s = self._stream_by_id.get(_as_msg_id(param1))
        if s is None:
            return _RESULT_DENIED  # not a stream we produce (HIL_SENSOR/HIL_GPS follow the sensors)
        if not math.isfinite(param2) or param2 > MAX_INTERVAL_US:
            return _RESULT_DENIED  # NaN, +-inf or beyond PX4's int32 microseconds: not an interval
        if param2 < 0:
            s.interval_us = 0  # -1: disable
        elif param2 == 0:
            s.interval_us = self.config.default_interval_us(s.msg_id)
        else:
            s.interval_us = max(1, int(round(param2)))  # a fraction of a microsecond is "every step", not "off"
        s.next_due_us = self.sim.t_us
        return _RESULT_ACCEPTED

    # ------------------------------------------------------------------ stepping
    @property
    def waiting_for(self) -> str | None:
        """Why no step may run now: "safing", "autopilot", "actuators", "boot_bound"; None when ready."""
        if self.safing:
            return "safing"
        if not self.autopilot_seen:
            return "autopilot"
        if not self.config.lockstep or self._credit:
            return None
        if not self.actuator_seen:
            return None if self._boot_left > 0 else "boot_bound"
        return "actuators"

    def ready_to_step(self) -> bool:
        return self.waiting_for is None

    def tick(self) -> bool:
        """Free-run step on the caller's clock; False (nothing done) when not ready."""
        if not self.ready_to_step():
            return False
        self.step()
        return True

    def step(self) -> None:
        """Advance the simulator by one HIL step and queue that step's messages.

        Raises RuntimeError when the handshake does not allow a step
        (``waiting_for`` says why); the transport asks ``ready_to_step`` first.
        """
        why = self.waiting_for
        if why is not None:
            raise RuntimeError(f"HIL step not allowed: waiting for {why}")
        st = self.statistics
        if self.config.lockstep:
            if self._credit:
                self._credit = False
            else:
                self._boot_left -= 1
                st.boot_steps += 1
                if self._boot_left == 0 and not self.actuator_seen:
                    st.boot_bound_reached = True
        self._run_step()

    def clock_offset_us(self) -> int | None:
        """The autopilot's clock minus ours, as last measured (HIL_ACTUATOR_CONTROLS.time_usec): the truth
        log's ``clock_offset`` (a bound method, so that sim_fast can see the log takes this core's)."""
        return self.statistics.autopilot_clock_offset_us

    def step_on_answer(self, buf: bytearray, n: int) -> bytes | None:
        """The steady lockstep's turn in one call: take ``buf[:n]`` (bytes from the autopilot, in a buffer
        the caller reuses) as ``receive_data`` takes them and, when they grant a step, run it
        (``step``) and return everything queued (``data_to_send``); None when no step may run (what
        was queued meanwhile, e.g. a COMMAND_ACK, stays for ``data_to_send``). For a lockstep link past
        the boot, unpaced: the caller's general loop handles everything else."""
        lean = self._lean
        if lean is not None and not self.conn.pending_bytes:
            act = lean.actuators_in(buf, n)
            if act is not None:
                self._actuators(*act)
            else:
                self._parse(bytes(buf[:n]))
        else:
            self._parse(bytes(buf[:n]))
        if not self._credit or self.safing or not self.autopilot_seen or not self.config.lockstep:
            return None
        self._credit = False
        self._run_step()
        out = self._out
        data = b"".join(out) if len(out) > 1 else out[0]
        out.clear()
        return data

    def _run_step(self) -> None:
        """The step itself: advance the simulator and queue the step's messages."""
        st = self.statistics
        sim = self.sim
        sim.advance(self.config.step_us)
        st.steps += 1
        t = sim.t_us
        due = self._due_streams(t)
        lean = self._lean
        if lean is not None:
            # HIL_SENSOR, HIL_GPS and the due streams up to the first it does not pack, in one kernel call
            data, gps, k = lean.encode_due(t, due)
            self._out.append(data)
            st.hil_sensor_sent += 1
            if gps:
                st.hil_gps_sent += 1
            if k < len(due):  # the rest (HEARTBEAT, ESC_INFO, BATTERY_STATUS) in Python
                for mid in due[k:]:
                    self._emit_stream(mid, t)
        else:
            self._absorb()
            self._emit_sensor(t)
            gps = self._sensors.gps
            if gps is not None:
                self._emit_gps(t, gps)
                self._sensors.gps = None
            for mid in due:
                self._emit_stream(mid, t)
        self._last_sensor_time_us = t

    def _due_streams(self, t: int) -> list[int]:
        """The interval streams due at simulator time ``t``, in STREAM_IDS order; their schedules move on."""
        due = []
        for s in self._streams:
            if s.once or (s.interval_us and t >= s.next_due_us):
                due.append(s.msg_id)
                if s.interval_us and t >= s.next_due_us:
                    # Drift-free schedule; after a long gap restart from now instead of bursting.
                    s.next_due_us += s.interval_us
                    if s.next_due_us <= t:
                        s.next_due_us = t + s.interval_us
                s.once = False
        return due

    def data_to_send(self) -> bytes:
        """Everything queued for the autopilot since the last call."""
        if not self._out:
            return b""
        data = b"".join(self._out)
        self._out.clear()
        return data

    # ------------------------------------------------------------------ sensors -> messages
    def _absorb(self) -> None:
        """The step's new sensor samples, from the simulator's objects or a compiled plant's block."""
        if self._sensor_block is not None:
            self._absorb_block(self._sensor_block())
        else:
            self._absorb_samples(self.sim.sensor_samples())

    def _absorb_block(self, out: Any) -> None:
        """``_absorb_samples`` of a compiled plant's sensor block (sim.sensors_kernel's ``out`` layout:
        counts of imu, baro, mag, gps since the last step, then each sensor's newest sample)."""
        ss = self._sensors
        ss.new_imu, ss.new_baro, ss.new_mag = out[0] > 0.0, out[1] > 0.0, out[2] > 0.0
        if ss.new_imu:
            ss.accel_frd = (float(out[5]), -float(out[6]), -float(out[7]))
            ss.gyro_frd = (float(out[8]), -float(out[9]), -float(out[10]))
        if ss.new_baro:
            ss.abs_pressure_hpa = units.pa_to_hpa(float(out[12]))
            ss.temperature_C = float(out[13])
            ss.pressure_alt_m = float(out[14])
        if ss.new_mag:
            ss.mag_frd = (float(out[16]), -float(out[17]), -float(out[18]))
        if out[3] > 0.0:
            from sim.sensors import GpsSample

            ss.gps = GpsSample(int(out[19]), float(out[20]), float(out[21]), float(out[22]),
                               np.array(out[23:26]), float(out[26]), float(out[27]), int(out[28]), int(out[29]))

    def _absorb_samples(self, samples: list[Any]) -> None:
        ss = self._sensors
        imu = mag = baro = None
        for s in samples:
            kind = self._kind_of.get(type(s))
            if kind is None:
                kind = self._kind_of[type(s)] = _sample_kind(s)
            if kind == "imu":
                imu = s
            elif kind == "mag":
                mag = s
            elif kind == "baro":
                baro = s
            elif kind == "gps":
                ss.gps = s  # several in one step: the newest wins
        ss.new_imu, ss.new_mag, ss.new_baro = imu is not None, mag is not None, baro is not None
        if imu is not None:
            f, g = imu.specific_force_body_m_s2, imu.gyro_body_rad_s
            ss.accel_frd = (float(f[0]), -float(f[1]), -float(f[2]))
            ss.gyro_frd = (float(g[0]), -float(g[1]), -float(g[2]))
        if mag is not None:
            b = mag.field_body_gauss
            ss.mag_frd = (float(b[0]), -float(b[1]), -float(b[2]))
        if baro is not None:
            ss.abs_pressure_hpa = units.pa_to_hpa(float(baro.pressure_Pa))
            ss.pressure_alt_m = float(baro.altitude_m)
            ss.temperature_C = float(baro.temperature_C)

    def _emit_sensor(self, t: int) -> None:
        ss = self._sensors
        bits = 0
        if ss.new_imu:
            bits |= FIELDS_ACCEL | FIELDS_GYRO
        if ss.new_mag:
            bits |= FIELDS_MAG
        if ss.new_baro:
            bits |= FIELDS_BARO
        a, g, m = ss.accel_frd, ss.gyro_frd, ss.mag_frd
        # packed straight into the wire layout (core.send_fields: the bytes of send(MAVLink_hil_sensor_message))
        self._out.append(self.conn.send_fields(
            _HIL_SENSOR, t, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            ss.abs_pressure_hpa, 0.0, ss.pressure_alt_m, ss.temperature_C, bits, self.config.sensor_id))
        self.statistics.hil_sensor_sent += 1

    def _emit_gps(self, t: int, gps: Any) -> None:
        v = gps.velocity_world_m_s
        vn, ve, vd = float(v[1]), float(v[0]), -float(v[2])
        ground = math.hypot(vn, ve)
        # wire order of HIL_GPS: time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type,
        # satellites_visible, id, yaw
        self._out.append(self.conn.send_fields(
            _HIL_GPS,
            self.config.start_epoch_us + t,
            units.deg_to_degE7(float(gps.lat_deg)),
            units.deg_to_degE7(float(gps.lon_deg)),
            units.m_to_mm(float(gps.alt_m)),
            units.m_to_cm_u16(float(gps.eph_m)),
            units.m_to_cm_u16(float(gps.epv_m)),
            units.m_s_to_cm_s(ground, units.UINT16),
            units.m_s_to_cm_s(vn), units.m_s_to_cm_s(ve), units.m_s_to_cm_s(vd),
            units.course_over_ground_cdeg(vn, ve),
            int(gps.fix_type),
            units.saturate_int(float(gps.satellites), units.UINT8),
            0, 0))
        self.statistics.hil_gps_sent += 1

    def _emit_stream(self, msg_id: int, t: int) -> None:
        send, out = self.conn.send, self._out
        tr = self.sim.truth
        if msg_id == MSG_HEARTBEAT:
            out.append(send(mavlink2.MAVLink_heartbeat_message(
                self.config.mav_type, self.config.mav_autopilot, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3)))
        elif msg_id == MSG_HIL_STATE_QUATERNION:
            out.append(self._state_quaternion_frame(t, tr))
        elif msg_id == MSG_RAW_RPM:
            for k in range(self.n_motors):
                out.append(send(mavlink2.MAVLink_raw_rpm_message(
                    k, units.rad_s_to_rpm(abs(float(tr.rotor_speed_rad_s[k]))))))
        elif msg_id == MAVLINK_MSG_ID_ESC_STATUS and self.n_motors == 4:
            # one message, packed straight into its wire layout (time_usec, rpm[4], voltage[4], current[4], index)
            w, volt, amp = tr.rotor_speed_rad_s.tolist(), tr.motor_voltage_V.tolist(), tr.motor_current_A.tolist()
            sat, i32 = units.saturate_int, units.INT32
            out.append(self.conn.send_fields(
                MAVLink_esc_status_message, t, sat(w[0] * 60.0 / _TWO_PI, i32), sat(w[1] * 60.0 / _TWO_PI, i32),
                sat(w[2] * 60.0 / _TWO_PI, i32), sat(w[3] * 60.0 / _TWO_PI, i32), *volt, *amp, 0))
        elif msg_id == MAVLINK_MSG_ID_ESC_STATUS:
            for first in range(0, self.n_motors, 4):
                idx = range(first, min(first + 4, self.n_motors))
                rpm = [units.saturate_int(units.rad_s_to_rpm(float(tr.rotor_speed_rad_s[k])), units.INT32)
                       for k in idx]
                volt = [float(tr.motor_voltage_V[k]) for k in idx]
                amp = [float(tr.motor_current_A[k]) for k in idx]
                pad = 4 - len(rpm)
                out.append(send(MAVLink_esc_status_message(
                    first, t, rpm + [0] * pad, volt + [0.0] * pad, amp + [0.0] * pad)))
        elif msg_id == MAVLINK_MSG_ID_ESC_INFO:
            for first in range(0, self.n_motors, 4):
                idx = range(first, min(first + 4, self.n_motors))
                flags = [ESC_FAILURE_OVER_CURRENT if bool(tr.current_saturated[k]) else ESC_FAILURE_NONE
                         for k in idx]
                pad = 4 - len(flags)
                self._esc_info_counter = (self._esc_info_counter + 1) & 0xFFFF
                out.append(send(MAVLink_esc_info_message(
                    first, t, self._esc_info_counter, self.n_motors, ESC_CONNECTION_TYPE_DSHOT,
                    (1 << len(flags)) - 1, flags + [0] * pad, [0, 0, 0, 0], [_INT16_MAX] * 4)))
        elif msg_id == MSG_ODOMETRY:
            out.append(self._odometry_frame(t, tr))
        elif msg_id == MSG_BATTERY_STATUS:
            v = float(tr.battery_voltage_V)
            mv = units.saturate_int(v * 1000.0, units.UINT16, nan_value=65535)
            cells = [mv] + [65535] * 9  # one "cell" holding the pack voltage, as PX4 does without cell data
            out.append(send(mavlink2.MAVLink_battery_status_message(
                0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, _INT16_MAX, cells,
                units.saturate_int(float(tr.battery_current_A) * 100.0, units.INT16, nan_value=-1),
                -1, -1, -1)))

    def _odometry_frame(self, t: int, tr: Any) -> bytes:
        """``conn.send(self._odometry(t, tr))`` on floats, packed straight into ODOMETRY's wire layout."""
        px, py, pz = tr.position_m.tolist()
        vx, vy, vz = tr.velocity_m_s.tolist()
        w, x, y, z = tr.quaternion.tolist()
        p, q, r = tr.body_rates_rad_s.tolist()
        # body FLU velocity R^T v (R: body FLU -> world ENU, sim.frames.quat_to_rotation)
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        bx = r00 * vx + r10 * vy + r20 * vz
        by = r01 * vx + r11 * vy + r21 * vz
        bz = r02 * vx + r12 * vy + r22 * vz
        qw, qx, qy, qz = _S * (w + z), _S * (x + y), _S * (x - y), _S * (w - z)  # units.q_ned_frd_from_q_enu_flu
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        # wire order: time_usec, x, y, z, q[4], vx, vy, vz, rates, pose_cov[21], vel_cov[21], frame_id,
        # child_frame_id, reset_counter, estimator_type, quality
        return self.conn.send_fields(
            _ODOMETRY, t, py, px, -pz, qw, qx, qy, qz, bx, -by, -bz, p, -q, -r,
            *_NAN_COVARIANCE, *_NAN_COVARIANCE, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 0,
            self.config.odometry_estimator_type, 100)

    def _state_quaternion_frame(self, t: int, tr: Any) -> bytes:
        """``conn.send(self._state_quaternion(t, tr))`` on floats, packed straight into its wire layout."""
        w, x, y, z = tr.quaternion.tolist()
        qw, qx, qy, qz = _S * (w + z), _S * (x + y), _S * (x - y), _S * (w - z)  # units.q_ned_frd_from_q_enu_flu
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        p, q, r = tr.body_rates_rad_s.tolist()
        vx, vy, vz = tr.velocity_m_s.tolist()
        ax, ay, az = tr.acceleration_m_s2.tolist()
        if self.home is not None:
            lat, lon, alt = units.local_to_geodetic(tr.position_m, self.home)
        else:
            lat = lon = alt = 0.0
        wind = getattr(tr, "wind_velocity_m_s", None)
        if wind is not None:
            wx, wy, wz = wind.tolist()
            sx, sy, sz = vx - wx, vy - wy, vz - wz
        else:
            sx, sy, sz = vx, vy, vz
        sat, i16 = units.saturate_int, units.INT16
        tas = sat(math.sqrt(sx * sx + sy * sy + sz * sz) * 100.0, units.UINT16)
        g = _MG_PER_M_S2
        # wire order: time_usec, q[4], rates, lat, lon, alt, vx, vy, vz, ind_airspeed, true_airspeed, acc
        return self.conn.send_fields(
            _HIL_STATE_QUATERNION, t, qw, qx, qy, qz, p, -q, -r,
            units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt),
            sat(vy * 100.0, i16), sat(vx * 100.0, i16), sat(-vz * 100.0, i16), tas, tas,
            sat(ay / g * 1000.0, i16), sat(ax / g * 1000.0, i16), sat(-az / g * 1000.0, i16))

    def _odometry(self, t: int, tr: Any) -> Any:
        """ODOMETRY as a vision/mocap source for PX4: pose in local NED about the simulator's world origin,
        attitude NED <- FRD, twist in the body (child frame MAV_FRAME_BODY_FRD, as PX4 v1.13's
        simulator_mavlink and mavlink_receiver rotate it), covariances unknown (NaN first element)."""
        p, v, q = tr.position_m, tr.velocity_m_s, tr.quaternion
        R = quat_to_rotation(q)  # body FLU -> world ENU
        vb = R.T @ v  # body FLU
        w = tr.body_rates_rad_s
        qn = units.q_ned_frd_from_q_enu_flu(q)
        return mavlink2.MAVLink_odometry_message(
            t, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
            float(p[1]), float(p[0]), -float(p[2]),
            [float(qn[0]), float(qn[1]), float(qn[2]), float(qn[3])],
            float(vb[0]), -float(vb[1]), -float(vb[2]),
            float(w[0]), -float(w[1]), -float(w[2]),
            _NAN_COVARIANCE, _NAN_COVARIANCE, 0, self.config.odometry_estimator_type, 100)

    def _state_quaternion(self, t: int, tr: Any) -> Any:
        q = units.q_ned_frd_from_q_enu_flu(tr.quaternion)
        w = tr.body_rates_rad_s
        v, a = tr.velocity_m_s, tr.acceleration_m_s2
        if self.home is not None:
            lat, lon, alt = units.local_to_geodetic(tr.position_m, self.home)
        else:
            lat = lon = alt = 0.0
        wind = getattr(tr, "wind_velocity_m_s", None)
        air = v - wind if wind is not None else v
        tas = units.saturate_int(float(np.sqrt(air[0] ** 2 + air[1] ** 2 + air[2] ** 2)) * 100.0, units.UINT16)
        cm = units.m_s_to_cm_s
        mg = units.m_s2_to_mG
        return mavlink2.MAVLink_hil_state_quaternion_message(
            t, [float(q[0]), float(q[1]), float(q[2]), float(q[3])],
            float(w[0]), -float(w[1]), -float(w[2]),
            units.deg_to_degE7(lat), units.deg_to_degE7(lon), units.m_to_mm(alt),
            cm(float(v[1])), cm(float(v[0])), cm(-float(v[2])),
            tas, tas,
            mg(float(a[1])), mg(float(a[0])), mg(-float(a[2])))


def _as_msg_id(param: float) -> int:
    if param != param or param < 0 or param > 0xFFFFFF:
        return -1
    return int(round(param))


def _sample_kind(sample: Any) -> str:
    """Classify a sensor sample by its fields (docs/architecture.md 'typed samples')."""
    if hasattr(sample, "specific_force_body_m_s2"):
        return "imu"
    if hasattr(sample, "field_body_gauss"):
        return "mag"
    if hasattr(sample, "pressure_Pa"):
        return "baro"
    if hasattr(sample, "lat_deg"):
        return "gps"
    return "other"
