"""The paper's controller as a PX4 companion program: ``quadlink offboard SCENARIO --connect udp://127.0.0.1:14540``.

How it works. ``OffboardCompanion`` is sans-IO (bytes in, bytes out, ``now_us``
passed in, ``get_timer``/``handle_timer``); ``serve_offboard`` and
``cli_main`` put it on a UDP socket that listens like MAVSDK's
``udpin://`` (the autopilot sends to us; we answer to whoever spoke last).

The sequence (``phase``):

1. ``wait_heartbeat``: our own HEARTBEAT goes out at 1 Hz (onboard controller,
   no autopilot); the first HEARTBEAT of a PX4 autopilot (autopilot 12 or any
   real autopilot type) selects the target system.
2. ``configure``: MAV_CMD_SET_MESSAGE_INTERVAL for what the controller needs,
   at the rate it needs: ODOMETRY at the control rate (required), ESC_STATUS
   at the control rate (rotor speeds; optional), EXTENDED_SYS_STATE at the
   control rate (the autopilot's land detector is the controller's
   ``landed`` input) and SYS_STATUS 2 Hz; with the scenario's ``home`` known,
   GPS_GLOBAL_ORIGIN once (REQUEST_MESSAGE), which places the autopilot's
   local frame (its EKF origin) in the scenario's world frame exactly;
   otherwise the local origin is taken to be ``initial_position_m``. Every command is retried (0.5 s, 3 times, like MAVSDK)
   until its COMMAND_ACK.
3. ``wait_ready``: the checks before arming, never skipped: a fresh
   autopilot heartbeat, a finite ODOMETRY, landed (EXTENDED_SYS_STATE on
   ground), disarmed, and the pre-arm bit of SYS_STATUS when the autopilot
   reports it. We never send the force value.
4. ``prestream``: neutral setpoints (zero thrust) at the control rate for
   ``prestream_s`` of vehicle time (PX4's documentation asks for 1 s of
   stream; PX4 v1.13.3 itself takes OFFBOARD at the first setpoint).
5. ``offboard`` -> ``arming``: DO_SET_MODE (176) to OFFBOARD while disarmed,
   then ARM (400) in OFFBOARD (PX4 v1.15 refuses to arm in its default
   POSCTL without manual control); a refusal is reported with the
   autopilot's STATUSTEXT and retried a few times, then the run is aborted.
6. ``flying``: for each ODOMETRY, the reference at ``t = odometry time -
   start``, the frame controller's step, and the setpoint, sent at once:
   - ``actuators``: the controller's per-motor ESC inputs ``u`` pass through
     the inverse of the autopilot's mixer (``controllers.px4_mixer.unmix``)
     into SET_ACTUATOR_CONTROL_TARGET group 0 (roll, pitch, yaw, thrust), so
     PX4's mixer outputs exactly ``u`` whenever ``u`` is in PX4's
     reproducible set; steps where it is not are counted (``unreproducible``)
     as are the controller's own saturations.
   - ``rates`` (PX4 v1.14+, which dropped actuator setpoints over MAVLink):
     SET_ATTITUDE_TARGET with body rates and thrust. Kept from the paper: the
     position loop with its translational disturbance estimators, the thrust
     U1 and the tilt references phi_d, theta_d (equations.md section 5) with
     the reference yaw. Replaced: the paper's attitude and torque laws (U2..U4
     and their rotational estimators) and the motor loop. The body rates come
     from PX4's attitude law run here, ``w_sp = 2 K im(q^-1 q_d)`` plus the yaw
     rate feed-forward, K = (MC_ROLL_P, MC_PITCH_P, MC_YAW_P) = (6.5, 6.5,
     2.8), clipped to MC_*RATE_MAX; PX4's rate controller and mixer do the
     rest. Why not the paper's own virtual rates k_2,d: its attitude gains
     (k_phi1 = 35 rad/s) exceed what PX4's default rate loop tracks on this
     airframe, and flying k_2,d through it diverges (tilt beyond 80 deg after
     2.3 s of the section 5.2 run), while this split tracks it with ~3.5 cm
     RMS error (the full paper cascade: ~0.6 cm). Thrust is sent as the
     normalised collective ``sqrt(U1 / (n kappa_b omega_max^2))``, the output
     that gives U1 through PX4's linear thrust model and a speed-loop ESC.
   Every ODOMETRY is answered, and the setpoint echoes its ``time_usec``
   (``time_boot_ms`` for SET_ATTITUDE_TARGET): against PX4 this is only a
   timestamp; against the mock autopilot it is the lockstep handshake.
   If the autopilot leaves OFFBOARD (or disarms) without being asked, the
   stream stops and the phase becomes ``aborted`` with the reason.
7. ``landing``: after the reference's duration, MAV_CMD_NAV_LAND (PX4 lands
   and disarms itself after COM_DISARM_LAND), or with ``land = "offboard"``
   our own descent to the ground followed by a disarm. ``done`` once disarmed.
   The step at t = duration is still logged (``on_step``: the state there and
   the command the controller would give), so a log spans 0 .. duration with
   both ends, as an in-process log does.

Link handling: nothing from the autopilot for ``heartbeat_timeout_us`` (3 s,
MAVSDK's; any of its messages counts, not heartbeats alone) is a lost link:
streaming stops and it is reported, and the autopilot's offboard-loss
failsafe takes the vehicle. When the autopilot is heard again with the
vehicle armed, the companion never restarts (that would stream zero-thrust
neutral setpoints into the air): it hands the vehicle over (``handed_over``),
asks it to land and ends once it has disarmed. Disarmed (or after an
autopilot restart: its ODOMETRY clock jumps back), streams are requested
again and, if ``restart_on_reconnect`` allows, the whole sequence starts over.

Identity: the companion takes the autopilot's system id and heartbeats as a
GCS-type component, as MAVSDK does: PX4 sends STATUSTEXT only where a GCS is
heard, and counts an onboard controller's heartbeat only from its own system.

Timing. Phase changes happen on ODOMETRY (vehicle time) and on COMMAND_ACKs,
never on heartbeat arrival times. Every ODOMETRY is answered from the first
one after the autopilot is found (neutral zero-thrust setpoints outside the
flight), and commands are held back and sent together with the next answer
(or after ``command_flush_us`` without ODOMETRY), so each command reaches the
autopilot at the vehicle time of the ODOMETRY that triggered it: against the
mock autopilot in lockstep the whole run is deterministic (byte-identical
logs); against PX4 a command waits one control period at most. Only retries,
TIMESYNC and the link timeout use the host clock.
"""

from __future__ import annotations

import argparse
import math
import selectors
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from controllers.types import ActuatorCommand, FlatReference, FrameMeasurement
from sim.frames import euler_to_quat, quat_conjugate, quat_multiply, quat_to_euler, quat_to_rotation
from sim.params import VehicleParams

from . import units
from .core import MAVLINK_MSG_ID_ESC_STATUS, MavlinkConnection, SigningConfig, mavlink2

m = mavlink2

__all__ = ["OffboardConfig", "OffboardCompanion", "OffboardStatistics", "StepRecord", "serve_offboard",
           "add_arguments", "run_from_args", "cli_main"]

_PX4_MAIN_OFFBOARD = 6
_PX4_MAIN_AUTO = 4
_PX4_SUB_LOITER = 3  # HOLD
_PX4_SUB_LAND = 6
_ATTITUDE_IGNORE = 128
# the setpoints (one per ODOMETRY), packed straight into their wire layout (core.send_fields: the bytes of
# send(MAVLink_set_actuator_control_target_message(...)) / send(MAVLink_set_attitude_target_message(...)))
_SET_ACTUATOR_CONTROL_TARGET = m.MAVLink_set_actuator_control_target_message
_SET_ATTITUDE_TARGET = m.MAVLink_set_attitude_target_message
_isfinite = math.isfinite


