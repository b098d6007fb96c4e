"""The paper's frame controllers (controllers.outer_loop) as one numba kernel over flat arrays.

``pack_outer_loop(controller)`` reads a NominalController or RobustController
(after its ``reset()``, or at any point of its life: its whole state is
read) into a parameter array P and a state array S; ``outer_loop_step(P, S,
meas, ref, t_s, cmd, tel)`` is then ``controller.step(meas, ref, t_s)``
followed by ``controller.telemetry()``: the same floating-point operations in
the same order (bit-identical in tests/test_outer_loop_kernel.py). meas, ref
and cmd follow controllers.kernel_layout (MEAS, REF, CMD); tel receives the
values of ``controller.telemetry_names()``. P is read only; S is the state.

Every configuration of the two classes is covered: nominal/robust (the six
super-twisting estimators, implicit or explicit scheme), governor on/off,
shaping sqrt/linear, the Levant or the filtered differentiator (order 2 or
3), ground hold, tilt mappings paper/yaw_rotated, aerodynamic measurement
present or not (MEAS M_HAS_AERO), rotor speeds measured or not (M_HAS_ROTOR;
the controller's own last reference then), any rotor count of the
Allocator (n-dependent parts at the tails of P and S).

One difference, outside the closed loops' regular cadence: the filtered
differentiator discretises w^n/(s + w)^n for each new measured step with
scipy's expm (cached per nanosecond of step). A kernel cannot call scipy, so
pack copies the object's cache (every step it has seen, bit for bit), and a
step new to it is discretised in the kernel by scaling and squaring of a
balanced Taylor series (agrees with scipy to ~1e-15 relative; tests). With a
regular clock (t_s from integer microseconds at the controller rate) the step is
always the nominal one, which is in the cache from the constructor.

Summation order notes (why the loops look as they do): Python's ``sum`` on
3.11 adds left to right from the int 0 (0 + x0 = 0.0 + x0), which the
kernel's ``acc = 0.0; acc += ...`` reproduces; ``min``/``max`` replace only
on a strict < / >, as here (identical with NaN too).
"""

from __future__ import annotations

import math

import numpy as np

from sim.jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files; a change there must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("controllers/kernel_layout.py", "controllers/outer_loop.py",
                                   "controllers/differentiators.py", "controllers/estimators.py",
                                   "controllers/allocation.py"))

from .allocation import Allocator
from .differentiators import FilteredDifferentiator, LevantDifferentiator
from .estimators import SuperTwistingEstimator
from .kernel_layout import (M_EUL, M_FAERO, M_HAS_AERO, M_HAS_ROTOR, M_LANDED, M_POS, M_RATES, M_ROTOR,
                            M_TAERO, M_VEL, MEAS_SIZE, R_ACC, R_JERK, R_POS, R_VEL, R_YAW, R_YAW_ACC, R_YAW_RATE,
                            REF_SIZE, cmd_size)
from .outer_loop import _DT_MAX_S, _DT_RESOLUTION_S, _TELEMETRY_NAMES, NominalController, RobustController
from .types import FlatReference, FrameMeasurement

N_TELEMETRY = len(_TELEMETRY_NAMES)
# The kernel writes the telemetry by position: fail at import if outer_loop's order changed.
_TEL_AT = {0: "e2_x", 6: "xi1_x", 12: "xi2_x", 18: "model_acc_x", 24: "phi_d_rad", 30: "U1_demand_N",
           34: "alloc_yaw_scale", 36: "sin_phi_d_raw", 38: "ground_hold", 39: "accel_max_phi_rad_s2",
           41: "rate_limited_phi", 43: "rate_limited_psi"}
if N_TELEMETRY != 44 or any(_TELEMETRY_NAMES[i] != name for i, name in _TEL_AT.items()):
    raise ImportError("controllers.outer_loop telemetry order changed: update outer_loop_kernel")

# ------------------------------------------------------------------ P layout
# Scalars, then the gains (k1, k01, k2, k02) per channel x, y, z, phi, theta,
# psi, the estimators' lambdas, the differentiator's constants, its
# continuous-time augmented matrix (for steps new to its cache), then the
# n-dependent tail: the allocator's M+ columns (n, 4), M rows (4, n), spins (n).
_P_N = 0  # rotor count
_P_DT = 1  # nominal step 1/rate_hz [s]
_P_M = 2
_P_G = 3
_P_L = 4
_P_IXX = 5
_P_IYY = 6
_P_IZZ = 7
_P_IR = 8
_P_INV_WMAX = 9
_P_U1MIN = 10
_P_U1MAX = 11
_P_SMAX = 12
_P_PAPER_TILT = 13
_P_AUTH_F = 14
_P_AUTH_T = 15
_P_SHAPE = 16
_P_RATE_MAX = 17
_P_YAW_RATE_MAX = 18
_P_CLIP_XY = 19
_P_GOVERNOR = 20
_P_GOV_RATE = 21
_P_GOV_H0 = 22
_P_A_XY = 23
_P_LIN_X = 24
_P_LIN_Y = 25
_P_J_FAC = 26
_P_GROUND_HOLD = 27
_P_ROBUST = 28
_P_TRACK_FILTERED = 29
_P_DIFF_KIND = 30  # 0 levant, 1 filtered
_P_LV_C0 = 31  # Levant constants
_P_LV_C1 = 32
_P_LV_C2 = 33
_P_F_ORDER = 34  # filtered: order, output constants (w^2, 2 w)
_P_F_W2 = 35
_P_F_TW = 36
_P_A_HI = 37  # allocator: omega_max^2, tolerance
_P_A_TOL = 38
_P_EST_IMPL_POS = 39  # estimators: implicit scheme (1) or explicit (0)
_P_EST_IMPL_ATT = 40
_P_K = 41  # 24 gains
_P_LAM1 = 65  # 6
_P_LAM2 = 71  # 6
_P_F_BIG = 77  # (5, 5) row-major: the filter's augmented matrix (order + 2 used)
_P_F_SCALE = 102  # (5,) its balancing: state k scaled by w^k, u by 1, u' by w
_P_DT_RES = 107  # outer_loop._DT_RESOLUTION_S, _DT_MAX_S (in P: numba's cache would not see them change)
_P_DT_MAX = 108
_P_FIXED = 109


@kernel
def _p_cols(n: int) -> int:
    return _P_FIXED


@kernel
def _p_rows(n: int) -> int:
    return _P_FIXED + 4 * n


@kernel
def _p_spins(n: int) -> int:
    return _P_FIXED + 8 * n


def _p_size(n: int) -> int:
    return _P_FIXED + 9 * n


