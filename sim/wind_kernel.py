"""Compiled wind models and airframe drag: sim.wind's objects as kernels over flat arrays.

How it works: ``pack_wind(wind)`` reads a model made by ``sim.wind.make_wind``
(after ``wind.reset(rng)``) into W (parameters, read only) and WS (state,
mutated), and names the noise stream it draws ("uniform", "normal" or None).
The caller builds ``sim.noise.NoiseBuffer(rng, kind)`` over the *same* rng
the model was reset with and, before a batch of calls, ``ensure``s
``n_calls * wind_draws_per_call(W)`` values; ``wind_velocity`` then takes
``noise[cursor[0]:]`` in the order the Python model takes them, so
``wind_velocity(W, WS, t_us, ...)`` returns exactly ``wind.velocity(t_us, ...)``
(tests/test_wind_kernel.py: bit-identical). ``aero_drag`` is
``sim.wind.aero_drag_components`` with the same operations in the same order.

Dryden: the exact discretisation over a step dt needs scipy (expm); the kernel
cannot compute it, so ``pack_wind`` stores the coefficients the object
computes (``Dryden._coefficients``) for the steps given in ``dts_us`` (the
physics period) and for any the object has already cached. A call with
another step, or with time going backwards (the Python model raises), writes
NaN into ``out``, leaves the state untouched and sets ``WS[WS_ERROR]``
(WIND_ERR_DT / WIND_ERR_BACKWARDS). The stationary start ``P_sqrt @ n`` is a
BLAS matrix-vector product in the reference, whose summation order (and use
of FMA) is BLAS's own; the kernel makes the same product with ``np.dot``
(numba calls BLAS gemv too), measured bit-identical here; explicit float
sums would differ from it in the last bit in ~25% of runs on this machine
(OpenBLAS's Haswell gemv uses FMA on part of the row).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files; a change there must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("sim/wind.py",))
from .wind import AeroParams, ConstantWind, Dryden, NoWind, PaperGust

# ---------------------------------------------------------------- W layout (parameters)
WIND_NONE, WIND_CONSTANT, WIND_PAPER_GUST, WIND_DRYDEN = 0, 1, 2, 3
_W_KIND = 0
_W_CV = 1  # ConstantWind velocity (3) [m/s]
_W_VW0 = 4  # PaperGust V_w0 [m/s]
_W_DV = 5  # dV [m/s]
_W_OMEGA = 6  # omega_w [rad/s]
_W_C = 7  # cos(beta_0 + dbeta)
_W_S = 8  # sin(beta_0 + dbeta)
_W_A = 9  # noise amplitude a [m/s]
_W_HOLD = 10  # noise_hold_us [us]
_W_MX = 11  # Dryden mean wind x [m/s]
_W_MY = 12  # mean wind y [m/s]
_W_CB = 13  # cos(direction)
_W_SB = 14  # sin(direction)
_W_CU = 15  # output rows: u = cu x0, v = cv1 x1 + cv2 x2, w = cw1 x3 + cw2 x4
_W_CV1 = 16
_W_CV2 = 17
_W_CW1 = 18
_W_CW2 = 19
_W_PSQRT = 20  # stationary covariance square root (5 x 5, row major)
_W_NDT = 45  # number of packed steps
_W_TABLE = 46  # entries of _W_ENTRY: dt_us, then Dryden._coefficients(dt_us) (18)
_W_ENTRY = 19

# ---------------------------------------------------------------- WS layout (state)
_WS_NX = 0  # PaperGust held noise N_x
_WS_NY = 1  # held N_y
_WS_NEXT = 2  # next draw time [us]; -inf: draw at the next call (Python's None)
_WS_X = 3  # Dryden filter state (5)
_WS_TPREV = 8  # time of the previous call [us]
_WS_STARTED = 9  # 0: no call yet (Python's _t_prev None)
WS_ERROR = 10  # 0 ok; WIND_ERR_DT: a step not packed; WIND_ERR_BACKWARDS: time went backwards
_WS_LAST = 11  # table index of the last step used (tried first)
WS_SIZE = 12
WIND_OK, WIND_ERR_DT, WIND_ERR_BACKWARDS = 0, 1, 2


def pack_wind(wind: object, dts_us: Sequence[int] = (1000,)) -> tuple[np.ndarray, np.ndarray, str | None]:
    """(W, WS, noise kind) of a wind model from sim.wind.make_wind, after ``wind.reset(rng)``.

    ``dts_us``: the call-to-call steps [us] a Dryden model must support (the
    physics period); ignored by the other models. The state is packed as the
    object holds it; its noise stream must not have drawn yet (the kernel's
    NoiseBuffer then starts where the model would).
    """
    W = np.zeros(_W_TABLE)
    WS = np.zeros(WS_SIZE)
    WS[_WS_NEXT] = -np.inf
    if isinstance(wind, NoWind):
        W[_W_KIND] = WIND_NONE
        return W, WS, None
    if isinstance(wind, ConstantWind):
        W[_W_KIND] = WIND_CONSTANT
        W[_W_CV:_W_CV + 3] = wind._v
        return W, WS, None
    if isinstance(wind, PaperGust):
        _require_fresh(wind)
        W[_W_KIND] = WIND_PAPER_GUST
        W[_W_VW0], W[_W_DV], W[_W_OMEGA] = wind.V_w0, wind.dV, wind.omega_w
        W[_W_C], W[_W_S] = wind._c, wind._s
        W[_W_A], W[_W_HOLD] = wind.noise_amplitude, float(wind.noise_hold_us)
        WS[_WS_NX], WS[_WS_NY] = wind._nx, wind._ny
        if wind._next_draw_us is not None:
            WS[_WS_NEXT] = float(wind._next_draw_us)
        return W, WS, ("uniform" if wind.noise_amplitude > 0.0 else None)
    if isinstance(wind, Dryden):
        _require_fresh(wind)
        dts = sorted({int(d) for d in dts_us} | set(wind._cache))
        if any(d <= 0 for d in dts):
            raise ValueError(f"pack_wind: steps must be > 0 us, got {dts}")
        W = np.zeros(_W_TABLE + _W_ENTRY * len(dts))
        W[_W_KIND] = WIND_DRYDEN
        W[_W_MX], W[_W_MY], W[_W_CB], W[_W_SB] = wind._mx, wind._my, wind._cb, wind._sb
        W[_W_CU], W[_W_CV1], W[_W_CV2] = wind._cu, wind._cv1, wind._cv2
        W[_W_CW1], W[_W_CW2] = wind._cw1, wind._cw2
        W[_W_PSQRT:_W_PSQRT + 25] = np.asarray(wind._P_sqrt, dtype=float).ravel()
        W[_W_NDT] = len(dts)
        for k, d in enumerate(dts):
            e = _W_TABLE + _W_ENTRY * k
            W[e] = d
            W[e + 1:e + _W_ENTRY] = wind._coefficients(d)  # as the object computes them (bit-identical)
        WS[_WS_X:_WS_X + 5] = wind._x
        if wind._t_prev is not None:
            WS[_WS_TPREV], WS[_WS_STARTED] = float(wind._t_prev), 1.0
        return W, WS, "normal"
    raise TypeError(f"pack_wind: no kernel for {type(wind).__name__} (NoWind, ConstantWind, PaperGust, Dryden)")


def _require_fresh(wind: PaperGust | Dryden) -> None:
    s = wind._noise
    if s is None:
        raise ValueError(f"pack_wind: {type(wind).__name__} before reset(rng)")
    if s._buf:
        raise ValueError(f"pack_wind: {type(wind).__name__} has drawn noise since reset(rng); pack right after it")


def wind_draws_per_call(W: np.ndarray) -> int:
    """The most noise values one ``wind_velocity`` call takes (PaperGust 2, Dryden 5, else 0)."""
    kind = int(W[_W_KIND])
    if kind == WIND_PAPER_GUST:
        return 2 if W[_W_A] > 0.0 else 0
    return 5 if kind == WIND_DRYDEN else 0


def pack_aero(aero: AeroParams) -> np.ndarray:
    """A (7,) of ``aero_drag``: A_x, A_y [m^2], C_d, l_cx, l_cy, l_cz [m], rho [kg/m^3]."""
    return np.array([aero.area_x_m2, aero.area_y_m2, aero.drag_coefficient, aero.lever_x_m, aero.lever_y_m,
                     aero.lever_z_m, aero.air_density_kg_m3])


_A_AX, _A_AY, _A_CD, _A_LX, _A_LY, _A_LZ, _A_RHO = range(7)


# ---------------------------------------------------------------- kernels


@kernel
def _dryden_start(W: np.ndarray, WS: np.ndarray, noise: np.ndarray, cursor: np.ndarray) -> None:
    """Dryden's stationary start x = P_sqrt @ n (once per run; apart, so the per-step path allocates nothing)."""
    c = cursor[0]
    P = W[_W_PSQRT:_W_PSQRT + 25].reshape((5, 5))
    x0 = np.dot(P, noise[c:c + 5])  # BLAS gemv, as the reference's P_sqrt @ n
    cursor[0] = c + 5
    for i in range(5):
        WS[_WS_X + i] = x0[i]
    WS[_WS_STARTED] = 1.0