@dataclass(frozen=True)
class OffboardConfig:
    """The companion's settings. Host-clock intervals in microseconds; vehicle-time ones in seconds."""

    interface: Literal["actuators", "rates"] = "actuators"
    control_rate_hz: float = 250.0  # PX4 SITL's 250 Hz: one setpoint per HIL step
    airframe: Literal["quad_x", "quad_w"] = "quad_x"  # the autopilot's mixer (to invert)
    # 0: the autopilot's own system id, as an onboard computer of the same vehicle. PX4 counts an
    # onboard controller's HEARTBEAT only from its own system, and sends STATUSTEXT only to links
    # where a GCS or an onboard controller is heard (mavlink_receiver.cpp, STATUSTEXT.hpp)
    system_id: int = 0
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 0  # 0: the first autopilot heard
    duration_s: float = 10.0  # length of the reference; then land
    initial_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world position of the local origin ...
    home: Any = None  # ... unless the world's geodetic origin (sim.sensors.HomeConfig) is given: then the
    # autopilot's GPS_GLOBAL_ORIGIN places its local frame in the world exactly
    prestream_s: float = 1.2  # > PX4's 1 s
    use_rotor_speeds: bool = True  # ask ESC_STATUS for the controller's rotor speeds
    land: Literal["autopilot", "offboard"] = "autopilot"
    land_speed_m_s: float = 0.5  # our own descent (land = "offboard")
    command_timeout_us: int = 500_000
    command_retries: int = 3
    heartbeat_interval_us: int = 1_000_000
    heartbeat_vehicle_interval_us: int = 500_000  # also every 0.5 s of vehicle (ODOMETRY) time
    # PX4 v1.13.3 and v1.15.2 send STATUSTEXT (the reasons for a refusal) only on links where a GCS
    # heartbeat is heard (STATUSTEXT.hpp: is_gcs_connected): so MAVSDK, whose default component type
    # is a ground station, gets them and an onboard controller does not. Headless, NAV_DLL_ACT = 0.
    heartbeat_as_gcs: bool = True
    heartbeat_timeout_us: int = 3_000_000
    timesync_interval_us: int = 1_000_000  # TIMESYNC requests: the link's round-trip latency (0: off)
    command_flush_us: int = 100_000  # a queued command waits at most this long for an ODOMETRY to ride on
    attempts: int = 3  # arm / mode requests refused this many times: abort
    restart_on_reconnect: bool = True
    # After the autopilot's failsafe took the vehicle in flight (link loss, offboard loss): fly on once it
    # holds (HOLD, armed) and the link is back, instead of handing it over to land. Never from LAND.
    reengage_after_link_loss: bool = False
    max_flights: int = 2
    rotor_speed_max_age_s: float = 0.1  # older ESC_STATUS is not used
    rates_attitude_gain: tuple[float, float, float] = (6.5, 6.5, 2.8)  # PX4's MC_ROLL_P, MC_PITCH_P, MC_YAW_P
    rates_max_rad_s: tuple[float, float, float] = (3.84, 3.84, 3.49)  # MC_*RATE_MAX 220, 220, 200 deg/s

    def __post_init__(self) -> None:
        if self.interface not in ("actuators", "rates"):
            raise ValueError(f"interface: expected actuators | rates, found {self.interface!r}")
        if not (math.isfinite(self.control_rate_hz) and 0 < self.control_rate_hz <= 1000):
            raise ValueError(f"control_rate_hz: expected (0, 1000], found {self.control_rate_hz}")
        if not (self.duration_s > 0 and self.prestream_s >= 1.0):
            raise ValueError("duration_s must be > 0 and prestream_s >= 1 (PX4 needs 1 s of stream)")
        if self.land not in ("autopilot", "offboard"):
            raise ValueError(f"land: expected autopilot | offboard, found {self.land!r}")

    @property
    def control_period_us(self) -> int:
        return int(round(1e6 / self.control_rate_hz))


@dataclass(slots=True)
class OffboardStatistics:
    odometry_in: int = 0
    control_steps: int = 0
    setpoints_sent: int = 0
    unreproducible: int = 0  # actuators: u outside PX4's reproducible set (PX4 desaturates)
    saturated_steps: int = 0  # the controller's own allocation saturated
    commands_sent: int = 0
    command_retries: int = 0
    command_failures: int = 0
    link_losses: int = 0
    foreign_datagrams: int = 0  # from an address other than the autopilot's (dropped unread)
    reengage_waits: int = 0  # the autopilot's failsafe took the vehicle, re-engaging was allowed
    reengaged: int = 0
    restarts: int = 0
    flights: int = 0
    rtt_count: int = 0  # TIMESYNC round trips measured (host clock)
    rtt_total_us: int = 0
    rtt_max_us: int = 0
    odometry_first_us: int = -1  # vehicle time of the first and last ODOMETRY: the rate the autopilot gives
    odometry_last_us: int = -1
    odometry_interval_max_us: int = 0

    @property
    def rtt_mean_us(self) -> float:
        return self.rtt_total_us / self.rtt_count if self.rtt_count else float("nan")

    @property
    def odometry_rate_hz(self) -> float:
        """ODOMETRY messages per second of vehicle time, as received (PX4: 125 Hz in lockstep)."""
        span = self.odometry_last_us - self.odometry_first_us
        return (self.odometry_in - 1) * 1e6 / span if span > 0 and self.odometry_in > 1 else float("nan")

    def as_dict(self) -> dict[str, float]:
        d: dict[str, float] = {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]
        d["rtt_mean_us"] = self.rtt_mean_us
        d["odometry_rate_hz"] = self.odometry_rate_hz
        return d


@dataclass(slots=True)
class StepRecord:
    """One control step, for logs: vehicle time, what was measured, asked and sent (internal frames)."""

    t_s: float
    time_usec: int
    measurement: FrameMeasurement
    reference: FlatReference
    command: ActuatorCommand
    setpoint: tuple[float, ...]  # (roll, pitch, yaw, thrust) or (p, q, r FRD, thrust)


@dataclass(slots=True)
class _PendingCommand:
    command: int
    params: tuple[float, ...]
    on_result: Callable[[int | None], None]
    deadline_us: int
    tries: int = 1


