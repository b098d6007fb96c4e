"""The mock autopilot's steady lockstep step, compiled: one kernel call per simulator chunk, one per setpoint.

In ``--mode mock`` (lockstep, a lockstep companion on the actuators interface,
the ground-truth estimator) a steady HIL step is two inputs to ``MockAutopilot``:

- the simulator's chunk: HIL_SENSOR(T), HIL_STATE_QUATERNION(T), ESC_STATUS,
  ODOMETRY(T), in that order, from one sender. The Python path
  (``receive_hil`` -> ``_on_hil_fields`` -> the estimator's
  ``on_truth_fields`` / ``on_odometry_fields`` -> ``_run_cycle``:
  ``update_checked``, ``_commander``, ``_land_detector``, ``_emit_streams``)
  frames and checks them, updates the estimate, finds nothing for the
  commander to do, sends the streams due and waits for the companion.
  ``hil_chunk`` does the framing, checks and float work of all of it in one
  kernel call (the same operations in the same order: the same floats and
  bytes; the two 3x3 BLAS products in OpenBLAS's summation order, checked at
  start by ``gemv_orders_match``), packing the streams EXTENDED_SYS_STATE,
  ESC_STATUS, ODOMETRY, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
  GLOBAL_POSITION_INT and HIGHRES_IMU; ``FastPath.hil`` folds what changed back into the Python
  objects (statistics, sequence tracking, the estimator's sample queue and
  filter, the stream schedule, ``recent_odometry``, the wait). When another
  stream is due (the 0.5-10 Hz ones) or the vehicle-time
  HEARTBEAT is, the kernel stops after the estimate (the changes up to there are
  the Python path's) and Python's own ``_emit_streams`` and the rest of
  ``_run_cycle`` follow. Three vehicle states are taken: the offboard flight
  (armed, in the air, OFFBOARD, the step waits for the companion), and
  disarmed on the ground in HOLD/LAND, with a lockstep companion (its
  prestream: the step waits) or without one (the step's zero
  HIL_ACTUATOR_CONTROLS goes out at once, packed by the kernel too).
- the companion's datagram: one SET_ACTUATOR_CONTROL_TARGET echoing the ODOMETRY
  time. ``sp_datagram`` frames and checks it, clamps the controls, mixes them
  when armed (``controllers.px4_mixer_kernel.mix4``, as ``_mix_actuator``) and
  packs HIL_ACTUATOR_CONTROLS; ``FastPath.api`` folds the setpoint, the lockstep
  match, the counters and the battery integration back (``_finish_step``'s).

Anything else goes the Python way untouched: every check (of the bytes, of the
autopilot's state: mode, armed, landed, failsafe, parser state, signing, the
estimator's configuration and queue, timers due, a land-detector contact, a
stream or value the kernel does not pack, non-finite or out-of-range values,
clock jumps, ...) comes before the first change, and a declined input is
handed to ``receive_hil`` / ``receive_mavlink``'s own code as if the fast path
did not exist. tests/test_autopilot_fast.py flies the same inputs through both
and compares bytes, statistics and state. Only the autopilot program attaches
it (``attach``, from ``autopilot_server.run_from_args``); ``QUADLINK_NO_JIT=1``,
``QUADLINK_AP_FAST=0`` or a BLAS whose order differs leave it off. Not
reproduced: the contents of the scratch arrays the Python path fills before its
numpy products (``_R``/``_v`` of the estimator, ``_R9``/``_v3`` of the
autopilot), which nothing reads.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from controllers.px4_mixer_kernel import mix4
from sim.exact_math import fma as _fma
from sim.exact_math import hypot as _hypot
from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

from .battery_kernel import consumed_mah
from .core import MAVLink_esc_status_message, mavlink2 as m
from .wire_kernel import crc_x25, frame_in_place, get_f32, get_uint, put_f32, put_uint

refresh_cache_on_change(__file__, (
    "bridge/mavlink/wire_kernel.py", "controllers/px4_mixer_kernel.py", "sim/exact_math.py",
    "bridge/mavlink/libc_kernel.py"))

__all__ = ["FastPath", "hil_chunk", "sp_datagram", "gemv_orders_match", "attach"]

from .libc_kernel import address_table
from .libc_kernel import carray as _carray
from .libc_kernel import voidptr as _voidptr

_SENSOR, _HSQ, _ODO, _ESC = (m.MAVLink_hil_sensor_message, m.MAVLink_hil_state_quaternion_message,
                             m.MAVLink_odometry_message, MAVLink_esc_status_message)
_SCT, _HAC, _EXT = (m.MAVLink_set_actuator_control_target_message, m.MAVLink_hil_actuator_controls_message,
                    m.MAVLink_extended_sys_state_message)
ID_SENSOR, ID_HSQ, ID_ODO, ID_ESC = _SENSOR.id, _HSQ.id, _ODO.id, _ESC.id
X_SENSOR, X_HSQ, X_ODO, X_ESC = _SENSOR.crc_extra, _HSQ.crc_extra, _ODO.crc_extra, _ESC.crc_extra
N_SENSOR, N_HSQ, N_ODO, N_ESC = (_SENSOR.unpacker.size, _HSQ.unpacker.size, _ODO.unpacker.size,
                                 _ESC.unpacker.size)
ID_SCT, X_SCT, N_SCT = _SCT.id, _SCT.crc_extra, _SCT.unpacker.size
ID_HAC, X_HAC = _HAC.id, _HAC.crc_extra
ID_EXT, X_EXT = _EXT.id, _EXT.crc_extra
_ATT, _ATQ, _LPN, _HRI = (m.MAVLink_attitude_message, m.MAVLink_attitude_quaternion_message,
                          m.MAVLink_local_position_ned_message, m.MAVLink_highres_imu_message)
ID_ATT, X_ATT, N_ATT = _ATT.id, _ATT.crc_extra, _ATT.unpacker.size
ID_ATQ, X_ATQ, N_ATQ = _ATQ.id, _ATQ.crc_extra, _ATQ.unpacker.size
ID_LPN, X_LPN, N_LPN = _LPN.id, _LPN.crc_extra, _LPN.unpacker.size
ID_HRI, X_HRI, N_HRI = _HRI.id, _HRI.crc_extra, _HRI.unpacker.size
_GPI = m.MAVLink_global_position_int_message
ID_GPI, X_GPI, N_GPI = _GPI.id, _GPI.crc_extra, _GPI.unpacker.size
_RAD_TO_DEG = 180.0 / math.pi  # math.degrees' factor (CPython: x * (180 / pi))
_I32_LO, _I32_HI, _I16_LO, _I16_HI = -2147483648, 2147483647, -32768, 32767
_BODY_FRD = int(m.MAV_FRAME_BODY_FRD)
_IN_AIR = int(m.MAV_LANDED_STATE_IN_AIR)
_ON_GROUND = int(m.MAV_LANDED_STATE_ON_GROUND)
_MODE_DISARMED = int(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
_MAX_TIME_US = 2**53
_MAX_HIL_JUMP_US = 10_000_000
_MAX_LAT, _MAX_LON = 900_000_000, 1_800_000_000
_S_HALF = math.sqrt(0.5)
_DEG = math.pi / 180.0  # math.radians' factor (CPython: x * (pi / 180))
_FLT_BIG = 3.4028234663852886e38
_MODE_ARMED = int(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED)

# I (int64) of hil_chunk: inputs, then outputs
(I_SYS, I_COMP, I_LAST_SEQ, I_LAST_HIL_T, I_TRUTH_DUE, I_OFFSET, I_Q_LAST_T, I_SP_LAST_T, I_OF_LOSS, I_NEXT_HB,
 I_KF_T, I_HAS_KF, I_LINK_SEQ, I_AP_SYS, I_AP_COMP, I_NS, I_IDLE, I_HIL_SEQ,
 O_T, O_SEQ, O_DROPS, O_CRC_BYTES, O_SENSOR_OFF, O_SENSOR_LEN, O_ESC_OFF, O_ESC_LEN, O_TX_N, O_PACKED,
 O_LINK_SEQ, O_KF_SET, O_MASK, O_HAC_N) = range(32)
I_SIZE = 32
# I_IDLE: 0 the offboard flight (armed, in the air, the step waits for the companion); 1 disarmed on the ground
# with no lockstep companion (the step's HIL_ACTUATOR_CONTROLS, zero, at once: packed at tx[HAC_AT:]); 2 disarmed
# on the ground with a lockstep companion (its prestream: the step waits for its setpoint)
HAC_AT = 1536
# W (float64) of hil_chunk: inputs
(W_LON0, W_LAT0, W_ALT0, W_RLON, W_RLAT, W_L, W_O0, W_O1, W_O2, W_KP, W_KV, W_KA, W_MAX_CLIMB, W_XY_MAX,
 W_LOW_THR) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 15, 18, 19, 20)
W_HOME_Z = 44  # the home's height (_height)
# ... and outputs: the truth sample's quaternion and rates, the filter's p, v, a, the ODOMETRY position, velocity
W_Q, W_RATES, W_FP, W_FV, W_FA, W_OP, W_OV = 21, 25, 28, 31, 34, 37, 40
W_SIZE = 45
# S rows (the link's plan, in order): interval, next due, kind (K_*), once
K_NONE, K_EXT, K_ESC, K_ODO, K_ATT, K_ATQ, K_LPN, K_HRI, K_GPI = 0, 1, 2, 3, 4, 5, 6, 7, 8
# hil_chunk's results
R_DECLINED, R_PACKED, R_STREAMS = 0, 1, 2


@kernel
def _get_i(b, p, plen, off, nbytes):
    """A signed little-endian field (two's complement) of the payload b[p:p + plen] (truncated zeros restored)."""
    v = np.int64(get_uint(b, p, plen, off, nbytes))
    top = np.int64(1) << (8 * nbytes - 1)
    return v - 2 * top if v >= top else v


@kernel
def _round_half_even(x):
    """Python's round(x) of a finite float (ties to even), as an integer."""
    r = math.floor(x)
    d = x - r
    k = np.int64(r)
    if d > 0.5 or (d == 0.5 and k % 2 != 0):
        k += 1
    return k


@kernel
def _saturate_int(x, lo, hi):
    """units.saturate_int(x, (lo, hi)): rounded to nearest, clamped; NaN -> 0."""
    if x != x:
        return np.int64(0)
    if x >= hi:
        return np.int64(hi)
    if x <= lo:
        return np.int64(lo)
    return _round_half_even(x)


@kernel
def _f32_overflows(x, f4):
    """struct.pack("<f", x) raises: a finite double that rounds to a float32 infinity."""
    f4[0] = x
    y = np.float64(f4[0])
    return math.isinf(y) and not math.isinf(x)


@kernel
def gemv_t3(r00, r01, r02, r10, r11, r12, r20, r21, r22, x0, x1, x2, out):
    """numpy's R @ x for a C-ordered (3, 3) R (OpenBLAS dgemv_t: offboard_kernel.gemv3_blas's order)."""
    out[0] = _fma(r02, x2, _fma(r00, x0, r01 * x1)) + 0.0
    out[1] = _fma(r12, x2, _fma(r10, x0, r11 * x1)) + 0.0
    out[2] = _fma(r22, x2, _fma(r20, x0, r21 * x1)) + 0.0


@kernel
def gemv_n3(r00, r01, r02, r10, r11, r12, r20, r21, r22, x0, x1, x2, out):
    """numpy's R.T @ x for a C-ordered (3, 3) R (the transposed view: OpenBLAS dgemv_n, columns in order)."""
    out[0] = _fma(r20, x2, _fma(r10, x1, r00 * x0)) + 0.0
    out[1] = _fma(r21, x2, _fma(r11, x1, r01 * x0)) + 0.0
    out[2] = _fma(r22, x2, _fma(r12, x1, r02 * x0)) + 0.0


@kernel
def _gemv_both(R, x, o1, o2):
    gemv_t3(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2], x[0], x[1], x[2], o1)
    gemv_n3(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2], x[0], x[1], x[2], o2)