# ------------------------------------------------------------------ S layout
_S_T_PREV = 0
_S_HAS_T_PREV = 1
_S_DT_USED = 2
_S_I1 = 3  # 6
_S_I2 = 9  # 6
_S_XI1 = 15  # 6: the controller's copies (set at each correction)
_S_XI2 = 21  # 6
_S_GOV = 27  # 4
# differentiator (2 channels)
_S_D_Z0 = 31
_S_D_Z1 = 33
_S_D_Z2 = 35
_S_D_S0 = 37  # Levant predicted state
_S_D_S1 = 39
_S_D_S2 = 41
_S_D_PREV = 43  # filtered: previous input
_S_D_STARTED = 45
_S_D_DT = 46
_S_D_PHI = 47  # (3, 3) row-major (order 2: the top-left 2 x 2)
_S_D_GU = 56  # 3
_S_D_GD = 59  # 3
# estimators: position (x, y, z) at 0..2, attitude (phi, theta, psi) at 3..5
_S_E_XI1 = 62  # 6
_S_E_XI2 = 68  # 6
_S_E_SIG = 74  # 6
_S_E_H = 80  # 2 (position, attitude)
_S_E_STARTED = 82  # 2
# allocation results of this step
_S_A_U = 84  # 4 achieved U
_S_A_TS = 88
_S_A_YS = 89
_S_A_RS = 90
# filtered differentiator's cache of discretisations: count, then entries
# [key (ns), phi (9), g_u (3), g_du (3)] in insertion order (a dict's order).
_S_C_COUNT = 91
_S_C = 92
_C_ENTRY = 16
_C_MAX = 256  # FilteredDifferentiator.set_dt clears its dict at 256 entries
_S_FIXED = _S_C + _C_ENTRY * _C_MAX
# tail (n each): last rotor reference, then allocator scratch
_ST_LAST_W = 0
_ST_RAW = 1
_ST_B = 2
_ST_RP = 3
_ST_YW = 4
_ST_BASE = 5
_ST_W = 6
_ST_SAT = 7
_ST_COUNT = 8


def _s_size(n: int) -> int:
    return _S_FIXED + _ST_COUNT * n


# ------------------------------------------------------------------ packing
def _put_disc(S: np.ndarray, at: int, d: tuple, order: int) -> None:
    """A (phi, g_u, g_du) discretisation into S[at:at + 15] (phi row-major in 3 x 3)."""
    phi, g_u, g_du = d
    for i in range(order):
        for j in range(order):
            S[at + 3 * i + j] = phi[i][j]
        S[at + 9 + i] = g_u[i]
        S[at + 12 + i] = g_du[i]


def pack_outer_loop(controller: NominalController) -> tuple[np.ndarray, np.ndarray]:
    """(P, S) float64 1-D for ``outer_loop_step`` from a NominalController or RobustController.

    Reads the object's precomputed constants and its whole current state
    (normally just after ``reset()``). Raises NotImplementedError for any
    other class (a subclass may override the step or its hooks).
    """
    if type(controller) not in (NominalController, RobustController):
        raise NotImplementedError(
            f"pack_outer_loop supports NominalController and RobustController, not {type(controller).__name__}")
    c = controller
    alloc = c.allocator
    if type(alloc) is not Allocator:
        raise NotImplementedError(f"pack_outer_loop: allocator {type(alloc).__name__} is not an Allocator")
    n = alloc.n
    if len(c._spins) != n or len(c._last_w) != n:
        raise NotImplementedError("pack_outer_loop: spins / last rotor speeds do not match the allocator's n")
    P = np.zeros(_p_size(n))
    P[_P_N] = n
    P[_P_DT] = c.dt
    P[_P_DT_RES], P[_P_DT_MAX] = _DT_RESOLUTION_S, _DT_MAX_S
    P[_P_M], P[_P_G], P[_P_L] = c._m, c._g, c._l
    P[_P_IXX], P[_P_IYY], P[_P_IZZ] = c._I
    P[_P_IR] = c._Ir
    P[_P_INV_WMAX] = c._inv_omega_max
    P[_P_U1MIN], P[_P_U1MAX] = c._U1_min, c._U1_max
    P[_P_SMAX] = c._s_max
    P[_P_PAPER_TILT] = 1.0 if c._paper_tilt else 0.0
    P[_P_AUTH_F], P[_P_AUTH_T] = c._auth
    P[_P_SHAPE] = 1.0 if c._shape else 0.0
    P[_P_RATE_MAX], P[_P_YAW_RATE_MAX] = c._rate_max, c._yaw_rate_max
    P[_P_CLIP_XY] = c._clip_xy
    P[_P_GOVERNOR] = 1.0 if c._governor else 0.0
    P[_P_GOV_RATE], P[_P_GOV_H0] = c._gov_rate, c._gov_h0
    P[_P_A_XY] = c._a_xy
    P[_P_LIN_X], P[_P_LIN_Y] = c._lin_x, c._lin_y
    P[_P_J_FAC] = c._j_fac
    P[_P_GROUND_HOLD] = 1.0 if c._ground_hold else 0.0
    P[_P_ROBUST] = 1.0 if isinstance(c, RobustController) else 0.0
    P[_P_TRACK_FILTERED] = 1.0 if c._track_filtered else 0.0
    P[_P_K:_P_K + 24] = [v for ch in c._k for v in ch]
    P[_P_A_HI], P[_P_A_TOL] = alloc._hi, alloc._tol
    cols, rows, spins = _p_cols(n), _p_rows(n), _p_spins(n)
    for i in range(n):
        P[cols + 4 * i:cols + 4 * i + 4] = alloc._cols[i]
        P[spins + i] = c._spins[i]
    for k in range(4):
        P[rows + n * k:rows + n * k + n] = alloc._rows[k]

    S = np.zeros(_s_size(n))
    S[_S_HAS_T_PREV] = 0.0 if c._t_prev is None else 1.0
    S[_S_T_PREV] = 0.0 if c._t_prev is None else c._t_prev
    S[_S_DT_USED] = c._dt_used
    S[_S_I1:_S_I1 + 6] = c._I1
    S[_S_I2:_S_I2 + 6] = c._I2
    S[_S_XI1:_S_XI1 + 6] = c._xi1
    S[_S_XI2:_S_XI2 + 6] = c._xi2
    S[_S_GOV:_S_GOV + 4] = c._gov
    S[_S_FIXED + _ST_LAST_W * n:_S_FIXED + _ST_LAST_W * n + n] = c._last_w

    d = c.differentiator
    if type(d) is LevantDifferentiator:
        P[_P_DIFF_KIND] = 0.0
        P[_P_LV_C0], P[_P_LV_C1], P[_P_LV_C2] = d._c0, d._c1, d._c2
        for at, lst in ((_S_D_S0, d._s0), (_S_D_S1, d._s1), (_S_D_S2, d._s2)):
            S[at:at + 2] = lst
    elif type(d) is FilteredDifferentiator:
        P[_P_DIFF_KIND] = 1.0
        order = d.order
        P[_P_F_ORDER] = order
        P[_P_F_W2], P[_P_F_TW] = d._out2
        # The augmented matrix of FilteredDifferentiator._discretise (same
        # construction), for steps not in the cache.
        coeffs = np.poly(np.full(order, -d.w))
        big = np.zeros((order + 2, order + 2))
        for k in range(order - 1):
            big[k, k + 1] = 1.0
        big[order - 1, :order] = -coeffs[:0:-1]
        big[order - 1, order] = d.w ** order
        big[order, order + 1] = 1.0
        for i in range(order + 2):
            P[_P_F_BIG + 5 * i:_P_F_BIG + 5 * i + order + 2] = big[i]
        # D^-1 big D = w * (integer matrix) for D = diag(1, w, .., w^(n-1), 1, w):
        # a well-scaled matrix for the kernel's expm (entries up to w^n otherwise).
        P[_P_F_SCALE:_P_F_SCALE + order + 2] = [d.w ** k for k in range(order)] + [1.0, d.w]
        S[_S_D_PREV:_S_D_PREV + 2] = d._prev
        _put_disc(S, _S_D_PHI, (d._phi, d._g_u, d._g_du), order)
        if len(d._discretised) > _C_MAX:
            raise NotImplementedError("pack_outer_loop: differentiator cache larger than its own bound")
        for j, (key, disc) in enumerate(d._discretised.items()):
            at = _S_C + _C_ENTRY * j
            S[at] = key
            _put_disc(S, at + 1, disc, order)
        S[_S_C_COUNT] = len(d._discretised)
    else:
        raise NotImplementedError(f"pack_outer_loop: differentiator {type(d).__name__}")
    if d.n != 2:
        raise NotImplementedError("pack_outer_loop: the differentiator must have 2 channels")
    S[_S_D_Z0:_S_D_Z0 + 2] = d.z0
    S[_S_D_Z1:_S_D_Z1 + 2] = d.z1
    S[_S_D_Z2:_S_D_Z2 + 2] = d.z2
    S[_S_D_STARTED] = 1.0 if d._started else 0.0
    S[_S_D_DT] = d.dt

    if isinstance(c, RobustController):
        for j, est in enumerate((c.est_position, c.est_attitude)):
            if type(est) is not SuperTwistingEstimator or est.n != 3:
                raise NotImplementedError("pack_outer_loop: estimators must be 3-channel SuperTwistingEstimator")
            P[_P_LAM1 + 3 * j:_P_LAM1 + 3 * j + 3] = est.lambda1
            P[_P_LAM2 + 3 * j:_P_LAM2 + 3 * j + 3] = est.lambda2
            P[_P_EST_IMPL_POS + j] = 1.0 if est.implicit else 0.0
            S[_S_E_XI1 + 3 * j:_S_E_XI1 + 3 * j + 3] = est._xi1
            S[_S_E_XI2 + 3 * j:_S_E_XI2 + 3 * j + 3] = est._xi2
            S[_S_E_SIG + 3 * j:_S_E_SIG + 3 * j + 3] = est._sigma
            S[_S_E_H + j] = est._h
            S[_S_E_STARTED + j] = 1.0 if est._started else 0.0
    return P, S