class OffboardCompanion:
    """Sans-IO companion; see the module docstring."""

    def __init__(self, config: OffboardConfig, controller: Any, reference: Any, nominal: VehicleParams,
                 now_us: int = 0, on_step: Callable[[StepRecord], None] | None = None,
                 signing: SigningConfig | None = None) -> None:
        """``signing``: MAVLink 2 signing of the link (core.SigningConfig; the key stays out of ``config``,
        which is printed and stored): everything sent is signed, and only validly signed frames are taken
        (unsigned, wrongly signed, replayed: dropped, counted in ``conn.statistics``)."""
        self.config = cfg = config
        self.controller, self.reference, self.nominal = controller, reference, nominal
        self.on_step = on_step
        self.conn = MavlinkConnection(cfg.system_id, cfg.component_id, signing=signing)
        self.statistics = OffboardStatistics()
        self._out: list[bytes] = []
        self.reports: deque[tuple[int, str]] = deque(maxlen=200)  # (host us, text)
        self.autopilot_text: deque[str] = deque(maxlen=20)  # the autopilot's STATUSTEXTs
        self._mixer = None
        if cfg.interface == "actuators":
            from controllers.px4_mixer import Px4Mixer

            self._mixer = Px4Mixer(cfg.airframe)
        af = nominal.airframe
        self._u1_max = af.n_rotors * af.kappa_b * nominal.motor.omega_max_rad_s ** 2
        self._tilt_idx: list[int] | None = None
        names = tuple(controller.telemetry_names()) if hasattr(controller, "telemetry_names") else ()
        if "phi_d_rad" in names and "theta_d_rad" in names:
            self._tilt_idx = [names.index("phi_d_rad"), names.index("theta_d_rad")]
        elif cfg.interface == "rates":
            raise ValueError("the rates interface needs a controller reporting phi_d_rad and theta_d_rad")
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._meas = FrameMeasurement()
        self._ref = FlatReference()
        self._origin = np.asarray(cfg.initial_position_m, dtype=float)
        self._next_hb_us = now_us
        self._next_ts_us = now_us
        self._ts_sent: dict[int, int] = {}  # ts1 [ns] -> host send time [us]
        self._now_us = now_us
        self._cmd_queue: list[Any] = []  # COMMAND_LONGs waiting for an ODOMETRY's answer to ride on
        self._cmd_queued_us = now_us
        self.phase = "wait_heartbeat"
        self.result: str | None = None
        self._target: tuple[int, int] | None = None
        self._hb_last_us: int | None = None
        self._ap_armed = False
        self._ap_custom_mode = 0
        self._commands: dict[int, _PendingCommand] = {}
        self._landed_state: int | None = None
        self._prearm_known = False
        self._prearm_ok = False
        self._reset_flight()
        self._last_odom_t: int | None = None
        self._hb_vehicle_t: int | None = None

    # ------------------------------------------------------------------ state
    def _reset_flight(self) -> None:
        self._prestream_t0: int | None = None
        self._t0_us: int | None = None  # vehicle time of t = 0 of the reference
        self._last_control_t: int | None = None
        self._last_setpoint: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        self._last_cmd: ActuatorCommand | None = None
        self._arm_tries = 0
        self._mode_tries = 0
        self._land_started = False
        self._land_accepted = False
        self._land_z0 = 0.0
        self._land_xy = np.zeros(2)
        self._land_t0 = 0
        self._disarm_sent = False
        self._ground_seen = False
        self._disarm_seen = False
        self._rotor = np.zeros(self.nominal.airframe.n_rotors)
        self._rotor_t: int | None = None
        if hasattr(self.controller, "reset"):
            self.controller.reset()

    def _report(self, now_us: int, text: str) -> None:
        self.reports.append((now_us, text))

    @property
    def done(self) -> bool:
        return self.phase in ("done", "aborted")

    @property
    def target(self) -> tuple[int, int] | None:
        """(system, component) of the autopilot flown with; None until its first heartbeat."""
        return self._target

    @property
    def last_odometry_us(self) -> int | None:
        """Vehicle time of the newest ODOMETRY received (and answered): the companion's progress."""
        return self._last_odom_t

    @property
    def autopilot_mode(self) -> tuple[int, int]:
        cm = self._ap_custom_mode
        return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF

    # ------------------------------------------------------------------ I/O
    def data_to_send(self) -> bytes:
        if not self._out:
            return b""
        data = b"".join(self._out)
        self._out.clear()
        return data

    def _send(self, msg: Any) -> None:
        self._out.append(self.conn.send(msg))

    def _send_heartbeat(self) -> None:
        kind = m.MAV_TYPE_GCS if self.config.heartbeat_as_gcs else m.MAV_TYPE_ONBOARD_CONTROLLER
        self._send(m.MAVLink_heartbeat_message(kind, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3))

    def get_timer(self) -> int | None:
        t = self._next_hb_us
        if self._cmd_queue:
            t = min(t, self._cmd_queued_us + self.config.command_flush_us)
        if self._target is not None and self.config.timesync_interval_us:
            t = min(t, self._next_ts_us)
        for c in self._commands.values():
            t = min(t, c.deadline_us)
        if self._hb_last_us is not None and self.phase not in ("wait_heartbeat", "link_lost", "done", "aborted"):
            t = min(t, self._hb_last_us + self.config.heartbeat_timeout_us)
        return t

    def handle_timer(self, now_us: int) -> None:
        cfg = self.config
        self._now_us = now_us
        if self._cmd_queue and now_us >= self._cmd_queued_us + cfg.command_flush_us:
            self._flush_commands()  # no ODOMETRY to ride on
        if now_us >= self._next_hb_us:
            self._send_heartbeat()
            self._next_hb_us = max(self._next_hb_us + cfg.heartbeat_interval_us, now_us + 1)
        if self._target is not None and cfg.timesync_interval_us and now_us >= self._next_ts_us:
            self._next_ts_us = now_us + cfg.timesync_interval_us
            ts1 = now_us * 1000
            self._ts_sent[ts1] = now_us
            while len(self._ts_sent) > 8:
                self._ts_sent.pop(next(iter(self._ts_sent)))
            self._send(m.MAVLink_timesync_message(0, ts1))
        for cid in list(self._commands):
            c = self._commands.get(cid)
            if c is None or now_us < c.deadline_us:
                continue
            if c.tries > cfg.command_retries:
                del self._commands[cid]
                self.statistics.command_failures += 1
                self._report(now_us, f"command {cid} unanswered after {c.tries} tries")
                c.on_result(None)
                continue
            c.tries += 1
            c.deadline_us = now_us + cfg.command_timeout_us
            self.statistics.command_retries += 1
            self._send_command(c.command, c.params, confirmation=c.tries - 1)
        if (self._hb_last_us is not None and now_us - self._hb_last_us > cfg.heartbeat_timeout_us
                and self.phase not in ("wait_heartbeat", "link_lost", "done", "aborted")):
            self._link_lost(now_us)

    def receive_data(self, data: bytes, now_us: int) -> None:
        self._now_us = now_us
        self.conn.receive_data(data)
        for msg in self.conn.events():
            self._on_message(msg, now_us)

    # ------------------------------------------------------------------ commands
    def _send_command(self, command: int, params: tuple[float, ...], confirmation: int = 0,
                      queue: bool = False) -> None:
        """Pack a COMMAND_LONG. ``queue``: hold it for the reply to the next ODOMETRY (see _flush_commands)."""
        ts, tc = self._target if self._target is not None else (1, 1)
        p = list(params) + [0.0] * (7 - len(params))
        msg = m.MAVLink_command_long_message(ts, tc, command, confirmation, *p)
        self.statistics.commands_sent += 1
        if queue:
            # packed when it goes out, so sequence numbers stay in sending order (no false "drops")
            if not self._cmd_queue:
                self._cmd_queued_us = self._now_us
            self._cmd_queue.append(msg)
        else:
            self._send(msg)

    def _flush_commands(self) -> None:
        """Queued commands go out just before a setpoint (or after command_flush_us without ODOMETRY).

        Sent with the answer to an ODOMETRY, a command reaches the autopilot at
        the vehicle time of that ODOMETRY, whatever the host's timing: the
        lockstep run stays deterministic. Against PX4 it costs one control
        period at most.
        """
        if self._cmd_queue:
            for msg in self._cmd_queue:
                self._send(msg)
            self._cmd_queue.clear()

    def _command(self, now_us: int, command: int, params: tuple[float, ...],
                 on_result: Callable[[int | None], None]) -> None:
        """Send a COMMAND_LONG; ``on_result(MAV_RESULT or None on timeout)`` at its ACK."""
        self._commands[command] = _PendingCommand(command, params, on_result,
                                                  now_us + self.config.command_timeout_us)
        self._send_command(command, params, queue=True)

    def _on_ack(self, msg: Any, now_us: int) -> None:
        if msg.target_system not in (0, self.conn.system_id):
            return
        c = self._commands.pop(int(msg.command), None)
        if c is None:
            return
        if msg.result == m.MAV_RESULT_IN_PROGRESS:
            self._commands[c.command] = c  # wait for the final answer
            return
        c.on_result(int(msg.result))

    # ------------------------------------------------------------------ messages
    def _on_message(self, msg: Any, now_us: int) -> None:
        mid = msg.get_msgId()
        if mid == m.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg, now_us)
            return
        if self._target is None or (msg.get_srcSystem(), msg.get_srcComponent()) != self._target:
            return
        if self._hb_last_us is not None and self.phase != "link_lost":
            self._hb_last_us = now_us  # the link lives on any of the autopilot's messages, not heartbeats alone
        if mid == m.MAVLINK_MSG_ID_ODOMETRY:
            self._on_odometry(msg, now_us)
        elif mid == m.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_ack(msg, now_us)
        elif mid == MAVLINK_MSG_ID_ESC_STATUS:
            if msg.index == 0:
                n = len(self._rotor)
                for k in range(min(n, 4)):
                    self._rotor[k] = units.rpm_to_rad_s(float(msg.rpm[k]))
                self._rotor_t = int(msg.time_usec)
        elif mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._landed_state = int(msg.landed_state)
            if self.phase == "landing" and self._landed_state == m.MAV_LANDED_STATE_ON_GROUND:
                self._ground_seen = True  # reported on the ground since the landing began
        elif mid == m.MAVLINK_MSG_ID_SYS_STATUS:
            pre = m.MAV_SYS_STATUS_PREARM_CHECK
            self._prearm_known = bool(msg.onboard_control_sensors_present & pre)
            self._prearm_ok = bool(msg.onboard_control_sensors_health & pre)
        elif mid == m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if self.config.home is not None:
                # the autopilot's local origin, in the world frame of the scenario's home
                self._origin = units.geodetic_to_local(units.degE7_to_deg(msg.latitude),
                                                       units.degE7_to_deg(msg.longitude),
                                                       units.mm_to_m(msg.altitude), self.config.home)
                self._report(now_us, f"local origin at world {np.round(self._origin, 4).tolist()} m")
        elif mid == m.MAVLINK_MSG_ID_TIMESYNC:
            sent = self._ts_sent.pop(int(msg.ts1), None) if msg.tc1 != 0 else None
            if sent is not None:
                st = self.statistics
                rtt = now_us - sent
                st.rtt_count += 1
                st.rtt_total_us += rtt
                st.rtt_max_us = max(st.rtt_max_us, rtt)
        elif mid == m.MAVLINK_MSG_ID_STATUSTEXT:
            text = msg.text if isinstance(msg.text, str) else msg.text.decode("ascii", "replace")
            text = text.rstrip("\x00")
            self.autopilot_text.append(text)
            self._report(now_us, f"autopilot says: {text}")

    def _on_heartbeat(self, msg: Any, now_us: int) -> None:
        if msg.autopilot == m.MAV_AUTOPILOT_INVALID or msg.type in (m.MAV_TYPE_GCS, m.MAV_TYPE_ONBOARD_CONTROLLER):
            return  # not an autopilot (a GCS, another companion, the simulator)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._target is None:
            if self.config.target_system not in (0, src[0]):
                return
            self._target = src
            if self.config.system_id == 0:
                self.conn.system_id = self.conn.mav.srcSystem = src[0]
            self._report(now_us, f"autopilot {src[0]}/{src[1]} found (autopilot type {msg.autopilot})")
        elif src != self._target:
            return
        was_lost = self.phase == "link_lost"
        self._hb_last_us = now_us
        self._ap_armed = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        self._ap_custom_mode = int(msg.custom_mode)
        if self.phase == "landing" and not self._ap_armed:
            self._disarm_seen = True
        if self.phase == "reengage_wait":
            main, sub = self.autopilot_mode
            if not self._ap_armed:
                self.phase = "done"
                self.result = "landed by the autopilot after a link loss"
                self._report(now_us, "the autopilot landed and disarmed the vehicle")
            elif (main, sub) == (_PX4_MAIN_AUTO, _PX4_SUB_LOITER) and not self._commands:
                self._reengage(now_us)
            elif (main, sub) == (_PX4_MAIN_AUTO, _PX4_SUB_LAND):
                self._hand_over_to_land(now_us, "the autopilot is landing: not re-engaging")
            return
        if self.phase == "handed_over" and not self._ap_armed:
            self.phase = "done"
            self.result = "landed by the autopilot after a link loss"
            self._report(now_us, "the autopilot landed and disarmed the vehicle after the link loss")
            return
        if self.phase == "wait_heartbeat":
            self._configure(now_us)
            return
        if was_lost:
            self._report(now_us, "autopilot heard again")
            self._on_restart(now_us)
            return
        if self.phase in ("flying", "offboard_confirm") and self._t0_us is not None:
            main, _ = self.autopilot_mode
            if not self._ap_armed or main != _PX4_MAIN_OFFBOARD:
                why = "disarmed" if not self._ap_armed else f"mode {main}/{self.autopilot_mode[1]}"
                last = f" ({self.autopilot_text[-1]})" if self.autopilot_text else ""
                if self._ap_armed:
                    # the autopilot took the vehicle (its failsafe, or a pilot): it is the autopilot's now
                    self._hand_over(now_us, f"autopilot left OFFBOARD: {why}{last}")
                else:
                    self._abort(now_us, f"autopilot left OFFBOARD: {why}{last}", disarm=False)

    def _link_lost(self, now_us: int) -> None:
        self.statistics.link_losses += 1
        self._commands.clear()
        self._report(now_us, f"link lost in phase {self.phase}: no heartbeat for "
                             f"{self.config.heartbeat_timeout_us / 1e6:g} s; setpoints stopped")
        self.phase = "link_lost"

    def _abort(self, now_us: int, why: str, disarm: bool) -> None:
        self.phase = "aborted"
        self.result = f"aborted: {why}"
        self._report(now_us, self.result)
        if disarm and self._ap_armed:
            self._command(now_us, m.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), lambda r: None)

    # ------------------------------------------------------------------ sequence
    def _configure(self, now_us: int) -> None:
        cfg = self.config
        self.phase = "configure"
        iv = float(cfg.control_period_us)
        # EXTENDED_SYS_STATE at the control rate too: the autopilot's land detector is the controller's
        # "landed" input (its ground hold)
        wanted = [(m.MAVLINK_MSG_ID_ODOMETRY, iv, True), (m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, iv, False),
                  (m.MAVLINK_MSG_ID_SYS_STATUS, 500_000.0, False)]
        if cfg.use_rotor_speeds:
            wanted.insert(1, (MAVLINK_MSG_ID_ESC_STATUS, iv, False))
        if cfg.home is not None:
            wanted.append((m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0.0, False))  # asked once (REQUEST_MESSAGE)
        self._config_left = [w for w in wanted]
        self._next_interval(now_us)

    def _next_interval(self, now_us: int) -> None:
        # one SET_MESSAGE_INTERVAL at a time: the ACK carries only the command id
        if not self._config_left:
            self.phase = "wait_ready"
            return
        msg_id, iv, required = self._config_left[0]

        def done(result: int | None, msg_id: int = msg_id, required: bool = required) -> None:
            if result != m.MAV_RESULT_ACCEPTED:
                if required:
                    self._abort(now_us, f"autopilot refused message {msg_id} (result {result})",
                                disarm=False)
                    return
                self._report(now_us, f"message {msg_id} not available (result {result}); continuing without")
            if self._config_left and self._config_left[0][0] == msg_id:
                self._config_left.pop(0)
            if self.phase == "configure":
                self._next_interval(now_us)

        if iv == 0.0:
            self._command(now_us, m.MAV_CMD_REQUEST_MESSAGE, (float(msg_id),), done)
        else:
            self._command(now_us, m.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), iv), done)

    def _ready(self) -> str | None:
        """Why the vehicle may not be armed now; None when every check passes."""
        if self._ap_armed:
            return "already armed by someone else"
        if self._landed_state != m.MAV_LANDED_STATE_ON_GROUND:
            return "not known to be on the ground"
        if self._prearm_known and not self._prearm_ok:
            return "autopilot pre-arm checks failing"
        return None

    def _on_odometry(self, msg: Any, now_us: int) -> None:
        st = self.statistics
        st.odometry_in += 1
        t = int(msg.time_usec)
        if st.odometry_first_us < 0:
            st.odometry_first_us = t
        elif st.odometry_last_us >= 0 and t > st.odometry_last_us:
            st.odometry_interval_max_us = max(st.odometry_interval_max_us, t - st.odometry_last_us)
        st.odometry_last_us = t
        if self._last_odom_t is not None and t < self._last_odom_t - 1_000_000:
            self._report(now_us, "autopilot clock jumped back: restarted")
            self._on_restart(now_us)
        self._last_odom_t = t
        ok = self._fill_measurement(msg)
        if self._hb_vehicle_t is None or t - self._hb_vehicle_t >= self.config.heartbeat_vehicle_interval_us:
            # PX4 times out an onboard controller after 1.5 s of its own clock, which in lockstep runs at
            # several times the host's: a heartbeat on the host clock alone comes too seldom
            self._hb_vehicle_t = t
            self._send_heartbeat()
        ph = self.phase
        if ph in ("link_lost", "aborted", "done", "wait_heartbeat", "handed_over"):
            return  # not streaming
        if ph == "wait_ready" and ok and self._ready() is None:
            self.phase = "prestream"
            self._prestream_t0 = t
            st.flights += 1
            self._report(now_us, "checks passed: streaming setpoints before switching")
        if self.phase == "prestream" and t - self._prestream_t0 >= int(self.config.prestream_s * 1e6):
            # OFFBOARD first, then arm in it: PX4 v1.14+ refuses to arm in its default POSCTL without
            # manual control ("Resolve system health failures"), and every version arms in OFFBOARD
            self.phase = "offboard"
            self._request_offboard(now_us)
        if self.phase == "reengage_wait":
            if ok:  # live setpoints, never neutral zero thrust, for the moment OFFBOARD is back
                t_ref = (t - self._t0_us) * 1e-6
                self.reference.sample(t_ref, self._ref)
                self._step_controller(t, t_ref)
            return
        if self.phase == "flying":
            if ok:
                self._control(msg, t, now_us)
            else:
                self._send_setpoint(t, self._last_setpoint)  # keep the echo; hold the last command
            return
        if self.phase == "landing":
            self._landing_step(msg, t, now_us)
            return
        # every other phase answers with a neutral setpoint: the lockstep echo, and PX4's stream rule
        self._send_neutral(t)

    def _on_restart(self, now_us: int) -> None:
        """The autopilot came back (or restarted): ask for telemetry again and, if allowed, fly again.

        Never while the vehicle is armed: its failsafe (COM_OF_LOSS_T, then COM_OBL_ACT) has it, and a
        companion that started over would stream neutral, zero-thrust setpoints into a flying vehicle.
        The vehicle is handed to the autopilot, asked to land, and the run ends when it has disarmed.
        """
        st = self.statistics
        if self._ap_armed and st.flights > 0:
            self._hand_over(now_us, "autopilot heard again with the vehicle armed: not restarting")
            return
        st.restarts += 1
        self._commands.clear()
        self._landed_state = None
        self._prearm_known = self._prearm_ok = False
        cfg = self.config
        if st.flights > 0 and (not cfg.restart_on_reconnect or st.flights >= cfg.max_flights):
            self._abort(now_us, "autopilot restarted or link lost after the flight had started", disarm=False)
            return
        self._reset_flight()
        self._report(now_us, "requesting telemetry again; the sequence starts over")
        self._configure(now_us)

    def _hand_over(self, now_us: int, why: str) -> None:
        """The vehicle is the autopilot's (its failsafe): stop streaming, ask it to land, end when disarmed.

        With ``reengage_after_link_loss`` and the reference not finished, wait for the autopilot to hold
        instead (``reengage_wait``) and take the vehicle back in OFFBOARD from there.
        """
        if self.config.reengage_after_link_loss and self._t0_us is not None and not self._land_started:
            self._commands.clear()
            self.phase = "reengage_wait"
            self.statistics.reengage_waits += 1
            self._report(now_us, f"{why}; waiting for the autopilot to hold, to re-engage")
            return
        self._commands.clear()
        self._hand_over_to_land(now_us, why)

    def _hand_over_to_land(self, now_us: int, why: str) -> None:
        self.phase = "handed_over"
        self._report(now_us, f"{why}; the vehicle is the autopilot's (failsafe) and is asked to land")
        self._command(now_us, m.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, float("nan"), float("nan"), float("nan"),
                                                   float("nan")), lambda r: None)
        self._flush_commands()

    def _reengage(self, now_us: int) -> None:
        """From the autopilot's HOLD, armed, link back: OFFBOARD again, flying the reference on."""

        def done(result: int | None) -> None:
            if self.phase != "reengage_wait":
                return
            if result == m.MAV_RESULT_ACCEPTED:
                self.phase = "flying"
                self.statistics.reengaged += 1
                self._report(now_us, "re-engaged: OFFBOARD again, flying the reference on")
            else:
                self._report(now_us, f"re-engaging refused (result {result}): retrying at the next heartbeat")

        base = float(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED)
        self._command(now_us, m.MAV_CMD_DO_SET_MODE, (base, float(_PX4_MAIN_OFFBOARD), 0.0), done)

    def _request_arm(self, now_us: int) -> None:
        self._arm_tries += 1

        def done(result: int | None) -> None:
            if result == m.MAV_RESULT_ACCEPTED:
                self.phase = "flying"
                self._t0_us = None  # set by the next ODOMETRY
                self._report(now_us, "armed in OFFBOARD: flying the reference")
                return
            last = self.autopilot_text[-1] if self.autopilot_text else "no reason given"
            self._report(now_us, f"arming refused (result {result}): {last}")
            if self._arm_tries >= self.config.attempts:
                self._abort(now_us, "arming refused repeatedly", disarm=False)
            else:
                self.phase = "wait_ready"  # re-check everything before asking again

        self._command(now_us, m.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), done)

    def _request_offboard(self, now_us: int) -> None:
        self._mode_tries += 1

        def done(result: int | None) -> None:
            if result == m.MAV_RESULT_ACCEPTED:
                self.phase = "arming"
                self._report(now_us, "OFFBOARD accepted: arming")
                self._request_arm(now_us)
                return
            last = self.autopilot_text[-1] if self.autopilot_text else "no reason given"
            self._report(now_us, f"OFFBOARD refused (result {result}): {last}")
            if self._mode_tries >= self.config.attempts:
                self._abort(now_us, "OFFBOARD refused repeatedly", disarm=True)
            else:
                self._request_offboard(now_us)

        base = float(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self._command(now_us, m.MAV_CMD_DO_SET_MODE, (base, float(_PX4_MAIN_OFFBOARD), 0.0), done)

    # ------------------------------------------------------------------ control
    def _fill_measurement(self, msg: Any) -> bool:
        """ODOMETRY (pose local NED, twist in child frame) -> internal-frame measurement; False if unusable."""
        for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed, *msg.q):
            if not _isfinite(v):
                return False
        q_ned = np.asarray(msg.q, dtype=float)
        n = float(np.linalg.norm(q_ned))
        if not (0.5 < n < 1.5):
            return False
        q_ned /= n
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if msg.child_frame_id == m.MAV_FRAME_BODY_FRD:
            v = quat_to_rotation(q_ned) @ v  # twist in body FRD (PX4 v1.13) -> NED
        mm = self._meas
        # NED -> ENU and FRD -> FLU are exact permutations and sign changes: done on floats, element by element
        pos, o = mm.position_m, self._origin
        pos[0] = msg.y + o[0]
        pos[1] = msg.x + o[1]
        pos[2] = -msg.z + o[2]
        vel = mm.velocity_m_s
        vel[0], vel[1], vel[2] = v[1], v[0], -v[2]
        q = units.q_enu_flu_from_q_ned_frd(q_ned)
        self._q[:] = q
        mm.euler_rad[:] = quat_to_euler(q)
        w = mm.body_rates_rad_s
        w[0], w[1], w[2] = msg.rollspeed, -msg.pitchspeed, -msg.yawspeed
        t = int(msg.time_usec)
        fresh = (self._rotor_t is not None and abs(t - self._rotor_t) <= self.config.rotor_speed_max_age_s * 1e6)
        mm.rotor_speed_rad_s = self._rotor.copy() if (fresh and self.config.use_rotor_speeds) else None
        if hasattr(mm, "landed"):
            mm.landed = self._landed_state == m.MAV_LANDED_STATE_ON_GROUND  # the autopilot's land detector
        return True

    def _send_neutral(self, t: int) -> None:
        self._send_setpoint(t, (0.0, 0.0, 0.0, 0.0))

    def _send_setpoint(self, t: int, sp: tuple[float, ...]) -> None:
        self._flush_commands()
        ts, tc = self._target if self._target is not None else (1, 1)
        if self.config.interface == "actuators":
            # wire order: time_usec, controls[8], group_mlx, target_system, target_component
            self._out.append(self.conn.send_fields(
                _SET_ACTUATOR_CONTROL_TARGET, t, float(sp[0]), float(sp[1]), float(sp[2]), float(sp[3]),
                0.0, 0.0, 0.0, 0.0, 0, ts, tc))
        else:
            # wire order: time_boot_ms, q[4], body_roll_rate, body_pitch_rate, body_yaw_rate, thrust,
            # target_system, target_component, type_mask
            self._out.append(self.conn.send_fields(
                _SET_ATTITUDE_TARGET, (t // 1000) & 0xFFFFFFFF, 1.0, 0.0, 0.0, 0.0,
                float(sp[0]), float(sp[1]), float(sp[2]), float(sp[3]), ts, tc, _ATTITUDE_IGNORE))
        self._last_setpoint = tuple(sp)
        self.statistics.setpoints_sent += 1

    def _control(self, msg: Any, t: int, now_us: int) -> None:
        if self._t0_us is None:
            self._t0_us = t
        t_ref_s = (t - self._t0_us) * 1e-6
        if t_ref_s >= self.config.duration_s:
            # the log's last row, as an in-process log ends: the state at t = duration and the command the
            # controller would give there, not sent (the autopilot lands from this step; our own landing
            # flies the controller on, so there the row keeps the previous command)
            self.reference.sample(t_ref_s, self._ref)
            cmd = self._last_cmd
            if self.config.land == "autopilot" or cmd is None:
                cmd = self.controller.step(self._meas, self._ref, t_ref_s)
            if self.on_step is not None:
                self.on_step(StepRecord(t_ref_s, t, self._meas, self._ref, cmd, self._last_setpoint))
            self._begin_landing(t, now_us)
            self._landing_step(msg, t, now_us)
            return
        self.reference.sample(t_ref_s, self._ref)
        self._step_controller(t, t_ref_s)

    def _step_controller(self, t: int, t_ref_s: float, log: bool = True) -> None:
        """One controller step at vehicle time t (or, between control ticks, the last setpoint again)."""
        period = self.config.control_period_us
        if self._last_control_t is not None and t - self._last_control_t < period - period // 10:
            self._send_setpoint(t, self._last_setpoint)  # answer every ODOMETRY (the lockstep echo)
            return
        self._last_control_t = t
        st = self.statistics
        cmd = self.controller.step(self._meas, self._ref, t_ref_s)
        self._last_cmd = cmd
        st.control_steps += 1
        if bool(np.any(cmd.saturated)):
            st.saturated_steps += 1
        if self.config.interface == "actuators":
            u = np.asarray(cmd.u, dtype=float)[:4]
            if not self._mixer.reproducible(u):
                st.unreproducible += 1
            r, p, y, thr = self._mixer.unmix(u)
            sp = (_clip(r, -1.0, 1.0), _clip(p, -1.0, 1.0), _clip(y, -1.0, 1.0), _clip(thr, 0.0, 1.0))
        else:
            sp = self._rates_setpoint(cmd)
        self._send_setpoint(t, sp)
        if log and self.on_step is not None:
            self.on_step(StepRecord(t_ref_s, t, self._meas, self._ref, cmd, sp))

    def _rates_setpoint(self, cmd: ActuatorCommand) -> tuple[float, float, float, float]:
        """Body rates (FRD) from PX4's attitude P law on the outer loop's tilt references, and the collective."""
        tel = self.controller.telemetry()
        phi_d, theta_d = float(tel[self._tilt_idx[0]]), float(tel[self._tilt_idx[1]])
        ref = self._ref
        q = self._q
        qd = euler_to_quat(phi_d, theta_d, float(ref.yaw_rad))
        qe = quat_multiply(quat_conjugate(q), qd)
        if qe[0] < 0.0:
            qe = -qe  # the short way round
        k = self.config.rates_attitude_gain
        lim = self.config.rates_max_rad_s
        # yaw-rate feed-forward: world z in the body frame times the reference yaw rate
        ez_body = quat_to_rotation(q)[2, :]
        w = [2.0 * k[i] * float(qe[i + 1]) + float(ez_body[i]) * ref.yaw_rate_rad_s for i in range(3)]
        w = [_clip(w[i], -lim[i], lim[i]) for i in range(3)]
        r_frd = units.flu_to_frd(w)
        thrust = math.sqrt(max(float(cmd.U[0]), 0.0) / self._u1_max) if self._u1_max > 0 else 0.0
        return float(r_frd[0]), float(r_frd[1]), float(r_frd[2]), _clip(thrust, 0.0, 1.0)

    # ------------------------------------------------------------------ landing
    def _begin_landing(self, t: int, now_us: int) -> None:
        self.phase = "landing"
        self._land_started = True
        self._land_t0 = t
        self._land_z0 = float(self._meas.position_m[2])
        self._land_xy = self._meas.position_m[:2].copy()
        self._report(now_us, f"reference finished after {self.config.duration_s:g} s: landing")
        if self.config.land == "autopilot":
            self._land_accepted = False

            def done(result: int | None) -> None:
                if result == m.MAV_RESULT_ACCEPTED:
                    self._land_accepted = True
                    return
                if result != m.MAV_RESULT_ACCEPTED:
                    self._report(now_us, f"LAND refused (result {result}): landing ourselves")
                    self._land_self = True

            self._land_self = False
            self._command(now_us, m.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, float("nan"), float("nan"), float("nan"),
                                                       float("nan")), done)
        else:
            self._land_self = True

    def _landing_step(self, msg: Any, t: int, now_us: int) -> None:
        # done on news from after the landing began: on the ground, and disarmed
        if self._ground_seen and self._disarm_seen:
            if self.phase != "done":
                self.phase = "done"
                self.result = "completed"
                self._report(now_us, "landed and disarmed")
            return
        if self._land_self:
            ground_z = float(self._origin[2])
            z = max(self._land_z0 - self.config.land_speed_m_s * (t - self._land_t0) * 1e-6, ground_z - 0.3)
            ref = self._ref
            ref.position_m[0], ref.position_m[1], ref.position_m[2] = self._land_xy[0], self._land_xy[1], z
            ref.velocity_m_s[:] = 0.0
            ref.velocity_m_s[2] = -self.config.land_speed_m_s if z > ground_z - 0.3 else 0.0
            ref.acceleration_m_s2[:] = 0.0
            ref.jerk_m_s3[:] = 0.0
            ref.yaw_rate_rad_s = 0.0
            ref.yaw_acceleration_rad_s2 = 0.0
            if self._ground_seen:
                self._request_disarm(now_us)
                self._send_neutral(t)
                return
            self._step_controller(t, (t - self._t0_us) * 1e-6 if self._t0_us is not None else 0.0)
            return
        # the autopilot lands: keep answering ODOMETRY (neutral; PX4 ignores setpoints outside OFFBOARD) --
        # but only once it has taken LAND (its ACK, or a heartbeat out of OFFBOARD). Until then the vehicle
        # is still flown from here: a lost NAV_LAND must not leave zero-thrust setpoints in OFFBOARD.
        if not (self._land_accepted or self.autopilot_mode[0] != _PX4_MAIN_OFFBOARD or not self._ap_armed):
            t_ref = (t - self._t0_us) * 1e-6 if self._t0_us is not None else 0.0
            self.reference.sample(t_ref, self._ref)
            self._step_controller(t, t_ref, log=False)  # the log spans the reference, 0 .. duration
            return
        if self._ground_seen:
            self._request_disarm(now_us)  # PX4 disarms by itself after COM_DISARM_LAND; ask in case that is off
        self._send_neutral(t)

    def _request_disarm(self, now_us: int) -> None:
        if self._disarm_sent:
            return
        self._disarm_sent = True

        def done(result: int | None) -> None:
            if result == m.MAV_RESULT_ACCEPTED:
                self._disarm_seen = True

        self._command(now_us, m.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), done)


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