def gemv_orders_match(cases: int = 3000, seed: int = 0) -> bool:
    """Do gemv_t3 / gemv_n3 give numpy's ``R @ x`` / ``R.T @ x`` (np.dot on a C-ordered R and on its transposed
    view, as the estimator and ``_odometry_values`` compute them) bit for bit here, signed zeros included?"""
    if not JIT_ENABLED:
        return False
    rng = np.random.default_rng(seed)
    R, x, o1, o2 = np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(3)
    specials = [0.0, -0.0, 5e-324, -5e-324, 1e-310]
    for k in range(cases + 200):
        R[:] = rng.normal(0.0, 1.0, (3, 3))
        if k < 200:
            R[rng.integers(3), :] = specials[k % 5]
            R[:, rng.integers(3)] = -specials[k % 5]
            x[:] = rng.choice(np.array(specials + [1.0, -2.0]), 3)
        else:
            x[:] = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.uniform(-3, 2)
        _gemv_both(R, x, o1, o2)
        if not (np.array_equal(np.dot(R, x).view(np.uint64), o1.view(np.uint64))
                and np.array_equal(np.dot(R.T, x).view(np.uint64), o2.view(np.uint64))):
            return False
    return True


@kernel
def hil_chunk(data, n, I, W, S, est16, u, tx, otail, f4, u4, sc):
    """The simulator's steady chunk (module docstring): R_PACKED (the streams packed in tx[:I[O_TX_N]]),
    R_STREAMS (the estimate done, Python's _emit_streams to follow) or R_DECLINED (nothing changed)."""
    # --- framing: four whole unsigned MAVLink 2 frames, CRC-good, one sender, in the steady order
    i = 0
    k = 0
    crcb = 0
    seq = I[I_LAST_SEQ]
    drops = 0
    offs = np.zeros(4, np.int64)
    lens = np.zeros(4, np.int64)
    while n - i > 12:
        if k == 4:
            return R_DECLINED
        if data[i] != 0xFD or data[i + 2] != 0:
            return R_DECLINED
        plen = np.int64(data[i + 1])
        mid = np.int64(data[i + 7]) | (np.int64(data[i + 8]) << 8) | (np.int64(data[i + 9]) << 16)
        if k == 0:
            want, size, extra = ID_SENSOR, N_SENSOR, X_SENSOR
        elif k == 1:
            want, size, extra = ID_HSQ, N_HSQ, X_HSQ
        elif k == 2:
            want, size, extra = ID_ESC, N_ESC, X_ESC
        else:
            want, size, extra = ID_ODO, N_ODO, X_ODO
        if mid != want or plen == 0 or plen > size:
            return R_DECLINED
        end = i + 10 + plen
        if end + 2 > n:
            return R_DECLINED
        if crc_x25(data, i + 1, end, extra) != (np.int64(data[end]) | (np.int64(data[end + 1]) << 8)):
            return R_DECLINED
        if np.int64(data[i + 5]) != I[I_SYS] or np.int64(data[i + 6]) != I[I_COMP]:
            return R_DECLINED  # another sender (the parser's sequence tracking is per sender)
        s = np.int64(data[i + 4])
        if seq >= 0:
            gap = (s - seq - 1) & 0xFF
            if gap != 0 and gap != 255:
                drops += gap
        seq = s
        crcb += 10 + plen
        offs[k] = i + 10
        lens[k] = plen
        k += 1
        i = end + 2
    if k != 4 or i != n:
        return R_DECLINED
    # --- HIL_SENSOR
    p, pl = offs[0], lens[0]
    if get_uint(data, p, pl, 64, 1) != 0:
        return R_DECLINED  # not the primary IMU
    Tu = get_uint(data, p, pl, 0, 8)
    if Tu > np.uint64(_MAX_TIME_US):
        return R_DECLINED
    T = np.int64(Tu)
    last = I[I_LAST_HIL_T]
    if last < 0 or T < last - 1_000_000 or T > last + _MAX_HIL_JUMP_US or T <= last:
        return R_DECLINED  # a restart, a jump, out of order
    if T < I[I_TRUTH_DUE] or T <= I[I_Q_LAST_T]:
        return R_DECLINED
    for c in range(13):
        if not math.isfinite(get_f32(data, p, pl, 8 + 4 * c, f4, u4)):
            return R_DECLINED
    # --- HIL_STATE_QUATERNION
    p, pl = offs[1], lens[1]
    if get_uint(data, p, pl, 0, 8) != Tu:
        return R_DECLINED  # not this step's truth
    w = get_f32(data, p, pl, 8, f4, u4)
    x = get_f32(data, p, pl, 12, f4, u4)
    y = get_f32(data, p, pl, 16, f4, u4)
    z = get_f32(data, p, pl, 20, f4, u4)
    g0 = get_f32(data, p, pl, 24, f4, u4)
    g1 = get_f32(data, p, pl, 28, f4, u4)
    g2 = get_f32(data, p, pl, 32, f4, u4)
    if not math.isfinite(g0 + g1 + g2) or not math.isfinite(w + x + y + z):
        return R_DECLINED
    lat_i = _get_i(data, p, pl, 36, 4)
    lon_i = _get_i(data, p, pl, 40, 4)
    alt_i = _get_i(data, p, pl, 44, 4)
    if not (0.25 < w * w + x * x + y * y + z * z < 2.25) or abs(lat_i) > _MAX_LAT or abs(lon_i) > _MAX_LON:
        return R_DECLINED
    hvx = _get_i(data, p, pl, 48, 2)
    hvy = _get_i(data, p, pl, 50, 2)
    hvz = _get_i(data, p, pl, 52, 2)
    hax = _get_i(data, p, pl, 58, 2)
    hay = _get_i(data, p, pl, 60, 2)
    haz = _get_i(data, p, pl, 62, 2)
    # on_truth_fields
    lat, lon, alt = lat_i * 1e-7, lon_i * 1e-7, alt_i * 1e-3
    s = _S_HALF
    qw = s * (w + z)
    if not qw < 0.0:
        q0, q1, q2, q3 = qw, s * (x + y), s * (x - y), s * (w - z)
    else:
        q0, q1, q2, q3 = -qw, -(s * (x + y)), -(s * (x - y)), -(s * (w - z))
    r0, r1, r2 = g0, -g1, -g2
    vel0, vel1, vel2 = hvy * 1e-2, hvx * 1e-2, -(hvz * 1e-2)
    d = lon - W[W_LON0]
    dlon = d if -180.0 <= d < 180.0 else (d + 180.0) % 360.0 - 180.0
    pos0, pos1, pos2 = (dlon * _DEG) * W[W_RLON], ((lat - W[W_LAT0]) * _DEG) * W[W_RLAT], alt - W[W_ALT0]
    g = 9.80665
    acc0, acc1, acc2 = hay * 1e-3 * g, hax * 1e-3 * g, -(haz * 1e-3 * g)  # units.mG_to_m_s2, ned_to_enu
    L = W[W_L]
    kf_set = 0
    if L > 0.0:
        kf_set = 1
        if I[I_HAS_KF] != 0 and 0 < T - I[I_KF_T] < 100_000:
            dt = (T - I[I_KF_T]) * 1e-6
            a0, a1, a2 = 0.5 * (W[W_KA] + acc0), 0.5 * (W[W_KA + 1] + acc1), 0.5 * (W[W_KA + 2] + acc2)
            p0 = W[W_KP] + W[W_KV] * dt + 0.5 * a0 * dt * dt
            p1 = W[W_KP + 1] + W[W_KV + 1] * dt + 0.5 * a1 * dt * dt
            p2 = W[W_KP + 2] + W[W_KV + 2] * dt + 0.5 * a2 * dt * dt
            v0, v1, v2 = W[W_KV] + a0 * dt, W[W_KV + 1] + a1 * dt, W[W_KV + 2] + a2 * dt
            v0 += L * (vel0 - v0)
            v1 += L * (vel1 - v1)
            v2 += L * (vel2 - v2)
            p0 += L * (pos0 - p0)
            p1 += L * (pos1 - p1)
            p2 += L * (pos2 - p2)
            pos0, pos1, pos2, vel0, vel1, vel2 = p0, p1, p2, v0, v1, v2
    # --- ESC_STATUS: index 0, voltages and currents finite
    p, pl = offs[2], lens[2]
    if get_uint(data, p, pl, 56, 1) != 0:
        return R_DECLINED
    for c in range(8):
        if not math.isfinite(get_f32(data, p, pl, 24 + 4 * c, f4, u4)):
            return R_DECLINED
    # --- ODOMETRY
    p, pl = offs[3], lens[3]
    if get_uint(data, p, pl, 0, 8) != Tu:
        return R_DECLINED
    ox = get_f32(data, p, pl, 8, f4, u4)
    oy = get_f32(data, p, pl, 12, f4, u4)
    oz = get_f32(data, p, pl, 16, f4, u4)
    ow = get_f32(data, p, pl, 20, f4, u4)
    oqx = get_f32(data, p, pl, 24, f4, u4)
    oqy = get_f32(data, p, pl, 28, f4, u4)
    oqz = get_f32(data, p, pl, 32, f4, u4)
    ovx = get_f32(data, p, pl, 36, f4, u4)
    ovy = get_f32(data, p, pl, 40, f4, u4)
    ovz = get_f32(data, p, pl, 44, f4, u4)
    if not math.isfinite(ox + oy + oz + ovx + ovy + ovz) or not math.isfinite(ow + oqx + oqy + oqz):
        return R_DECLINED
    if not (0.25 < ow * ow + oqx * oqx + oqy * oqy + oqz * oqz < 2.25):
        return R_DECLINED
    if np.int64(get_uint(data, p, pl, 229, 1)) == _BODY_FRD:
        ww, xx, yy, zz = ow, oqx, oqy, oqz
        gemv_t3(1 - 2 * (yy * yy + zz * zz), 2 * (xx * yy - ww * zz), 2 * (xx * zz + ww * yy),
                2 * (xx * yy + ww * zz), 1 - 2 * (xx * xx + zz * zz), 2 * (yy * zz - ww * xx),
                2 * (xx * zz - ww * yy), 2 * (yy * zz + ww * xx), 1 - 2 * (xx * xx + yy * yy), ovx, ovy, ovz, sc)
        n0, n1, n2 = sc[0], sc[1], sc[2]
    else:
        n0, n1, n2 = ovx, ovy, ovz
    op0, op1, op2 = oy - W[W_O0], ox - W[W_O1], -oz - W[W_O2]
    ov0, ov1, ov2 = n1, n0, -n2
    # --- the cycle: update_checked (the newest sample: its pose is the ODOMETRY's), finite
    ew, ex, ey, ez = q0, q1, q2, q3
    phi = math.atan2(2 * (ew * ex + ey * ez), 1 - 2 * (ex * ex + ey * ey))
    sn = 2 * (ew * ey - ez * ex)
    theta = math.asin(1.0 if sn > 1.0 else (-1.0 if sn < -1.0 else sn))
    psi = math.atan2(2 * (ew * ez + ex * ey), 1 - 2 * (ey * ey + ez * ez))
    ss = (op0 * op0 + op1 * op1 + op2 * op2 + ov0 * ov0 + ov1 * ov1 + ov2 * ov2 + ew * ew + ex * ex + ey * ey
          + ez * ez + phi * phi + theta * theta + psi * psi + r0 * r0 + r1 * r1 + r2 * r2)
    if not ss < 1e300:
        return R_DECLINED
    t = T + I[I_OFFSET]
    idle = I[I_IDLE] != 0  # on the ground, disarmed
    at_once = I[I_IDLE] == 1
    if not idle:
        # _commander: the offboard stream alive, no stream restart
        spl = I[I_SP_LAST_T]
        if spl < 0 or t - spl > I[I_OF_LOSS] or t - spl > 500_000:
            return R_DECLINED
        # _land_detector (armed, in the air): no ground contact
        vertical = abs(ov2) > W[W_MAX_CLIMB]
        horizontal = _hypot(ov0, ov1) > W[W_XY_MAX]
        low = (((u[0] + u[1]) + u[2]) + u[3]) / 4 <= W[W_LOW_THR]
        if low and not horizontal and not vertical:
            return R_DECLINED
    # (idle: disarmed is landed; the commander has nothing to do but what FastPath does: FastPath.hil)
    # --- _emit_streams: what is due; only EXTENDED_SYS_STATE, ESC_STATUS and ODOMETRY are packed here
    packed = True
    nh = I[I_NEXT_HB]
    if nh < 0 or t >= nh:
        packed = False
    odo_due = False
    ns = I[I_NS]
    for r in range(ns):
        iv, due, kind, once = S[r, 0], S[r, 1], S[r, 2], S[r, 3]
        if once != 0:
            packed = False
        elif iv != 0 and t >= due:
            if kind == K_NONE:
                packed = False
            elif kind == K_ODO:
                odo_due = True
    if not odo_due and not at_once:
        packed = False  # (the step waits on the companion's answer to its ODOMETRY)
    # ODOMETRY's values (_odometry_values) and their float32 packing
    s = _S_HALF
    px, py, pz = op0, op1, op2
    qw2, qx2, qy2, qz2 = ew, ex, ey, ez
    a, b, c, dd = s * (qw2 + qz2), s * (qx2 + qy2), s * (qx2 - qy2), s * (qw2 - qz2)
    if a < 0.0:
        a, b, c, dd = -a, -b, -c, -dd
    gemv_n3(1 - 2 * (c * c + dd * dd), 2 * (b * c - a * dd), 2 * (b * dd + a * c),
            2 * (b * c + a * dd), 1 - 2 * (b * b + dd * dd), 2 * (c * dd - a * b),
            2 * (b * dd - a * c), 2 * (c * dd + a * b), 1 - 2 * (b * b + c * c), ov1, ov0, -ov2, sc)
    vals = sc[3:16]
    vals[0], vals[1], vals[2] = py, px, -pz
    vals[3], vals[4], vals[5], vals[6] = a, b, c, dd
    vals[7], vals[8], vals[9] = sc[0], sc[1], sc[2]
    vals[10], vals[11], vals[12] = r0, -r1, -r2
    # ATTITUDE's Euler angles of the NED/FRD attitude (_euler_ned), LOCAL_POSITION_NED's pose
    roll = math.atan2(2 * (a * b + c * dd), 1 - 2 * (b * b + c * c))
    sn2 = 2 * (a * c - dd * b)
    pitch = math.asin(1.0 if sn2 > 1.0 else (-1.0 if sn2 < -1.0 else sn2))
    yaw = math.atan2(2 * (a * dd + b * c), 1 - 2 * (c * c + dd * dd))
    if packed:
        for j in range(13):
            if _f32_overflows(vals[j], f4):
                return R_DECLINED  # (streams_unpackable: Python's)
        if (_f32_overflows(ov0, f4) or _f32_overflows(ov1, f4) or _f32_overflows(ov2, f4)
                or _f32_overflows(op2, f4) or _f32_overflows(op0, f4) or _f32_overflows(op1, f4)):
            return R_DECLINED
    # ================= every check passed: the changes
    I[O_T] = T
    I[O_SEQ] = seq
    I[O_DROPS] = drops
    I[O_CRC_BYTES] = crcb
    I[O_SENSOR_OFF] = offs[0]
    I[O_SENSOR_LEN] = lens[0]
    I[O_ESC_OFF] = offs[2]
    I[O_ESC_LEN] = lens[2]
    I[O_KF_SET] = kf_set
    W[W_Q], W[W_Q + 1], W[W_Q + 2], W[W_Q + 3] = q0, q1, q2, q3
    W[W_RATES], W[W_RATES + 1], W[W_RATES + 2] = r0, r1, r2
    W[W_FP], W[W_FP + 1], W[W_FP + 2] = pos0, pos1, pos2
    W[W_FV], W[W_FV + 1], W[W_FV + 2] = vel0, vel1, vel2
    W[W_FA], W[W_FA + 1], W[W_FA + 2] = acc0, acc1, acc2
    if kf_set:  # the filter's state for the next chunk (FastPath keeps est._kf and W in step)
        for j in range(9):
            W[W_KP + j] = W[W_FP + j]
    W[W_OP], W[W_OP + 1], W[W_OP + 2] = op0, op1, op2
    W[W_OV], W[W_OV + 1], W[W_OV + 2] = ov0, ov1, ov2
    est16[0], est16[1], est16[2] = op0, op1, op2
    est16[3], est16[4], est16[5] = ov0, ov1, ov2
    est16[6], est16[7], est16[8], est16[9] = ew, ex, ey, ez
    est16[10], est16[11], est16[12] = phi, theta, psi
    est16[13], est16[14], est16[15] = r0, r1, r2
    if not packed:
        I[O_PACKED] = 0
        return R_STREAMS
    pos = 0
    mask = 0
    lseq = I[I_LINK_SEQ]
    sysid, compid = I[I_AP_SYS], I[I_AP_COMP]
    for r in range(ns):
        iv, due, kind = S[r, 0], S[r, 1], S[r, 2]
        if iv == 0 or t < due:
            continue
        nd = due + iv
        S[r, 1] = nd if nd > t else t + iv
        q = pos + 10
        mask |= 1 << kind
        if kind == K_EXT:
            tx[q] = 0
            tx[q + 1] = _ON_GROUND if idle else _IN_AIR
            pos = frame_in_place(tx, pos, 2, ID_EXT, X_EXT, lseq, sysid, compid)
        elif kind == K_ESC:
            put_uint(tx, q, t, 8)
            ep, epl = offs[2], lens[2]
            for j in range(48):
                tx[q + 8 + j] = data[ep + 8 + j] if 8 + j < epl else 0
            tx[q + 56] = 0
            pos = frame_in_place(tx, pos, N_ESC, ID_ESC, X_ESC, lseq, sysid, compid)
        elif kind == K_ODO:
            put_uint(tx, q, t, 8)
            for j in range(13):
                put_f32(tx, q + 8 + 4 * j, vals[j], f4, u4)
            for j in range(otail.shape[0]):
                tx[q + 60 + j] = otail[j]
            pos = frame_in_place(tx, pos, N_ODO, ID_ODO, X_ODO, lseq, sysid, compid)
        elif kind == K_ATT:  # (time_boot_ms, roll, pitch, yaw, the FRD rates)
            put_uint(tx, q, (t // 1000) & 0xFFFFFFFF, 4)
            put_f32(tx, q + 4, roll, f4, u4)
            put_f32(tx, q + 8, pitch, f4, u4)
            put_f32(tx, q + 12, yaw, f4, u4)
            put_f32(tx, q + 16, r0, f4, u4)
            put_f32(tx, q + 20, -r1, f4, u4)
            put_f32(tx, q + 24, -r2, f4, u4)
            pos = frame_in_place(tx, pos, N_ATT, ID_ATT, X_ATT, lseq, sysid, compid)
        elif kind == K_ATQ:  # (time_boot_ms, q NED/FRD, the FRD rates, repr_offset_q zero)
            put_uint(tx, q, (t // 1000) & 0xFFFFFFFF, 4)
            put_f32(tx, q + 4, a, f4, u4)
            put_f32(tx, q + 8, b, f4, u4)
            put_f32(tx, q + 12, c, f4, u4)
            put_f32(tx, q + 16, dd, f4, u4)
            put_f32(tx, q + 20, r0, f4, u4)
            put_f32(tx, q + 24, -r1, f4, u4)
            put_f32(tx, q + 28, -r2, f4, u4)
            for j in range(16):
                tx[q + 32 + j] = 0
            pos = frame_in_place(tx, pos, N_ATQ, ID_ATQ, X_ATQ, lseq, sysid, compid)
        elif kind == K_LPN:  # (time_boot_ms, position and velocity in NED)
            put_uint(tx, q, (t // 1000) & 0xFFFFFFFF, 4)
            put_f32(tx, q + 4, op1, f4, u4)
            put_f32(tx, q + 8, op0, f4, u4)
            put_f32(tx, q + 12, -op2, f4, u4)
            put_f32(tx, q + 16, ov1, f4, u4)
            put_f32(tx, q + 20, ov0, f4, u4)
            put_f32(tx, q + 24, -ov2, f4, u4)
            pos = frame_in_place(tx, pos, N_LPN, ID_LPN, X_LPN, lseq, sysid, compid)
        elif kind == K_GPI:  # GLOBAL_POSITION_INT (_global_position_fields: the estimator's geodetic, _height)
            lat = W[W_LAT0] + (op1 / W[W_RLAT]) * _RAD_TO_DEG
            lon = W[W_LON0] + (op0 / W[W_RLON]) * _RAD_TO_DEG
            lon = lon if -180.0 <= lon < 180.0 else (lon + 180.0) % 360.0 - 180.0
            alt = W[W_ALT0] + op2
            put_uint(tx, q, (t // 1000) & 0xFFFFFFFF, 4)
            put_uint(tx, q + 4, _saturate_int(lat * 1e7, _I32_LO, _I32_HI), 4)
            put_uint(tx, q + 8, _saturate_int(lon * 1e7, _I32_LO, _I32_HI), 4)
            put_uint(tx, q + 12, _saturate_int(alt * 1000.0, _I32_LO, _I32_HI), 4)
            put_uint(tx, q + 16, _saturate_int((op2 - W[W_HOME_Z]) * 1000.0, _I32_LO, _I32_HI), 4)
            put_uint(tx, q + 20, _saturate_int(ov1 * 100.0, _I16_LO, _I16_HI), 2)
            put_uint(tx, q + 22, _saturate_int(ov0 * 100.0, _I16_LO, _I16_HI), 2)
            put_uint(tx, q + 24, _saturate_int(-ov2 * 100.0, _I16_LO, _I16_HI), 2)
            put_uint(tx, q + 26, _round_half_even((yaw * _RAD_TO_DEG) * 100.0) % 36000, 2)
            pos = frame_in_place(tx, pos, N_GPI, ID_GPI, X_GPI, lseq, sysid, compid)
        else:  # HIGHRES_IMU: (t, this step's HIL_SENSOR xacc .. temperature, fields_updated & 0xFFFF, id 0)
            put_uint(tx, q, t, 8)
            sp_, spl_ = offs[0], lens[0]
            for j in range(52):
                tx[q + 8 + j] = data[sp_ + 8 + j] if 8 + j < spl_ else 0
            put_uint(tx, q + 60, np.int64(get_uint(data, sp_, spl_, 60, 4)) & 0xFFFF, 2)
            tx[q + 62] = 0
            pos = frame_in_place(tx, pos, N_HRI, ID_HRI, X_HRI, lseq, sysid, compid)
        lseq = (lseq + 1) & 0xFF
    I[O_TX_N] = pos
    I[O_MASK] = mask
    I[O_LINK_SEQ] = lseq
    I[O_PACKED] = 1
    I[O_HAC_N] = 0
    if at_once:  # _finish_step disarmed: zero outputs, HIL_ACTUATOR_CONTROLS of the step
        for j in range(4):
            u[j] = 0.0
        q = HAC_AT + 10
        put_uint(tx, q, T, 8)
        put_uint(tx, q + 8, 1, 8)  # lockstep
        for j in range(64):
            tx[q + 16 + j] = 0
        tx[q + 80] = _MODE_DISARMED
        I[O_HAC_N] = frame_in_place(tx, HAC_AT, 81, ID_HAC, X_HAC, I[I_HIL_SEQ], sysid, compid) - HAC_AT
    return R_PACKED


# J (int64) of sp_datagram
(J_SYS, J_COMP, J_LAST_SEQ, J_AP_SYS, J_AP_COMP, J_WANT, J_STEP_T, J_HIL_SEQ, J_LOCKSTEP, J_ARMED,
 P_SEQ, P_DROPS, P_CRC_BYTES, P_SAT, P_TX_N) = range(15)
J_SIZE = 15


@kernel
def sp_datagram(data, n, J, C, M, u, tx, f4, u4):
    """The companion's steady datagram (module docstring): the HIL_ACTUATOR_CONTROLS frame's length in tx
    (the clamped controls in C[0:4]), or 0 (declined: nothing changed)."""
    if n <= 12 or data[0] != 0xFD or data[2] != 0:
        return 0
    plen = np.int64(data[1])
    mid = np.int64(data[7]) | (np.int64(data[8]) << 8) | (np.int64(data[9]) << 16)
    if mid != ID_SCT or plen == 0 or plen > N_SCT or 12 + plen != n:
        return 0
    if crc_x25(data, 1, 10 + plen, X_SCT) != (np.int64(data[10 + plen]) | (np.int64(data[11 + plen]) << 8)):
        return 0
    if np.int64(data[5]) != J[J_SYS] or np.int64(data[6]) != J[J_COMP]:
        return 0
    p = 10
    ts = np.int64(get_uint(data, p, plen, 41, 1))
    tc = np.int64(get_uint(data, p, plen, 42, 1))
    if not ((ts == 0 or ts == J[J_AP_SYS]) and (tc == 0 or tc == J[J_AP_COMP])):
        return 0
    if get_uint(data, p, plen, 40, 1) != 0:
        return 0  # group 0 only
    stamp = get_uint(data, p, plen, 0, 8)
    if stamp > np.uint64(_MAX_TIME_US) or np.int64(stamp) != J[J_WANT]:
        return 0  # not the echo of the ODOMETRY this step waits on
    c0 = get_f32(data, p, plen, 8, f4, u4)
    c1 = get_f32(data, p, plen, 12, f4, u4)
    c2 = get_f32(data, p, plen, 16, f4, u4)
    c3 = get_f32(data, p, plen, 20, f4, u4)
    if not math.isfinite(c0 + c1 + c2 + c3):
        return 0
    c0 = -1.0 if c0 < -1.0 else 1.0 if c0 > 1.0 else c0
    c1 = -1.0 if c1 < -1.0 else 1.0 if c1 > 1.0 else c1
    c2 = -1.0 if c2 < -1.0 else 1.0 if c2 > 1.0 else c2
    c3 = 0.0 if c3 < 0.0 else 1.0 if c3 > 1.0 else c3
    armed = J[J_ARMED] != 0
    if armed:
        u0, u1, u2, u3, dmax = mix4(M, c0, c1, c2, c3)
        if (0.5e-9 < dmax < 2e-9) or dmax != dmax:
            return 0  # numpy's own difference decides there (_mix_actuator)
    else:  # disarmed: no outputs (_finish_step)
        u0 = u1 = u2 = u3 = dmax = 0.0
    if not (u0 * u0 + u1 * u1 + u2 * u2 + u3 * u3 < 1e300):
        return 0
    if (_f32_overflows(u0, f4) or _f32_overflows(u1, f4) or _f32_overflows(u2, f4)
            or _f32_overflows(u3, f4)):
        return 0
    # --- the changes
    s = np.int64(data[4])
    seq0 = J[J_LAST_SEQ]
    drops = 0
    if seq0 >= 0:
        gap = (s - seq0 - 1) & 0xFF
        if gap != 0 and gap != 255:
            drops = gap
    J[P_SEQ] = s
    J[P_DROPS] = drops
    J[P_CRC_BYTES] = 10 + plen
    J[P_SAT] = 1 if dmax > 1e-9 else 0
    C[0], C[1], C[2], C[3] = c0, c1, c2, c3
    u[0], u[1], u[2], u[3] = u0, u1, u2, u3
    q = 10
    put_uint(tx, q, J[J_STEP_T], 8)
    put_uint(tx, q + 8, J[J_LOCKSTEP], 8)
    put_f32(tx, q + 16, u0, f4, u4)
    put_f32(tx, q + 20, u1, f4, u4)
    put_f32(tx, q + 24, u2, f4, u4)
    put_f32(tx, q + 28, u3, f4, u4)
    for j in range(48):
        tx[q + 32 + j] = 0
    tx[q + 80] = _MODE_ARMED if armed else _MODE_DISARMED
    size = frame_in_place(tx, 0, 81, ID_HAC, X_HAC, J[J_HIL_SEQ], J[J_AP_SYS], J[J_AP_COMP])
    J[P_TX_N] = size
    return size


# The kernels' arrays by address (libc_kernel.address_table): a call converts 3 arguments, not 12.
HIL_DTYPES = (np.int64, np.float64, np.int64, np.float64, np.float64, np.uint8, np.uint8, np.float32, np.uint32,
              np.float64)  # I, W, S, est16, u, tx, otail, f4, u4, sc
HIL_NDIMS = (1, 1, 2, 1, 1, 1, 1, 1, 1, 1)
SP_DTYPES = (np.int64, np.float64, np.float64, np.float64, np.uint8, np.float32, np.uint32)  # J, C, M, u, tx, f4, u4
SP_NDIMS = (1, 1, 1, 1, 1, 1, 1)


@kernel
def hil_chunk_at(A, data, n):
    """hil_chunk on the arrays of address table ``A`` (HIL_DTYPES) and the chunk data[:n]."""
    return hil_chunk(data, n, _carray(_voidptr(A[0]), (A[1],), np.int64), _carray(_voidptr(A[3]), (A[4],), np.float64),
                     _carray(_voidptr(A[6]), (A[7], A[8]), np.int64), _carray(_voidptr(A[9]), (A[10],), np.float64),
                     _carray(_voidptr(A[12]), (A[13],), np.float64), _carray(_voidptr(A[15]), (A[16],), np.uint8),
                     _carray(_voidptr(A[18]), (A[19],), np.uint8), _carray(_voidptr(A[21]), (A[22],), np.float32),
                     _carray(_voidptr(A[24]), (A[25],), np.uint32), _carray(_voidptr(A[27]), (A[28],), np.float64))


@kernel
def sp_datagram_at(A, data, n):
    """sp_datagram on the arrays of address table ``A`` (SP_DTYPES) and the datagram data[:n]."""
    return sp_datagram(data, n, _carray(_voidptr(A[0]), (A[1],), np.int64),
                       _carray(_voidptr(A[3]), (A[4],), np.float64), _carray(_voidptr(A[6]), (A[7],), np.float64),
                       _carray(_voidptr(A[9]), (A[10],), np.float64), _carray(_voidptr(A[12]), (A[13],), np.uint8),
                       _carray(_voidptr(A[15]), (A[16],), np.float32), _carray(_voidptr(A[18]), (A[19],), np.uint32))


# ----------------------------------------------------------------------------- the Python glue
_PUT_I = struct.Struct("<18q").pack_into  # I[I_SYS:I_HIL_SEQ + 1]
_GET_O = struct.Struct("<14q").unpack_from  # I[O_T:O_HAC_N + 1]
_PUT_J = struct.Struct("<10q").pack_into
_GET_P = struct.Struct("<5q").unpack_from
_GET3 = struct.Struct("3d").unpack_from
_GET4 = struct.Struct("4d").unpack_from
_PUT3 = struct.Struct("3d").pack_into
_PUT9 = struct.Struct("9d").pack_into
_PUT5 = struct.Struct("5d").pack_into
_KIND = {ID_EXT: K_EXT, ID_ESC: K_ESC, ID_ODO: K_ODO, ID_ATT: K_ATT, ID_ATQ: K_ATQ, ID_LPN: K_LPN, ID_HRI: K_HRI,
         ID_GPI: K_GPI}
_KIND_NAME = {K_EXT: "EXTENDED_SYS_STATE", K_ESC: "ESC_STATUS", K_ODO: "ODOMETRY", K_ATT: "ATTITUDE",
              K_ATQ: "ATTITUDE_QUATERNION", K_LPN: "LOCAL_POSITION_NED", K_HRI: "HIGHRES_IMU",
              K_GPI: "GLOBAL_POSITION_INT"}
_UNPACK_SENSOR, _UNPACK_ESC = _SENSOR.unpacker, _ESC.unpacker
_frombuffer, _u8 = np.frombuffer, np.uint8


def _fields(unpacker: Any, data: bytes, off: int, plen: int) -> tuple:
    """The payload tuple core.set_lean gives (MAVLink 2's truncated zeros restored)."""
    size = unpacker.size
    if plen == size:
        return unpacker.unpack_from(data, off)
    return unpacker.unpack(data[off:off + plen] + bytes(size - plen))


def eligible(ap: Any) -> bool:
    """Is this autopilot's configuration the one the kernels fly (the checks that never change)?"""
    cfg = ap.config
    e = cfg.estimator
    if not (JIT_ENABLED and cfg.lockstep and cfg.companion_lockstep and e.kind == "groundtruth"
            and e.prefer_odometry and e.delay_us == 0 and getattr(ap.estimator, "_plain", False)
            and not ap._est_reads_sensor and len(ap.links) == 1 and ap.links[0].conn.signing is None
            and ap.hil.signing is None and hasattr(ap.estimator, "_est16")):
        return False
    return gemv_orders_match()


class FastPath:
    """The compiled steady step of one MockAutopilot (module docstring): ``hil`` / ``api`` take an input and
    return True, or return False having changed nothing (the caller's Python path then takes it)."""

    def __init__(self, ap: Any) -> None:
        from . import autopilot as _ap_module
        from .estimator import _TruthSample

        self.ap = ap
        self._apm = _ap_module
        self._sample = _TruthSample
        self.I = np.zeros(I_SIZE, np.int64)
        self.W = np.zeros(W_SIZE)
        self.S = np.zeros((64, 4), np.int64)
        self.tx = np.zeros(2048, np.uint8)
        self.J = np.zeros(J_SIZE, np.int64)
        self.C = np.zeros(4)
        self.tx2 = np.zeros(128, np.uint8)
        self.f4 = np.zeros(1, np.float32)
        self.u4 = self.f4.view(np.uint32)
        self.sc = np.zeros(16)
        self._M0 = np.zeros(64)  # (the mixer's place in the table when disarmed: not read)
        self.otail = np.frombuffer(ap._odometry_tail, np.uint8).copy()
        self._hil_arrays: tuple = ()  # (est16, u) of the table below (the autopilot replaces them on a reset)
        self._hil_A: Any = None
        self._sp_arrays: tuple = ()  # (M, u)
        self._sp_A: Any = None
        self.dirty = True  # S no longer mirrors the plan's streams (Python's _emit_streams may have run)
        self._plan: Any = None
        self._rows: list = []  # (row, stream, kind) of the packed kinds
        self._geo: Any = None
        self._origin: Any = None
        self._kf: Any = None
        self._home: Any = None
        self._limits_dirty = True
        self.taken_hil = self.taken_api = self.declined_hil = self.declined_api = 0
        self.taken_by_state = [0, 0, 0]  # chunks taken in flight, on the ground answered at once, ... waiting
        ap.params.on_change(self._on_param)

    def _on_param(self, _name: str, _value: float) -> None:
        self._limits_dirty = True

    def _sync_plan(self, ln: Any) -> bool:
        plan = ln.plan
        if len(plan) > self.S.shape[0]:
            return False
        if plan is not self._plan:
            self._kinds = [_KIND.get(mid, K_NONE) for _st, mid, _fast in plan]
            self._rows = [(r, plan[r][0], kind) for r, kind in enumerate(self._kinds) if kind != K_NONE]
            self._pack_rows = struct.Struct(f"<{4 * len(plan)}q").pack_into
            self._plan = plan
        flat = []
        for (st, _mid, _fast), kind in zip(plan, self._kinds):
            flat += (st.interval_us, st.next_due_us, kind, 1 if st.once else 0)
        self._pack_rows(self.S, 0, *flat)
        self.dirty = False
        return True

    # ------------------------------------------------------------------ the simulator's chunk
    def hil(self, data: Any, now_us: int) -> bool:
        ap = self.ap
        if (type(data) is not bytes or ap._pending_T is not None or ap._wait_T is not None or not ap._hil_connected
                or ap.failsafe or ap._landed_since is not None or ap._api_silent or not ap._gate_open
                or ap._home_enu is None or not ap._odom_per_step or not ap._truth_per_step or ap._hil_step_us is None
                or ap._last_hil_t < 0 or ap._last_odom_t != ap._last_hil_t):
            # (_last_odom_t: a rejected ODOMETRY stamped ahead makes Python run the next cycle at its truth)
            return self._decline_hil()
        ln = ap.links[0]
        if ap.armed:  # the offboard flight: in the air, a lockstep companion
            if ap.landed or ap.mode != "OFFBOARD" or ap._sp_last_t is None or not ln.lockstep_peer:
                return self._decline_hil()
            idle = 0
        else:  # disarmed on the ground: answered at once, or (a lockstep companion) when its setpoint comes
            if not ap.landed or ap.mode not in ("HOLD", "LAND"):
                return self._decline_hil()
            idle = 2 if ln.lockstep_peer else 1
        hil = ap.hil
        est = ap.estimator
        e = ap.estimate
        ls = hil._last_seq
        q = est._queue
        nq = len(q)
        od = est._odom  # (ODOMETRY whose truth never came: none may be this step's, which is > _last_hil_t)
        if (hil._buf or hil._events or hil._lean is None or (od and max(od) > ap._last_hil_t)
                or est._odom_origin is None
                or est._geo is None or e is not est.estimate or not (e.attitude_valid and e.position_valid)
                or e.position_m.base is not est._est16 or len(data) < 12 or not 0 < nq <= 2
                or (nq == 2 and q[0].t_us > q[1].t_us)):
            return self._decline_hil()
        if self.dirty or ln.plan is not self._plan:
            if not self._sync_plan(ln):
                return self._decline_hil()
        W = self.W
        geo = est._geo
        if geo is not self._geo:
            _PUT5(W, 8 * W_LON0, geo._lon0, geo._lat0, geo._alt0, geo._r_lon, geo._r_lat)
            W[W_L] = est.config.dequantize_gain
            self._geo = geo
        o = est._odom_origin
        if o is not self._origin:
            _PUT3(W, 8 * W_O0, *o)
            self._origin = o
        kf = est._kf
        has_kf = kf is not None
        if kf is not self._kf and has_kf:
            _PUT9(W, 8 * W_KP, *kf[1], *kf[2], *kf[3])
        self._kf = kf
        home = ap._home_enu
        if home is not self._home:
            W[W_HOME_Z] = home[2]
            self._home = home
        lim = ap._limits
        if self._limits_dirty:
            _PUT3(W, 8 * W_MAX_CLIMB, lim.max_climb, lim.xy_vel_max, lim.low_throttle)
            self._limits_dirty = False
        key = (data[5], data[6])  # the first frame's sender (the kernel takes only frames of one sender)
        lseq = ls.get(key, -1)
        mav = ln.conn.mav
        I = self.I
        spl = ap._sp_last_t
        try:
            _PUT_I(I, 0, key[0], key[1], lseq, ap._last_hil_t, ap._truth_due_T, ap._hil_offset_us, q[-1].t_us,
                   -1 if spl is None else spl, lim.of_loss_us, -1 if ap._next_vehicle_heartbeat_us is None else
                   ap._next_vehicle_heartbeat_us, kf[0] if has_kf else -1, 1 if has_kf else 0, mav.seq,
                   mav.srcSystem, mav.srcComponent, len(self._plan), idle, hil.mav.seq)
        except struct.error:  # a value beyond int64 (none the Python path keeps should be): its step, not ours
            return self._decline_hil()
        n = len(data)
        e16, u = est._est16, ap._u
        arrs = self._hil_arrays
        if not arrs or arrs[0] is not e16 or arrs[1] is not u:
            self._hil_A = address_table((I, W, self.S, e16, u, self.tx, self.otail, self.f4, self.u4, self.sc),
                                        HIL_DTYPES, HIL_NDIMS)
            self._hil_arrays = (e16, u)
        r = hil_chunk_at(self._hil_A, _frombuffer(data, _u8), n)
        if r == R_DECLINED:
            return self._decline_hil()
        self.taken_hil += 1
        self.taken_by_state[idle] += 1
        T, seq, drops, crcb, s_off, s_len, e_off, e_len, tx_n, _packed, lseq2, kf_set, mask, hac_n = _GET_O(I, 8 * O_T)
        # --- receive_data / _lean_run's accounting
        ap._host_us = now_us
        st = hil.statistics
        st.bytes_in += n
        st.candidates += 4
        st.crc_bytes += crcb
        st.frames_in += 4
        mi = st.messages_in
        for name in ("HIL_SENSOR", "HIL_STATE_QUATERNION", "ESC_STATUS", "ODOMETRY"):
            mi[name] = mi.get(name, 0) + 1
        if drops:
            st.drops += drops
        ls[key] = seq
        # --- _on_hil_fields: HIL_SENSOR
        ast = ap.statistics
        ast.hil_sensor_in += 1
        ap._last_hil_t = T
        ap._last_sensor = _fields(_UNPACK_SENSOR, data, s_off, s_len)
        ap._pending_host_us = now_us
        # HIL_STATE_QUATERNION (on_truth_fields), ESC_STATUS, ODOMETRY (on_odometry_fields: the sample's pose)
        if kf_set:
            est._kf = self._kf = (T, _GET3(W, 8 * W_FP), _GET3(W, 8 * W_FV), _GET3(W, 8 * W_FA))
        q.append(self._sample(T, _GET3(W, 8 * W_OP), _GET3(W, 8 * W_OV), _GET4(W, 8 * W_Q), _GET3(W, 8 * W_RATES)))
        while len(q) > 2 and q[1].t_us <= T:
            q.popleft()
        ap._last_truth_t = T
        ap._esc = _fields(_UNPACK_ESC, data, e_off, e_len)
        ap._last_odom_t = T
        # --- _run_cycle
        t = T + ap._hil_offset_us
        ap.t_us = t
        ast.cycles += 1
        ap._last_cycle_host_us = now_us
        e.t_us = t
        ap._step_T = T
        if spl is not None and t - spl > 500_000:
            ap._sp_stream_start = None  # (_commander: the setpoint stream has to start over)
        cfg = ap.config
        if r == R_STREAMS:
            self.dirty = True
            if ap._emit_streams(t):
                ap._wait_T = T
                ap._wait_start_us = now_us
                ap._wait_deadline_us = now_us + cfg.companion_wait_us
                ast.companion_waits += 1
            else:
                ap._finish_step(now_us)
            return True
        S = self.S
        cst = ln.conn.statistics
        mo = cst.messages_out
        k = 0
        for row, stream, kind in self._rows:
            if mask >> kind & 1:  # (sent, so due: its next time moved on)
                stream.next_due_us = int(S[row, 1])
                k += 1
                name = _KIND_NAME[kind]
                mo[name] = mo.get(name, 0) + 1
        cst.frames_out += k
        cst.bytes_out += tx_n
        mav.seq = lseq2
        if tx_n:
            ln.out.append(self.tx[:tx_n].tobytes())
        if mask >> K_ODO & 1:
            ln.recent_odometry.append(t)
        if idle != 1:
            ap._wait_T = T
            ap._wait_start_us = now_us
            ap._wait_deadline_us = now_us + cfg.companion_wait_us
            ast.companion_waits += 1
            return True
        # _finish_step, disarmed (the zero outputs are in ap._u)
        ap._wait_gate = False
        self._actuators_out(self.tx[HAC_AT:HAC_AT + hac_n], t)
        return True

    def _actuators_out(self, frame: np.ndarray, t: int) -> None:
        """_finish_step's end for the HIL_ACTUATOR_CONTROLS frame a kernel packed: its send, counts and the
        consumed charge over the vehicle time since the last step (A * s -> mAh)."""
        ap = self.ap
        hil = ap.hil
        hst = hil.statistics
        hst.frames_out += 1
        hst.bytes_out += frame.size
        hmo = hst.messages_out
        hmo["HIL_ACTUATOR_CONTROLS"] = hmo.get("HIL_ACTUATOR_CONTROLS", 0) + 1
        hmav = hil.mav
        hmav.seq = (hmav.seq + 1) & 0xFF
        ap._hil_out.append(frame.tobytes())
        ap.statistics.actuator_out += 1
        bt = ap._battery_t_us
        ap._battery_mah = consumed_mah(ap._battery_mah, ap._battery_a, t, -1 if bt is None else bt)
        ap._battery_t_us = t

    def _decline_hil(self) -> bool:
        self.declined_hil += 1
        self.dirty = True  # the Python path may run _emit_streams
        return False

    # ------------------------------------------------------------------ the companion's datagram
    def api(self, data: Any, now_us: int, link: int) -> bool:
        ap = self.ap
        if link != 0 or type(data) is not bytes or ap._wait_T is None or ap._wait_gate:
            return self._decline_api()
        armed = ap.armed
        ln = ap.links[0]
        conn = ln.conn
        cfg = ap.config
        sent = ln.recent_odometry
        ls = conn._last_seq
        fc = ap.flight
        mixer = fc._mixer
        mk = fc._mix_k
        if (ln.param_queue or conn._events or conn._buf or conn._lean is None or not sent or sent[-1] != ap.t_us
                or len(data) < 12 or (cfg.max_datagram_bytes and len(data) > cfg.max_datagram_bytes)):
            return self._decline_api()
        if armed and (ap.mode != "OFFBOARD" or mixer is None or mk is None or mk[0] is not mixer or mk[1] is None
                      or type(mixer).mix_with_status is not mk[2] or not (fc._pid is None or fc._pid_finite)
                      or self._apm._MIXER_KERNEL is None):
            return self._decline_api()  # (armed: flown by the compiled mixer, as _mix_actuator does)
        key = (data[5], data[6])  # the frame's sender (the kernel checks the header)
        lseq = ls.get(key, -1)
        sysid = key[0]
        if sysid == 0 or (ap._trusted_ids and sysid not in ap._trusted_ids):
            return self._decline_api()
        hil = ap.hil
        hmav = hil.mav
        mav = conn.mav
        J = self.J
        try:
            _PUT_J(J, 0, sysid, key[1], lseq, cfg.system_id, cfg.component_id, ap.t_us, ap._step_T, hmav.seq, 1,
                   1 if armed else 0)
        except struct.error:  # (as in hil)
            return self._decline_api()
        n = len(data)
        M, u = (mk[1] if armed else self._M0), ap._u
        arrs = self._sp_arrays
        if not arrs or arrs[0] is not M or arrs[1] is not u:
            self._sp_A = address_table((J, self.C, M, u, self.tx2, self.f4, self.u4), SP_DTYPES, SP_NDIMS)
            self._sp_arrays = (M, u)
        size = sp_datagram_at(self._sp_A, _frombuffer(data, _u8), n)
        if not size:
            return self._decline_api()
        self.taken_api += 1
        seq, drops, crcb, sat, _n = _GET_P(J, 8 * P_SEQ)
        ap._host_us = now_us
        st = conn.statistics
        st.bytes_in += n
        st.candidates += 1
        st.crc_bytes += crcb
        st.frames_in += 1
        mi = st.messages_in
        mi["SET_ACTUATOR_CONTROL_TARGET"] = mi.get("SET_ACTUATOR_CONTROL_TARGET", 0) + 1
        if drops:
            st.drops += drops
        ls[key] = seq
        # _on_actuator_fields, _note_setpoint
        ast = ap.statistics
        ast.setpoints_in += 1
        t = ap.t_us
        last = ap._sp_last_t
        if last is None or t - last > 500_000 or ap._sp_stream_start is None:
            ap._sp_stream_start = t
        ap._sp_last_t = t
        ap._sp_link = ln.index
        sp = ap._setpoint
        sp.kind = "actuator"
        controls = _GET4(self.C, 0)
        sp.controls = controls
        sp.stamp_us = t
        ln.lockstep_peer = True
        ast.companion_matched += 1
        waited = now_us - ap._wait_start_us
        ast.companion_wait_total_us += waited
        if waited > ast.companion_wait_max_us:
            ast.companion_wait_max_us = waited
        # _finish_step (the motor outputs are in ap._u)
        ap._wait_T = None
        ap._wait_gate = False
        if armed:  # (_FlightControl.outputs)
            if sat:
                ast.mixer_saturations += 1
            ap._controls = controls
        self._actuators_out(self.tx2[:size], t)
        return True

    def _decline_api(self) -> bool:
        self.declined_api += 1
        self.dirty = True
        return False


def attach(ap: Any) -> FastPath | None:
    """Give ``ap`` (a MockAutopilot) the compiled steady step when its configuration is the kernels' (and
    QUADLINK_AP_FAST is not 0); the FastPath, or None (the Python path alone)."""
    import os

    if os.environ.get("QUADLINK_AP_FAST", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    try:
        if not eligible(ap):
            return None
        fp = FastPath(ap)
        # compile (or load) both kernels now, on inputs they decline: not in a lockstep step
        empty = np.frombuffer(bytes(16), np.uint8)  # (read-only, as the received bytes' view)
        M = np.zeros(64)
        hil_chunk_at(address_table((fp.I, fp.W, fp.S, ap.estimator._est16, ap._u, fp.tx, fp.otail, fp.f4, fp.u4,
                                    fp.sc), HIL_DTYPES, HIL_NDIMS), empty, 0)
        sp_datagram_at(address_table((fp.J, fp.C, M, ap._u, fp.tx2, fp.f4, fp.u4), SP_DTYPES, SP_NDIMS), empty, 0)
    except Exception:  # noqa: BLE001 - a kernel that does not build: the Python path flies, with the same results
        return None
    ap._steady = fp
    return fp
