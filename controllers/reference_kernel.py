"""The reference generators of controllers.reference as one compiled kernel over a flat array.

``pack_reference(reference)`` flattens any generator ``make_reference``
returns (Step, MinimumJerk, TimedWaypoints, Circle) into a float64 array R
(a type code, then that type's parameters, read from the object's attributes:
the object stays the one construction path); ``reference_sample(R, t_s, out)``
(``@kernel``) writes exactly what ``reference.sample(t_s, FlatReference())``
gives into ``out`` (REF layout, controllers.kernel_layout).

Same floating-point operations in the same order as the Python generators
(the profiles of ``shaped_step_profile`` / ``minimum_jerk_profile`` and the
sample formulas, operand for operand). Two interpreter details are
reproduced: ``sum(P)`` of the step profile is plain left-to-right addition on
CPython 3.11 and Neumaier-compensated from 3.12 on (``_SUM_NEUMAIER``), and
``a ** 3`` is libm's ``pow`` (``math.pow`` here, not repeated products).
Bit-identical on every type and option (tests/test_reference_kernel.py).

TimedWaypoints keeps a cached segment index, which only speeds its search up:
the kernel has no state and finds the segment by ``bisect_right``'s binary
search each call (the same segment: times are strictly increasing).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from sim.jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files; a change there must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("controllers/kernel_layout.py", "controllers/reference.py"))

from .kernel_layout import R_ACC, R_JERK, R_POS, R_VEL, R_YAW, R_YAW_ACC, R_YAW_RATE
from .reference import Circle, MinimumJerk, Step, TimedWaypoints

# CPython 3.12 made sum() of floats Neumaier-compensated (3.11: plain additions).
_SUM_NEUMAIER = sys.version_info >= (3, 12)

# Type codes (R[_R_TYPE]).
REF_STEP = 1.0
REF_MIN_JERK = 2.0
REF_WAYPOINTS = 3.0
REF_CIRCLE = 4.0

_R_TYPE = 0
# Step: t0, w, order, r0 (3), dr (3), y0, dy
_ST_T0, _ST_W, _ST_ORDER, _ST_R0, _ST_DR, _ST_Y0, _ST_DY, _ST_SIZE = 1, 2, 3, 4, 7, 10, 11, 12
# One minimum-jerk segment (MinimumJerk, and each TimedWaypoints segment), from its offset o:
# t0, T, r0 (3), dr (3), y0, dy
_MJ_T0, _MJ_T, _MJ_R0, _MJ_DR, _MJ_Y0, _MJ_DY, _MJ_SIZE = 0, 1, 2, 5, 8, 9, 10
_MJ_OFF = 1  # MinimumJerk's segment starts after the type code
# TimedWaypoints: n_times, n_segments, hold_first p (3) + yaw, hold_last p (3) + yaw, times (n_times),
# then n_segments segments of _MJ_SIZE
_WP_NT, _WP_NS, _WP_FIRST, _WP_FIRST_YAW, _WP_LAST, _WP_LAST_YAW, _WP_TIMES = 1, 2, 3, 6, 7, 10, 11
# Circle: R, w, cx, cy, z, yaw, t0, ramp
_CI_R, _CI_W, _CI_CX, _CI_CY, _CI_Z, _CI_YAW, _CI_T0, _CI_RAMP, _CI_SIZE = 1, 2, 3, 4, 5, 6, 7, 8, 9


def _segment_values(seg: MinimumJerk) -> list[float]:
    return [seg.t0, seg.T, *seg.r0, *seg.dr, seg.y0, seg.dy]


def pack_reference(reference: Step | MinimumJerk | TimedWaypoints | Circle) -> np.ndarray:
    """R (float64, 1-D): the type code and the generator's parameters, from its attributes."""
    t = type(reference)
    if t is Step:
        r = reference
        if r.order not in (3, 4, 5):
            raise NotImplementedError(f"Step order {r.order}: the kernel has orders 3, 4 and 5")
        vals = [REF_STEP, r.t0, r.w, float(r.order), *r.r0, *r.dr, r.y0, r.dy]
    elif t is MinimumJerk:
        vals = [REF_MIN_JERK, *_segment_values(reference)]
    elif t is TimedWaypoints:
        r = reference
        if len(r.segments) != len(r.times) - 1 or any(type(s) is not MinimumJerk for s in r.segments):
            raise NotImplementedError("TimedWaypoints whose segments are not its minimum-jerk segments")
        vals = [REF_WAYPOINTS, float(len(r.times)), float(len(r.segments)),
                *r._hold_first[0], r._hold_first[1], *r._hold_last[0], r._hold_last[1], *r.times]
        for s in r.segments:
            vals += _segment_values(s)
    elif t is Circle:
        r = reference
        vals = [REF_CIRCLE, r.R, r.w, r.cx, r.cy, r.z, r.yaw, r.t0, r.ramp]
    else:
        raise NotImplementedError(f"no reference kernel for {t.__name__} (Step, MinimumJerk, TimedWaypoints, "
                                  "Circle only)")
    R = np.array(vals, dtype=np.float64)
    if len(R) != len(vals) or R.ndim != 1:
        raise NotImplementedError("reference with non-scalar parameters")
    return R


