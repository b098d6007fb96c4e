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
   (rotor speeds; optional) and EXTENDED_SYS_STATE (the autopilot's land
   detector is the controller's ``landed`` input) at the control rate or
   ``state_interval_us``, and SYS_STATUS 2 Hz; with the scenario's ``home`` known,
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

Cost (the lean step, ``lean=True`` with numba). A control step is one datagram
in (ODOMETRY, ESC_STATUS, EXTENDED_SYS_STATE and the streams due) and one
setpoint out. One kernel frames and decodes such a datagram when it is nothing
but good unsigned MAVLink 2 frames of ids the companion only counts or reads
here; anything else (a heartbeat, an ACK, a signed link, anything malformed)
goes whole to the parser as before. The measurement, the reference
(controllers.reference_kernel), the compiled controller (on its own flat
arrays: controllers.compiled ``step_filled``), PX4's mixer inverted, the
setpoint's frame and the log row are kernels or numpy calls on preallocated
arrays, with the floating-point operations of the Python they replace (the
norm, the twist's rotation and the mixer's inverse stay numpy's BLAS calls);
no pymavlink message objects, no per-field Python. ``serve_offboard`` waits in
``recvfrom`` itself (SO_RCVTIMEO) when its next timer is far, in ``poll`` when
it is near: one system call in, one out per step. tests/test_offboard_lean.py
flies the lean and the generic companion on the same input: the same bytes out,
the same log.

The fused step (bridge.mavlink.offboard_kernel). Where every step is the same
(flying with a compiled controller on the actuators interface, the prestream,
the autopilot's landing), the companion enters it: all of the above is one
compiled call per datagram, its counters kept in arrays and folded into
``statistics`` and ``conn`` whenever those are read (or the companion leaves
it: any datagram it does not take, any timer), and ``serve_offboard`` runs its
own loop with it. tests/test_offboard_fused.py flies it against the lean
Python path: the same bytes, the same log, the same counters.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from controllers.kernel_layout import (M_EUL, M_HAS_ROTOR, M_LANDED, M_POS, M_RATES, M_ROTOR, M_VEL, MEAS_SIZE,
                                       R_POS, R_VEL, R_YAW, R_YAW_ACC, R_YAW_RATE, REF_SIZE)
from controllers.types import ActuatorCommand, FlatReference, FrameMeasurement
from sim.frames import euler_to_quat, quat_conjugate, quat_multiply, quat_to_rotation
from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change
from sim.params import VehicleParams

from . import units
from .core import (MAVLINK_MSG_ID_ESC_INFO, MAVLINK_MSG_ID_ESC_STATUS, MavlinkConnection, MAVLink_esc_status_message,
                   SigningConfig, mavlink2)
from .wire_kernel import HEADER_LEN, crc_ok, frame_in_place, get_f32, get_uint, put_f32, put_uint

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

# ----------------------------------------------------------------------------- the lean step (kernels)
# Per ODOMETRY the companion takes one datagram (ODOMETRY, ESC_STATUS, EXTENDED_SYS_STATE and whatever
# streams are due) and answers one setpoint. The kernels below frame and decode such a datagram, turn the
# ODOMETRY into the measurement, invert the mixer and pack the setpoint and the log row, with the same
# floating-point operations as the Python they replace (tests/test_offboard_lean.py flies both). What
# they do not take (a v1 or signed frame, a message the companion acts on besides those three, anything
# malformed) goes whole to the parser (MavlinkConnection), as every datagram did before. The numpy BLAS
# calls of the Python path (the quaternion's norm, the twist's rotation, the mixer's inverse) stay numpy
# calls: their summation order is the library's.
# numba freezes the layout constants this file takes from kernel_layout and compiles in the wire's kernels
# (CRC, fields, framing: wire_kernel); a change in either must recompile (sim.jit).
refresh_cache_on_change(__file__, ("controllers/kernel_layout.py", "bridge/mavlink/wire_kernel.py"))

_K_FALLBACK, _K_IGNORE, _K_ODOMETRY, _K_ESC, _K_EXT_STATE = 0, 1, 2, 3, 4  # what _scan_datagram does per id
_ID_ODOM, _X_ODOM = 331, 91
_ID_ESC, _X_ESC = 291, 10
_ID_EXT, _X_EXT = 245, 130
_ID_SACT, _X_SACT, _LEN_SACT = 139, 168, 43
_ID_SATT, _X_SATT, _LEN_SATT = 82, 49, 39
for _cls, _id, _x in ((m.MAVLink_odometry_message, _ID_ODOM, _X_ODOM), (MAVLink_esc_status_message, _ID_ESC, _X_ESC),
                      (m.MAVLink_extended_sys_state_message, _ID_EXT, _X_EXT),
                      (_SET_ACTUATOR_CONTROL_TARGET, _ID_SACT, _X_SACT), (_SET_ATTITUDE_TARGET, _ID_SATT, _X_SATT)):
    if (_cls.id, _cls.crc_extra) != (_id, _x):
        raise RuntimeError(f"pymavlink's {_cls.msgname} is not the one the companion's kernels frame")
if (_SET_ACTUATOR_CONTROL_TARGET.unpacker.format, _SET_ATTITUDE_TARGET.unpacker.format,
        m.MAVLink_odometry_message.unpacker.format, MAVLink_esc_status_message.unpacker.format) != (
        "<Q8fBBB", "<I4fffffBBB", "<Qfff4fffffff21f21fBBBBb", "<Q4i4f4fB"):
    raise RuntimeError("pymavlink's wire layouts are not the ones the companion's kernels use")
# Ids whose frames the companion acts on in Python beyond the three hot ones: a datagram with one goes to
# the parser. Every other known id is only counted (and keeps the link alive), as _on_message does.
_ACTED_ON = (m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_COMMAND_ACK, m.MAVLINK_MSG_ID_SYS_STATUS,
             m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, m.MAVLINK_MSG_ID_TIMESYNC, m.MAVLINK_MSG_ID_STATUSTEXT)
# What PX4's onboard link streams by default (v1.13.3 and v1.15.2 on the fixture, the mock's own) that the
# companion does not read: turned off once it has asked for what it reads (OffboardConfig.quiet_unread_streams)
_UNREAD_STREAMS = (MAVLINK_MSG_ID_ESC_INFO,) + tuple(getattr(m, f"MAVLINK_MSG_ID_{n}") for n in (
    "ACTUATOR_CONTROL_TARGET", "ACTUATOR_OUTPUT_STATUS", "ALTITUDE", "ATTITUDE", "ATTITUDE_QUATERNION",
    "ATTITUDE_TARGET", "BATTERY_STATUS", "ESTIMATOR_STATUS", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
    "HIGHRES_IMU", "HOME_POSITION", "LOCAL_POSITION_NED", "MISSION_CURRENT", "OPEN_DRONE_ID_LOCATION",
    "OPEN_DRONE_ID_SYSTEM", "PING", "POSITION_TARGET_LOCAL_NED", "RAW_RPM", "SCALED_PRESSURE", "SERVO_OUTPUT_RAW",
    "SYSTEM_TIME", "UTM_GLOBAL_POSITION", "VFR_HUD", "VIBRATION"))
_MAX_FRAMES = 64  # frames per datagram the kernel takes (PX4's bursts are far fewer)
# V columns of a decoded ODOMETRY: x, y, z, q[4], vx, vy, vz, rollspeed, pitchspeed, yawspeed, child_frame_id,
# all of the first 13 finite (1.0 / 0.0). ESC_STATUS: rpm[4] as rad/s, index. EXTENDED_SYS_STATE: landed_state.
_V_CHILD, _V_FINITE, _V_ESC_INDEX = 13, 14, 4
_V_COLS = 16


@kernel
def _scan_datagram(data, n, kinds, extras, maxlens, F, V, T, f4, u4):
    """Frame and decode one datagram that is nothing but unsigned MAVLink 2 frames of ids the companion
    takes here (``kinds``), each with a good CRC; the number of frames, or -1 for anything else (the parser
    takes it then). F[j] = msgid, seq, sysid, compid, frame length, kind; V[j], T[j] (time_usec) decoded."""
    i = 0
    k = 0
    nk = kinds.shape[0]
    while i < n:
        if k == F.shape[0] or n - i < 12 or data[i] != 0xFD:
            return -1
        plen = data[i + 1]
        if plen == 0 or data[i + 2] != 0:  # empty (not a frame start for the parser) or signed / unknown flags
            return -1
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        if msgid >= nk:
            return -1
        kind = kinds[msgid]
        if kind == _K_FALLBACK or plen > maxlens[msgid]:
            return -1
        end = i + HEADER_LEN + plen
        if end + 2 > n:
            return -1
        if not crc_ok(data, i, extras[msgid]):
            return -1
        F[k, 0] = msgid
        F[k, 1] = data[i + 4]
        F[k, 2] = data[i + 5]
        F[k, 3] = data[i + 6]
        F[k, 4] = plen + 12
        F[k, 5] = kind
        p = i + HEADER_LEN
        if kind == _K_ODOMETRY:
            # wire order: time_usec Q, x, y, z, q[4], vx, vy, vz, rollspeed, pitchspeed, yawspeed (f), ...,
            # frame_id B (228), child_frame_id B (229)
            T[k] = get_uint(data, p, plen, 0, 8)
            finite = 1.0
            for c in range(13):
                x = get_f32(data, p, plen, 8 + 4 * c, f4, u4)
                V[k, c] = x
                if not math.isfinite(x):
                    finite = 0.0
            V[k, _V_CHILD] = np.float64(get_uint(data, p, plen, 229, 1))
            V[k, _V_FINITE] = finite
        elif kind == _K_ESC:
            # wire order: time_usec Q, rpm 4i, voltage 4f, current 4f, index B (56)
            T[k] = get_uint(data, p, plen, 0, 8)
            for c in range(4):
                r = np.int64(get_uint(data, p, plen, 8 + 4 * c, 4))
                if r >= 2147483648:
                    r -= 4294967296
                V[k, c] = np.float64(r) * 2.0 * math.pi / 60.0  # units.rpm_to_rad_s
            V[k, _V_ESC_INDEX] = np.float64(get_uint(data, p, plen, 56, 1))
        elif kind == _K_EXT_STATE:
            V[k, 0] = np.float64(get_uint(data, p, plen, 1, 1))  # vtol_state B, landed_state B
        k += 1
        i = end + 2
    return k


@kernel
def _odometry_rotation(odo, nrm, qn, R, v, out):
    """The normalised quaternion (NED/FRD), its rotation matrix (sim.frames.quat_to_rotation) and the twist;
    ``out`` (where numpy puts R @ v) cleared, as a fresh array for the product."""
    for k in range(4):
        qn[k] = odo[3 + k] / nrm
    w, x, y, z = qn[0], qn[1], qn[2], qn[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    v[0] = odo[7]
    v[1] = odo[8]
    v[2] = odo[9]
    for k in range(3):
        out[k] = 0.0


@kernel
def _odometry_measure(odo, qn, v, o, M, q_out):
    """ODOMETRY (local NED, twist ``v`` already in NED) -> the internal-frame measurement in M (MEAS layout):
    NED -> ENU, FRD -> FLU (units.q_enu_flu_from_q_ned_frd, sim.frames.quat_to_euler)."""
    M[M_POS] = odo[1] + o[0]
    M[M_POS + 1] = odo[0] + o[1]
    M[M_POS + 2] = -odo[2] + o[2]
    M[M_VEL] = v[1]
    M[M_VEL + 1] = v[0]
    M[M_VEL + 2] = -v[2]
    s = math.sqrt(0.5)  # units._S
    w0, x0, y0, z0 = qn[0], qn[1], qn[2], qn[3]
    w, x, y, z = s * (w0 + z0), s * (x0 + y0), s * (x0 - y0), s * (w0 - z0)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    q_out[0] = w
    q_out[1] = x
    q_out[2] = y
    q_out[3] = z
    M[M_EUL] = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sn = 2 * (w * y - z * x)
    M[M_EUL + 1] = math.asin(1.0 if sn > 1.0 else (-1.0 if sn < -1.0 else sn))
    M[M_EUL + 2] = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    M[M_RATES] = odo[10]
    M[M_RATES + 1] = -odo[11]
    M[M_RATES + 2] = -odo[12]


@kernel
def _thrusts(u, f, rel, out):
    """Px4Mixer.output_to_thrust of each output (the relative thrusts unmix inverts); ``out`` (where numpy
    puts the inverse's product) cleared."""
    for i in range(rel.shape[0]):
        x = u[i]
        rel[i] = f * x * x + (1.0 - f) * x
    for i in range(out.shape[0]):
        out[i] = 0.0


@kernel
def _any(a):
    for i in range(a.shape[0]):
        if a[i]:
            return True
    return False


@kernel
def _actuator_setpoint(x, tab, sp):
    """Px4Mixer.reproducible of the unmixed demand x (roll, pitch, yaw, thrust; tab: the mixer's roll,
    pitch, yaw, thrust columns) and the setpoint clipped as _step_controller clips it, into sp."""
    r, p, y, t = x[0], x[1], x[2], x[3]
    eps = 1e-12
    ok = True
    if abs(r) > 1.0 + eps or abs(p) > 1.0 + eps or abs(y) > 1.0 + eps or not (-eps <= t <= 1.0 + eps):
        ok = False
    else:
        for i in range(tab.shape[1]):
            partial = r * tab[0, i] + p * tab[1, i] + t * tab[3, i]
            full = partial + y * tab[2, i]
            if not (-eps <= partial <= 1.0 + eps and -eps <= full <= 1.0 + eps):
                ok = False
                break
    sp[0] = -1.0 if r < -1.0 else 1.0 if r > 1.0 else r
    sp[1] = -1.0 if p < -1.0 else 1.0 if p > 1.0 else p
    sp[2] = -1.0 if y < -1.0 else 1.0 if y > 1.0 else y
    sp[3] = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
    return ok


@kernel
def _pack_setpoint(tx, rates, t, s0, s1, s2, s3, seq, sysid, compid, ts, tc, f4, u4):
    """SET_ACTUATOR_CONTROL_TARGET (or, ``rates``, SET_ATTITUDE_TARGET) as MavlinkConnection.send_fields
    frames it on an unsigned link, into tx; the frame's length, or -1 (a value float32 cannot hold: the
    caller packs it in Python, which refuses it)."""
    for x in (s0, s1, s2, s3):
        if math.isfinite(x) and not math.isfinite(np.float64(np.float32(x))):
            return -1
    pay = tx[HEADER_LEN:]  # packed in place
    if rates:
        # time_boot_ms I, q[4], body rates (3), thrust (f), target_system, target_component, type_mask (B)
        plen, msgid, extra = _LEN_SATT, _ID_SATT, _X_SATT
        put_uint(pay, 0, (t // 1000) & 0xFFFFFFFF, 4)
        put_f32(pay, 4, 1.0, f4, u4)
        put_f32(pay, 8, 0.0, f4, u4)
        put_f32(pay, 12, 0.0, f4, u4)
        put_f32(pay, 16, 0.0, f4, u4)
        put_f32(pay, 20, s0, f4, u4)
        put_f32(pay, 24, s1, f4, u4)
        put_f32(pay, 28, s2, f4, u4)
        put_f32(pay, 32, s3, f4, u4)
        pay[36] = ts
        pay[37] = tc
        pay[38] = _ATTITUDE_IGNORE
    else:
        # time_usec Q, controls[8] (f), group_mlx, target_system, target_component (B)
        plen, msgid, extra = _LEN_SACT, _ID_SACT, _X_SACT
        put_uint(pay, 0, t, 8)
        put_f32(pay, 8, s0, f4, u4)
        put_f32(pay, 12, s1, f4, u4)
        put_f32(pay, 16, s2, f4, u4)
        put_f32(pay, 20, s3, f4, u4)
        for k in range(24, 40):
            pay[k] = 0
        pay[40] = 0
        pay[41] = ts
        pay[42] = tc
    return frame_in_place(tx, 0, plen, msgid, extra, seq, sysid, compid)


@kernel
def _log_row(row, t_s, t_us, M, RF, U, u, sp, sat, tel, tel_idx, n_fixed):
    """_StepLog's row of one control step (the columns of _open_log)."""
    row[0] = t_s
    row[1] = t_us
    for k in range(3):
        row[2 + k] = M[M_POS + k]
        row[5 + k] = RF[R_POS + k]
        row[8 + k] = M[M_VEL + k]
        row[11 + k] = M[M_EUL + k]
        row[14 + k] = M[M_RATES + k]
        row[30 + k] = RF[R_VEL + k]
    for k in range(4):
        row[17 + k] = U[k]
        row[21 + k] = u[k] if k < u.shape[0] else np.nan
        row[25 + k] = sp[k]
    row[29] = 1.0 if _any(sat) else 0.0
    row[33] = RF[R_YAW]
    for k in range(tel_idx.shape[0]):
        row[n_fixed + k] = tel[tel_idx[k]]


@dataclass(frozen=True)
class OffboardConfig:
    """The companion's settings. Host-clock intervals in microseconds; vehicle-time ones in seconds, but
    the stream intervals asked of the autopilot (SET_MESSAGE_INTERVAL's microseconds)."""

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
    # ESC_STATUS and EXTENDED_SYS_STATE (the rotor speeds, the land detector) at this vehicle-time interval
    # [us]; 0: the control period. Faster than the autopilot's ODOMETRY they only add datagrams to read
    # (PX4 sends ODOMETRY every 8 ms in lockstep, whatever is asked: bridge.mock_run)
    state_interval_us: int = 0
    # after its own requests, ask the autopilot to stop the streams of PX4's onboard link it does not read
    # (_UNREAD_STREAMS: ~25 by default, the autopilot's work and every datagram's wake-up here)
    quiet_unread_streams: bool = True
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
        most = int(self.rotor_speed_max_age_s * 1e6)  # (rarer, the rotor speeds would expire between them)
        if not (isinstance(self.state_interval_us, int) and 0 <= self.state_interval_us <= most):
            raise ValueError(f"state_interval_us: expected microseconds from 0 to {most} (rotor_speed_max_age_s), "
                             f"found {self.state_interval_us!r}")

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


class _RxTables:
    """_scan_datagram's per-id tables for a dialect: what to do with a frame (_K_*), its CRC_EXTRA, its
    largest payload; and the names the parser counts frames under."""

    _cache: dict[tuple[int, int], "_RxTables"] = {}

    def __init__(self, mavlink_map: dict[int, Any]) -> None:
        size = min(max(mavlink_map) + 1, 1 << 16)  # larger ids: the parser's
        self.kinds = np.zeros(size, dtype=np.int8)
        self.extras = np.zeros(size, dtype=np.uint8)
        self.maxlens = np.zeros(size, dtype=np.int16)
        self.names: dict[int, str] = {}
        special = {m.MAVLINK_MSG_ID_ODOMETRY: _K_ODOMETRY, MAVLINK_MSG_ID_ESC_STATUS: _K_ESC,
                   m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _K_EXT_STATE}
        for msgid, cls in mavlink_map.items():
            if msgid >= size or msgid in _ACTED_ON:
                continue
            self.kinds[msgid] = special.get(msgid, _K_IGNORE)
            self.extras[msgid] = cls.crc_extra & 0xFF
            self.maxlens[msgid] = cls.unpacker.size
            self.names[msgid] = cls.msgname

    @classmethod
    def get(cls, conn: MavlinkConnection) -> "_RxTables":
        mp = conn.dialect.mavlink_map
        key = (id(mp), len(mp))
        t = cls._cache.get(key)
        if t is None:
            t = cls._cache[key] = cls(mp)
        return t


def _reference_kernel(reference: Any) -> tuple[np.ndarray | None, Callable | None]:
    """(packed reference, controllers.reference_kernel.reference_sample) when the kernel covers it."""
    if not JIT_ENABLED:
        return None, None
    try:
        from controllers.reference_kernel import pack_reference, reference_sample

        return pack_reference(reference), reference_sample
    except (ImportError, NotImplementedError, AttributeError, TypeError, ValueError):
        return None, None


_BLAS_ORDER_OK: dict[bytes, bool] = {}  # mixer inverse's bytes -> offboard_kernel.blas_order_matches


class _FusedStep:
    """What the fused flying step (bridge.mavlink.offboard_kernel.fused_step) works on: its state arrays
    and the companion's (measurement, reference, controller, log buffer), bound once per entry."""

    @classmethod
    def build(cls, comp: "OffboardCompanion") -> "_FusedStep | None":
        """For a lean companion whose every steady step the fused kernel covers: the actuators interface on
        a 4-output mixer, a compiled controller (controllers.compiled) of 4 rotors, the reference on its
        kernel, an unsigned link, and numpy's BLAS products in the order the kernel computes them."""
        from controllers.compiled import Compiled

        cfg, ctrl = comp.config, comp.controller
        if not (comp._lean and comp._filled_step and comp._ref_pack is not None and comp._mix_tab is not None
                and cfg.interface == "actuators" and comp._rx is not None and comp._conn.signing is None
                and type(ctrl) is Compiled and ctrl.n == 4 and len(comp._rotor) == 4):
            return None
        from controllers.outer_loop_kernel import outer_loop_step
        from controllers.px4_pid_kernel import px4_pid_step

        from . import offboard_kernel as k

        kind = {outer_loop_step: k.CTRL_OUTER, px4_pid_step: k.CTRL_PX4_PID}.get(ctrl._step)
        if kind is None:
            return None
        inv = comp._mixer._inverse
        if not (isinstance(inv, np.ndarray) and inv.shape == (4, 4) and inv.dtype == np.float64
                and inv.flags.c_contiguous):
            return None
        key = inv.tobytes()
        if key not in _BLAS_ORDER_OK:
            _BLAS_ORDER_OK[key] = k.blas_order_matches(inv)
        if not _BLAS_ORDER_OK[key]:
            return None
        return cls(comp, k, kind, inv)

    def __init__(self, comp: "OffboardCompanion", k: Any, kind: int, inv: np.ndarray) -> None:
        self.k, self.kind, self.inv = k, kind, inv
        self.config, self.controller, self.on_step = comp.config, comp.controller, comp.on_step
        self.I = np.zeros(k.I_SIZE, dtype=np.int64)
        self.W = np.zeros(k.W_SIZE)
        self.cnt = np.zeros(len(comp._rx.kinds), dtype=np.int64)  # frames taken per message id
        self.tx = np.zeros(64, dtype=np.uint8)
        self.log = None
        self.logbuf, self.tel_idx = np.zeros((1, 1)), np.zeros(0, dtype=np.intp)
        on_step = comp.on_step
        if on_step is not None:
            if not (type(on_step) is _StepLog and on_step.controller is comp.controller):
                raise _NotFused
            self.log = on_step.writer
            self.logbuf, self.tel_idx = self.log.buffer, on_step.tel_idx
        self.call: Callable[[bytes, int], int] | None = None
        self.bind(comp)
        self.call(b"", 0)  # compile (or load numba's cache of) the kernel now, not at the first flying step

    def bind(self, comp: "OffboardCompanion") -> None:
        """The kernel with every argument but the datagram (the controller's arrays: reset() packs new ones)."""
        import functools

        ctrl, rx = comp.controller, comp._rx
        # fused_step's arguments but the datagram, passed by address (offboard_kernel.fused_step_at): kept here
        self.arrays = (rx.kinds, rx.extras, rx.maxlens, comp._rx_F, comp._rx_V, comp._rx_T, comp._f4, comp._u4,
                       self.I, self.W, self.cnt, comp._rotor, comp._M, comp._R, ctrl.P, ctrl.S, ctrl._c, ctrl._tel,
                       ctrl.cmd.saturated, comp._ref_pack, self.inv, comp._mix_tab, self.tx, self.logbuf,
                       self.tel_idx)
        self.table = self.k.address_table(self.arrays)
        self.call = functools.partial(self.k.fused_step_at, self.table)


class _NotFused(Exception):
    """The companion's configuration is not one the fused step covers."""


class OffboardCompanion:
    """Sans-IO companion; see the module docstring."""

    def __init__(self, config: OffboardConfig, controller: Any, reference: Any, nominal: VehicleParams,
                 now_us: int = 0, on_step: Callable[[StepRecord], None] | None = None,
                 signing: SigningConfig | None = None, lean: bool = True) -> None:
        """``signing``: MAVLink 2 signing of the link (core.SigningConfig; the key stays out of ``config``,
        which is printed and stored): everything sent is signed, and only validly signed frames are taken
        (unsigned, wrongly signed, replayed: dropped, counted in ``conn.statistics``).

        ``lean`` (with numba): the per-step work on the kernels above (the hot datagram decoded by one,
        the measurement, reference, mixer inversion, setpoint frame and log row without Python per field;
        a compiled controller stepped on its own arrays). False: every datagram through the parser and
        pymavlink's message objects, the controller through ``step(meas, ref, t)``. The same bytes out
        and the same log either way (tests/test_offboard_lean.py)."""
        self.config = cfg = config
        self._lean = lean = bool(lean) and JIT_ENABLED
        self.controller, self.reference, self.nominal = controller, reference, nominal
        self.on_step = on_step
        self._fz: _FusedStep | None = None  # the fused flying step, while the companion is in it
        self._fused: _FusedStep | None = None
        self._conn = MavlinkConnection(cfg.system_id, cfg.component_id, signing=signing)
        self._stats = OffboardStatistics()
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
        # The measurement and the reference live in flat arrays (controllers.kernel_layout) that the
        # FrameMeasurement and FlatReference view: the compiled controller's own (controllers.compiled:
        # step_filled, no copies per step), or the companion's for any other controller.
        n_rot = af.n_rotors
        M, Rf = getattr(controller, "meas_array", None), getattr(controller, "ref_array", None)
        self._filled_step = (lean and hasattr(controller, "step_filled") and isinstance(M, np.ndarray)
                             and isinstance(Rf, np.ndarray) and M.shape == (MEAS_SIZE + n_rot,)
                             and Rf.shape == (REF_SIZE,) and M.dtype == Rf.dtype == np.float64)
        if not self._filled_step:
            M, Rf = np.zeros(MEAS_SIZE + n_rot), np.zeros(REF_SIZE)
        self._M, self._R = M, Rf
        self._meas = FrameMeasurement(position_m=M[M_POS:M_POS + 3], velocity_m_s=M[M_VEL:M_VEL + 3],
                                      euler_rad=M[M_EUL:M_EUL + 3], body_rates_rad_s=M[M_RATES:M_RATES + 3])
        self._ref = FlatReference(position_m=Rf[0:3], velocity_m_s=Rf[3:6], acceleration_m_s2=Rf[6:9],
                                  jerk_m_s3=Rf[9:12])
        self._ref_views = (self._ref.position_m, self._ref.velocity_m_s, self._ref.acceleration_m_s2,
                           self._ref.jerk_m_s3)
        # the reference on its kernel (controllers.reference_kernel), or None
        self._ref_pack, self._ref_sample = _reference_kernel(reference) if lean else (None, None)
        self._origin = np.asarray(cfg.initial_position_m, dtype=float)
        # the lean step's buffers (see the kernels above)
        self._qn, self._Rq = np.zeros(4), np.zeros((3, 3))
        self._v, self._vr = np.zeros(3), np.zeros(3)
        self._odo_in = np.zeros(_V_COLS)  # an ODOMETRY the parser decoded, in the kernel's columns
        self._f4 = np.zeros(1, dtype=np.float32)
        self._u4 = self._f4.view(np.uint32)
        self._tx = np.zeros(64, dtype=np.uint8)
        self._sp = np.zeros(4)
        self._rel, self._unmixed = np.zeros(4), np.zeros(4)
        self._mix_tab = None
        if lean and self._mixer is not None and self._mixer.n == 4 == n_rot:
            mx = self._mixer
            self._mix_tab = np.array([mx._roll, mx._pitch, mx._yaw, mx._thr], dtype=float)
        self._rx = _RxTables.get(self.conn) if (lean and signing is None) else None
        self._rx_F = np.zeros((_MAX_FRAMES, 6), dtype=np.int64)
        self._rx_V = np.zeros((_MAX_FRAMES, _V_COLS))
        self._rx_T = np.zeros(_MAX_FRAMES, dtype=np.uint64)
        if JIT_ENABLED:
            self._warm_up()
        self._next_hb_us = now_us
        self._next_ts_us = now_us
        self._ts_sent: dict[int, int] = {}  # ts1 [ns] -> host send time [us]
        self._now_us = now_us
        self._cmd_queue: list[Any] = []  # COMMAND_LONGs waiting for an ODOMETRY's answer to ride on
        self._stray_acks = 0  # ACKs still to come for untracked SET_MESSAGE_INTERVALs (_quiet_unread_streams)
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
        try:
            self._fused = _FusedStep.build(self) if lean else None
        except _NotFused:
            self._fused = None

    # ------------------------------------------------------------------ state
    def _reset_flight(self) -> None:
        self._prestream_t0: int | None = None
        self._t0_us: int | None = None  # vehicle time of t = 0 of the reference
        self._last_control_t: int | None = None
        self._last_setpoint: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        self._last_cmd: ActuatorCommand | None = None
        self._arm_tries = 0
        self._config_unanswered = 0  # interval requests of the configuration that went unanswered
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
        fz = self._fz
        return int(fz.I[fz.k.I_LAST_ODOM]) if fz is not None else self._last_odom_t

    @property
    def conn(self) -> MavlinkConnection:
        """The MAVLink link (its statistics with the fused step's counters folded in)."""
        if self._fz is not None:
            self._fused_leave()
        return self._conn

    @property
    def statistics(self) -> OffboardStatistics:
        """The companion's counters (with the fused step's folded in)."""
        if self._fz is not None:
            self._fused_leave()
        return self._stats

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
        t = self._timer_base()
        if self._hb_last_us is not None and self.phase not in ("wait_heartbeat", "link_lost", "done", "aborted"):
            t = min(t, self._hb_last_us + self.config.heartbeat_timeout_us)
        return t

    def _timer_base(self) -> int:
        """get_timer but for the link timeout: what only timers and the Python path change."""
        t = self._next_hb_us
        if self._cmd_queue:
            t = min(t, self._cmd_queued_us + self.config.command_flush_us)
        if self._target is not None and self.config.timesync_interval_us:
            t = min(t, self._next_ts_us)
        for c in self._commands.values():
            t = min(t, c.deadline_us)
        return t

    def handle_timer(self, now_us: int) -> None:
        if self._fz is not None:
            self._fused_leave()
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
        fz = self._fz
        if fz is not None:
            # the fused flying step (offboard_kernel): one compiled call, or 0 and the Python path below
            r = fz.call(data, len(data))
            if r:
                self._hb_last_us = now_us
                logged = r < 0
                if logged:
                    r = -r
                self._out.append(fz.tx[:r].tobytes())  # the setpoint first, as the Python path queues it
                if logged:
                    self._fused_commit_row()
                return
            self._fused_leave()
        self._receive_data(data, now_us)
        if self._fused is not None and self.phase in ("flying", "prestream", "landing"):
            self._fused_enter()

    def _receive_data(self, data: bytes, now_us: int) -> None:
        rx = self._rx
        if rx is not None and len(data) >= 12 and data[0] == 0xFD and not self.conn.pending_bytes:
            F = self._rx_F
            k = _scan_datagram(data, len(data), rx.kinds, rx.extras, rx.maxlens, F, self._rx_V, self._rx_T,
                               self._f4, self._u4)
            if k > 0:
                self._take_frames(F[:k].tolist(), now_us)
                return
        # anything else: the parser (malformed input dropped and counted there)
        self.conn.receive_data(data)
        for msg in self.conn.events():
            self._on_message(msg, now_us)

    def _take_frames(self, frames: list[list[int]], now_us: int) -> None:
        """The frames _scan_datagram decoded: counted as the parser counts them, then taken in order as
        _on_message takes them."""
        account, names = self.conn.account_frame, self._rx.names
        for msgid, seq, sysid, compid, size, _kind in frames:
            account(size, seq, sysid, compid, names[msgid])
        V, T = self._rx_V, self._rx_T
        for j, (_msgid, _seq, sysid, compid, _size, kind) in enumerate(frames):
            if self._target is None or (sysid, compid) != self._target:
                continue
            if self._hb_last_us is not None and self.phase != "link_lost":
                self._hb_last_us = now_us
            if kind == _K_ODOMETRY:
                self._on_odometry(V[j], int(T[j]), now_us)
            elif kind == _K_ESC:
                if V[j, _V_ESC_INDEX] == 0.0:
                    r = self._rotor
                    n = min(len(r), 4)
                    r[:n] = V[j, :n]
                    self._rotor_t = int(T[j])
            elif kind == _K_EXT_STATE:
                self._on_landed_state(int(V[j, 0]))

    def _warm_up(self) -> None:
        """Compile (or load numba's cache of) the lean step's kernels now, not at the first ODOMETRY."""
        V = np.zeros((1, _V_COLS))
        V[0, 3] = 1.0
        _scan_datagram(b"", 0, np.zeros(1, dtype=np.int8), np.zeros(1, dtype=np.uint8), np.zeros(1, dtype=np.int16),
                       self._rx_F, self._rx_V, self._rx_T, self._f4, self._u4)
        qn, R, v, q = np.zeros(4), np.zeros((3, 3)), np.zeros(3), np.zeros(4)
        _odometry_rotation(V[0], 1.0, qn, R, v, np.zeros(3))
        _odometry_measure(V[0], qn, v, np.zeros(3), np.zeros(MEAS_SIZE + 4), q)
        _thrusts(np.zeros(4), 0.0, np.zeros(4), np.zeros(4))
        _actuator_setpoint(np.zeros(4), np.zeros((4, 4)), np.zeros(4))
        _any(np.zeros(4, dtype=bool))
        tx = np.zeros(64, dtype=np.uint8)
        for rates in (False, True):
            _pack_setpoint(tx, rates, 0, 0.0, 0.0, 0.0, 0.0, 0, 1, 191, 1, 1, self._f4, self._u4)
        if self._ref_pack is not None:
            self._ref_sample(self._ref_pack, 0.0, np.zeros(REF_SIZE))

    def _fused_enter(self) -> None:
        """Enter the fused step (offboard_kernel) if the companion is where it covers every step: flying,
        or answering with neutral setpoints (the prestream, the autopilot's landing), the state it reads
        copied into its arrays. Left again (_fused_leave) before anything else reads or changes that
        state: a datagram it does not take, a timer, the statistics or the link."""
        fu = self._fused
        ref, views = self._ref, self._ref_views
        sp = self._last_setpoint
        if (fu is None or self._target is None or self._hb_last_us is None or self._hb_vehicle_t is None
                or self._cmd_queue or self._conn.pending_bytes or self._conn.signing is not None
                or self.config is not fu.config or self.controller is not fu.controller
                or self.on_step is not fu.on_step
                or not (ref.position_m is views[0] and ref.velocity_m_s is views[1]
                        and ref.acceleration_m_s2 is views[2] and ref.jerk_m_s3 is views[3])
                or len(sp) != 4 or not all(-1.0 <= x <= 1.0 for x in sp)
                or (fu.log is not None and (fu.log.closed or not 0 <= fu.log.n_buffered < len(fu.logbuf)))
                or self._origin.shape != (3,)):
            return  # (the kernel fills row n_buffered of the log's buffer: it must be one)
        k, ph = fu.k, self.phase
        if ph == "flying" and self._t0_us is not None:
            mode = k.MODE_FLYING
        elif ph == "prestream" and self._prestream_t0 is not None:
            mode = k.MODE_PRESTREAM
        elif (ph == "landing" and not self._land_self and not self._ground_seen
              and (self._land_accepted or self.autopilot_mode[0] != _PX4_MAIN_OFFBOARD or not self._ap_armed)):
            mode = k.MODE_LANDING
        else:
            return
        t0 = self._t0_us if mode == k.MODE_FLYING else 0
        end = self._prestream_t0 + int(self.config.prestream_s * 1e6) if mode == k.MODE_PRESTREAM else 0
        times = (t0, end, self._hb_vehicle_t, self._last_odom_t, self._last_control_t, self._rotor_t)
        if any(t is not None and not 0 <= t < 1 << 53 for t in times):
            return
        cfg, st, cs, conn = self.config, self._stats, self._conn.statistics, self._conn
        ctrl = self.controller
        I, W = fu.I, fu.W
        I[:] = 0
        I[k.I_TS], I[k.I_TC] = self._target
        I[k.I_LAST_SEQ] = conn._last_seq.get(self._target, -1)
        none = -1
        I[k.I_LAST_ODOM] = none if self._last_odom_t is None else self._last_odom_t
        I[k.I_HB_VEH], I[k.I_HB_IV] = self._hb_vehicle_t, cfg.heartbeat_vehicle_interval_us
        I[k.I_MODE], I[k.I_T0], I[k.I_PRESTREAM_END] = mode, t0, end
        I[k.I_LAST_CTRL] = none if self._last_control_t is None else self._last_control_t
        period = cfg.control_period_us
        I[k.I_PERIOD_MIN] = period - period // 10
        I[k.I_ROTOR_T] = none if self._rotor_t is None else self._rotor_t
        I[k.I_LANDED] = none if self._landed_state is None else self._landed_state
        (I[k.I_ODOM_IN], I[k.I_ODOM_FIRST], I[k.I_ODOM_LAST], I[k.I_ODOM_IVMAX], I[k.I_CTRL_STEPS],
         I[k.I_SAT_STEPS], I[k.I_UNREPRO], I[k.I_SP_SENT]) = (
            st.odometry_in, st.odometry_first_us, st.odometry_last_us, st.odometry_interval_max_us,
            st.control_steps, st.saturated_steps, st.unreproducible, st.setpoints_sent)
        (I[k.I_FRAMES_IN], I[k.I_BYTES_IN], I[k.I_CAND], I[k.I_CRC_BYTES], I[k.I_DROPS], I[k.I_FRAMES_OUT],
         I[k.I_BYTES_OUT]) = (cs.frames_in, cs.bytes_in, cs.candidates, cs.crc_bytes, cs.drops, cs.frames_out,
                              cs.bytes_out)
        mav = conn.mav
        I[k.I_SEQ], I[k.I_SYSID], I[k.I_COMPID] = mav.seq, mav.srcSystem, mav.srcComponent
        if fu.log is not None:
            I[k.I_LOG_N], I[k.I_LOG_CAP], I[k.I_N_FIXED] = fu.log.n_buffered, len(fu.logbuf), self.on_step.n_fixed
        I[k.I_USE_ROTOR] = 1 if cfg.use_rotor_speeds else 0
        I[k.I_CTRL_KIND] = fu.kind
        iu, iU, _iw, isat = ctrl._at
        I[k.I_IU], I[k.I_IUU], I[k.I_ISAT] = iu, iU, isat
        W[:] = 0.0
        W[k.W_ORIGIN:k.W_ORIGIN + 3] = self._origin
        W[k.W_ROTOR_AGE] = cfg.rotor_speed_max_age_s * 1e6
        W[k.W_DURATION] = cfg.duration_s
        W[k.W_THR_F] = float(self._mixer.thrust_model_factor)
        W[k.W_SP:k.W_SP + 4] = sp
        self._fz_ctrl_steps = st.control_steps
        a = fu.arrays
        if a[11] is not self._rotor or a[14] is not ctrl.P or a[15] is not ctrl.S:
            fu.bind(self)  # a new flight: reset() packed new controller state, and new rotor speeds
        self._fz = fu

    def _fused_commit_row(self) -> None:
        """The log row the fused step filled, into the log (after its setpoint went out, as the Python path
        orders them); a failed commit (a full disk, a closed log) leaves the fused step, whose row count is
        then not the log's."""
        try:
            self._fz.log.commit_row()
        except BaseException:
            self._fused_leave()
            raise

    def _fused_leave(self) -> None:
        """Fold the fused steps' counters and state back into the companion, its statistics and its link."""
        fu = self._fz
        self._fz = None
        k = fu.k
        L = fu.I.tolist()
        if L[k.I_STEPS] == 0:
            return
        st, conn = self._stats, self._conn
        cs = conn.statistics
        (st.odometry_in, st.odometry_first_us, st.odometry_last_us, st.odometry_interval_max_us, st.control_steps,
         st.saturated_steps, st.unreproducible, st.setpoints_sent) = (
            L[k.I_ODOM_IN], L[k.I_ODOM_FIRST], L[k.I_ODOM_LAST], L[k.I_ODOM_IVMAX], L[k.I_CTRL_STEPS],
            L[k.I_SAT_STEPS], L[k.I_UNREPRO], L[k.I_SP_SENT])
        (cs.frames_in, cs.bytes_in, cs.candidates, cs.crc_bytes, cs.drops, cs.frames_out, cs.bytes_out) = (
            L[k.I_FRAMES_IN], L[k.I_BYTES_IN], L[k.I_CAND], L[k.I_CRC_BYTES], L[k.I_DROPS], L[k.I_FRAMES_OUT],
            L[k.I_BYTES_OUT])
        mi, names, cnt = cs.messages_in, self._rx.names, fu.cnt
        for i in np.flatnonzero(cnt).tolist():
            mi[names[i]] = mi.get(names[i], 0) + int(cnt[i])
        cnt[:] = 0
        if L[k.I_SP_COUNT]:
            mo, name = cs.messages_out, _SET_ACTUATOR_CONTROL_TARGET.msgname
            mo[name] = mo.get(name, 0) + L[k.I_SP_COUNT]
        conn._last_seq[self._target] = L[k.I_LAST_SEQ]
        conn.mav.seq = L[k.I_SEQ]
        self._last_odom_t = L[k.I_LAST_ODOM]
        self._last_control_t = None if L[k.I_LAST_CTRL] < 0 else L[k.I_LAST_CTRL]
        self._rotor_t = None if L[k.I_ROTOR_T] < 0 else L[k.I_ROTOR_T]
        self._landed_state = None if L[k.I_LANDED] < 0 else L[k.I_LANDED]
        W = fu.W
        self._last_setpoint = tuple(W[k.W_SP:k.W_SP + 4].tolist())
        self._q[:] = W[k.W_Q:k.W_Q + 4]
        mm, M = self._meas, self._M
        mm.rotor_speed_rad_s = M[M_ROTOR:M_ROTOR + len(self._rotor)].copy() if L[k.I_HAS_ROTOR_MEAS] else None
        mm.landed = bool(L[k.I_LANDED_MEAS])
        if L[k.I_CTRL_STEPS] != self._fz_ctrl_steps:
            self._last_cmd = self.controller.cmd
            ref = self._ref
            ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acceleration_rad_s2 = self._R[R_YAW:R_YAW_ACC + 1].tolist()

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
        if int(msg.command) == m.MAV_CMD_SET_MESSAGE_INTERVAL and self._stray_acks > 0:
            # the answers to _quiet_unread_streams' requests come first, in order: not a tracked request's
            self._stray_acks -= 1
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
            self._on_odometry(self._odometry_values(msg), int(msg.time_usec), now_us)
        elif mid == m.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_ack(msg, now_us)
        elif mid == MAVLINK_MSG_ID_ESC_STATUS:
            if msg.index == 0:
                n = len(self._rotor)
                for k in range(min(n, 4)):
                    self._rotor[k] = units.rpm_to_rad_s(float(msg.rpm[k]))
                self._rotor_t = int(msg.time_usec)
        elif mid == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._on_landed_state(int(msg.landed_state))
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

    def _on_landed_state(self, state: int) -> None:
        self._landed_state = state
        if self.phase == "landing" and state == m.MAV_LANDED_STATE_ON_GROUND:
            self._ground_seen = True  # reported on the ground since the landing began

    def _odometry_values(self, msg: Any) -> np.ndarray:
        """A decoded ODOMETRY's fields in _scan_datagram's columns (V)."""
        o = self._odo_in
        vals = (msg.x, msg.y, msg.z, *msg.q, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        finite = True
        for v in vals:
            if not _isfinite(v):
                finite = False
        o[:13] = vals
        o[_V_CHILD] = msg.child_frame_id
        o[_V_FINITE] = 1.0 if finite else 0.0
        return o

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
        # EXTENDED_SYS_STATE as often as ESC_STATUS: the autopilot's land detector is the controller's
        # "landed" input (its ground hold)
        iv_state = float(cfg.state_interval_us or cfg.control_period_us)
        wanted = [(m.MAVLINK_MSG_ID_ODOMETRY, iv, True), (m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, iv_state, False),
                  (m.MAVLINK_MSG_ID_SYS_STATUS, 500_000.0, False)]
        if cfg.use_rotor_speeds:
            wanted.insert(1, (MAVLINK_MSG_ID_ESC_STATUS, iv_state, False))
        if cfg.home is not None:
            wanted.append((m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0.0, False))  # asked once (REQUEST_MESSAGE)
        self._config_left = [w for w in wanted]
        self._config_unanswered = 0
        self._stray_acks = 0  # (at a restart: the autopilot before it answers none of them)
        self._next_interval(now_us)

    def _quiet_unread_streams(self) -> None:
        """SET_MESSAGE_INTERVAL -1 (off) for each of _UNREAD_STREAMS (ESC_STATUS too when not asked for),
        queued together: a best effort, unacknowledged (an ACK names only the command, and none of them
        matters to the flight), sent with the next answer, so a lockstep run stays deterministic."""
        ids = list(_UNREAD_STREAMS) + ([] if self.config.use_rotor_speeds else [MAVLINK_MSG_ID_ESC_STATUS])
        for i in ids:
            self._send_command(m.MAV_CMD_SET_MESSAGE_INTERVAL, (float(i), -1.0), queue=True)
        # their ACKs, skipped: one lost on the link only makes a later tracked request's ACK look lost (it
        # is retried)
        self._stray_acks += len(ids)

    def _next_interval(self, now_us: int) -> None:
        # one SET_MESSAGE_INTERVAL at a time: the ACK carries only the command id
        if not self._config_left:
            if self.config.quiet_unread_streams:
                self._quiet_unread_streams()
            self.phase = "wait_ready"
            return
        msg_id, iv, required = self._config_left[0]

        def done(result: int | None, msg_id: int = msg_id, required: bool = required) -> None:
            if result is None and required and self._config_unanswered < self.config.attempts:
                # unanswered (every try or its ACK lost: a bursty link), not refused: still on the
                # ground, so the request starts over, ``attempts`` times, before the companion gives up
                self._config_unanswered += 1
                self._report(now_us, f"message {msg_id}: interval request unanswered; asking again")
                if self.phase == "configure":
                    self._next_interval(now_us)
                return
            if result != m.MAV_RESULT_ACCEPTED:
                if required:
                    self._abort(now_us, f"autopilot refused message {msg_id} (result {result})" if result is not None
                                else f"autopilot never answered the interval request for message {msg_id} "
                                     f"({1 + self._config_unanswered} rounds)", disarm=False)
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

    def _on_odometry(self, odo: np.ndarray, t: int, now_us: int) -> None:
        """One ODOMETRY (``odo``: its fields in _scan_datagram's columns, ``t`` its time_usec)."""
        st = self.statistics
        st.odometry_in += 1
        if st.odometry_first_us < 0:
            st.odometry_first_us = t
        elif st.odometry_last_us >= 0 and t > st.odometry_last_us:
            st.odometry_interval_max_us = max(st.odometry_interval_max_us, t - st.odometry_last_us)
        st.odometry_last_us = t
        if self._last_odom_t is not None and t < self._last_odom_t - 1_000_000:
            self._report(now_us, "autopilot clock jumped back: restarted")
            self._on_restart(now_us)
        self._last_odom_t = t
        ok = self._fill_measurement(odo, t)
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
                self._sample_reference(t_ref)
                self._step_controller(t, t_ref)
            return
        if self.phase == "flying":
            if ok:
                self._control(t, now_us)
            else:
                self._send_setpoint(t, self._last_setpoint)  # keep the echo; hold the last command
            return
        if self.phase == "landing":
            self._landing_step(t, now_us)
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
        self._cmd_queue.clear()  # (what the autopilot before the restart was to get: a new one gets anew)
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
    def _fill_measurement(self, odo: np.ndarray, t: int) -> bool:
        """ODOMETRY (pose local NED, twist in child frame; ``odo`` in _scan_datagram's columns) ->
        internal-frame measurement (in self._M, which self._meas views); False if unusable."""
        if odo[_V_FINITE] == 0.0:
            return False
        qv = odo[3:7]
        n = math.sqrt(qv.dot(qv))  # np.linalg.norm(q): the same dot (BLAS) and square root
        if not (0.5 < n < 1.5):
            return False
        qn, v = self._qn, self._v
        _odometry_rotation(odo, n, qn, self._Rq, v, self._vr)  # q / |q|, quat_to_rotation(q), the twist
        if odo[_V_CHILD] == m.MAV_FRAME_BODY_FRD:
            v = np.matmul(self._Rq, v, out=self._vr)  # twist in body FRD (PX4 v1.13) -> NED: R @ v, as numpy does it
        # NED -> ENU and FRD -> FLU: exact permutations and sign changes; the attitude's Euler angles
        _odometry_measure(odo, qn, v, self._origin, self._M, self._q)
        mm, M = self._meas, self._M
        fresh = (self._rotor_t is not None and abs(t - self._rotor_t) <= self.config.rotor_speed_max_age_s * 1e6)
        if fresh and self.config.use_rotor_speeds:
            rot = mm.rotor_speed_rad_s = self._rotor.copy()
            M[M_HAS_ROTOR] = 1.0  # as controllers.outer_loop_kernel.fill_meas
            M[M_ROTOR:M_ROTOR + len(rot)] = rot
        else:
            mm.rotor_speed_rad_s = None
            M[M_HAS_ROTOR] = 0.0
        landed = mm.landed = self._landed_state == m.MAV_LANDED_STATE_ON_GROUND  # the autopilot's land detector
        M[M_LANDED] = 1.0 if landed else 0.0
        return True

    def _send_neutral(self, t: int) -> None:
        self._send_setpoint(t, (0.0, 0.0, 0.0, 0.0))

    def _send_setpoint(self, t: int, sp: tuple[float, ...]) -> None:
        if self._cmd_queue:
            self._flush_commands()
        ts, tc = self._target if self._target is not None else (1, 1)
        rates = self.config.interface != "actuators"
        conn = self.conn
        if self._lean and conn.signing is None and 0 <= t < 1 << 63:
            # framed by a kernel: send_fields' bytes (tests/test_offboard_lean.py), its accounting below
            mav = conn.mav
            size = _pack_setpoint(self._tx, rates, t, float(sp[0]), float(sp[1]), float(sp[2]), float(sp[3]),
                                  mav.seq, mav.srcSystem, mav.srcComponent, ts, tc, self._f4, self._u4)
            if size > 0:
                self._out.append(self._tx[:size].tobytes())
                mav.seq = (mav.seq + 1) & 0xFF
                cs = conn.statistics
                cs.frames_out += 1
                cs.bytes_out += size
                name = _SET_ATTITUDE_TARGET.msgname if rates else _SET_ACTUATOR_CONTROL_TARGET.msgname
                mo = cs.messages_out
                mo[name] = mo.get(name, 0) + 1
                self._last_setpoint = tuple(sp)
                self.statistics.setpoints_sent += 1
                return
        if not rates:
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

    def _control(self, t: int, now_us: int) -> None:
        if self._t0_us is None:
            self._t0_us = t
        t_ref_s = (t - self._t0_us) * 1e-6
        if t_ref_s >= self.config.duration_s:
            # the log's last row, as an in-process log ends: the state at t = duration and the command the
            # controller would give there, not sent (the autopilot lands from this step; our own landing
            # flies the controller on, so there the row keeps the previous command)
            self._sample_reference(t_ref_s)
            cmd = self._last_cmd
            if self.config.land == "autopilot" or cmd is None:
                cmd = self._controller_step(t_ref_s)
            if self.on_step is not None:
                self.on_step(StepRecord(t_ref_s, t, self._meas, self._ref, cmd, self._last_setpoint))
            self._begin_landing(t, now_us)
            self._landing_step(t, now_us)
            return
        self._sample_reference(t_ref_s)
        self._step_controller(t, t_ref_s)

    def _sample_reference(self, t_ref_s: float) -> None:
        """``reference.sample(t_ref_s, self._ref)``, on the reference kernel when there is one."""
        if self._ref_pack is None or self._ref.position_m is not self._ref_views[0]:
            self.reference.sample(t_ref_s, self._ref)
            return
        R = self._R
        self._ref_sample(self._ref_pack, t_ref_s, R)  # the arrays of self._ref are views into R
        ref = self._ref
        ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acceleration_rad_s2 = R[R_YAW:R_YAW_ACC + 1].tolist()

    def _controller_step(self, t_ref_s: float) -> ActuatorCommand:
        """``controller.step(self._meas, self._ref, t_ref_s)``; a compiled one steps on the arrays it reads
        (self._M, self._R: already the measurement, and the reference once its scalars are in)."""
        if not self._filled_step:
            return self.controller.step(self._meas, self._ref, t_ref_s)
        ref, R, views = self._ref, self._R, self._ref_views
        if not (ref.position_m is views[0] and ref.velocity_m_s is views[1] and ref.acceleration_m_s2 is views[2]
                and ref.jerk_m_s3 is views[3]):
            return self.controller.step(self._meas, self._ref, t_ref_s)  # someone replaced an array: copy it in
        R[R_YAW], R[R_YAW_RATE], R[R_YAW_ACC] = ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acceleration_rad_s2
        return self.controller.step_filled(t_ref_s)

    def _step_controller(self, t: int, t_ref_s: float, log: bool = True) -> None:
        """One controller step at vehicle time t (or, between control ticks, the last setpoint again)."""
        period = self.config.control_period_us
        if self._last_control_t is not None and t - self._last_control_t < period - period // 10:
            self._send_setpoint(t, self._last_setpoint)  # answer every ODOMETRY (the lockstep echo)
            return
        self._last_control_t = t
        st = self.statistics
        cmd = self._controller_step(t_ref_s)
        self._last_cmd = cmd
        st.control_steps += 1
        sat = cmd.saturated
        if (_any(sat) if self._lean and isinstance(sat, np.ndarray) and sat.dtype == np.bool_
                else bool(np.any(sat))):
            st.saturated_steps += 1
        if self.config.interface == "actuators":
            u = cmd.u
            if (self._mix_tab is not None and isinstance(u, np.ndarray) and u.shape == (4,)
                    and u.dtype == np.float64):
                # Px4Mixer.reproducible and unmix: the thrust model, the inverse's product (numpy, as
                # unmix does it), the checks and the clip on floats
                mx, x = self._mixer, self._unmixed
                _thrusts(u, float(mx.thrust_model_factor), self._rel, x)
                np.matmul(mx._inverse, self._rel, out=x)
                if not _actuator_setpoint(x, self._mix_tab, self._sp):
                    st.unreproducible += 1
                sp = tuple(self._sp.tolist())
            else:
                u = np.asarray(u, dtype=float)[:4]
                if not self._mixer.reproducible(u):
                    st.unreproducible += 1
                r, p, y, thr = self._mixer.unmix(u)
                sp = (_clip(r, -1.0, 1.0), _clip(p, -1.0, 1.0), _clip(y, -1.0, 1.0), _clip(thr, 0.0, 1.0))
        else:
            sp = self._rates_setpoint(cmd)
        self._send_setpoint(t, sp)
        if log and self.on_step is not None:
            on_step = self.on_step
            if (type(on_step) is _StepLog and on_step.controller is self.controller and self._filled_step
                    and 0 <= t < 1 << 63 and len(sp) == 4):
                on_step.write_arrays(t_ref_s, t, self._M, self._R, cmd, sp)
            else:
                on_step(StepRecord(t_ref_s, t, self._meas, self._ref, cmd, sp))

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

    def _landing_step(self, t: int, now_us: int) -> None:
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
            self._sample_reference(t_ref)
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
    rx = _Receiver(sock)
    peer: tuple[str, int] | None = None
    shown = 0
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    monotonic_ns = time.monotonic_ns
    recv, send = rx.recv, rx.send

    try:
        while not stop() and not core.done:
            if t_end is not None and time.monotonic() > t_end:
                say("timeout")
                break
            if core._fz is not None and peer is not None and gate_sock is None and rx._blocking:
                _serve_fused(core, rx, peer, stop, t_end)
                continue
            timer = core.get_timer()
            n = monotonic_ns() // 1000
            # one datagram, waiting at most until the next timer (50 ms at most: stop() is looked at)
            got = recv(_MAX_WAIT_US if timer is None else min(_MAX_WAIT_US, timer - n))
            if got is not None:
                data, addr = got
                if peer is not None and addr != peer:
                    core.statistics.foreign_datagrams += 1  # not our autopilot: neither read nor answered
                else:
                    had_target = core.target is not None
                    core.receive_data(data, monotonic_ns() // 1000)
                    if peer is None and core.target is not None and not had_target:
                        peer = addr  # the address the autopilot's first heartbeat came from, from now on
                    out = core.data_to_send()
                    if peer is not None:  # nothing is answered before an autopilot is found
                        if out:
                            send(out, peer)
                        answered = core.last_odometry_us if gate_sock is not None else None
                        if answered is not None and answered != gate_sent:
                            gate_sent = answered
                            try:
                                gate_sock.sendto(int(answered).to_bytes(8, "little", signed=True), gate)
                            except OSError:
                                pass
            # the timers, once the one known before the datagram is due (what the datagram changed is later)
            if timer is not None and monotonic_ns() // 1000 >= timer:
                n = monotonic_ns() // 1000
                timer = core.get_timer()
                if timer is not None and n >= timer:
                    core.handle_timer(n)
                out = core.data_to_send()
                if out and peer is not None:
                    send(out, peer)
            if shown < len(core.reports):
                while shown < len(core.reports):
                    say(core.reports[shown][1])
                    shown += 1
        # a last flush (e.g. a disarm command)
        out = core.data_to_send()
        if out and peer is not None:
            send(out, peer)
        while shown < len(core.reports):
            say(core.reports[shown][1])
            shown += 1
    finally:
        sock.close()
        if gate_sock is not None:
            gate_sock.close()
    return core.phase


def _serve_fused(core: OffboardCompanion, rx: "_Receiver", peer: tuple[str, int], stop: Callable[[], bool],
                 t_end: float | None) -> None:
    """serve_offboard's loop while the companion is in its fused step (OffboardCompanion._fused_enter):
    the same waits, datagrams and timers, without the general loop's calls per datagram (the fused step
    inline, its setpoint sent as is; stop() and the timeout looked at every 32 datagrams or wait). Returns
    once the companion has left the fused step, a timer has fired, or on a wait without a datagram."""
    fz = core._fz
    sock, poll = rx.sock, rx._poll.poll
    recvfrom, sendto = sock.recvfrom, sock.sendto
    call, tx = fz.call, fz.tx
    base = core._timer_base()  # the link timeout apart, the next timer changes only outside the fused step
    link_us = core.config.heartbeat_timeout_us
    monotonic_ns = time.monotonic_ns
    k = 0
    while core._fz is fz:
        k += 1
        if not k & 31 and (stop() or (t_end is not None and time.monotonic() > t_end)):
            return
        timer = base if base < core._hb_last_us + link_us else core._hb_last_us + link_us
        wait_us = min(_MAX_WAIT_US, timer - monotonic_ns() // 1000)
        try:  # _Receiver.recv
            if wait_us >= _LONG_WAIT_US:
                data, addr = recvfrom(65536)
            else:
                if wait_us > 0 and not poll((wait_us + 999) // 1000):
                    data = None
                else:
                    data, addr = recvfrom(65536, _DONTWAIT)
        except OSError:  # BlockingIOError, InterruptedError, TimeoutError: no datagram
            data = None
        general = True
        if data is None:
            pass
        elif addr != peer:
            core.statistics.foreign_datagrams += 1  # not our autopilot: neither read nor answered
        else:
            now = monotonic_ns() // 1000
            r = call(data, len(data))
            if r:  # OffboardCompanion.receive_data's fused branch
                general = False
                core._hb_last_us = now
                logged = r < 0
                if logged:
                    r = -r
                try:
                    sendto(tx[:r].tobytes(), _DONTWAIT, peer)
                except OSError:
                    pass
                if logged:
                    core._fused_commit_row()
            else:
                core._fused_leave()
                core.receive_data(data, now)  # the Python path
                out = core.data_to_send()
                if out:
                    rx.send(out, peer)
        # the timers, once the one known before the datagram is due (as serve_offboard)
        if monotonic_ns() // 1000 >= timer:
            n = monotonic_ns() // 1000
            timer = core.get_timer()
            if timer is not None and n >= timer:
                core.handle_timer(n)
            out = core.data_to_send()
            if out:
                rx.send(out, peer)
            return
        if general:
            return  # no datagram, a foreign one, or the Python path's: the general loop from here


_MAX_WAIT_US = 50_000
_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
_TIMEVAL = struct.Struct("@ll")  # struct timeval (Linux, BSD)
_RCVTIMEO_US = 10_000  # the blocking receive's bound; the kernel rounds it up to its ticks (up to ~20 ms seen)
_LONG_WAIT_US = 40_000  # waits at least this long block in recvfrom alone: it returns before the wait is over


class _Receiver:
    """One datagram per call, waiting at most ``wait_us``: in one system call when the wait is long (the
    steady state: the next timer is a second away and datagrams come every control period), a blocking
    ``recvfrom`` whose SO_RCVTIMEO (coarse: the kernel's ticks) returns well before the wait is over;
    with a timer near, ``poll`` for the wait (ms, rounded up, as the selector did) and a non-blocking
    ``recvfrom``. Elsewhere the socket's own timeout. Sends never block (a full buffer drops the datagram,
    as before)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._poll = select.poll() if hasattr(select, "poll") else None
        self._blocking = False
        if _DONTWAIT and hasattr(socket, "SO_RCVTIMEO") and self._poll is not None:
            try:
                sock.setblocking(True)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _TIMEVAL.pack(0, _RCVTIMEO_US))
                self._blocking = True
            except (OSError, struct.error):
                pass
        if self._blocking:
            self._poll.register(sock, select.POLLIN)
        else:
            sock.setblocking(False)

    def recv(self, wait_us: int) -> tuple[bytes, Any] | None:
        sock = self.sock
        try:
            if self._blocking:
                if wait_us >= _LONG_WAIT_US:
                    return sock.recvfrom(65536)
                if wait_us > 0 and not self._poll.poll((wait_us + 999) // 1000):
                    return None
                return sock.recvfrom(65536, _DONTWAIT)
            sock.settimeout(max(0.0, wait_us * 1e-6))
            return sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return None
        except OSError:
            return None

    def send(self, data: bytes, peer: tuple[str, int]) -> None:
        try:
            if self._blocking:
                self.sock.sendto(data, _DONTWAIT, peer)
            else:
                self.sock.sendto(data, peer)
        except OSError:
            pass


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
    p.add_argument("--state-interval-us", type=int, default=0, metavar="US",
                   help="ask ESC_STATUS and EXTENDED_SYS_STATE at this interval (default 0: the control period; "
                        "quadlink run --mode px4 passes PX4's 8 ms ODOMETRY period)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a scenario value (repeatable)")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="give up after S wall seconds")
    p.add_argument("--ready-file", default=None, metavar="PATH",
                   help="written once the companion is ready to serve (its kernels compiled or loaded): "
                        "what a parent waits for before it starts the autopilot")
    p.add_argument("--gate", default=None, metavar="URL",
                   help="udp://127.0.0.1:PORT of the simulator's companion gate (quadlink sim --companion-gate)")
    p.add_argument("--log", default=None, metavar="PATH",
                   help="binary log of every control step (companion view): PATH (.f64) and its .columns.json "
                        "(bridge.logging; CSV: quadlink export)")
    p.add_argument("--stats", default=None, metavar="PATH",
                   help="write the run's result, counters and MAVLink link statistics as JSON")


class _StepLog:
    """The companion's step log: what it measured, asked and sent, and the controller's telemetry
    (estimator states, tilt references, model accelerations) at that step, for the run's figures.

    A binary log (``bridge.logging.LogWriter``: float64 rows, exact; ``time_usec`` is exact in float64
    up to 2**53 us), appended in blocks of 64 rows so that the run's parent sees it grow (progress).
    Called with a StepRecord (``on_step``); the companion's lean step fills the same row from its flat
    arrays instead (``write_arrays``)."""

    COLUMNS = ("t_s", "time_usec", "x_m", "y_m", "z_m", "x_ref_m", "y_ref_m", "z_ref_m", "vx_m_s", "vy_m_s",
               "vz_m_s", "phi_rad", "theta_rad", "psi_rad", "p_rad_s", "q_rad_s", "r_rad_s", "U1_N", "U2_N", "U3_N",
               "U4_N_m", "u_1", "u_2", "u_3", "u_4", "sp_0", "sp_1", "sp_2", "sp_3", "saturated",
               "vx_ref_m_s", "vy_ref_m_s", "vz_ref_m_s", "psi_ref_rad")

    def __init__(self, path: str, controller: Any = None) -> None:
        from bridge.logging import LogWriter

        cols = list(self.COLUMNS)
        tel_names = tuple(controller.telemetry_names()) if hasattr(controller, "telemetry_names") else ()
        self.tel_keep = [i for i, n in enumerate(tel_names) if n not in cols]
        self.n_fixed = len(cols)
        self.controller = controller
        self.writer = LogWriter(path, cols + [tel_names[i] for i in self.tel_keep], buffer_rows=64)
        self.row = np.zeros(len(self.writer.columns))
        self.tel_idx = np.asarray(self.tel_keep, dtype=np.intp)
        self._sp = np.zeros(4)
        self.close = self.writer.close
        if JIT_ENABLED:  # compile (or load numba's cache of) the row's kernel now, not at the first step
            z4 = np.zeros(4)
            _log_row(np.zeros(len(self.row)), 0.0, 0, np.zeros(MEAS_SIZE + 4), np.zeros(REF_SIZE), z4, z4, z4,
                     np.zeros(4, dtype=bool), np.zeros(max(len(tel_names), 1)), self.tel_idx[:0], self.n_fixed)

    def __call__(self, r: StepRecord) -> None:
        row, c = self.row, r.command
        mm, ref = r.measurement, r.reference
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
        if self.tel_keep:
            row[self.n_fixed:] = np.asarray(self.controller.telemetry())[self.tel_idx]
        self.writer.write_row(row)

    def write_arrays(self, t_s: float, time_usec: int, M: np.ndarray, R: np.ndarray, cmd: ActuatorCommand,
                     setpoint: tuple[float, ...]) -> None:
        """The row ``__call__`` writes for this step, from the measurement and reference arrays (MEAS, REF) of
        a compiled controller (controllers.compiled: float64 u, U and telemetry, bool saturated), by a kernel."""
        sp = self._sp
        sp[0], sp[1], sp[2], sp[3] = setpoint
        _log_row(self.row, t_s, time_usec, M, R, cmd.U, cmd.u[:4], sp, cmd.saturated, self.controller.telemetry(),
                 self.tel_idx, self.n_fixed)
        self.writer.write_row(self.row)


def _open_log(path: str, controller: Any = None) -> tuple[Callable[[StepRecord], None], Callable[[], None]]:
    """The companion's step log (_StepLog) and its close."""
    log = _StepLog(path, controller)
    return log, log.close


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
        if not (math.isfinite(args.rate) and 0 < args.rate <= 1000):
            raise ValueError(f"--rate {args.rate:g}: expected a control rate in (0, 1000] Hz")
        most = int(OffboardConfig.rotor_speed_max_age_s * 1e6)
        if not 0 <= args.state_interval_us <= most:
            raise ValueError(f"--state-interval-us {args.state_interval_us}: expected microseconds from 0 to {most} "
                             "(the rotor speeds' freshness)")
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
                         reengage_after_link_loss=c.reengage_after_link_loss,
                         state_interval_us=args.state_interval_us)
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
        if args.ready_file:
            from pathlib import Path

            tmp = Path(f"{args.ready_file}.tmp")
            tmp.write_text(f"{os.getpid()}\n")
            os.replace(tmp, args.ready_file)  # (whole when it appears)
        cpu0 = time.process_time()
        phase = serve_offboard(core, (ep.host, ep.port),
                               stop=lambda: stop_flag.is_set() or (stop is not None and stop()),
                               timeout_s=args.timeout, log=say, gate=gate)
        cpu_s = time.process_time() - cpu0  # this process's CPU time (user + system) while it served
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
                   "statistics": st.as_dict(), "link": core.conn.statistics.as_dict(), "cpu_s": cpu_s,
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