@kernel
def _dryden_velocity(W: np.ndarray, WS: np.ndarray, t_us: int, noise: np.ndarray, cursor: np.ndarray,
                     out: np.ndarray) -> None:
    """Dryden.velocity, same operations and order."""
    if WS[_WS_STARTED] == 0.0:
        _dryden_start(W, WS, noise, cursor)
    else:
        dt = t_us - int(WS[_WS_TPREV])
        if dt < 0:
            WS[WS_ERROR] = WIND_ERR_BACKWARDS
            out[0] = out[1] = out[2] = np.nan
            return
        if dt != 0:
            e = -1
            last = int(WS[_WS_LAST])
            if W[_W_TABLE + _W_ENTRY * last] == dt:
                e = _W_TABLE + _W_ENTRY * last
            else:
                for k in range(int(W[_W_NDT])):
                    if W[_W_TABLE + _W_ENTRY * k] == dt:
                        e = _W_TABLE + _W_ENTRY * k
                        WS[_WS_LAST] = k
                        break
            if e < 0:
                WS[WS_ERROR] = WIND_ERR_DT
                out[0] = out[1] = out[2] = np.nan
                return
            a0, a11, a12, a21, a22 = W[e + 1], W[e + 2], W[e + 3], W[e + 4], W[e + 5]
            b11, b12, b21, b22 = W[e + 6], W[e + 7], W[e + 8], W[e + 9]
            l0, l11, l12, l21, l22 = W[e + 10], W[e + 11], W[e + 12], W[e + 13], W[e + 14]
            m11, m12, m21, m22 = W[e + 15], W[e + 16], W[e + 17], W[e + 18]
            x0, x1, x2, x3, x4 = WS[_WS_X], WS[_WS_X + 1], WS[_WS_X + 2], WS[_WS_X + 3], WS[_WS_X + 4]
            c = cursor[0]
            n0, n1, n2, n3, n4 = noise[c], noise[c + 1], noise[c + 2], noise[c + 3], noise[c + 4]
            cursor[0] = c + 5
            WS[_WS_X] = a0 * x0 + l0 * n0
            WS[_WS_X + 1] = a11 * x1 + a12 * x2 + l11 * n1 + l12 * n2
            WS[_WS_X + 2] = a21 * x1 + a22 * x2 + l21 * n1 + l22 * n2
            WS[_WS_X + 3] = b11 * x3 + b12 * x4 + m11 * n3 + m12 * n4
            WS[_WS_X + 4] = b21 * x3 + b22 * x4 + m21 * n3 + m22 * n4
    WS[_WS_TPREV] = t_us
    u = W[_W_CU] * WS[_WS_X]
    v = W[_W_CV1] * WS[_WS_X + 1] + W[_W_CV2] * WS[_WS_X + 2]
    cb, sb = W[_W_CB], W[_W_SB]
    out[0] = W[_W_MX] + cb * u - sb * v
    out[1] = W[_W_MY] + sb * u + cb * v
    out[2] = W[_W_CW1] * WS[_WS_X + 3] + W[_W_CW2] * WS[_WS_X + 4]