# ----------------------------------------------------------------------------- transport
def serve_offboard(core: OffboardCompanion, listen: tuple[str, int], *, stop: Callable[[], bool] = lambda: False,
                   timeout_s: float | None = None, log: Callable[[str], None] | None = None,
                   gate: tuple[str, int] | None = None) -> str:
    """Run the companion on a UDP socket bound to ``listen`` (as MAVSDK's udpin://) until done/stop/timeout.

    Returns the final phase. The autopilot's address is learnt from the datagram that carried its first
    heartbeat; datagrams from any other address are then dropped unread and counted. ``gate``: after
    each ODOMETRY answered, its vehicle time (8 bytes, little-endian µs) goes to this address, the
    simulator's companion gate (``quadlink sim --companion-gate``), which holds a lockstep PX4 until
    the companion has caught up: PX4's lockstep does not wait for a companion by itself.
    """
    say = log or (lambda _m: None)
    gate_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if gate is not None else None
    gate_sent = -1
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(listen)
    sock.setblocking(False)
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ)
    peer: tuple[str, int] | None = None
    shown = 0
    t_end = None if timeout_s is None else time.monotonic() + timeout_s

    def now_us() -> int:
        return time.monotonic_ns() // 1000

    try:
        while not stop() and not core.done:
            if t_end is not None and time.monotonic() > t_end:
                say("timeout")
                break
            timer = core.get_timer()
            n = now_us()
            wait = 0.05 if timer is None else min(0.05, max(0.0, (timer - n) * 1e-6))
            if sel.select(wait):
                while True:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    if peer is not None and addr != peer:
                        core.statistics.foreign_datagrams += 1  # not our autopilot: neither read nor answered
                        continue
                    had_target = core.target is not None
                    core.receive_data(data, now_us())
                    if peer is None and core.target is not None and not had_target:
                        peer = addr  # the address the autopilot's first heartbeat came from, from now on
                    if peer is None:
                        continue  # nothing is answered before an autopilot is found
                    out = core.data_to_send()
                    if out and peer is not None:
                        try:
                            sock.sendto(out, peer)
                        except OSError:
                            pass
                    answered = core.last_odometry_us
                    if gate_sock is not None and answered is not None and answered != gate_sent:
                        gate_sent = answered
                        try:
                            gate_sock.sendto(int(answered).to_bytes(8, "little", signed=True), gate)
                        except OSError:
                            pass
            n = now_us()
            timer = core.get_timer()
            if timer is not None and n >= timer:
                core.handle_timer(n)
            out = core.data_to_send()
            if out and peer is not None:
                try:
                    sock.sendto(out, peer)
                except OSError:
                    pass
            while shown < len(core.reports):
                say(core.reports[shown][1])
                shown += 1
        # a last flush (e.g. a disarm command)
        out = core.data_to_send()
        if out and peer is not None:
            try:
                sock.sendto(out, peer)
            except OSError:
                pass
        while shown < len(core.reports):
            say(core.reports[shown][1])
            shown += 1
    finally:
        sel.close()
        sock.close()
        if gate_sock is not None:
            gate_sock.close()
    return core.phase


