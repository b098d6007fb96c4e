"""The companion's fused flying step: one compiled call per ODOMETRY datagram (bridge.mavlink.offboard).

In the ``flying`` phase of a lean companion (actuators interface, a compiled
controller, the reference on its kernel) a steady control step is one
datagram in (ODOMETRY, ESC_STATUS, EXTENDED_SYS_STATE and whatever streams are
due, all from the autopilot) and one SET_ACTUATOR_CONTROL_TARGET out.
``fused_step`` does all of it in one call (and, in the phases that answer every ODOMETRY with the
neutral setpoint, the prestream and the autopilot's landing, all but the control): it frames and decodes the datagram
(offboard._scan_datagram), takes the frames in order as ``_take_frames`` does,
makes the measurement, samples the reference, steps the controller's kernel,
inverts PX4's mixer, packs the setpoint and fills the log row; the counters
go to the int array ``I`` and are folded into the companion's statistics when
it leaves the fused step (``OffboardCompanion._fused_leave``). Whatever the
Python path would do differently (a frame of another id or system, a second
ODOMETRY, a vehicle-time heartbeat due, a clock jump, an unusable ODOMETRY,
the end of the reference) makes it return 0 before it changes anything: the
companion leaves the fused step and the datagram goes the Python way.

The three numpy BLAS products of the Python path (the quaternion's norm
``q.dot(q)``, the twist's rotation ``R @ v``, the mixer's inverse ``inv @ rel``)
are computed here in the summation order OpenBLAS's kernels use on this
machine (fused multiply-adds, pairwise for 4); ``blas_order_matches`` checks
that order against numpy on random inputs, and the companion uses the fused
step only where it holds (other BLAS builds keep the Python path).
"""

from __future__ import annotations

import math

import numpy as np

from controllers.kernel_layout import M_HAS_ROTOR, M_LANDED, M_ROTOR
from controllers.outer_loop_kernel import outer_loop_step
from controllers.px4_pid_kernel import px4_pid_step
from controllers.reference_kernel import reference_sample
from sim.exact_math import fma as _fma  # a * b + c rounded once: the instruction OpenBLAS's kernels use
from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

from .offboard import (m, _K_ESC, _K_EXT_STATE, _K_ODOMETRY, _V_CHILD, _V_ESC_INDEX, _V_FINITE, _actuator_setpoint,
                       _log_row, _odometry_measure, _pack_setpoint, _scan_datagram, _thrusts)

# numba compiles in the kernels of these files (and the constants they take from theirs)
refresh_cache_on_change(__file__, (
    "bridge/mavlink/offboard.py", "bridge/mavlink/wire_kernel.py", "controllers/kernel_layout.py",
    "controllers/outer_loop_kernel.py", "controllers/outer_loop.py", "controllers/differentiators.py",
    "controllers/estimators.py", "controllers/allocation.py", "controllers/px4_pid_kernel.py",
    "controllers/px4_pid.py", "controllers/px4_mixer.py", "controllers/px4_mixer_kernel.py", "sim/exact_math.py",
    "controllers/reference_kernel.py", "controllers/reference.py", "bridge/mavlink/libc_kernel.py"))

from .libc_kernel import address_table as _address_table
from .libc_kernel import carray as _carray
from .libc_kernel import voidptr as _voidptr

# I: the fused step's integer state and counters (int64), copied in when the companion enters the fused
# step and out when it leaves (-1: None)
(I_TS, I_TC, I_LAST_SEQ, I_LAST_ODOM, I_HB_VEH, I_HB_IV, I_T0, I_LAST_CTRL, I_PERIOD_MIN, I_ROTOR_T, I_LANDED,
 I_ODOM_IN, I_ODOM_FIRST, I_ODOM_LAST, I_ODOM_IVMAX, I_CTRL_STEPS, I_SAT_STEPS, I_UNREPRO, I_SP_SENT,
 I_FRAMES_IN, I_BYTES_IN, I_CAND, I_CRC_BYTES, I_DROPS, I_FRAMES_OUT, I_BYTES_OUT, I_SP_COUNT, I_SEQ, I_SYSID,
 I_COMPID, I_LOG_N, I_LOG_CAP, I_N_FIXED, I_USE_ROTOR, I_CTRL_KIND, I_N_ROT, I_STEPS, I_IU, I_IUU, I_ISAT,
 I_HAS_ROTOR_MEAS, I_LANDED_MEAS, I_MODE, I_PRESTREAM_END) = range(44)
