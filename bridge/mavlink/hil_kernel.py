"""The simulator's per-step MAVLink frames packed by one compiled kernel: the lean HIL step.

``HilSimulatorCore`` (bridge.mavlink.hil) sends per HIL step one HIL_SENSOR,
a HIL_GPS per new fix and the interval streams that are due. Packed in Python
(``MavlinkConnection.send_fields``) that was most of the simulator program's
time per step against PX4 (docs/px4.md). ``encode_step`` does the same from
the compiled plant's arrays (bridge.mavlink.plant.CompiledPlant): it takes
the step's sensor block, keeps the last value of each sensor, and frames
HIL_SENSOR, HIL_GPS and the streams it is given (HIL_STATE_QUATERNION,
RAW_RPM, ESC_STATUS of a quad, ODOMETRY) as MAVLink 2 into one buffer: the
same bytes as hil.py's Python path, field for field and rounding for rounding
(tests/test_lean_step.py flies both). Unsigned links only; HEARTBEAT, ESC_INFO,
BATTERY_STATUS (1 Hz at most) and signed links stay in Python. The wire itself
(fields, framing, CRC) is bridge.mavlink.wire_kernel's.

Conversions are bridge.mavlink.units' own (``saturate_int`` compiled; numba's
``round`` of a float is Python's, ties to even), with CPython's ``math.hypot``
(ported in controllers.px4_pid_kernel); float32 fields rounded to nearest.
"""

from __future__ import annotations

import math

import numpy as np

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

from .core import MAVLink_esc_status_message, mavlink2

from . import units
from .plant import direct_entry
from .wire_kernel import HEADER_LEN, crc_ok, get_f32, get_uint, put_f32, put_frame, put_uint

if JIT_ENABLED:
    from sim.exact_math import hypot as _hypot
    from sim import plant_kernel as PK
    from sim.motor import M_CURRENT, M_SPEED, M_VOLTAGE
    from sim.sensors_kernel import O_N_GPS, O_N_IMU, _wrap_deg

    refresh_cache_on_change(__file__, ("sim/exact_math.py", "sim/plant_kernel.py", "sim/motor.py",
                                       "sim/sensors_kernel.py", "sim/sensors.py", "bridge/mavlink/units.py",
                                       "bridge/mavlink/wire_kernel.py"))
    # units.saturate_int itself, compiled (numba's round of a float is Python's: ties to even)
    _sat = kernel(units.saturate_int)

__all__ = ["KIND_STATE_QUATERNION", "KIND_RAW_RPM", "KIND_ESC_STATUS", "KIND_ODOMETRY", "KIND_OF_MSG",
           "H_SIZE", "SST_SIZE", "encode_step", "hil_params", "MAX_STEP_BYTES"]

# Stream kinds the kernel packs (``plan`` entries).
KIND_STATE_QUATERNION, KIND_RAW_RPM, KIND_ESC_STATUS, KIND_ODOMETRY = 0, 1, 2, 3
KIND_OF_MSG = {mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: KIND_STATE_QUATERNION,
               mavlink2.MAVLINK_MSG_ID_RAW_RPM: KIND_RAW_RPM,
               MAVLink_esc_status_message.id: KIND_ESC_STATUS,
               mavlink2.MAVLINK_MSG_ID_ODOMETRY: KIND_ODOMETRY}

# Message ids and CRC extras, as numbers a kernel compiles in (checked against pymavlink below).
_ID_SENSOR, _X_SENSOR, _LEN_SENSOR = 107, 108, 65
_ID_GPS, _X_GPS, _LEN_GPS = 113, 124, 39
_ID_HSQ, _X_HSQ, _LEN_HSQ = 115, 4, 64
_ID_ODOM, _X_ODOM, _LEN_ODOM = 331, 91, 233
_ID_ESC, _X_ESC, _LEN_ESC = 291, 10, 57
_ID_RPM, _X_RPM, _LEN_RPM = 339, 199, 5
ID_ACTUATORS, _X_ACT, LEN_ACTUATORS = 93, 47, 81
for _cls, _id, _x, _len in ((mavlink2.MAVLink_hil_sensor_message, _ID_SENSOR, _X_SENSOR, _LEN_SENSOR),
                            (mavlink2.MAVLink_hil_gps_message, _ID_GPS, _X_GPS, _LEN_GPS),
                            (mavlink2.MAVLink_hil_state_quaternion_message, _ID_HSQ, _X_HSQ, _LEN_HSQ),
                            (mavlink2.MAVLink_odometry_message, _ID_ODOM, _X_ODOM, _LEN_ODOM),
                            (MAVLink_esc_status_message, _ID_ESC, _X_ESC, _LEN_ESC),
                            (mavlink2.MAVLink_raw_rpm_message, _ID_RPM, _X_RPM, _LEN_RPM),
                            (mavlink2.MAVLink_hil_actuator_controls_message, ID_ACTUATORS, _X_ACT, LEN_ACTUATORS)):
    if (_cls.id, _cls.crc_extra, _cls.unpacker.size) != (_id, _x, _len):
        raise RuntimeError(f"pymavlink's {_cls.msgname} is not the one hil_kernel packs")