# ----------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML file (reference, controller, nominal vehicle, duration)")
    p.add_argument("--connect", default="udp://127.0.0.1:14540", metavar="URL",
                   help="where to listen for the autopilot: udp://HOST:PORT (PX4 sends to 14540); 127.0.0.1 "
                        "unless HOST says otherwise (then a warning is printed)")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex characters): sign the link and take only "
                        "signed frames; without it the key is read from QUADLINK_SIGNING_KEY (64 hex), if set")
    p.add_argument("--interface", choices=("actuators", "rates"), default="actuators",
                   help="actuators: SET_ACTUATOR_CONTROL_TARGET (PX4 <= v1.13); rates: SET_ATTITUDE_TARGET (v1.14+)")
    p.add_argument("--rate", type=float, default=250.0, metavar="HZ", help="control rate (default 250 Hz)")
    p.add_argument("--airframe", choices=("quad_x", "quad_w"), default="quad_x",
                   help="the autopilot's mixer, to invert (quad_w for PX4's iris)")
    p.add_argument("--land", choices=("autopilot", "offboard"), default="autopilot",
                   help="land with MAV_CMD_NAV_LAND (default) or with our own descent")
    p.add_argument("--no-rotor-speeds", action="store_true", help="do not use ESC_STATUS rotor speeds")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a scenario value (repeatable)")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="give up after S wall seconds")
    p.add_argument("--gate", default=None, metavar="URL",
                   help="udp://127.0.0.1:PORT of the simulator's companion gate (quadlink sim --companion-gate)")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="binary log of every control step (companion view): PATH (.f64) and its .columns.json "
                        "(bridge.logging; CSV: quadlink export)")
    p.add_argument("--stats", default=None, metavar="PATH",
                   help="write the run's result, counters and MAVLink link statistics as JSON")