@kernel
def wind_velocity(W: np.ndarray, WS: np.ndarray, t_us: int, px: float, py: float, pz: float,
                  noise: np.ndarray, cursor: np.ndarray, out: np.ndarray) -> None:
    """``wind.velocity(t_us, (px, py, pz))`` into out (3,) [m/s, world]; noise from ``noise[cursor[0]]`` on.

    The models are uniform in space, so the position is unused (kept for the
    WindModel interface).
    """
    kind = W[_W_KIND]
    if kind == WIND_PAPER_GUST:
        Vw = W[_W_VW0] + W[_W_DV] * math.sin(W[_W_OMEGA] * (t_us * 1e-6))
        a = W[_W_A]
        if a > 0.0:
            if t_us >= WS[_WS_NEXT]:
                c = cursor[0]
                WS[_WS_NX], WS[_WS_NY] = noise[c], noise[c + 1]
                cursor[0] = c + 2
                hold = int(W[_W_HOLD])
                WS[_WS_NEXT] = t_us + (hold if hold != 0 else 1)
            out[0] = Vw * W[_W_C] + a * WS[_WS_NX]
            out[1] = Vw * W[_W_S] + a * WS[_WS_NY]
        else:
            out[0] = Vw * W[_W_C]
            out[1] = Vw * W[_W_S]
        out[2] = 0.0
    elif kind == WIND_DRYDEN:
        _dryden_velocity(W, WS, t_us, noise, cursor, out)
    elif kind == WIND_CONSTANT:
        out[0], out[1], out[2] = W[_W_CV], W[_W_CV + 1], W[_W_CV + 2]
    else:
        out[0] = out[1] = out[2] = 0.0


@kernel
def aero_drag(A: np.ndarray, vx: float, vy: float, vz: float, R9: np.ndarray, wx: float, wy: float, wz: float,
              out6: np.ndarray) -> None:
    """``aero_drag_components(v, R, w, aero)`` into out6: force (world) [N], torque (body FLU) [N m].

    R9: R body -> world (9,) row major (``R.ravel()``); A: ``pack_aero``.
    """
    r00, r01, r10, r11, r20, r21 = R9[0], R9[1], R9[3], R9[4], R9[6], R9[7]
    dx, dy, dz = vx - wx, vy - wy, vz - wz
    ax = r00 * dx + r10 * dy + r20 * dz  # (R^T d)_x
    ay = r01 * dx + r11 * dy + r21 * dz  # (R^T d)_y
    k = -0.5 * A[_A_RHO] * A[_A_CD]
    fx = k * A[_A_AX] * abs(ax) * ax
    fy = k * A[_A_AY] * abs(ay) * ay
    lz = A[_A_LZ]
    out6[0] = r00 * fx + r01 * fy
    out6[1] = r10 * fx + r11 * fy
    out6[2] = r20 * fx + r21 * fy
    out6[3] = lz * fy
    out6[4] = -lz * fx
    out6[5] = A[_A_LX] * fy - A[_A_LY] * fx