# H: the link's constants (hil_params).
(H_SYSID, H_COMPID, H_SENSOR_ID, H_HAS_HOME, H_HOME_LAT, H_HOME_LON, H_HOME_ALT, H_R_LAT, H_R_LON,
 H_ESTIMATOR_TYPE, H_N) = range(11)
H_SIZE = 11
# SST: the sensor state between steps (hil._SensorState), then what the last call did.
S_ACC, S_GYRO, S_MAG = 0, 3, 6
S_PRESS_HPA, S_PALT, S_TEMP = 9, 10, 11
S_GPS_SENT, S_FRAMES = 12, 13
SST_SIZE = 14
MAX_STEP_BYTES = 4096  # a step's frames: HIL_SENSOR, HIL_GPS and the streams, each at most 280 bytes

_S = math.sqrt(0.5)  # units.q_ned_frd_from_q_enu_flu
_TWO_PI = 2.0 * math.pi  # units.rad_s_to_rpm
_G0 = units.G0_M_S2
_FIELDS_IMU = (1 | 2 | 4) | (8 | 16 | 32)  # hil.FIELDS_ACCEL | FIELDS_GYRO
_FIELDS_MAG = 64 | 128 | 256
_FIELDS_BARO = 512 | 2048 | 4096
_I16, _U16, _I32, _U8 = units.INT16, units.UINT16, units.INT32, units.UINT8
_FRAME_LOCAL_NED, _FRAME_BODY_FRD = 1, 12  # MAV_FRAME_*
if (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD) != (_FRAME_LOCAL_NED, _FRAME_BODY_FRD):
    raise RuntimeError("pymavlink's MAV_FRAME values are not the ones hil_kernel packs")


def hil_params(config, home, n_motors: int) -> np.ndarray:
    """``encode_step``'s H from the core's HilConfig and home (sim.sensors.HomeConfig or None)."""
    from sim.sensors import _radii

    H = np.zeros(H_SIZE)
    H[H_SYSID], H[H_COMPID], H[H_SENSOR_ID] = config.system_id, config.component_id, config.sensor_id
    H[H_ESTIMATOR_TYPE], H[H_N] = config.odometry_estimator_type, n_motors
    if home is not None:
        H[H_HAS_HOME] = 1.0
        H[H_HOME_LAT], H[H_HOME_LON], H[H_HOME_ALT] = home.lat_deg, home.lon_deg, home.alt_m
        H[H_R_LAT], H[H_R_LON] = _radii(home)
    return H


# ----------------------------------------------------------------------------- conversions (bridge.mavlink.units)
@kernel
def _cog_cdeg(vn, ve):
    """units.course_over_ground_cdeg (minimum speed 0.1 m/s)."""
    if not (_hypot(vn, ve) >= 0.1):
        return 65535
    c = math.degrees(math.atan2(ve, vn)) % 360.0
    cd = round(c * 100.0)
    return 0 if cd >= 36000 else cd


# ----------------------------------------------------------------------------- the actuators in
@kernel
def decode_actuators(frame, n, f4, u4, controls, head):
    """``frame[:n]`` (bytes or uint8) when it is exactly one unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frame
    with a good CRC: True with controls[16] (float32 -> float64) and head = time_usec, flags, mode (uint64),
    as the parser decodes them (trailing zeros restored); False for anything else."""
    plen = n - 12
    if (plen < 1 or plen > LEN_ACTUATORS or frame[0] != 0xFD or frame[1] != plen or frame[2] != 0
            or frame[7] != ID_ACTUATORS or frame[8] != 0 or frame[9] != 0):
        return False
    if not crc_ok(frame, 0, _X_ACT):
        return False
    # wire order: time_usec Q, flags Q, controls 16f, mode B
    head[0] = get_uint(frame, HEADER_LEN, plen, 0, 8)
    head[1] = get_uint(frame, HEADER_LEN, plen, 8, 8)
    head[2] = get_uint(frame, HEADER_LEN, plen, 80, 1)
    for k in range(16):
        controls[k] = get_f32(frame, HEADER_LEN, plen, 16 + 4 * k, f4, u4)
    return True