I_SIZE = 44
# I_MODE: the phase the fused step answers for. FLYING: the control step; PRESTREAM (until its end) and
# LANDING (the autopilot lands; until the ground is reported): the neutral setpoint
MODE_FLYING, MODE_PRESTREAM, MODE_LANDING = 0, 1, 2
CTRL_OUTER, CTRL_PX4_PID = 0, 1
# W: float64 state and scratch
W_ORIGIN, W_ROTOR_AGE, W_DURATION, W_THR_F, W_SP, W_QN, W_V, W_Q, W_REL, W_X = 0, 3, 4, 5, 6, 10, 14, 17, 21, 25
W_SIZE = 29
_BODY_FRD = float(m.MAV_FRAME_BODY_FRD)  # ODOMETRY's child_frame_id of a twist in the body frame (PX4 v1.13)
_ON_GROUND = int(m.MAV_LANDED_STATE_ON_GROUND)
_T_MAX = 1 << 53  # times (us) beyond exact float64 or int64 comparisons: the Python path's


@kernel
def dot4_blas(a):
    """numpy's ``a.dot(a)`` of 4 float64 (OpenBLAS ddot's tail loop: a chain of fused multiply-adds)."""
    s = a[0] * a[0]
    s = _fma(a[1], a[1], s)
    s = _fma(a[2], a[2], s)
    return _fma(a[3], a[3], s)


@kernel
def gemv3_blas(r0, r1, r2, x0, x1, x2):
    """One row of numpy's (3, 3) @ (3,) (OpenBLAS dgemv_t's 3-element tail)."""
    # + 0.0: BLAS adds the sum to a zeroed output, so an all-zero row of products is +0.0, never -0.0
    return _fma(r2, x2, _fma(r0, x0, r1 * x1)) + 0.0


@kernel
def gemv4_blas(A, x, out):
    """numpy's ``A @ x`` for (4, 4) @ (4,) into out (OpenBLAS dgemv_t's 4-lane kernel: products, pairwise sum)."""
    for i in range(4):
        out[i] = ((A[i, 0] * x[0] + A[i, 2] * x[2]) + (A[i, 1] * x[1] + A[i, 3] * x[3])) + 0.0  # (gemv3_blas)


@kernel
def _gemv3_all(R, v, out):
    for i in range(3):
        out[i] = gemv3_blas(R[i, 0], R[i, 1], R[i, 2], v[0], v[1], v[2])


def blas_order_matches(inverse: np.ndarray, cases: int = 3000, seed: int = 0) -> bool:
    """Do the kernels above give numpy's products bit for bit here (signs of zero included), on random
    quaternions, rotations, twists and relative thrusts through ``inverse``, and on zero, signed-zero and
    subnormal ones? Different orders differ in about half of the random cases."""
    if not JIT_ENABLED:
        return False
    rng = np.random.default_rng(seed)
    inv = np.ascontiguousarray(inverse, dtype=np.float64)
    if inv.shape != (4, 4):
        return False
    q, R, v, o1, o2 = np.zeros(4), np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(3)
    x, y1, y2 = np.zeros(4), np.zeros(4), np.zeros(4)
    A = np.zeros((4, 4))

    def same(a: np.ndarray, b: np.ndarray) -> bool:
        return bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))  # -0.0 is not +0.0 here

    specials = [0.0, -0.0, 5e-324, -5e-324, 1e-310] * 8  # each with several random rotations and signs
    for k in range(cases + len(specials)):
        tiny = specials[k] if k < len(specials) else None  # first the special values, then random ones
        q[:] = rng.normal(0.0, 1.0, 4) * 10.0 ** rng.uniform(-1, 0.3) if tiny is None else tiny
        if not same(np.array([q.dot(q)]), np.array([dot4_blas(q)])):
            return False
        R[:] = rng.normal(0.0, 1.0, (3, 3))
        v[:] = rng.normal(0.0, 1.0, 3) * 10.0 ** rng.uniform(-3, 2) if tiny is None else [tiny, -tiny, tiny]
        np.matmul(R, v, out=o1)
        _gemv3_all(R, v, o2)
        if not same(o1, o2):
            return False
        x[:] = rng.uniform(-0.2, 1.2, 4) if tiny is None else [tiny, -tiny, -tiny, tiny]
        np.matmul(inv, x, out=y1)
        gemv4_blas(inv, x, y2)
        if not same(y1, y2):
            return False
        A[:] = rng.normal(0.0, 1.0, (4, 4))
        np.matmul(A, x, out=y1)
        gemv4_blas(A, x, y2)
        if not same(y1, y2):
            return False
    return True