def _open_log(path: str, controller: Any = None) -> tuple[Callable[[StepRecord], None], Callable[[], None]]:
    """The companion's step log: what it measured, asked and sent, and the controller's telemetry
    (estimator states, tilt references, model accelerations) at that step, for the run's figures.

    A binary log (``bridge.logging.LogWriter``: float64 rows, exact; ``time_usec`` is exact in float64
    up to 2**53 us), appended in blocks of 64 rows so that the run's parent sees it grow (progress)."""
    from bridge.logging import LogWriter

    cols = ["t_s", "time_usec", "x_m", "y_m", "z_m", "x_ref_m", "y_ref_m", "z_ref_m", "vx_m_s", "vy_m_s", "vz_m_s",
            "phi_rad", "theta_rad", "psi_rad", "p_rad_s", "q_rad_s", "r_rad_s", "U1_N", "U2_N", "U3_N", "U4_N_m",
            "u_1", "u_2", "u_3", "u_4", "sp_0", "sp_1", "sp_2", "sp_3", "saturated",
            "vx_ref_m_s", "vy_ref_m_s", "vz_ref_m_s", "psi_ref_rad"]
    tel_names = tuple(controller.telemetry_names()) if hasattr(controller, "telemetry_names") else ()
    tel_keep = [i for i, n in enumerate(tel_names) if n not in cols]
    n_fixed = len(cols)
    writer = LogWriter(path, cols + [tel_names[i] for i in tel_keep], buffer_rows=64)
    row = np.zeros(len(writer.columns))
    tel_idx = np.asarray(tel_keep, dtype=np.intp)

    def write(r: StepRecord) -> None:
        mm, ref, c = r.measurement, r.reference, r.command
        row[0] = r.t_s
        row[1] = r.time_usec
        row[2:5] = mm.position_m
        row[5:8] = ref.position_m
        row[8:11] = mm.velocity_m_s
        row[11:14] = mm.euler_rad
        row[14:17] = mm.body_rates_rad_s
        row[17:21] = c.U
        u = np.asarray(c.u, dtype=float)[:4]
        row[21:25] = np.nan
        row[21:21 + u.size] = u
        row[25:29] = r.setpoint
        row[29] = 1.0 if np.any(c.saturated) else 0.0
        row[30:33] = ref.velocity_m_s
        row[33] = ref.yaw_rad
        if tel_keep:
            row[n_fixed:] = np.asarray(controller.telemetry())[tel_idx]
        writer.write_row(row)

    return write, writer.close