# ----------------------------------------------------------------------------- the step
@kernel
def absorb(SST, sout, acc):
    """hil._absorb_block of CompiledPlant.sensor_block(): the new samples into SST; returns the
    fields_updated bits and whether a GPS fix is new (bits + 65536)."""
    for j in range(4):
        sout[O_N_IMU + j] = acc[j]
        acc[j] = 0.0
    bits = 0
    if sout[0] > 0.0:
        bits |= _FIELDS_IMU
        SST[S_ACC] = sout[5]
        SST[S_ACC + 1] = -sout[6]
        SST[S_ACC + 2] = -sout[7]
        SST[S_GYRO] = sout[8]
        SST[S_GYRO + 1] = -sout[9]
        SST[S_GYRO + 2] = -sout[10]
    if sout[2] > 0.0:
        bits |= _FIELDS_MAG
        SST[S_MAG] = sout[16]
        SST[S_MAG + 1] = -sout[17]
        SST[S_MAG + 2] = -sout[18]
    if sout[1] > 0.0:
        bits |= _FIELDS_BARO
        SST[S_PRESS_HPA] = sout[12] * 0.01  # units.pa_to_hpa
        SST[S_TEMP] = sout[13]
        SST[S_PALT] = sout[14]
    if sout[O_N_GPS] > 0.0:
        bits |= 65536
    return bits