@kernel
def fused_step(kinds, extras, maxlens, F, V, T, f4, u4, I, W, cnt, rotor, M, Rf, P, S, C, tel, sat, refp, inv, tab,
               tx, logbuf, tel_idx, data, n):
    """One datagram of the flying phase (see the module docstring): the setpoint frame's length in tx, negated
    when a log row was filled (logbuf[I[I_LOG_N]] before the step); 0: not taken, nothing changed. The
    datagram comes last: the companion binds the rest once (functools.partial) when it enters the fused step."""
    k = _scan_datagram(data, n, kinds, extras, maxlens, F, V, T, f4, u4)
    if k <= 0:
        return 0
    # --- the checks: everything the Python path would do otherwise, before anything changes
    mode = I[I_MODE]
    jo = -1
    for j in range(k):
        if F[j, 2] != I[I_TS] or F[j, 3] != I[I_TC]:
            return 0  # another system's frame
        kd = F[j, 5]
        if kd == _K_ODOMETRY:
            if jo >= 0:
                return 0  # a second ODOMETRY
            jo = j
        elif kd == _K_ESC:
            if T[j] >= _T_MAX:
                return 0
        elif kd == _K_EXT_STATE:
            if mode == MODE_LANDING and V[j, 0] == _ON_GROUND:
                return 0  # the ground seen while landing
    if jo < 0 or T[jo] >= _T_MAX:
        return 0
    t = np.int64(T[jo])
    last_odom = I[I_LAST_ODOM]
    if last_odom >= 0 and t < last_odom - 1_000_000:
        return 0  # the autopilot's clock jumped back
    if I[I_HB_VEH] < 0 or t - I[I_HB_VEH] >= I[I_HB_IV]:
        return 0  # a heartbeat on vehicle time is due
    if V[jo, _V_FINITE] == 0.0:
        return 0
    odo = V[jo]
    nrm = math.sqrt(dot4_blas(odo[3:7]))  # np.linalg.norm(q)
    if not (0.5 < nrm < 1.5):
        return 0
    t_ref = (t - I[I_T0]) * 1e-6
    if mode == MODE_FLYING and t_ref >= W[W_DURATION]:
        return 0  # the end of the reference: the last row, the landing
    if mode == MODE_PRESTREAM and t >= I[I_PRESTREAM_END]:
        return 0  # time to ask for OFFBOARD
    # --- the frames, counted as the parser counts them (MavlinkConnection.account_frame)
    for j in range(k):
        size = F[j, 4]
        I[I_BYTES_IN] += size
        I[I_CAND] += 1
        I[I_CRC_BYTES] += size - 2
        I[I_FRAMES_IN] += 1
        cnt[F[j, 0]] += 1
        seq = F[j, 1]
        if I[I_LAST_SEQ] >= 0:
            gap = (seq - I[I_LAST_SEQ] - 1) & 0xFF
            if gap != 0 and gap != 255:
                I[I_DROPS] += gap
        I[I_LAST_SEQ] = seq
    # --- the frames before the ODOMETRY (those after it come last), as _take_frames takes them
    nr = rotor.shape[0]
    for j in range(jo):
        _take_state_frame(F, V, T, I, rotor, j, nr)
    # --- _on_odometry
    I[I_ODOM_IN] += 1
    if I[I_ODOM_FIRST] < 0:
        I[I_ODOM_FIRST] = t
    elif I[I_ODOM_LAST] >= 0 and t > I[I_ODOM_LAST]:
        if t - I[I_ODOM_LAST] > I[I_ODOM_IVMAX]:
            I[I_ODOM_IVMAX] = t - I[I_ODOM_LAST]
    I[I_ODOM_LAST] = t
    I[I_LAST_ODOM] = t
    # _fill_measurement: q / |q|, quat_to_rotation(q) (offboard._odometry_rotation), the twist to NED
    qn = W[W_QN:W_QN + 4]
    for c in range(4):
        qn[c] = odo[3 + c] / nrm
    v = W[W_V:W_V + 3]
    if odo[_V_CHILD] == _BODY_FRD:  # R @ v
        w, x, y, z = qn[0], qn[1], qn[2], qn[3]
        v0, v1, v2 = odo[7], odo[8], odo[9]
        v[0] = gemv3_blas(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), v0, v1, v2)
        v[1] = gemv3_blas(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), v0, v1, v2)
        v[2] = gemv3_blas(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), v0, v1, v2)
    else:
        v[0] = odo[7]
        v[1] = odo[8]
        v[2] = odo[9]
    _odometry_measure(odo, qn, v, W[W_ORIGIN:W_ORIGIN + 3], M, W[W_Q:W_Q + 4])
    rt = I[I_ROTOR_T]
    if rt >= 0 and abs(t - rt) <= W[W_ROTOR_AGE] and I[I_USE_ROTOR] != 0:
        M[M_HAS_ROTOR] = 1.0
        for c in range(nr):
            M[M_ROTOR + c] = rotor[c]
        I[I_HAS_ROTOR_MEAS] = 1
    else:
        M[M_HAS_ROTOR] = 0.0
        I[I_HAS_ROTOR_MEAS] = 0
    landed = I[I_LANDED] == _ON_GROUND
    M[M_LANDED] = 1.0 if landed else 0.0
    I[I_LANDED_MEAS] = 1 if landed else 0
    I[I_STEPS] += 1
    sp = W[W_SP:W_SP + 4]
    iu = I[I_IU]
    logged = False
    lc = I[I_LAST_CTRL]
    if mode != MODE_FLYING:
        for c in range(4):
            sp[c] = 0.0  # _send_neutral
    elif lc >= 0 and t - lc < I[I_PERIOD_MIN]:
        # between control ticks: the last setpoint again (the lockstep echo); the reference is sampled all
        # the same, as _control samples it for every ODOMETRY
        reference_sample(refp, t_ref, Rf)
    else:
        # _control -> _sample_reference, _controller_step, _step_controller
        I[I_LAST_CTRL] = t
        reference_sample(refp, t_ref, Rf)
        if I[I_CTRL_KIND] == CTRL_PX4_PID:
            px4_pid_step(P, S, M, Rf, t_ref, C, tel)
        else:
            outer_loop_step(P, S, M, Rf, t_ref, C, tel)
        isat = I[I_ISAT]
        any_sat = False
        for c in range(sat.shape[0]):
            s = C[isat + c] != 0.0
            sat[c] = s
            if s:
                any_sat = True
        I[I_CTRL_STEPS] += 1
        if any_sat:
            I[I_SAT_STEPS] += 1
        # Px4Mixer.reproducible and unmix, clipped (offboard._step_controller's lean branch)
        u = C[iu:iu + 4]
        rel, xx = W[W_REL:W_REL + 4], W[W_X:W_X + 4]
        _thrusts(u, W[W_THR_F], rel, xx)
        gemv4_blas(inv, rel, xx)
        if not _actuator_setpoint(xx, tab, sp):
            I[I_UNREPRO] += 1
        logged = I[I_LOG_CAP] > 0
    # _send_setpoint: SET_ACTUATOR_CONTROL_TARGET (the clipped setpoint always fits a float32)
    size = _pack_setpoint(tx, False, t, sp[0], sp[1], sp[2], sp[3], I[I_SEQ], I[I_SYSID], I[I_COMPID], I[I_TS],
                          I[I_TC], f4, u4)
    I[I_SEQ] = (I[I_SEQ] + 1) & 0xFF
    I[I_FRAMES_OUT] += 1
    I[I_BYTES_OUT] += size
    I[I_SP_COUNT] += 1
    I[I_SP_SENT] += 1
    if logged:
        iUU = I[I_IUU]
        nf = I[I_N_FIXED]
        _log_row(logbuf[I[I_LOG_N]], t_ref, t, M, Rf, C[iUU:iUU + 4], C[iu:iu + 4], sp, sat, tel, tel_idx,
                 nf)
        ln = I[I_LOG_N] + 1
        I[I_LOG_N] = 0 if ln == I[I_LOG_CAP] else ln
    # the frames after the ODOMETRY
    for j in range(jo + 1, k):
        _take_state_frame(F, V, T, I, rotor, j, nr)
    return -size if logged else size