def run_from_args(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> int:
    from bridge.scenario import ScenarioError, load_scenario
    from controllers.compiled import compiled_or_python
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    from .core import key_file_exposure, load_signing_key
    from .transport import exposure_warning, parse_endpoint

    def say(msg: str) -> None:
        print(f"quadlink offboard: {msg}", file=sys.stderr, flush=True)

    try:
        ep = parse_endpoint(args.connect, 14540)
        if ep.scheme != "udp":
            raise ValueError(f"--connect {args.connect!r}: expected udp://HOST:PORT")
        exposed = exposure_warning(ep.host, "--connect")
        if exposed:
            say(exposed)
        scenario = load_scenario(args.scenario, args.overrides)
        key_file = getattr(args, "signing_key_file", None)
        key = load_signing_key(key_file)  # errors name the file or the variable, never the key
    except (ValueError, OSError, ScenarioError) as e:
        say(str(e))
        return 2
    signing = None
    if key is not None:
        signing = SigningConfig(key, clock=time.time)
        say(f"MAVLink 2 signing (key from {key_file or 'QUADLINK_SIGNING_KEY'}): unsigned, wrongly signed and "
            "replayed frames are dropped")
        exposed = key_file_exposure(key_file) if key_file else None
        if exposed:
            say(f"warning: {exposed}")
    c = scenario.controller
    gains = c.px4 if c.name == "px4_pid" else c.outer
    # On its compiled kernel where there is one (controllers.compiled: the class's results, ~40x cheaper).
    controller = compiled_or_python(make_outer_loop(c.name, scenario.vehicle, gains, args.rate))
    reference = make_reference(scenario.reference)
    # Vision fused by EKF2 puts PX4's local frame on the vision frame: the simulator's world (its ODOMETRY
    # is about the world origin). PX4 still announces a GPS_GLOBAL_ORIGIN from GPS, which must not move it.
    vision = c.state_source == "ekf2_vision"
    cfg = OffboardConfig(interface=args.interface, control_rate_hz=args.rate, airframe=args.airframe,
                         duration_s=scenario.duration_s,
                         initial_position_m=(0.0, 0.0, 0.0) if vision else tuple(scenario.initial.position_m),
                         home=None if vision else scenario.sensors.home,
                         use_rotor_speeds=not args.no_rotor_speeds, land=args.land,
                         reengage_after_link_loss=c.reengage_after_link_loss)
    on_step, close = (None, lambda: None)
    if args.log:
        on_step, close = _open_log(args.log, controller)
    core = OffboardCompanion(cfg, controller, reference, scenario.vehicle, time.monotonic_ns() // 1000, on_step,
                             signing=signing)
    stop_flag = threading.Event()
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop_flag.set())
    say(f"{scenario.name}: listening on udp://{ep.host}:{ep.port} ({args.interface}, {args.rate:g} Hz)")
    try:
        gate = None
        if args.gate:
            g = parse_endpoint(args.gate, 0)
            gate = (g.host, g.port)
        phase = serve_offboard(core, (ep.host, ep.port),
                               stop=lambda: stop_flag.is_set() or (stop is not None and stop()),
                               timeout_s=args.timeout, log=say, gate=gate)
    except OSError as e:
        say(f"cannot listen on {ep.url()}: {e}")
        return 1
    finally:
        close()
        for sig, h in old.items():
            signal.signal(sig, h)
    st = core.statistics
    say(f"{phase}: {core.result or ''}; {st.control_steps} control steps, {st.setpoints_sent} setpoints, "
        f"{st.unreproducible} outside PX4's mixer range, {st.saturated_steps} saturated; "
        f"round trip {st.rtt_mean_us / 1000:.2f} ms mean ({st.rtt_count} TIMESYNC); ODOMETRY asked at "
        f"{args.rate:g} Hz, got {st.odometry_rate_hz:.1f} Hz (longest gap {st.odometry_interval_max_us / 1000:.1f} ms)")
    if args.stats:
        import json
        from pathlib import Path

        summary = {"phase": phase, "result": core.result, "interface": args.interface, "rate_hz": args.rate,
                   "statistics": st.as_dict(), "link": core.conn.statistics.as_dict(),
                   "reports": [t for _, t in core.reports]}
        Path(args.stats).write_text(json.dumps(summary, indent=2, sort_keys=True, default=str) + "\n")
    return 0 if phase == "done" else 1


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``quadlink offboard SCENARIO --connect udp://127.0.0.1:14540 [--interface actuators|rates]``."""
    p = argparse.ArgumentParser(prog="quadlink offboard", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else None)
    return run_from_args(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())