@kernel
def encode_step(tx, t_us, epoch_us, seq, plan, n_plan, SST, sout, acc, X, M, H, pay, f4, u4):
    """Absorb the step's sensor block and frame HIL_SENSOR, HIL_GPS (a new fix) and the ``plan`` streams
    (KIND_*) into ``tx`` from sequence number ``seq``; returns the bytes written. SST[S_GPS_SENT] and
    SST[S_FRAMES] say what was sent."""
    bits = absorb(SST, sout, acc)
    sysid, compid = int(H[H_SYSID]), int(H[H_COMPID])
    gps_new = (bits & 65536) != 0
    bits &= 0xFFFF
    pos = 0
    frames = 0
    # HIL_SENSOR: time_usec, acc, gyro, mag, abs_pressure, diff_pressure, pressure_alt, temperature, fields, id
    i = put_uint(pay, 0, t_us, 8)
    for j in range(9):
        i = put_f32(pay, i, SST[S_ACC + j], f4, u4)
    i = put_f32(pay, i, SST[S_PRESS_HPA], f4, u4)
    i = put_f32(pay, i, 0.0, f4, u4)
    i = put_f32(pay, i, SST[S_PALT], f4, u4)
    i = put_f32(pay, i, SST[S_TEMP], f4, u4)
    i = put_uint(pay, i, bits, 4)
    pay[i] = int(H[H_SENSOR_ID])
    pos = put_frame(tx, pos, pay, _LEN_SENSOR, _ID_SENSOR, _X_SENSOR, seq + frames, sysid, compid)
    frames += 1
    SST[S_GPS_SENT] = 0.0
    if gps_new:
        # HIL_GPS (hil._emit_gps): time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix, sats, id, yaw
        vn, ve, vd = sout[24], sout[23], -sout[25]
        ground = _hypot(vn, ve)
        i = put_uint(pay, 0, epoch_us + t_us, 8)
        i = put_uint(pay, i, _sat(sout[20] * 1e7, _I32, 0), 4)
        i = put_uint(pay, i, _sat(sout[21] * 1e7, _I32, 0), 4)
        i = put_uint(pay, i, _sat(sout[22] * 1000.0, _I32, 0), 4)
        i = put_uint(pay, i, _sat(sout[26] * 100.0, _U16, 65535), 2)
        i = put_uint(pay, i, _sat(sout[27] * 100.0, _U16, 65535), 2)
        i = put_uint(pay, i, _sat(ground * 100.0, _U16, 0), 2)
        i = put_uint(pay, i, _sat(vn * 100.0, _I16, 0), 2)
        i = put_uint(pay, i, _sat(ve * 100.0, _I16, 0), 2)
        i = put_uint(pay, i, _sat(vd * 100.0, _I16, 0), 2)
        i = put_uint(pay, i, _cog_cdeg(vn, ve), 2)
        pay[i] = int(sout[28]) & 0xFF
        pay[i + 1] = _sat(float(int(sout[29])), _U8, 0)
        pay[i + 2] = 0
        pay[i + 3] = 0
        pay[i + 4] = 0
        pos = put_frame(tx, pos, pay, _LEN_GPS, _ID_GPS, _X_GPS, seq + frames, sysid, compid)
        frames += 1
        SST[S_GPS_SENT] = 1.0
    x = X[PK.X_STATE:PK.X_STATE + 13]
    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    nw, nx, ny, nz = _S * (w + qz), _S * (qx + qy), _S * (qx - qy), _S * (w - qz)  # NED <- FRD
    if nw < 0.0:
        nw, nx, ny, nz = -nw, -nx, -ny, -nz
    for s in range(n_plan):
        kind = plan[s]
        if kind == KIND_STATE_QUATERNION:
            # hil._state_quaternion_frame
            vx, vy, vz = x[3], x[4], x[5]
            ax, ay, az = X[PK.X_DERIV + 3], X[PK.X_DERIV + 4], X[PK.X_DERIV + 5]
            if H[H_HAS_HOME] != 0.0:
                lat = H[H_HOME_LAT] + math.degrees(x[1] / H[H_R_LAT])
                lon = _wrap_deg(H[H_HOME_LON] + math.degrees(x[0] / H[H_R_LON]))
                alt = H[H_HOME_ALT] + x[2]
            else:
                lat = lon = alt = 0.0
            sx, sy, sz = vx - X[PK.X_WIND], vy - X[PK.X_WIND + 1], vz - X[PK.X_WIND + 2]
            tas = _sat(math.sqrt(sx * sx + sy * sy + sz * sz) * 100.0, _U16, 0)
            i = put_uint(pay, 0, t_us, 8)
            i = put_f32(pay, i, nw, f4, u4)
            i = put_f32(pay, i, nx, f4, u4)
            i = put_f32(pay, i, ny, f4, u4)
            i = put_f32(pay, i, nz, f4, u4)
            i = put_f32(pay, i, x[10], f4, u4)
            i = put_f32(pay, i, -x[11], f4, u4)
            i = put_f32(pay, i, -x[12], f4, u4)
            i = put_uint(pay, i, _sat(lat * 1e7, _I32, 0), 4)
            i = put_uint(pay, i, _sat(lon * 1e7, _I32, 0), 4)
            i = put_uint(pay, i, _sat(alt * 1000.0, _I32, 0), 4)
            i = put_uint(pay, i, _sat(vy * 100.0, _I16, 0), 2)
            i = put_uint(pay, i, _sat(vx * 100.0, _I16, 0), 2)
            i = put_uint(pay, i, _sat(-vz * 100.0, _I16, 0), 2)
            i = put_uint(pay, i, tas, 2)
            i = put_uint(pay, i, tas, 2)
            i = put_uint(pay, i, _sat(ay / _G0 * 1000.0, _I16, 0), 2)
            i = put_uint(pay, i, _sat(ax / _G0 * 1000.0, _I16, 0), 2)
            i = put_uint(pay, i, _sat(-az / _G0 * 1000.0, _I16, 0), 2)
            pos = put_frame(tx, pos, pay, _LEN_HSQ, _ID_HSQ, _X_HSQ, seq + frames, sysid, compid)
            frames += 1
        elif kind == KIND_RAW_RPM:
            for k in range(int(H[H_N])):
                i = put_f32(pay, 0, abs(M[M_SPEED, k]) * 60.0 / _TWO_PI, f4, u4)
                pay[i] = k
                pos = put_frame(tx, pos, pay, _LEN_RPM, _ID_RPM, _X_RPM, seq + frames, sysid, compid)
                frames += 1
        elif kind == KIND_ESC_STATUS:
            # a quad's one ESC_STATUS: time_usec, rpm[4], voltage[4], current[4], index
            i = put_uint(pay, 0, t_us, 8)
            for k in range(4):
                i = put_uint(pay, i, _sat(M[M_SPEED, k] * 60.0 / _TWO_PI, _I32, 0), 4)
            for k in range(4):
                i = put_f32(pay, i, M[M_VOLTAGE, k], f4, u4)
            for k in range(4):
                i = put_f32(pay, i, M[M_CURRENT, k], f4, u4)
            pay[i] = 0
            pos = put_frame(tx, pos, pay, _LEN_ESC, _ID_ESC, _X_ESC, seq + frames, sysid, compid)
            frames += 1
        elif kind == KIND_ODOMETRY:
            # hil._odometry_frame: body FLU velocity R^T v (R: body FLU -> world ENU)
            vx, vy, vz = x[3], x[4], x[5]
            r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy)
            r10, r11, r12 = 2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx)
            r20, r21, r22 = 2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)
            bx = r00 * vx + r10 * vy + r20 * vz
            by = r01 * vx + r11 * vy + r21 * vz
            bz = r02 * vx + r12 * vy + r22 * vz
            i = put_uint(pay, 0, t_us, 8)
            i = put_f32(pay, i, x[1], f4, u4)
            i = put_f32(pay, i, x[0], f4, u4)
            i = put_f32(pay, i, -x[2], f4, u4)
            i = put_f32(pay, i, nw, f4, u4)
            i = put_f32(pay, i, nx, f4, u4)
            i = put_f32(pay, i, ny, f4, u4)
            i = put_f32(pay, i, nz, f4, u4)
            i = put_f32(pay, i, bx, f4, u4)
            i = put_f32(pay, i, -by, f4, u4)
            i = put_f32(pay, i, -bz, f4, u4)
            i = put_f32(pay, i, x[10], f4, u4)
            i = put_f32(pay, i, -x[11], f4, u4)
            i = put_f32(pay, i, -x[12], f4, u4)
            for c in range(2):  # pose and velocity covariance: unknown (NaN first, hil._NAN_COVARIANCE)
                i = put_f32(pay, i, np.nan, f4, u4)
                for _ in range(20):
                    i = put_f32(pay, i, 0.0, f4, u4)
            pay[i] = _FRAME_LOCAL_NED
            pay[i + 1] = _FRAME_BODY_FRD
            pay[i + 2] = 0
            pay[i + 3] = int(H[H_ESTIMATOR_TYPE])
            pay[i + 4] = 100
            pos = put_frame(tx, pos, pay, _LEN_ODOM, _ID_ODOM, _X_ODOM, seq + frames, sysid, compid)
            frames += 1
    SST[S_FRAMES] = frames
    return pos