def meas_size(n: int) -> int:
    """Length of a MEAS array for n rotors."""
    return MEAS_SIZE + n


def fill_meas(out: np.ndarray, meas: FrameMeasurement) -> np.ndarray:
    """A FrameMeasurement into a MEAS array (for tests and Python callers); returns out.

    The layout has one flag for the aerodynamic force and torque: given if
    either is (a missing one then reads as zeros, as the controller does).
    """
    out[M_POS:M_POS + 3] = meas.position_m
    out[M_VEL:M_VEL + 3] = meas.velocity_m_s
    out[M_EUL:M_EUL + 3] = meas.euler_rad
    out[M_RATES:M_RATES + 3] = meas.body_rates_rad_s
    has_aero = meas.aero_force_N is not None or meas.aero_torque_N_m is not None
    out[M_FAERO:M_FAERO + 3] = meas.aero_force_N if meas.aero_force_N is not None else 0.0
    out[M_TAERO:M_TAERO + 3] = meas.aero_torque_N_m if meas.aero_torque_N_m is not None else 0.0
    out[M_HAS_AERO] = 1.0 if has_aero else 0.0
    out[M_LANDED] = 1.0 if meas.landed else 0.0
    if meas.rotor_speed_rad_s is not None:
        out[M_HAS_ROTOR] = 1.0
        out[M_ROTOR:M_ROTOR + len(meas.rotor_speed_rad_s)] = meas.rotor_speed_rad_s
    else:
        out[M_HAS_ROTOR] = 0.0
    return out


def fill_ref(out: np.ndarray, ref: FlatReference) -> np.ndarray:
    """A FlatReference into a REF array; returns out."""
    out[R_POS:R_POS + 3] = ref.position_m
    out[R_VEL:R_VEL + 3] = ref.velocity_m_s
    out[R_ACC:R_ACC + 3] = ref.acceleration_m_s2
    out[R_JERK:R_JERK + 3] = ref.jerk_m_s3
    out[R_YAW] = ref.yaw_rad
    out[R_YAW_RATE] = ref.yaw_rate_rad_s
    out[R_YAW_ACC] = ref.yaw_acceleration_rad_s2
    return out


