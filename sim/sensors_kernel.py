"""Compiled sensor suite: sim.sensors.SensorSuite.update as a kernel over flat arrays.

How it works: ``pack_sensors(suite)`` reads a SensorSuite (after ``reset``)
into C (parameters, read only) and SS (state: IMU biases, the schedule, the
GPS delay FIFO as a ring buffer). The caller builds
``sim.noise.NoiseBuffer(suite.rng, "normal")`` (the suite's rng, or one seeded
alike) and, before a batch of calls, ``ensure``s
``n_calls * sensor_draws_per_call(C)`` values. ``sensors_update`` then samples
exactly what ``suite.update`` samples (same schedule, same draws in the same
order, same bias random walk; tests/test_sensors_kernel.py: bit-identical)
and writes into ``out`` (OUT_SIZE) the latest sample of each sensor produced
by the call, with per-sensor counts; a sensor that produced nothing keeps its
previous values there.

out layout (O_* constants):
    O_N_IMU, O_N_BARO, O_N_MAG, O_N_GPS   samples of each sensor produced by this call
    O_IMU_T  [us], O_IMU_F (3) specific force FLU [m/s^2], O_IMU_G (3) gyro FLU [rad/s]
    O_BARO_T [us], O_BARO_P [Pa], O_BARO_TEMP [C], O_BARO_ALT [m MSL]
    O_MAG_T  [us], O_MAG_B (3) field FLU [gauss]
    O_GPS_T  [us] (delivery time), O_GPS_LAT, O_GPS_LON [deg], O_GPS_ALT [m MSL],
             O_GPS_VEL (3) world [m/s], O_GPS_EPH, O_GPS_EPV [m], O_GPS_FIX, O_GPS_SATS
Several GPS fixes delivered by one call (only when calls skip ticks) count in
O_N_GPS; out holds the last.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files; a change there must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("sim/sensors.py",))
from .sensors import ISA_EXPONENT, ISA_K_PER_M, ISA_LAPSE_K_PER_M, ISA_P0_PA, ISA_T0_C, NEVER, SensorSuite

# ---------------------------------------------------------------- C layout (parameters)
_C_ENABLED = 0
_C_PER = 1  # periods [us] of imu, baro, mag, gps (4); 0: off
_C_DELAY = 5  # GPS delay [us]
_C_ACC_SD = 6
_C_GYR_SD = 7
_C_ACC_RW = 8
_C_GYR_RW = 9
_C_BARO_SD = 10
_C_MAG_SD = 11
_C_GPS_H = 12
_C_GPS_V = 13
_C_GPS_VEL = 14
_C_G = 15  # gravity [m/s^2]
_C_HOME_ALT = 16
_C_HOME_LAT = 17
_C_HOME_LON = 18
_C_R_LAT = 19
_C_R_LON = 20
_C_HAS_T = 21  # 1: fixed baro temperature _C_T; 0: ISA
_C_T = 22
_C_FIELD = 23  # earth field, world (3) [gauss]
_C_EPH = 26
_C_EPV = 27
_C_FIX = 28
_C_SATS = 29
_C_FIFO_CAP = 30
C_SIZE = 31

# ---------------------------------------------------------------- SS layout (state)
_SS_BA = 0  # accelerometer bias (3)
_SS_BG = 3  # gyro bias (3)
_SS_STARTED = 6  # 0: no call yet (Python's _due None)
_SS_DUE = 7  # next sample time of imu, baro, mag, gps (4) [us]; NEVER: off
_SS_NEXT_ANY = 11
_SS_FIFO_HEAD = 12
_SS_FIFO_LEN = 13
_SS_FIFO = 14  # ring of _FIFO_ENTRY: due [us], lat, lon, alt, vx, vy, vz
_FIFO_ENTRY = 7

# ---------------------------------------------------------------- out layout
O_N_IMU, O_N_BARO, O_N_MAG, O_N_GPS = 0, 1, 2, 3
O_IMU_T = 4
O_IMU_F = 5
O_IMU_G = 8
O_BARO_T = 11
O_BARO_P = 12
O_BARO_TEMP = 13
O_BARO_ALT = 14
O_MAG_T = 15
O_MAG_B = 16
O_GPS_T = 19
O_GPS_LAT = 20
O_GPS_LON = 21
O_GPS_ALT = 22
O_GPS_VEL = 23
O_GPS_EPH = 26
O_GPS_EPV = 27
O_GPS_FIX = 28
O_GPS_SATS = 29
OUT_SIZE = 30

_NEVER_F = float(NEVER)  # 2^62: exact in float64
_INV_EXP = 1.0 / ISA_EXPONENT


def pack_sensors(suite: SensorSuite) -> tuple[np.ndarray, np.ndarray]:
    """(C, SS) of a SensorSuite, read from the object (its state as it holds it; call after reset).

    The FIFO holds every fix that can be pending at once: the fixes taken in
    one GPS delay (at most delay // period + 2, the sample times being distinct
    multiples of the period) plus the one taken at the current tick.
    """
    if suite._out:
        raise ValueError("pack_sensors: the suite holds undrained samples; pack right after reset/drain")
    c = suite.config
    gps_p = suite._gps_us
    cap = (suite._gps_delay_us // gps_p + 4) if gps_p else 1
    cap = max(cap, len(suite._gps_fifo) + 1)
    C = np.zeros(C_SIZE)
    C[_C_ENABLED] = 1.0 if c.enabled else 0.0
    C[_C_PER:_C_PER + 4] = suite._periods
    C[_C_DELAY] = suite._gps_delay_us
    C[_C_ACC_SD], C[_C_GYR_SD] = suite._acc_sd, suite._gyr_sd
    C[_C_ACC_RW], C[_C_GYR_RW] = suite._acc_rw_sd, suite._gyr_rw_sd
    C[_C_BARO_SD], C[_C_MAG_SD] = suite._baro_sd, suite._mag_sd
    C[_C_GPS_H], C[_C_GPS_V], C[_C_GPS_VEL] = suite._gps_h_sd, suite._gps_v_sd, suite._gps_vel_sd
    C[_C_G] = suite.gravity_m_s2
    C[_C_HOME_ALT], C[_C_HOME_LAT], C[_C_HOME_LON] = c.home.alt_m, c.home.lat_deg, c.home.lon_deg
    C[_C_R_LAT], C[_C_R_LON] = suite._r_lat, suite._r_lon
    if c.baro.temperature_C is not None:
        C[_C_HAS_T], C[_C_T] = 1.0, float(c.baro.temperature_C)
    C[_C_FIELD:_C_FIELD + 3] = suite._field
    C[_C_EPH], C[_C_EPV] = c.gps.eph_m, c.gps.epv_m
    C[_C_FIX], C[_C_SATS] = c.gps.fix_type, c.gps.satellites
    C[_C_FIFO_CAP] = cap

    SS = np.zeros(_SS_FIFO + _FIFO_ENTRY * cap)
    SS[_SS_BA:_SS_BA + 3] = suite._acc_bias
    SS[_SS_BG:_SS_BG + 3] = suite._gyr_bias
    if suite._due is not None:
        SS[_SS_STARTED] = 1.0
        SS[_SS_DUE:_SS_DUE + 4] = suite._due
    SS[_SS_NEXT_ANY] = suite._next_any
    for k, (due, f) in enumerate(suite._gps_fifo):
        e = _SS_FIFO + _FIFO_ENTRY * k
        SS[e] = due
        SS[e + 1:e + 4] = f[0:3]
        SS[e + 4:e + 7] = f[3]
    SS[_SS_FIFO_LEN] = len(suite._gps_fifo)
    return C, SS


def sensor_draws_per_call(C: np.ndarray) -> int:
    """The most normal draws one ``sensors_update`` call takes (IMU 12, baro 1, mag 3, GPS 6 when on)."""
    if C[_C_ENABLED] == 0.0:
        return 0
    return sum(n for n, p in zip((12, 1, 3, 6), C[_C_PER:_C_PER + 4]) if p > 0)


@kernel
def _wrap_deg(a: float) -> float:
    """sim.sensors._wrap_deg (numba's float % is Python's)."""
    return a if -180.0 <= a < 180.0 else (a + 180.0) % 360.0 - 180.0


@kernel
def sensors_update(C: np.ndarray, SS: np.ndarray, t_us: int, pos3: np.ndarray, vel3: np.ndarray,
                   quat4: np.ndarray, rates3: np.ndarray, acc3: np.ndarray, noise: np.ndarray,
                   cursor: np.ndarray, out: np.ndarray) -> int:
    """``suite.update(t_us, pos, vel, quat, rates, acc)``; returns the number of samples produced.

    Samples go into out (module docstring); noise from ``noise[cursor[0]]`` on.
    """
    out[O_N_IMU] = out[O_N_BARO] = out[O_N_MAG] = out[O_N_GPS] = 0.0
    if t_us < SS[_SS_NEXT_ANY] or C[_C_ENABLED] == 0.0:
        return 0
    if SS[_SS_STARTED] == 0.0:  # first call: each sensor's first multiple of its period at or after t_us
        for i in range(4):
            p = int(C[_C_PER + i])
            SS[_SS_DUE + i] = (-(-t_us // p) * p) if p != 0 else _NEVER_F
        SS[_SS_STARTED] = 1.0
    imu = t_us >= SS[_SS_DUE]
    baro = t_us >= SS[_SS_DUE + 1]
    mag = t_us >= SS[_SS_DUE + 2]
    gps = t_us >= SS[_SS_DUE + 3]
    for i in range(4):
        if t_us >= SS[_SS_DUE + i]:
            p = int(C[_C_PER + i])
            nxt = int(SS[_SS_DUE + i]) + p
            SS[_SS_DUE + i] = nxt if nxt > t_us else (t_us // p + 1) * p  # skip missed ones
    produced = 0
    if imu or baro or mag or gps:
        k = cursor[0]
        cursor[0] = k + 12 * imu + baro + 3 * mag + 6 * gps
        r00 = r01 = r02 = r10 = r11 = r12 = r20 = r21 = r22 = 0.0
        if imu or mag:  # sim.sensors._rotation_floats
            w, x, y, z = quat4[0], quat4[1], quat4[2], quat4[3]
            r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
            r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
            r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        if imu:  # _sample_imu: n = 3 accel, 3 gyro white noise; 3 + 3 bias random walk
            ax, ay, az = acc3[0], acc3[1], acc3[2]
            az += C[_C_G]
            sa, sg = C[_C_ACC_SD], C[_C_GYR_SD]
            out[O_IMU_T] = t_us
            out[O_IMU_F] = r00 * ax + r10 * ay + r20 * az + SS[_SS_BA] + sa * noise[k]
            out[O_IMU_F + 1] = r01 * ax + r11 * ay + r21 * az + SS[_SS_BA + 1] + sa * noise[k + 1]
            out[O_IMU_F + 2] = r02 * ax + r12 * ay + r22 * az + SS[_SS_BA + 2] + sa * noise[k + 2]
            out[O_IMU_G] = rates3[0] + SS[_SS_BG] + sg * noise[k + 3]
            out[O_IMU_G + 1] = rates3[1] + SS[_SS_BG + 1] + sg * noise[k + 4]
            out[O_IMU_G + 2] = rates3[2] + SS[_SS_BG + 2] + sg * noise[k + 5]
            wa, wg = C[_C_ACC_RW], C[_C_GYR_RW]
            for i in range(3):  # the bias walks after the sample
                SS[_SS_BA + i] += wa * noise[k + 6 + i]
                SS[_SS_BG + i] += wg * noise[k + 9 + i]
            out[O_N_IMU] = 1.0
            produced += 1
            k += 12
        if baro:  # _sample_baro with isa_pressure_Pa / isa_temperature_C / isa_altitude_m
            h = C[_C_HOME_ALT] + pos3[2]
            pr = ISA_P0_PA * (1.0 - ISA_K_PER_M * h) ** ISA_EXPONENT + C[_C_BARO_SD] * noise[k]
            out[O_BARO_T] = t_us
            out[O_BARO_P] = pr
            out[O_BARO_TEMP] = (ISA_T0_C - ISA_LAPSE_K_PER_M * h) if C[_C_HAS_T] == 0.0 else C[_C_T]
            out[O_BARO_ALT] = (1.0 - (pr / ISA_P0_PA) ** _INV_EXP) / ISA_K_PER_M
            out[O_N_BARO] = 1.0
            produced += 1
            k += 1
        if mag:  # _sample_mag: R^T m_world + noise
            mx, my, mz = C[_C_FIELD], C[_C_FIELD + 1], C[_C_FIELD + 2]
            s = C[_C_MAG_SD]
            out[O_MAG_T] = t_us
            out[O_MAG_B] = r00 * mx + r10 * my + r20 * mz + s * noise[k]
            out[O_MAG_B + 1] = r01 * mx + r11 * my + r21 * mz + s * noise[k + 1]
            out[O_MAG_B + 2] = r02 * mx + r12 * my + r22 * mz + s * noise[k + 2]
            out[O_N_MAG] = 1.0
            produced += 1
            k += 3
        if gps:  # _measure_gps: n = 3 position (east, north, up), 3 velocity; into the FIFO
            x = pos3[0] + C[_C_GPS_H] * noise[k]
            y = pos3[1] + C[_C_GPS_H] * noise[k + 1]
            z = pos3[2] + C[_C_GPS_V] * noise[k + 2]
            cap = int(C[_C_FIFO_CAP])
            e = _SS_FIFO + _FIFO_ENTRY * ((int(SS[_SS_FIFO_HEAD]) + int(SS[_SS_FIFO_LEN])) % cap)
            SS[e] = t_us + int(C[_C_DELAY])
            SS[e + 1] = C[_C_HOME_LAT] + math.degrees(y / C[_C_R_LAT])
            SS[e + 2] = _wrap_deg(C[_C_HOME_LON] + math.degrees(x / C[_C_R_LON]))
            SS[e + 3] = C[_C_HOME_ALT] + z
            sv = C[_C_GPS_VEL]
            SS[e + 4] = vel3[0] + sv * noise[k + 3]
            SS[e + 5] = vel3[1] + sv * noise[k + 4]
            SS[e + 6] = vel3[2] + sv * noise[k + 5]
            SS[_SS_FIFO_LEN] += 1.0
    # Deliver the fixes that are due (at this tick's time).
    cap = int(C[_C_FIFO_CAP])
    while SS[_SS_FIFO_LEN] > 0.0:
        head = int(SS[_SS_FIFO_HEAD])
        e = _SS_FIFO + _FIFO_ENTRY * head
        if SS[e] > t_us:
            break
        out[O_GPS_T] = t_us
        out[O_GPS_LAT], out[O_GPS_LON], out[O_GPS_ALT] = SS[e + 1], SS[e + 2], SS[e + 3]
        out[O_GPS_VEL], out[O_GPS_VEL + 1], out[O_GPS_VEL + 2] = SS[e + 4], SS[e + 5], SS[e + 6]
        out[O_GPS_EPH], out[O_GPS_EPV] = C[_C_EPH], C[_C_EPV]
        out[O_GPS_FIX], out[O_GPS_SATS] = C[_C_FIX], C[_C_SATS]
        out[O_N_GPS] += 1.0
        produced += 1
        SS[_SS_FIFO_HEAD] = (head + 1) % cap
        SS[_SS_FIFO_LEN] -= 1.0
    nxt = SS[_SS_DUE]
    for i in range(1, 4):
        if SS[_SS_DUE + i] < nxt:
            nxt = SS[_SS_DUE + i]
    head_due = SS[_SS_FIFO + _FIFO_ENTRY * int(SS[_SS_FIFO_HEAD])] if SS[_SS_FIFO_LEN] > 0.0 else _NEVER_F
    SS[_SS_NEXT_ANY] = nxt if nxt < head_due else head_due
    return produced