_NAMES = {KIND_STATE_QUATERNION: "HIL_STATE_QUATERNION", KIND_RAW_RPM: "RAW_RPM", KIND_ESC_STATUS: "ESC_STATUS",
          KIND_ODOMETRY: "ODOMETRY"}


class LeanHilStep:
    """``encode_step`` for one HilSimulatorCore on a compiled plant: its buffers, and the link's sequence
    number and statistics kept as ``MavlinkConnection.send_payload`` keeps them.

    ``kinds``: the stream message ids it packs (KIND_OF_MSG; ESC_STATUS only for a quad).
    """

    def __init__(self, plant, conn, config, home, n_motors: int) -> None:
        if not JIT_ENABLED:
            raise NotImplementedError("numba is off")
        if conn.signing is not None:
            raise NotImplementedError("a signed link is framed in Python")
        self.P = plant.packed
        self.conn = conn
        self.epoch_us = int(config.start_epoch_us)
        self.H = hil_params(config, home, n_motors)
        self.SST = np.zeros(SST_SIZE)
        self.tx = np.zeros(MAX_STEP_BYTES, dtype=np.uint8)
        self.pay = np.zeros(256, dtype=np.uint8)
        self.f4 = np.zeros(1, dtype=np.float32)
        self.u4 = self.f4.view(np.uint32)
        self.kinds = {m: k for m, k in KIND_OF_MSG.items() if k != KIND_ESC_STATUS or n_motors == 4}
        self._rpm_frames = n_motors
        self._plans: dict[tuple[int, ...], tuple[np.ndarray, int, list[tuple[str, int]]]] = {}  # encode_due
        self.controls = np.zeros(16)
        self.head = np.zeros(3, dtype=np.uint64)
        self._rx: bytearray | None = None  # the caller's receive buffer (actuators_in), and its uint8 view
        self._rx_u8 = np.zeros(0, dtype=np.uint8)
        self.absorb_only()  # compile (or load numba's cache) now, not in the first HIL step
        self.SST[:] = 0.0
        decode_actuators(self._rx_u8, 0, self.f4, self.u4, self.controls, self.head)  # the same for a buffer
        decode_actuators(b"", 0, self.f4, self.u4, self.controls, self.head)  # and for bytes (actuators)
        # the kernels' compiled overloads, called without numba's type dispatch (plant.direct_entry)
        self._decode_rx = direct_entry(decode_actuators, (self._rx_u8, 0, self.f4, self.u4, self.controls, self.head))
        # encode_step compiled (or loaded from numba's cache) now too, on copies of the state it changes, so that
        # the first HIL step does not pay for it
        plan = np.zeros(len(KIND_OF_MSG), dtype=np.int64)
        P = self.P
        args = (np.zeros_like(self.tx), 0, self.epoch_us, 0, plan, 0, self.SST.copy(), P.sout.copy(), P.acc.copy(),
                P.X.copy(), P.M.copy(), self.H, np.zeros_like(self.pay), self.f4, self.u4)
        encode_step(*args)
        self._encode = direct_entry(encode_step, args)  # the overload (encode_due's calls have these types)

    def actuators(self, data: bytes) -> tuple[int, int, int, list[float]] | None:
        """(time_usec, flags, mode, controls) of ``data`` when it is exactly one unsigned MAVLink 2
        HIL_ACTUATOR_CONTROLS frame with a good CRC; None otherwise (the parser takes it)."""
        if not decode_actuators(data, len(data), self.f4, self.u4, self.controls, self.head):
            return None
        self.conn.account_frame(len(data), data[4], data[5], data[6], "HIL_ACTUATOR_CONTROLS")
        h = self.head
        return int(h[0]), int(h[1]), int(h[2]), self.controls.tolist()

    def actuators_in(self, buf: bytearray, n: int) -> tuple[int, int, int, list[float]] | None:
        """``actuators(bytes(buf[:n]))`` without the copy: ``buf`` is a receive buffer the caller reuses."""
        if not 0 <= n <= len(buf):  # the kernel does not check its bounds
            raise ValueError(f"{n} bytes of a {len(buf)}-byte buffer")
        if buf is not self._rx:
            self._rx, self._rx_u8 = buf, np.frombuffer(buf, dtype=np.uint8)
        if not self._decode_rx(self._rx_u8, n, self.f4, self.u4, self.controls, self.head):
            return None
        self.conn.account_frame(n, buf[4], buf[5], buf[6], "HIL_ACTUATOR_CONTROLS")
        h = self.head
        return int(h[0]), int(h[1]), int(h[2]), self.controls.tolist()

    def absorb_only(self) -> None:
        """The step's sensor samples into the kept state, nothing framed (``safe_step``)."""
        absorb(self.SST, self.P.sout, self.P.acc)

    def encode_due(self, t_us: int, due: list[int]) -> tuple[bytes, bool, int]:
        """This step's HIL_SENSOR, HIL_GPS (a new fix) and the interval streams ``due`` (message ids, STREAM_IDS
        order) as wire bytes, as far as the longest prefix of ``due`` it packs goes; (bytes, gps sent, length
        of that prefix). The plan of each ``due`` seen
        is kept (a run has a handful), so that a step fills nothing but the kernel's output."""
        key = tuple(due)
        plan = self._plans.get(key)
        if plan is None:
            k = 0
            for mid in due:
                if mid not in self.kinds:
                    break
                k += 1
            kinds = [self.kinds[mid] for mid in due[:k]]
            counts = [(_NAMES[x], self._rpm_frames if x == KIND_RAW_RPM else 1) for x in kinds]
            plan = self._plans[key] = (np.array(kinds + [0] * (len(KIND_OF_MSG) - k), dtype=np.int64), k,
                                       counts)
        arr, k, counts = plan
        mav, P, SST, st = self.conn.mav, self.P, self.SST, self.conn.statistics
        args = (self.tx, t_us, self.epoch_us, mav.seq, arr, k, SST, P.sout, P.acc, P.X, P.M, self.H, self.pay,
                self.f4, self.u4)
        size = self._encode(*args)
        frames = int(SST[S_FRAMES])
        mav.seq = (mav.seq + frames) & 0xFF
        st.frames_out += frames
        st.bytes_out += size
        out = st.messages_out
        out["HIL_SENSOR"] = out.get("HIL_SENSOR", 0) + 1
        gps = SST[S_GPS_SENT] != 0.0
        if gps:
            out["HIL_GPS"] = out.get("HIL_GPS", 0) + 1
        for name, c in counts:
            out[name] = out.get(name, 0) + c
        return self.tx[:size].tobytes(), gps, k