@kernel
def _py_sum(p0: float, p1: float, p2: float, p3: float, p4: float, n: int) -> float:
    """Python's ``sum([p0, ..., p_{n-1}])`` of floats, p0 = 1.0 (3 <= n <= 5), as the interpreter adds."""
    f = p0  # sum's start 0 + p0: exact
    c = 0.0
    for k in range(1, n):
        x = p1 if k == 1 else (p2 if k == 2 else (p3 if k == 3 else p4))
        if _SUM_NEUMAIER:
            t = f + x
            if abs(f) >= abs(x):
                c += (f - t) + x
            else:
                c += (x - t) + f
            f = t
        else:
            f = f + x
    if _SUM_NEUMAIER and c != 0.0 and math.isfinite(c):
        f += c
    return f


@kernel
def _shaped_step(tau: float, w: float, order: int) -> tuple[float, float, float, float]:
    """shaped_step_profile, operation for operation."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    x = w * tau
    e = math.exp(-x)
    p0 = 1.0
    p1 = p0 * x / 1
    p2 = p1 * x / 2
    p3 = 0.0
    p4 = 0.0
    if order >= 4:
        p3 = p2 * x / 3
    if order >= 5:
        p4 = p3 * x / 4
    # P[n-1], P[n-2], P[n-3]
    if order == 3:
        a, b, c = p2, p1, p0
    elif order == 4:
        a, b, c = p3, p2, p1
    else:
        a, b, c = p4, p3, p2
    return (1.0 - e * _py_sum(p0, p1, p2, p3, p4, order),
            w * e * a,
            w * w * e * (b - a),
            w * w * w * e * (c - 2.0 * b + a))


@kernel
def _min_jerk(tau: float, T: float) -> tuple[float, float, float, float]:
    """minimum_jerk_profile, operation for operation."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if tau >= T:
        return 1.0, 0.0, 0.0, 0.0
    u = tau / T
    u2 = u * u
    return (u2 * u * (10.0 - 15.0 * u + 6.0 * u2),
            30.0 * u2 * (1.0 - 2.0 * u + u2) / T,
            60.0 * u * (1.0 - 3.0 * u + 2.0 * u2) / (T * T),
            60.0 * (1.0 - 6.0 * u + 6.0 * u2) / (T * T * T))


@kernel
def _write_scaled(R: np.ndarray, r0: int, dr: int, y0: int, dy: int, s: float, s1: float, s2: float, s3: float,
                  out: np.ndarray) -> None:
    """Step.sample / MinimumJerk.sample: r0 + s d, s' d, s'' d, s''' d and the yaw likewise."""
    for i in range(3):
        d = R[dr + i]
        out[R_POS + i] = R[r0 + i] + s * d
        out[R_VEL + i] = s1 * d
        out[R_ACC + i] = s2 * d
        out[R_JERK + i] = s3 * d
    out[R_YAW] = R[y0] + s * R[dy]
    out[R_YAW_RATE] = s1 * R[dy]
    out[R_YAW_ACC] = s2 * R[dy]