@kernel
def _take_state_frame(F, V, T, I, rotor, j, nr):
    """ESC_STATUS (index 0: the rotor speeds) or EXTENDED_SYS_STATE (the landed state), as _take_frames."""
    kd = F[j, 5]
    if kd == _K_ESC:
        if V[j, _V_ESC_INDEX] == 0.0:
            for c in range(min(nr, 4)):
                rotor[c] = V[j, c]
            I[I_ROTOR_T] = np.int64(T[j])
    elif kd == _K_EXT_STATE:
        I[I_LANDED] = np.int64(V[j, 0])


# fused_step's arrays, in its argument order, with their dtypes: fused_step_at takes their addresses and shapes
# from one int64 table (address_table), so that a call converts 3 arguments instead of 27 (~0.3 us, not ~2.3)
ARRAY_DTYPES = (np.int8, np.uint8, np.int16, np.int64, np.float64, np.uint64, np.float32, np.uint32, np.int64,
                np.float64, np.int64, np.float64, np.float64, np.float64, np.float64, np.float64, np.float64,
                np.float64, np.bool_, np.float64, np.float64, np.float64, np.uint8, np.float64, np.intp)
ARRAY_NDIMS = (1, 1, 1, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2, 1, 2, 1)


def address_table(arrays) -> np.ndarray:
    """(address, rows, columns) of each of fused_step's arrays, checked against ARRAY_DTYPES / ARRAY_NDIMS (C
    order, writable): the caller keeps the arrays alive and the table current."""
    if len(arrays) != len(ARRAY_DTYPES):
        raise ValueError("fused_step takes 25 arrays")
    return _address_table(arrays, ARRAY_DTYPES, ARRAY_NDIMS)