def empty_io(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(meas, ref, cmd, tel) zero arrays of the right sizes for n rotors."""
    return np.zeros(MEAS_SIZE + n), np.zeros(REF_SIZE), np.zeros(cmd_size(n)), np.zeros(N_TELEMETRY)


# ------------------------------------------------------------------ kernels
@kernel
def _shape(e: float, k: float, a: float) -> tuple[float, float, float]:
    """outer_loop._shape: (S(e), dS/de, e clipped to the linear region)."""
    lin = a / (k * k)
    if e > lin:
        g = math.sqrt(2.0 * a * (e - 0.5 * lin))
        return g, a / g, lin
    if e < -lin:
        g = math.sqrt(2.0 * a * (-e - 0.5 * lin))
        return -g, a / g, -lin
    return k * e, k, e


@kernel
def _fhan(x1: float, x2: float, r: float, h: float) -> float:
    """outer_loop._fhan: Han's time-optimal synthesis function."""
    d = r * h
    d0 = h * d
    y = x1 + h * x2
    ay = abs(y)
    if ay > d0:
        a = x2 + 0.5 * (math.sqrt(d * d + 8.0 * r * ay) - d) * (1.0 if y > 0.0 else -1.0)
    else:
        a = x2 + y / h
    if a > d:
        return -r
    if a < -d:
        return r
    return -r * a / d


@kernel
def _wrap_angle(a: float) -> float:
    """sim.frames.wrap_angle, (a + pi) % 2 pi - pi with Python's float % (CPython float_rem)."""
    x = a + math.pi
    w = 2.0 * math.pi
    mod = np.fmod(x, w)  # exact (no rounding), as C's fmod in CPython
    if mod != 0.0:
        if (w < 0.0) != (mod < 0.0):
            mod += w
    else:
        mod = math.copysign(0.0, w)
    return mod - math.pi


@kernel
def _round_half_even(x: float) -> float:
    """Python's round(x) for a float (ties to even), as a float."""
    f = math.floor(x)
    d = x - f
    if d > 0.5:
        return f + 1.0
    if d == 0.5 and f - 2.0 * math.floor(0.5 * f) != 0.0:  # odd
        return f + 1.0
    return f


@kernel
def _discretise(P: np.ndarray, dt_s: float, out: np.ndarray, at: int) -> None:
    """FilteredDifferentiator._discretise in the kernel: expm(big dt), balanced, by scaling and squaring.

    expm(big dt) = D expm(D^-1 big D dt) D^-1 with D = the balancing in P
    (D^-1 big D = w times a small integer matrix); the Taylor series
    on it scaled to an inf-norm <= 1 (degree 30), then squared back. Agrees with
    scipy's expm to ~1e-15 relative, 1e-13 of each block's scale at worst (tests). Writes (phi, g_u, g_du) at
    out[at:at + 15] (phi in 3 x 3 row-major).
    """
    order = int(P[_P_F_ORDER])
    k = order + 2
    X = np.empty((k, k))
    nrm = 0.0
    for i in range(k):
        s = 0.0
        for j in range(k):
            X[i, j] = P[_P_F_BIG + 5 * i + j] * (P[_P_F_SCALE + j] / P[_P_F_SCALE + i]) * dt_s
            s += abs(X[i, j])
        if s > nrm:
            nrm = s
    sq = 0
    while nrm > 1.0:
        nrm *= 0.5
        sq += 1
    scale = 0.5 ** sq
    for i in range(k):
        for j in range(k):
            X[i, j] *= scale
    E = np.eye(k)
    T = np.eye(k)
    T2 = np.empty((k, k))
    for p in range(1, 31):
        for i in range(k):
            for j in range(k):
                s = 0.0
                for m in range(k):
                    s += T[i, m] * X[m, j]
                T2[i, j] = s / p
        for i in range(k):
            for j in range(k):
                T[i, j] = T2[i, j]
                E[i, j] += T2[i, j]
    for _ in range(sq):
        for i in range(k):
            for j in range(k):
                s = 0.0
                for m in range(k):
                    s += E[i, m] * E[m, j]
                T2[i, j] = s
        for i in range(k):
            for j in range(k):
                E[i, j] = T2[i, j]
    for i in range(k):
        for j in range(k):
            E[i, j] *= P[_P_F_SCALE + i] / P[_P_F_SCALE + j]
    for i in range(order):
        for j in range(order):
            out[at + 3 * i + j] = E[i, j]
        out[at + 9 + i] = E[i, order]
        out[at + 12 + i] = E[i, order + 1] / dt_s


@kernel
def _diff_set_dt(P: np.ndarray, S: np.ndarray, dt_s: float) -> None:
    """differentiator.set_dt(dt_s): Levant takes the step; the filter looks its discretisation up
    in the cache (per nanosecond of step, bounded at 256 entries like the dict), else computes it."""
    if P[_P_DIFF_KIND] == 0.0:
        S[_S_D_DT] = dt_s
        return
    key = _round_half_even(dt_s * 1e9)
    count = int(S[_S_C_COUNT])
    found = -1
    for j in range(count):
        if S[_S_C + _C_ENTRY * j] == key:
            found = j
            break
    if found < 0:
        if count >= _C_MAX:
            count = 0
        found = count
        at = _S_C + _C_ENTRY * found
        S[at] = key
        _discretise(P, dt_s, S, at + 1)
        S[_S_C_COUNT] = count + 1
    at = _S_C + _C_ENTRY * found + 1
    S[_S_D_DT] = dt_s
    for i in range(15):
        S[_S_D_PHI + i] = S[at + i]


@kernel
def _diff_step(P: np.ndarray, S: np.ndarray, f0: float, f1: float) -> None:
    """differentiator.step((f0, f1)): Levant or filtered (order 2 or 3), as in controllers.differentiators."""
    if P[_P_DIFF_KIND] == 0.0:
        if S[_S_D_STARTED] == 0.0:
            S[_S_D_S0] = f0
            S[_S_D_S0 + 1] = f1
            S[_S_D_STARTED] = 1.0
        dt = S[_S_D_DT]
        c0, c1, c2 = P[_P_LV_C0], P[_P_LV_C1], P[_P_LV_C2]
        half_dt2 = 0.5 * dt * dt
        for i in range(2):
            fi = f0 if i == 0 else f1
            a0, a1, a2 = S[_S_D_S0 + i], S[_S_D_S1 + i], S[_S_D_S2 + i]
            S[_S_D_Z0 + i], S[_S_D_Z1 + i], S[_S_D_Z2 + i] = a0, a1, a2
            e = a0 - fi
            a = abs(e)
            if a > 0.0:
                sg = 1.0 if e > 0.0 else -1.0
                r = a ** (1.0 / 3.0)
                v0 = -c0 * r * r * sg + a1
                v1 = -c1 * r * sg + a2
                v2 = -c2 * sg
            else:
                v0, v1, v2 = a1, a2, 0.0
            S[_S_D_S0 + i] = a0 + dt * v0 + half_dt2 * a2
            S[_S_D_S1 + i] = a1 + dt * v1
            S[_S_D_S2 + i] = a2 + dt * v2
        return
    if S[_S_D_STARTED] == 0.0:
        S[_S_D_Z0] = S[_S_D_PREV] = f0
        S[_S_D_Z0 + 1] = S[_S_D_PREV + 1] = f1
        S[_S_D_Z1] = S[_S_D_Z2] = 0.0
        S[_S_D_Z1 + 1] = S[_S_D_Z2 + 1] = 0.0
        S[_S_D_STARTED] = 1.0
    ph = _S_D_PHI
    if P[_P_F_ORDER] == 3.0:
        p00, p01, p02 = S[ph], S[ph + 1], S[ph + 2]
        p10, p11, p12 = S[ph + 3], S[ph + 4], S[ph + 5]
        p20, p21, p22 = S[ph + 6], S[ph + 7], S[ph + 8]
        gu0, gu1, gu2 = S[_S_D_GU], S[_S_D_GU + 1], S[_S_D_GU + 2]
        gd0, gd1, gd2 = S[_S_D_GD], S[_S_D_GD + 1], S[_S_D_GD + 2]
        for i in range(2):
            fi = f0 if i == 0 else f1
            fp = S[_S_D_PREV + i]
            df = fi - fp
            x0, x1, x2 = S[_S_D_Z0 + i], S[_S_D_Z1 + i], S[_S_D_Z2 + i]
            S[_S_D_Z0 + i] = p00 * x0 + p01 * x1 + p02 * x2 + gu0 * fp + gd0 * df
            S[_S_D_Z1 + i] = p10 * x0 + p11 * x1 + p12 * x2 + gu1 * fp + gd1 * df
            S[_S_D_Z2 + i] = p20 * x0 + p21 * x1 + p22 * x2 + gu2 * fp + gd2 * df
            S[_S_D_PREV + i] = fi
        return
    p00, p01 = S[ph], S[ph + 1]
    p10, p11 = S[ph + 3], S[ph + 4]
    gu0, gu1 = S[_S_D_GU], S[_S_D_GU + 1]
    gd0, gd1 = S[_S_D_GD], S[_S_D_GD + 1]
    w2, tw = P[_P_F_W2], P[_P_F_TW]
    for i in range(2):
        fi = f0 if i == 0 else f1
        fp = S[_S_D_PREV + i]
        df = fi - fp
        x0, x1 = S[_S_D_Z0 + i], S[_S_D_Z1 + i]
        n0 = p00 * x0 + p01 * x1 + gu0 * fp + gd0 * df
        n1 = p10 * x0 + p11 * x1 + gu1 * fp + gd1 * df
        S[_S_D_Z0 + i], S[_S_D_Z1 + i] = n0, n1
        S[_S_D_Z2 + i] = w2 * (fi - n0) - tw * n1
        S[_S_D_PREV + i] = fi


@kernel
def _est_correct(P: np.ndarray, S: np.ndarray, j: int, e0: float, e1: float, e2: float, hold: bool) -> None:
    """RobustController._correct_position (j = 0) / _correct_attitude (j = 1):
    SuperTwistingEstimator.update or outer_loop._hold, then the controller's xi copies."""
    b = 3 * j
    if hold:
        S[_S_E_XI1 + b], S[_S_E_XI1 + b + 1], S[_S_E_XI1 + b + 2] = e0, e1, e2
        S[_S_E_SIG + b] = S[_S_E_SIG + b + 1] = S[_S_E_SIG + b + 2] = 0.0
        S[_S_E_H + j] = 0.0
        S[_S_E_STARTED + j] = 0.0
    elif S[_S_E_STARTED + j] == 0.0:
        S[_S_E_XI1 + b], S[_S_E_XI1 + b + 1], S[_S_E_XI1 + b + 2] = e0, e1, e2
        S[_S_E_STARTED + j] = 1.0
    elif P[_P_EST_IMPL_POS + j] == 0.0:
        for i in range(3):
            ei = e0 if i == 0 else (e1 if i == 1 else e2)
            S[_S_E_SIG + b + i] = S[_S_E_XI1 + b + i] - ei
    else:
        h = S[_S_E_H + j]
        if h > 0.0:
            hh = h * h
            for i in range(3):
                ei = e0 if i == 0 else (e1 if i == 1 else e2)
                a = S[_S_E_XI1 + b + i] - ei
                l1, l2 = P[_P_LAM1 + b + i], P[_P_LAM2 + b + i]
                thr = hh * l2
                if a > thr:
                    hl = h * l1
                    r = 0.5 * (-hl + math.sqrt(hl * hl + 4.0 * (a - thr)))
                    S[_S_E_XI1 + b + i] = ei + r * r
                    S[_S_E_XI2 + b + i] -= h * l2
                elif a < -thr:
                    hl = h * l1
                    r = 0.5 * (-hl + math.sqrt(hl * hl + 4.0 * (-a - thr)))
                    S[_S_E_XI1 + b + i] = ei - r * r
                    S[_S_E_XI2 + b + i] += h * l2
                else:
                    S[_S_E_XI1 + b + i] = ei
                    S[_S_E_XI2 + b + i] -= a / h
            S[_S_E_H + j] = 0.0
    for i in range(3):
        S[_S_XI1 + b + i] = S[_S_E_XI1 + b + i]
        S[_S_XI2 + b + i] = S[_S_E_XI2 + b + i]


@kernel
def _est_predict(P: np.ndarray, S: np.ndarray, j: int, f0: float, f1: float, f2: float, dt_s: float) -> None:
    """SuperTwistingEstimator.predict(f, dt_s) of the position (j = 0) or attitude (j = 1) estimator."""
    b = 3 * j
    if P[_P_EST_IMPL_POS + j] != 0.0:
        for i in range(3):
            fi = f0 if i == 0 else (f1 if i == 1 else f2)
            S[_S_E_XI1 + b + i] += dt_s * (S[_S_E_XI2 + b + i] + fi)
    else:
        for i in range(3):
            fi = f0 if i == 0 else (f1 if i == 1 else f2)
            s = S[_S_E_SIG + b + i]
            if s > 0.0:
                sq, sg = math.sqrt(s), 1.0
            elif s < 0.0:
                sq, sg = -math.sqrt(-s), -1.0
            else:
                sq = sg = 0.0
            S[_S_E_XI1 + b + i] += dt_s * (-P[_P_LAM1 + b + i] * sq + S[_S_E_XI2 + b + i] + fi)
            S[_S_E_XI2 + b + i] -= dt_s * P[_P_LAM2 + b + i] * sg
    S[_S_E_H + j] = dt_s


@kernel
def _max_scale(S: np.ndarray, base_at: int, d_at: int, n: int, hi: float) -> float:
    """Allocator._max_scale over S[base_at:base_at + n], S[d_at:d_at + n]."""
    s = 1.0
    for i in range(n):
        b = S[base_at + i]
        di = S[d_at + i]
        v = b + di
        if v > hi:
            c = (hi - b) / di
            if c < s:
                s = c
        elif v < 0.0:
            c = -b / di
            if c < s:
                s = c
    return s if s > 0.0 else 0.0


@kernel
def _allocate(P: np.ndarray, S: np.ndarray, n: int, U1: float, U2: float, U3: float, U4: float) -> None:
    """Allocator.allocate_scalars: rotor speeds at the tail (_ST_W), flags (_ST_SAT), U and scales in S."""
    hi, tol = P[_P_A_HI], P[_P_A_TOL]
    cols, rows = _p_cols(n), _p_rows(n)
    t = _S_FIXED
    raw, bb, rpa, ywa, basea, wa, sata = (t + _ST_RAW * n, t + _ST_B * n, t + _ST_RP * n, t + _ST_YW * n,
                                          t + _ST_BASE * n, t + _ST_W * n, t + _ST_SAT * n)
    for i in range(n):
        cT, cR, cP, cY = P[cols + 4 * i], P[cols + 4 * i + 1], P[cols + 4 * i + 2], P[cols + 4 * i + 3]
        S[raw + i] = cT * U1 + cR * U2 + cP * U3 + cY * U4
    lo_v, hi_v = S[raw], S[raw]
    for i in range(1, n):
        v = S[raw + i]
        if v < lo_v:
            lo_v = v
        if v > hi_v:
            hi_v = v
    if lo_v >= -tol and hi_v <= hi + tol:
        # Inside the limits (up to rounding): nothing given up.
        if lo_v < 0.0 or hi_v > hi:
            for i in range(n):
                v = S[raw + i]
                S[raw + i] = hi if v > hi else (0.0 if v < 0.0 else v)
            for k in range(4):
                acc = 0.0
                for i in range(n):
                    acc += P[rows + n * k + i] * S[raw + i]
                S[_S_A_U + k] = acc
        else:
            S[_S_A_U], S[_S_A_U + 1], S[_S_A_U + 2], S[_S_A_U + 3] = U1, U2, U3, U4
        for i in range(n):
            S[wa + i] = math.sqrt(S[raw + i])
            S[sata + i] = 0.0
        S[_S_A_TS] = S[_S_A_YS] = S[_S_A_RS] = 1.0
        return
    for i in range(n):
        v = S[raw + i]
        S[sata + i] = 1.0 if (v > hi + tol or v < -tol) else 0.0
    # 1) thrust alone must fit.
    ts = 1.0
    for i in range(n):
        bi = P[cols + 4 * i] * U1
        S[bb + i] = bi
        if bi > hi:
            c = hi / bi
            if c < ts:
                ts = c
        elif bi < 0.0:
            ts = 0.0
    if ts < 1.0:
        for i in range(n):
            S[bb + i] = S[bb + i] * ts
    for i in range(n):
        S[rpa + i] = P[cols + 4 * i + 1] * U2 + P[cols + 4 * i + 2] * U3
        S[ywa + i] = P[cols + 4 * i + 3] * U4
        S[basea + i] = S[bb + i] + S[rpa + i]
    lo_b, hi_b = S[basea], S[basea]
    for i in range(1, n):
        v = S[basea + i]
        if v < lo_b:
            lo_b = v
        if v > hi_b:
            hi_b = v
    # 2) keep roll/pitch and give up yaw first; 3) then scale roll/pitch too.
    if lo_b >= 0.0 and hi_b <= hi:
        ys, rs = _max_scale(S, basea, ywa, n, hi), 1.0
        for i in range(n):
            S[raw + i] = S[basea + i] + ys * S[ywa + i]
    else:
        ys = 0.0
        rs = _max_scale(S, bb, rpa, n, hi)
        for i in range(n):
            S[raw + i] = S[bb + i] + rs * S[rpa + i]
    for i in range(n):
        v = S[raw + i]
        S[raw + i] = hi if v > hi else (0.0 if v < 0.0 else v)
    S[_S_A_TS], S[_S_A_YS], S[_S_A_RS] = ts, ys, rs
    for i in range(n):
        S[wa + i] = math.sqrt(S[raw + i])
    for k in range(4):
        acc = 0.0
        for i in range(n):
            acc += P[rows + n * k + i] * S[raw + i]
        S[_S_A_U + k] = acc


@kernel
def outer_loop_step(P: np.ndarray, S: np.ndarray, meas: np.ndarray, ref: np.ndarray, t_s: float,
                    cmd: np.ndarray, tel: np.ndarray) -> None:
    """NominalController/RobustController.step(meas, ref, t_s) then telemetry(), on flat arrays.

    P, S from pack_outer_loop; meas (MEAS), ref (REF) read; cmd (CMD: u,
    U, rotor_speed_ref_rad_s, saturated 0/1) and tel (telemetry_names()
    order) written. Line for line the Python step (controllers/outer_loop.py).
    """
    n = int(P[_P_N])
    # --- the measured step (NominalController.step) ---
    dt = P[_P_DT]
    if S[_S_HAS_T_PREV] != 0.0:
        dm = t_s - S[_S_T_PREV]
        if dm > 0.0 and abs(dm - dt) > P[_P_DT_RES]:
            dt = dm if dm < P[_P_DT_MAX] else P[_P_DT_MAX]
    S[_S_T_PREV] = t_s
    S[_S_HAS_T_PREV] = 1.0
    if dt != S[_S_DT_USED]:
        _diff_set_dt(P, S, dt)
        S[_S_DT_USED] = dt
    landed = meas[M_LANDED] != 0.0 and P[_P_GROUND_HOLD] != 0.0
    robust = P[_P_ROBUST] != 0.0
    m, grav, l = P[_P_M], P[_P_G], P[_P_L]
    Ixx, Iyy, Izz = P[_P_IXX], P[_P_IYY], P[_P_IZZ]
    K = _P_K
    kx1, kx01, kx2, kx02 = P[K], P[K + 1], P[K + 2], P[K + 3]
    ky1, ky01, ky2, ky02 = P[K + 4], P[K + 5], P[K + 6], P[K + 7]
    kz1, kz01, kz2, kz02 = P[K + 8], P[K + 9], P[K + 10], P[K + 11]
    kf1, kf01, kf2, kf02 = P[K + 12], P[K + 13], P[K + 14], P[K + 15]
    kt1, kt01, kt2, kt02 = P[K + 16], P[K + 17], P[K + 18], P[K + 19]
    ks1, ks01, ks2, ks02 = P[K + 20], P[K + 21], P[K + 22], P[K + 23]
    I1, I2, XI2 = _S_I1, _S_I2, _S_XI2

    px, py, pz = meas[M_POS], meas[M_POS + 1], meas[M_POS + 2]
    vx, vy, vz = meas[M_VEL], meas[M_VEL + 1], meas[M_VEL + 2]
    phi, theta, psi = meas[M_EUL], meas[M_EUL + 1], meas[M_EUL + 2]
    p, q, r = meas[M_RATES], meas[M_RATES + 1], meas[M_RATES + 2]
    if meas[M_HAS_AERO] != 0.0:
        Fx, Fy, Fz = meas[M_FAERO], meas[M_FAERO + 1], meas[M_FAERO + 2]
        Tf, Tt, Ts = meas[M_TAERO], meas[M_TAERO + 1], meas[M_TAERO + 2]
    else:
        Fx = Fy = Fz = 0.0
        Tf = Tt = Ts = 0.0
    spins = _p_spins(n)
    last_w = _S_FIXED + _ST_LAST_W * n
    h_r = 0.0
    if meas[M_HAS_ROTOR] != 0.0:
        for i in range(n):
            h_r += P[spins + i] * meas[M_ROTOR + i]
    else:
        for i in range(n):
            h_r += P[spins + i] * S[last_w + i]
    h_r *= P[_P_IR]  # rotor angular momentum about body z [N m s]

    rx, ry, rz = ref[R_POS], ref[R_POS + 1], ref[R_POS + 2]
    rvx, rvy, rvz = ref[R_VEL], ref[R_VEL + 1], ref[R_VEL + 2]
    rax, ray, raz = ref[R_ACC], ref[R_ACC + 1], ref[R_ACC + 2]

    # --- position channels (section 5) ---
    ex1, ey1, ez1 = px - rx, py - ry, pz - rz
    cxy = P[_P_CLIP_XY]
    a_xy = P[_P_A_XY]
    lx, ly = P[_P_LIN_X], P[_P_LIN_Y]
    if -lx <= ex1 and ex1 <= lx:
        gx, dgx, exi = kx1 * ex1, kx1, ex1
    else:
        gx, dgx, exi = _shape(ex1, kx1, a_xy)
    if -ly <= ey1 and ey1 <= ly:
        gy, dgy, eyi = ky1 * ey1, ky1, ey1
    else:
        gy, dgy, eyi = _shape(ey1, ky1, a_xy)
    exi = cxy if exi > cxy else (-cxy if exi < -cxy else exi)
    eyi = cxy if eyi > cxy else (-cxy if eyi < -cxy else eyi)
    ex2 = vx - (rvx - gx - kx01 * S[I1])
    ey2 = vy - (rvy - gy - ky01 * S[I1 + 1])
    ez2 = vz - (rvz - kz1 * ez1 - kz01 * S[I1 + 2])
    dx2d = rax - dgx * (vx - rvx) - kx01 * exi
    dy2d = ray - dgy * (vy - rvy) - ky01 * eyi
    dz2d = raz - kz1 * (vz - rvz) - kz01 * ez1
    if robust:
        _est_correct(P, S, 0, ex2, ey2, ez2, landed)
    nuz = dz2d - kz2 * ez2 - kz02 * S[I2 + 2] - S[XI2 + 2]

    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    ss, cs = math.sin(psi), math.cos(psi)

    # --- thrust ---
    ctcf = ct * cf
    if ctcf < 0.3:
        ctcf = 0.3
    U1 = m * (nuz + grav - Fz / m) / ctcf
    z_sat = 0
    U1_min, U1_max = P[_P_U1MIN], P[_P_U1MAX]
    if U1 < U1_min:
        U1, z_sat = U1_min, -1
    elif U1 > U1_max:
        U1, z_sat = U1_max, 1

    if P[_P_SHAPE] != 0.0:
        U1_full = U1_max
        u_auth = U1 if U1 < U1_full - U1 else U1_full - U1
        if u_auth < U1_min:
            u_auth = U1_min
        af, at = P[_P_AUTH_F] * u_auth, P[_P_AUTH_T] * u_auth
        jxy = P[_P_J_FAC] * math.sqrt(af if af < at else at)
    else:
        af = at = jxy = math.inf

    lx, ly = jxy / (kx2 * kx2), jxy / (ky2 * ky2)
    if -lx <= ex2 and ex2 <= lx:
        hx, ex2i = kx2 * ex2, ex2
    else:
        hx, _d, ex2i = _shape(ex2, kx2, jxy)
    if -ly <= ey2 and ey2 <= ly:
        hy, ey2i = ky2 * ey2, ey2
    else:
        hy, _d, ey2i = _shape(ey2, ky2, jxy)
    nux = dx2d - hx - kx02 * S[I2] - S[XI2]
    nuy = dy2d - hy - ky02 * S[I2 + 1] - S[XI2 + 1]

    # --- tilt references through their sines ---
    governor = P[_P_GOVERNOR] != 0.0
    if landed and governor:
        s_td = s_fd = 0.0
    elif P[_P_PAPER_TILT] != 0.0:
        den_t = cf * cs * U1
        den_f = cs * U1
        if abs(den_t) < 1e-6:
            den_t = 1e-6 if den_t >= 0.0 else -1e-6
        if abs(den_f) < 1e-6:
            den_f = 1e-6 if den_f >= 0.0 else -1e-6
        s_td = m * (nux - sf * ss * U1 / m - Fx / m) / den_t
        s_fd = -m * (nuy - cf * st * ss * U1 / m - Fy / m) / den_f
    else:
        ax = (m * nux - Fx) / U1
        ay = (m * nuy - Fy) / U1
        s_fd = ss * ax - cs * ay
        s_td = (cs * ax + ss * ay) / cf
    smax = P[_P_SMAX]
    x_sat = 0
    y_sat = 0
    if s_td > smax:
        s_td, x_sat = smax, 1
    elif s_td < -smax:
        s_td, x_sat = -smax, -1
    if s_fd > smax:
        s_fd, y_sat = smax, -1
    elif s_fd < -smax:
        s_fd, y_sat = -smax, 1
    if cs < 0.0:
        x_sat, y_sat = -x_sat, -y_sat
    s_fd_raw, s_td_raw = s_fd, s_td

    if governor:
        G = _S_GOV
        if landed:
            S[G] = S[G + 1] = S[G + 2] = S[G + 3] = 0.0
        h, h0, rg = dt, P[_P_GOV_H0], P[_P_GOV_RATE]
        x1, x2 = S[G], S[G + 1]
        v2 = x2 + h * _fhan(x1 - s_fd, x2, af, h0)
        v2 = rg if v2 > rg else (-rg if v2 < -rg else v2)
        S[G], S[G + 1] = x1 + h * x2, v2
        s_fd, ds_fd, dds_fd = x1, x2, (v2 - x2) / h
        x1, x2 = S[G + 2], S[G + 3]
        v2 = x2 + h * _fhan(x1 - s_td, x2, at, h0)
        v2 = rg if v2 > rg else (-rg if v2 < -rg else v2)
        S[G + 2], S[G + 3] = x1 + h * x2, v2
        s_td, ds_td, dds_td = x1, x2, (v2 - x2) / h
    else:
        _diff_step(P, S, s_fd, s_td)
        if P[_P_TRACK_FILTERED] != 0.0:
            s_fd, s_td = S[_S_D_Z0], S[_S_D_Z0 + 1]
        ds_fd, ds_td = S[_S_D_Z1], S[_S_D_Z1 + 1]
        dds_fd, dds_td = S[_S_D_Z2], S[_S_D_Z2 + 1]

    # --- attitude: roll, pitch on sines, yaw on the angle ---
    rmax = P[_P_RATE_MAX]

    ef1 = sf - s_fd
    lf = af / (kf1 * kf1)
    if -lf <= ef1 and ef1 <= lf:
        gf, dgf, eif = kf1 * ef1, kf1, ef1
    else:
        gf, dgf, eif = _shape(ef1, kf1, af)
    f2d = (ds_fd - gf - kf01 * S[I1 + 3]) / cf
    rl_f = 0
    if f2d > rmax:
        f2d, rl_f = rmax, 1
    elif f2d < -rmax:
        f2d, rl_f = -rmax, -1
    ef2 = p - f2d
    df2d = 0.0 if rl_f else (dds_fd - dgf * (cf * p - ds_fd) - kf01 * eif) / cf + f2d * (sf / cf) * p

    et1 = st - s_td
    lt = at / (kt1 * kt1)
    if -lt <= et1 and et1 <= lt:
        gt, dgt, eit = kt1 * et1, kt1, et1
    else:
        gt, dgt, eit = _shape(et1, kt1, at)
    t2d = (ds_td - gt - kt01 * S[I1 + 4]) / ct
    rl_t = 0
    if t2d > rmax:
        t2d, rl_t = rmax, 1
    elif t2d < -rmax:
        t2d, rl_t = -rmax, -1
    et2 = q - t2d
    dt2d = 0.0 if rl_t else (dds_td - dgt * (ct * q - ds_td) - kt01 * eit) / ct + t2d * (st / ct) * q

    if landed:
        es1, ryr, rya = 0.0, 0.0, 0.0
    else:
        es1 = _wrap_angle(psi - ref[R_YAW])
        ryr, rya = ref[R_YAW_RATE], ref[R_YAW_ACC]
    s2d = ryr - ks1 * es1 - ks01 * S[I1 + 5]
    rl_s = 0
    ymax = P[_P_YAW_RATE_MAX]
    if s2d > ymax:
        s2d, rl_s = ymax, 1
    elif s2d < -ymax:
        s2d, rl_s = -ymax, -1
    es2 = r - s2d
    ds2d = 0.0 if rl_s else rya - ks1 * (r - ryr) - ks01 * es1

    if robust:
        _est_correct(P, S, 1, ef2, et2, es2, landed)

    # --- torques ---
    U2 = (Ixx / l) * (df2d - (Iyy - Izz) * q * r / Ixx + q * h_r / Ixx - Tf / Ixx
                      - kf2 * ef2 - kf02 * S[I2 + 3] - S[XI2 + 3])
    U3 = (Iyy / l) * (dt2d - (Izz - Ixx) * p * r / Iyy - p * h_r / Iyy - Tt / Iyy
                      - kt2 * et2 - kt02 * S[I2 + 4] - S[XI2 + 4])
    U4 = Izz * (ds2d - (Ixx - Iyy) * p * q / Izz - Ts / Izz - ks2 * es2 - ks02 * S[I2 + 5] - S[XI2 + 5])

    # --- allocation ---
    _allocate(P, S, n, U1, U2, U3, U4)
    wa = _S_FIXED + _ST_W * n
    sata = _S_FIXED + _ST_SAT * n
    Ua1, Ua2, Ua3, Ua4 = S[_S_A_U], S[_S_A_U + 1], S[_S_A_U + 2], S[_S_A_U + 3]
    inv = P[_P_INV_WMAX]
    for k in range(4):
        cmd[n + k] = S[_S_A_U + k]
    for i in range(n):
        wi = S[wa + i]
        cmd[n + 4 + i] = wi
        cmd[2 * n + 4 + i] = S[sata + i]
        cmd[i] = wi * inv
        S[last_w + i] = wi  # the rotor speeds when none are measured

    # --- model accelerations of the allocated command ---
    a1 = Ua1 / m
    acc_x = (ss * sf + cs * st * cf) * a1 + Fx / m
    acc_y = (-cs * sf + ss * st * cf) * a1 + Fy / m
    acc_z = -grav + ct * cf * a1 + Fz / m
    acc_p = ((Iyy - Izz) * q * r - q * h_r + l * Ua2 + Tf) / Ixx
    acc_q = ((Izz - Ixx) * p * r + p * h_r + l * Ua3 + Tt) / Iyy
    acc_r = ((Ixx - Iyy) * p * q + Ua4 + Ts) / Izz

    # --- telemetry (before the prediction: the xi copies are the corrected ones) ---
    tel[0], tel[1], tel[2], tel[3], tel[4], tel[5] = ex2, ey2, ez2, ef2, et2, es2
    for i in range(6):
        tel[6 + i] = S[_S_XI1 + i]
        tel[12 + i] = S[XI2 + i]
    tel[18], tel[19], tel[20], tel[21], tel[22], tel[23] = acc_x, acc_y, acc_z, acc_p, acc_q, acc_r
    tel[24] = math.asin(s_fd)
    tel[25] = math.asin(s_td)
    tel[26], tel[27], tel[28], tel[29] = s_fd, s_td, ds_fd, ds_td
    tel[30], tel[31], tel[32], tel[33] = U1, U2, U3, U4
    ys_info, rs_info = S[_S_A_YS], S[_S_A_RS]
    tel[34], tel[35] = ys_info, rs_info
    tel[36], tel[37] = s_fd_raw, s_td_raw
    tel[38] = 1.0 if landed else 0.0
    tel[39], tel[40] = af, at
    tel[41], tel[42], tel[43] = float(rl_f), float(rl_t), float(rl_s)

    if landed:
        return  # ground hold: every integrator and estimator keeps its value
    if robust:
        _est_predict(P, S, 0, acc_x - dx2d, acc_y - dy2d, acc_z - dz2d, dt)
        _est_predict(P, S, 1, acc_p - df2d, acc_q - dt2d, acc_r - ds2d, dt)

    # --- integrators (explicit Euler, conditional under saturation) ---
    if not (x_sat * exi < 0.0):
        S[I1] += dt * exi
    if not (y_sat * eyi < 0.0):
        S[I1 + 1] += dt * eyi
    S[I1 + 2] += dt * ez1
    if not (x_sat * ex2i < 0.0):
        S[I2] += dt * ex2i
    if not (y_sat * ey2i < 0.0):
        S[I2 + 1] += dt * ey2i
    if not (z_sat * ez2 < 0.0):
        S[I2 + 2] += dt * ez2
    rp_free = rs_info >= 1.0
    if (rp_free or eif * U2 >= 0.0) and not (rl_f * eif < 0.0):
        S[I1 + 3] += dt * eif
    if rp_free or ef2 * U2 >= 0.0:
        S[I2 + 3] += dt * ef2
    if (rp_free or eit * U3 >= 0.0) and not (rl_t * eit < 0.0):
        S[I1 + 4] += dt * eit
    if rp_free or et2 * U3 >= 0.0:
        S[I2 + 4] += dt * et2
    y_free = ys_info >= 1.0
    if (y_free or es1 * U4 >= 0.0) and not (rl_s * es1 < 0.0):
        S[I1 + 5] += dt * es1
    if y_free or es2 * U4 >= 0.0:
        S[I2 + 5] += dt * es2