@kernel
def _write_hold(R: np.ndarray, p: int, yaw: int, out: np.ndarray) -> None:
    for i in range(3):
        out[R_POS + i] = R[p + i]
        out[R_VEL + i] = 0.0
        out[R_ACC + i] = 0.0
        out[R_JERK + i] = 0.0
    out[R_YAW] = R[yaw]
    out[R_YAW_RATE] = 0.0
    out[R_YAW_ACC] = 0.0


@kernel
def _segment_sample(R: np.ndarray, o: int, t_s: float, out: np.ndarray) -> None:
    s, s1, s2, s3 = _min_jerk(t_s - R[o + _MJ_T0], R[o + _MJ_T])
    _write_scaled(R, o + _MJ_R0, o + _MJ_DR, o + _MJ_Y0, o + _MJ_DY, s, s1, s2, s3, out)


@kernel
def reference_sample(R: np.ndarray, t_s: float, out: np.ndarray) -> None:
    """``reference.sample(t_s, FlatReference())`` of the packed reference R, written into out (REF layout)."""
    code = R[_R_TYPE]
    if code == REF_STEP:
        s, s1, s2, s3 = _shaped_step(t_s - R[_ST_T0], R[_ST_W], int(R[_ST_ORDER]))
        _write_scaled(R, _ST_R0, _ST_DR, _ST_Y0, _ST_DY, s, s1, s2, s3, out)
    elif code == REF_MIN_JERK:
        _segment_sample(R, _MJ_OFF, t_s, out)
    elif code == REF_WAYPOINTS:
        nt = int(R[_WP_NT])
        ns = int(R[_WP_NS])
        t_first = R[_WP_TIMES]
        if t_s <= t_first or ns == 0:
            if t_s <= t_first:
                _write_hold(R, _WP_FIRST, _WP_FIRST_YAW, out)
            else:
                _write_hold(R, _WP_LAST, _WP_LAST_YAW, out)
            return
        if t_s >= R[_WP_TIMES + nt - 1]:
            _write_hold(R, _WP_LAST, _WP_LAST_YAW, out)
            return
        lo = 0  # bisect.bisect_right(times, t_s) - 1
        hi = nt
        while lo < hi:
            mid = (lo + hi) // 2
            if t_s < R[_WP_TIMES + mid]:
                hi = mid
            else:
                lo = mid + 1
        k = lo - 1
        _segment_sample(R, _WP_TIMES + nt + k * _MJ_SIZE, t_s, out)
    else:  # REF_CIRCLE
        w = R[_CI_W]
        Tr = R[_CI_RAMP]
        tau = t_s - R[_CI_T0]
        # Circle.phase
        if tau <= 0.0:
            a, a1, a2, a3 = 0.0, 0.0, 0.0, 0.0
        elif tau >= Tr:
            a, a1, a2, a3 = w * (tau - 0.5 * Tr), w, 0.0, 0.0
        else:
            u = tau / Tr
            u2 = u * u
            h, h1, h2, _h3 = _min_jerk(tau, Tr)
            a, a1, a2, a3 = w * Tr * u2 * u2 * (2.5 - 3.0 * u + u2), w * h, w * h1, w * h2
        Rr = R[_CI_R]
        c = math.cos(a)
        s = math.sin(a)
        a1_3 = math.pow(a1, 3.0)  # Python's a1 ** 3 is libm pow
        out[R_POS + 0] = R[_CI_CX] + Rr * c
        out[R_POS + 1] = R[_CI_CY] + Rr * s
        out[R_POS + 2] = R[_CI_Z]
        out[R_VEL + 0] = -Rr * s * a1
        out[R_VEL + 1] = Rr * c * a1
        out[R_VEL + 2] = 0.0
        out[R_ACC + 0] = -Rr * c * a1 * a1 - Rr * s * a2
        out[R_ACC + 1] = -Rr * s * a1 * a1 + Rr * c * a2
        out[R_ACC + 2] = 0.0
        out[R_JERK + 0] = Rr * s * a1_3 - 3.0 * Rr * c * a1 * a2 - Rr * s * a3
        out[R_JERK + 1] = -Rr * c * a1_3 - 3.0 * Rr * s * a1 * a2 + Rr * c * a3
        out[R_JERK + 2] = 0.0
        out[R_YAW] = R[_CI_YAW]
        out[R_YAW_RATE] = 0.0
        out[R_YAW_ACC] = 0.0