@kernel
def fused_step_at(A, data, n):
    """fused_step on the arrays of address_table ``A`` and the datagram data[:n]."""
    return fused_step(
        _carray(_voidptr(A[0]), (A[1],), np.int8), _carray(_voidptr(A[3]), (A[4],), np.uint8),
        _carray(_voidptr(A[6]), (A[7],), np.int16), _carray(_voidptr(A[9]), (A[10], A[11]), np.int64),
        _carray(_voidptr(A[12]), (A[13], A[14]), np.float64), _carray(_voidptr(A[15]), (A[16],), np.uint64),
        _carray(_voidptr(A[18]), (A[19],), np.float32), _carray(_voidptr(A[21]), (A[22],), np.uint32),
        _carray(_voidptr(A[24]), (A[25],), np.int64), _carray(_voidptr(A[27]), (A[28],), np.float64),
        _carray(_voidptr(A[30]), (A[31],), np.int64), _carray(_voidptr(A[33]), (A[34],), np.float64),
        _carray(_voidptr(A[36]), (A[37],), np.float64), _carray(_voidptr(A[39]), (A[40],), np.float64),
        _carray(_voidptr(A[42]), (A[43],), np.float64), _carray(_voidptr(A[45]), (A[46],), np.float64),
        _carray(_voidptr(A[48]), (A[49],), np.float64), _carray(_voidptr(A[51]), (A[52],), np.float64),
        _carray(_voidptr(A[54]), (A[55],), np.bool_), _carray(_voidptr(A[57]), (A[58],), np.float64),
        _carray(_voidptr(A[60]), (A[61], A[62]), np.float64), _carray(_voidptr(A[63]), (A[64], A[65]), np.float64),
        _carray(_voidptr(A[66]), (A[67],), np.uint8), _carray(_voidptr(A[69]), (A[70], A[71]), np.float64),
        _carray(_voidptr(A[72]), (A[73],), np.intp), data, n)
