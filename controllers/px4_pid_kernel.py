"""The PX4-style cascaded PID (controllers.px4_pid) as one compiled kernel over flat arrays.

``pack_px4_pid(controller) -> (P, S)``: P the parameters (gains, limits, the
Butterworth coefficients, the mixer table and thrust-model factor, the
nominal motor constants and mixing matrix, all read from the controller and
its mixer as they computed them), S the state (read from the controller, so
after ``reset()`` it is the reset state). ``px4_pid_step(P, S, meas, ref, t_s,
cmd, tel)`` (``@kernel``) is ``controller.step(meas, ref, t_s)`` followed by
``controller.telemetry()``: meas in the MEAS layout, ref in the REF layout
(controllers.kernel_layout), cmd (CMD layout) receives the ActuatorCommand
(u, U, rotor_speed_ref_rad_s, saturated as 0/1), tel the telemetry in
``controller.telemetry_names()`` order.

Bit-identical results need the operations the Python code actually runs:
numpy's short dot products, CPython's hypot, Python's min/max and np.clip
come from sim.exact_math (which says what each is), the mixer from
controllers.px4_mixer_kernel, and ``M @ x`` for the 4x4 mixing matrix
(``U``) is OpenBLAS ``dgemv``, measured as ``(m0 x0 + m2 x2) + (m1 x1 + m3
x3)`` per row (``U`` is output only: an ulp there never feeds back).

Bit-identical to the class on every step of closed-loop scenario flights and
of random/saturating sequences, for every configuration
(tests/test_px4_pid_kernel.py); a plain ``a0 b0 + a1 b1 + a2 b2`` in ``_dot3``
instead breaks even a 1e-12 tolerance on saturating inputs (branches flip).
"""

from __future__ import annotations

import math

import numpy as np

from sim.exact_math import clip as _clip
from sim.exact_math import dot2 as _dot2
from sim.exact_math import dot3 as _dot3
from sim.exact_math import dot4 as _dot4
from sim.exact_math import hypot as _hypot
from sim.exact_math import pmax as _pmax
from sim.exact_math import pmin as _pmin
from sim.jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files, and keys its cache on this file only;
# a change in one of those files must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("controllers/kernel_layout.py", "controllers/px4_pid.py", "controllers/px4_mixer.py",
                                   "controllers/px4_mixer_kernel.py", "sim/exact_math.py"))

from .kernel_layout import (M_EUL, M_POS, M_RATES, M_VEL, R_ACC, R_POS, R_VEL, R_YAW, R_YAW_RATE,  # noqa: E402
                            cmd_omega_ref, cmd_saturated, cmd_size, cmd_u, cmd_U)
from .px4_mixer_kernel import (SAT_PITCH_NEG, SAT_PITCH_POS, SAT_ROLL_NEG, SAT_ROLL_POS, SAT_YAW_NEG,  # noqa: E402
                               SAT_YAW_POS, mix_with_status, mixer_table, runs_on_kernel)
from .px4_pid import G_PX4, Px4PidController  # noqa: E402

# ------------------------------------------------------------ small-vector helpers

@kernel
def _cross(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@kernel
def _qmul(aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
          ) -> tuple[float, float, float, float]:
    """sim.frames.quat_multiply."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@kernel
def _canonical(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    if w < 0.0:
        return -w, -x, -y, -z
    return w, x, y, z


@kernel
def _constrain_xy(a0: float, a1: float, b0: float, b1: float, vmax: float) -> tuple[float, float]:
    """px4_pid._constrain_xy(v0 = a, v1 = b, vmax)."""
    s0 = a0 + b0
    s1 = a1 + b1
    if _hypot(s0, s1) <= vmax:
        return s0, s1
    n0 = _hypot(a0, a1)
    if n0 >= vmax:
        return a0 / n0 * vmax, a1 / n0 * vmax
    d0 = b0 - a0
    d1 = b1 - a1
    if _hypot(d0, d1) < 0.001:
        return a0 / n0 * vmax, a1 / n0 * vmax
    n1 = _hypot(b0, b1)
    if n0 < 0.001:
        return b0 / n1 * vmax, b1 / n1 * vmax
    u0 = b0 / n1
    u1 = b1 / n1
    m = _dot2(u0, u1, a0, a1)
    c = _dot2(a0, a1, a0, a1) - vmax * vmax
    k = -m + math.sqrt(m * m - c)
    return a0 + u0 * k, a1 + u1 * k


@kernel
def _limit_tilt(b0: float, b1: float, b2: float, max_angle: float) -> tuple[float, float, float]:
    """px4_pid._limit_tilt."""
    dot = _pmax(-1.0, _pmin(1.0, b2))
    angle = _pmin(math.acos(dot), max_angle)
    r0 = b0 - 0.0
    r1 = b1 - 0.0
    r2 = b2 - dot
    n = math.sqrt(_dot3(r0, r1, r2, r0, r1, r2))
    if n * n < 1.1920929e-07:
        r0, r1, r2 = 1.0, 0.0, 0.0
    else:
        r0, r1, r2 = r0 / n, r1 / n, r2 / n
    sa = math.sin(angle)
    return r0 * sa, r1 * sa, r2 * sa + math.cos(angle)


@kernel
def _dcm_to_quat(R00: float, R01: float, R02: float, R10: float, R11: float, R12: float, R20: float, R21: float,
                 R22: float) -> tuple[float, float, float, float]:
    """px4_pid._dcm_to_quat, its three non-trace branches written out (i = 0, 1, 2)."""
    tr = R00 + R11 + R22
    if tr > 0.0:
        t = math.sqrt(tr + 1.0)
        w = 0.5 * t
        t = 0.5 / t
        q0, q1, q2, q3 = w, (R21 - R12) * t, (R02 - R20) * t, (R10 - R01) * t
    else:
        i = 0
        if R11 > R00:
            i = 1
        Rii = R00 if i == 0 else R11
        if R22 > Rii:
            i = 2
        if i == 0:  # j, k = 1, 2
            t = math.sqrt(R00 - R11 - R22 + 1.0)
            q1 = 0.5 * t
            t = 0.5 / t
            q0 = (R21 - R12) * t
            q2 = (R10 + R01) * t
            q3 = (R20 + R02) * t
        elif i == 1:  # j, k = 2, 0
            t = math.sqrt(R11 - R22 - R00 + 1.0)
            q2 = 0.5 * t
            t = 0.5 / t
            q0 = (R02 - R20) * t
            q3 = (R21 + R12) * t
            q1 = (R01 + R10) * t
        else:  # j, k = 0, 1
            t = math.sqrt(R22 - R00 - R11 + 1.0)
            q3 = 0.5 * t
            t = 0.5 / t
            q0 = (R10 - R01) * t
            q1 = (R02 + R20) * t
            q2 = (R12 + R21) * t
    n = math.sqrt(_dot4(q0, q1, q2, q3, q0, q1, q2, q3))
    return q0 / n, q1 / n, q2 / n, q3 / n


@kernel
def _quat_between(s0: float, s1: float, s2: float, d0: float, d1: float, d2: float
                  ) -> tuple[float, float, float, float]:
    """px4_pid._quat_between(src = s, dst = d)."""
    c0, c1, c2 = _cross(s0, s1, s2, d0, d1, d2)
    dt = _dot3(s0, s1, s2, d0, d1, d2)
    if math.sqrt(_dot3(c0, c1, c2, c0, c1, c2)) < 1e-5 and dt < 0.0:
        a0, a1, a2 = abs(s0), abs(s1), abs(s2)
        if a0 < a1:
            if a0 < a2:
                x0, x1, x2 = 1.0, 0.0, 0.0
            else:
                x0, x1, x2 = 0.0, 0.0, 1.0
        else:
            if a1 < a2:
                x0, x1, x2 = 0.0, 1.0, 0.0
            else:
                x0, x1, x2 = 0.0, 0.0, 1.0
        c0, c1, c2 = _cross(s0, s1, s2, x0, x1, x2)
        w = 0.0
    else:
        w = dt + math.sqrt(_dot3(s0, s1, s2, s0, s1, s2) * _dot3(d0, d1, d2, d0, d1, d2))
    n = math.sqrt(_dot4(w, c0, c1, c2, w, c0, c1, c2))
    return w / n, c0 / n, c1 / n, c2 / n


# ------------------------------------------------------------------------ layouts
# P: parameters (read only).
(_P_N, _P_RATE_HZ, _P_VELD_LP, _P_HOVER, _P_XY_VEL_MAX, _P_Z_VEL_MAX_DN, _P_Z_VEL_MAX_UP, _P_THR_MIN,
 _P_THR_MAX, _P_THR_XY_MARG, _P_TILT_MAX, _P_YAW_W, _P_I_FACTOR_RATE, _P_LP_ENABLED, _P_LP_B0, _P_LP_B1,
 _P_LP_B2, _P_LP_A1, _P_LP_A2, _P_TMF, _P_MOT_A, _P_MOT_B, _P_V_BAT) = range(23)
_P_KP_POS = 23  # (3) position P
_P_KV_P = 26  # (3) velocity P, I, D
_P_KV_I = 29
_P_KV_D = 32
_P_K_ATT = 35  # (3) attitude P (yaw divided by the yaw weight)
_P_RATE_MAX = 38  # (3) [rad/s]
_P_KR_P = 41  # (3) rate P, I, D, FF, integrator limits
_P_KR_I = 44
_P_KR_D = 47
_P_KR_FF = 50
_P_R_INT_LIM = 53
_P_TABLE = 56  # (n, 4) mixer rows (roll, pitch, yaw, thrust scale), row-major; then M (4, n) row-major


def _p_mix_matrix(n: int) -> int:
    return _P_TABLE + 4 * n


def _p_size(n: int) -> int:
    return _P_TABLE + 8 * n


# S: state (mutated), then per-step scratch.
(_S_STARTED, _S_T_PREV) = range(2)
_S_V_PREV = 2  # (3)
_S_W_PREV = 5  # (3)
_S_VEL_DOT = 8  # (3)
_S_VEL_INT = 11  # (3)
_S_RATE_INT = 14  # (3)
_S_SAT_POS = 17  # (3) FLU axes, 0/1
_S_SAT_NEG = 20  # (3)
_S_LP_D1 = 23  # (3) Butterworth delay states
_S_LP_D2 = 26  # (3)
_S_OUT = 29  # (n) scratch: mixer outputs; then (n) the linear mix


def _s_size(n: int) -> int:
    return _S_OUT + 2 * n


TELEMETRY_SIZE = len(Px4PidController._TELEMETRY)
# px4_pid_step writes the telemetry by position: a changed list must change the kernel too.
_TEL_AT = {0: "px4_vel_sp_x", 9: "px4_q_sp_w", 16: "px4_rate_sp_p", 23: "px4_vel_int_x", 29: "px4_mixer_saturation"}
if TELEMETRY_SIZE != 30 or any(Px4PidController._TELEMETRY[i] != name for i, name in _TEL_AT.items()):
    raise ImportError("controllers.px4_pid telemetry changed: update px4_pid_kernel's telemetry writes")


def pack_px4_pid(controller: Px4PidController) -> tuple[np.ndarray, np.ndarray]:
    """(P, S) float64 1-D of a Px4PidController (its present state: call after ``reset()``)."""
    c = controller
    if not isinstance(c, Px4PidController):
        raise NotImplementedError(f"pack_px4_pid needs a Px4PidController, got {type(c).__name__}")
    for name in ("step", "_position_velocity", "_thrust_to_attitude", "_attitude", "_rates", "telemetry",
                 "reset"):
        if getattr(type(c), name) is not getattr(Px4PidController, name):
            raise NotImplementedError(f"{type(c).__name__} overrides Px4PidController.{name}: the kernel "
                                      "runs the base class's algorithm only")
    mix = c.mixer
    if not runs_on_kernel(mix):
        raise NotImplementedError(f"mixer {type(mix).__name__}: the kernel has Px4Mixer's algorithm only")
    n = c.n
    if mix.n != n or n != 4:
        raise NotImplementedError(f"{mix.n}-output mixer on a {n}-rotor vehicle: the kernel runs 4 rotors "
                                  "(PX4's quad geometries) only")
    M = np.asarray(c._M, dtype=np.float64)
    if M.shape != (4, n):
        raise NotImplementedError(f"mixing matrix of shape {M.shape}")
    g = c.gains
    lp = c._dgyro
    nom = c.nominal
    mp, kt = nom.motor, nom.airframe.kappa_tau
    P = np.zeros(_p_size(n))
    P[_P_N] = n
    P[_P_RATE_HZ] = c.rate_hz
    P[_P_VELD_LP] = g.mpc_veld_lp
    P[_P_HOVER] = c.scaling.hover_thrust
    P[_P_XY_VEL_MAX] = g.mpc_xy_vel_max
    P[_P_Z_VEL_MAX_DN] = g.mpc_z_vel_max_dn
    P[_P_Z_VEL_MAX_UP] = g.mpc_z_vel_max_up
    P[_P_THR_MIN] = max(g.mpc_thr_min, 1e-3)  # as _position_velocity takes it
    P[_P_THR_MAX] = g.mpc_thr_max
    P[_P_THR_XY_MARG] = g.mpc_thr_xy_marg
    P[_P_TILT_MAX] = c._tilt_max
    P[_P_YAW_W] = c._yaw_w
    P[_P_I_FACTOR_RATE] = c._i_factor_rate
    P[_P_LP_ENABLED] = 1.0 if lp.enabled else 0.0
    if lp.enabled:
        P[_P_LP_B0:_P_LP_A2 + 1] = (lp.b0, lp.b1, lp.b2, lp.a1, lp.a2)
    P[_P_TMF] = mix.thrust_model_factor
    # steady_rotor_speed_rad_s's coefficients, with its expressions
    P[_P_MOT_A] = mp.R_ohm * kt / mp.K_m_N_m_A
    P[_P_MOT_B] = mp.R_ohm * mp.B_m_N_m_s_rad / mp.K_m_N_m_A + mp.K_b_V_s_rad
    P[_P_V_BAT] = nom.battery.voltage_V
    for off, v in ((_P_KP_POS, c._kp_pos), (_P_KV_P, c._kv_p), (_P_KV_I, c._kv_i), (_P_KV_D, c._kv_d),
                   (_P_K_ATT, c._k_att), (_P_RATE_MAX, c._rate_max), (_P_KR_P, c._kr_p), (_P_KR_I, c._kr_i),
                   (_P_KR_D, c._kr_d), (_P_KR_FF, c._kr_ff), (_P_R_INT_LIM, c._r_int_lim)):
        P[off:off + 3] = v
    P[_P_TABLE:_P_TABLE + 4 * n] = mixer_table(mix)
    P[_p_mix_matrix(n):_p_mix_matrix(n) + 4 * n] = M.ravel()

    S = np.zeros(_s_size(n))
    S[_S_STARTED] = 0.0 if c._t_prev is None else 1.0
    S[_S_T_PREV] = 0.0 if c._t_prev is None else c._t_prev
    for off, v in ((_S_V_PREV, c._v_prev), (_S_W_PREV, c._w_prev), (_S_VEL_DOT, c._vel_dot),
                   (_S_VEL_INT, c._vel_int), (_S_RATE_INT, c._rate_int), (_S_SAT_POS, c._sat_pos),
                   (_S_SAT_NEG, c._sat_neg), (_S_LP_D1, lp.d1), (_S_LP_D2, lp.d2)):
        S[off:off + 3] = np.asarray(v, dtype=np.float64)
    return P, S


def make_px4_pid_arrays(controller: Px4PidController) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(P, S, cmd, tel): packed arrays and output buffers of the right sizes."""
    P, S = pack_px4_pid(controller)
    return P, S, np.zeros(cmd_size(controller.n)), np.zeros(TELEMETRY_SIZE)


# -------------------------------------------------------------------------- step
@kernel
def px4_pid_step(P: np.ndarray, S: np.ndarray, meas: np.ndarray, ref: np.ndarray, t_s: float, cmd: np.ndarray,
                 tel: np.ndarray) -> None:
    """Px4PidController.step(meas, ref, t_s) then .telemetry(): cmd (CMD layout) and tel written."""
    n = int(P[_P_N])
    G = G_PX4
    # dt as the class takes it
    first = S[_S_STARTED] == 0.0
    if first:
        dt = 1.0 / P[_P_RATE_HZ]
    else:
        dt = _pmin(_pmax(t_s - S[_S_T_PREV], 0.000125), 0.02)
    S[_S_T_PREV] = t_s
    S[_S_STARTED] = 1.0
    if first:
        for i in range(3):
            S[_S_VEL_DOT + i] = 0.0
    else:  # first-order low-pass of the velocity difference (MPC_VELD_LP)
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * P[_P_VELD_LP]))
        for i in range(3):
            vd = S[_S_VEL_DOT + i]
            S[_S_VEL_DOT + i] = vd + alpha * ((meas[M_VEL + i] - S[_S_V_PREV + i]) / dt - vd)
    for i in range(3):
        S[_S_V_PREV + i] = meas[M_VEL + i]

    # ---- _position_velocity
    hover = P[_P_HOVER]
    sp0 = P[_P_KP_POS] * (ref[R_POS] - meas[M_POS])
    sp1 = P[_P_KP_POS + 1] * (ref[R_POS + 1] - meas[M_POS + 1])
    sp2 = P[_P_KP_POS + 2] * (ref[R_POS + 2] - meas[M_POS + 2])
    vs0, vs1 = _constrain_xy(sp0, sp1, ref[R_VEL], ref[R_VEL + 1], P[_P_XY_VEL_MAX])
    vs2 = _pmin(_pmax(ref[R_VEL + 2] + sp2, -P[_P_Z_VEL_MAX_DN]), P[_P_Z_VEL_MAX_UP])
    e0 = vs0 - meas[M_VEL]
    e1 = vs1 - meas[M_VEL + 1]
    e2 = vs2 - meas[M_VEL + 2]
    acc0 = ref[R_ACC] + P[_P_KV_P] * e0 + S[_S_VEL_INT] - P[_P_KV_D] * S[_S_VEL_DOT]
    acc1 = ref[R_ACC + 1] + P[_P_KV_P + 1] * e1 + S[_S_VEL_INT + 1] - P[_P_KV_D + 1] * S[_S_VEL_DOT + 1]
    acc2 = ref[R_ACC + 2] + P[_P_KV_P + 2] * e2 + S[_S_VEL_INT + 2] - P[_P_KV_D + 2] * S[_S_VEL_DOT + 2]
    # _accelerationControl (z up: thrust direction (a_x, a_y, g))
    bn = math.sqrt(_dot3(acc0, acc1, G, acc0, acc1, G))
    bz0, bz1, bz2 = _limit_tilt(acc0 / bn, acc1 / bn, G / bn, P[_P_TILT_MAX])
    thr_min = P[_P_THR_MIN]
    thr_max = P[_P_THR_MAX]
    coll = (acc2 + G) * (hover / G) / bz2
    coll = _pmax(coll, thr_min)
    t0 = bz0 * coll
    t1 = bz1 * coll
    t2 = bz2 * coll
    ez = e2
    if (t2 <= thr_min and ez <= 0.0) or (t2 >= thr_max and ez >= 0.0):
        ez = 0.0
    xy = _hypot(t0, t1)
    alloc = _pmin(xy, P[_P_THR_XY_MARG])
    t2 = _pmin(t2, math.sqrt(_pmax(thr_max * thr_max - alloc * alloc, 0.0)))
    rem = thr_max * thr_max - t2 * t2
    xy_max = math.sqrt(rem) if rem > 0.0 else 0.0
    if xy > xy_max:
        t0 *= xy_max / xy
        t1 *= xy_max / xy
    gh = G / hover
    pr0 = t0 * gh
    pr1 = t1 * gh
    if _dot2(acc0, acc1, acc0, acc1) > _dot2(pr0, pr1, pr0, pr1):
        l0, l1 = pr0, pr1
    else:
        l0, l1 = acc0, acc1
    kaw = 2.0 / P[_P_KV_P]
    ex0 = e0 - kaw * (acc0 - l0)
    ex1 = e1 - kaw * (acc1 - l1)
    S[_S_VEL_INT] += ex0 * P[_P_KV_I] * dt
    S[_S_VEL_INT + 1] += ex1 * P[_P_KV_I + 1] * dt
    S[_S_VEL_INT + 2] += ez * P[_P_KV_I + 2] * dt
    vi2 = S[_S_VEL_INT + 2]
    S[_S_VEL_INT + 2] = _pmin(abs(vi2), G) * (1.0 if vi2 >= 0.0 else -1.0)

    # ---- _thrust_to_attitude
    n2 = _dot3(t0, t1, t2, t0, t1, t2)
    if n2 < 1.1920929e-07:
        z0, z1, z2 = 0.0, 0.0, 1.0
    else:
        nt = math.sqrt(n2)
        z0, z1, z2 = t0 / nt, t1 / nt, t2 / nt
    yaw = ref[R_YAW]
    x0, x1, x2 = _cross(-math.sin(yaw), math.cos(yaw), 0.0, z0, z1, z2)
    if z2 < 0.0:
        x0, x1, x2 = -x0, -x1, -x2
    if abs(z2) < 1e-6:
        x0, x1, x2 = 0.0, 0.0, 1.0
    nx = math.sqrt(_dot3(x0, x1, x2, x0, x1, x2))
    x0 /= nx
    x1 /= nx
    x2 /= nx
    y0, y1, y2 = _cross(z0, z1, z2, x0, x1, x2)
    qdw, qdx, qdy, qdz = _dcm_to_quat(x0, y0, z0, x1, y1, z1, x2, y2, z2)
    thrust = math.sqrt(_dot3(t0, t1, t2, t0, t1, t2))

    # ---- euler_to_quat
    phi = meas[M_EUL]
    theta = meas[M_EUL + 1]
    psi = meas[M_EUL + 2]
    cf, sf = math.cos(phi / 2), math.sin(phi / 2)
    ct, st = math.cos(theta / 2), math.sin(theta / 2)
    cp, sp = math.cos(psi / 2), math.sin(psi / 2)
    qw = cp * ct * cf + sp * st * sf
    qx = cp * ct * sf - sp * st * cf
    qy = cp * st * cf + sp * ct * sf
    qz = sp * ct * cf - cp * st * sf

    # ---- _attitude (quat_to_rotation columns / rows written out)
    ez0 = 2 * (qx * qz + qw * qy)
    ez1 = 2 * (qy * qz - qw * qx)
    ez2 = 1 - 2 * (qx * qx + qy * qy)
    ed0 = 2 * (qdx * qdz + qdw * qdy)
    ed1 = 2 * (qdy * qdz - qdw * qdx)
    ed2 = 1 - 2 * (qdx * qdx + qdy * qdy)
    rw, rx, ry, rz = _quat_between(ez0, ez1, ez2, ed0, ed1, ed2)
    if abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5:
        rw, rx, ry, rz = qdw, qdx, qdy, qdz
    else:
        rw, rx, ry, rz = _qmul(rw, rx, ry, rz, qw, qx, qy, qz)
    mw, mx, my, mz = _canonical(*_qmul(rw, -rx, -ry, -rz, qdw, qdx, qdy, qdz))
    w0 = _pmin(_pmax(mw, -1.0), 1.0)
    w3 = _pmin(_pmax(mz, -1.0), 1.0)
    yw = P[_P_YAW_W]
    aw, ax, ay, az = _qmul(rw, rx, ry, rz, math.cos(yw * math.acos(w0)), 0.0, 0.0, math.sin(yw * math.asin(w3)))
    _ew, qe1, qe2, qe3 = _canonical(*_qmul(qw, -qx, -qy, -qz, aw, ax, ay, az))
    rs0 = 2.0 * qe1 * P[_P_K_ATT]
    rs1 = 2.0 * qe2 * P[_P_K_ATT + 1]
    rs2 = 2.0 * qe3 * P[_P_K_ATT + 2]
    yawspeed = ref[R_YAW_RATE]
    rs0 += 2 * (qx * qz - qw * qy) * yawspeed
    rs1 += 2 * (qy * qz + qw * qx) * yawspeed
    rs2 += (1 - 2 * (qx * qx + qy * qy)) * yawspeed
    rs0 = _clip(rs0, -P[_P_RATE_MAX], P[_P_RATE_MAX])
    rs1 = _clip(rs1, -P[_P_RATE_MAX + 1], P[_P_RATE_MAX + 1])
    rs2 = _clip(rs2, -P[_P_RATE_MAX + 2], P[_P_RATE_MAX + 2])

    # ---- _rates
    lp_on = P[_P_LP_ENABLED] != 0.0
    if first:  # the Butterworth's reset to zero, then no derivative on the first step
        k0 = 1.0 / (1.0 + P[_P_LP_A1] + P[_P_LP_A2]) if lp_on else 1.0
        for i in range(3):
            S[_S_LP_D1 + i] = 0.0 * k0
            S[_S_LP_D2 + i] = 0.0 * k0
    tau0 = 0.0
    tau1 = 0.0
    tau2 = 0.0
    for i in range(3):
        w = meas[M_RATES + i]
        if first:
            acc_w = 0.0
        else:
            xin = (w - S[_S_W_PREV + i]) / dt
            if lp_on:
                d1 = S[_S_LP_D1 + i]
                d2 = S[_S_LP_D2 + i]
                d0 = xin - d1 * P[_P_LP_A1] - d2 * P[_P_LP_A2]
                acc_w = d0 * P[_P_LP_B0] + d1 * P[_P_LP_B1] + d2 * P[_P_LP_B2]
                S[_S_LP_D2 + i] = d1
                S[_S_LP_D1 + i] = d0
            else:
                acc_w = xin
        S[_S_W_PREV + i] = w
        rsp = rs0 if i == 0 else (rs1 if i == 1 else rs2)
        err = rsp - w
        integ = S[_S_RATE_INT + i]
        torque = P[_P_KR_P + i] * err + integ - P[_P_KR_D + i] * acc_w + P[_P_KR_FF + i] * rsp
        e = err
        if S[_S_SAT_POS + i] != 0.0:  # np.minimum(e, 0.0)
            e = e if (e < 0.0 or e != e) else 0.0
        if S[_S_SAT_NEG + i] != 0.0:  # np.maximum(e, 0.0)
            e = e if (e > 0.0 or e != e) else 0.0
        qf = e / P[_P_I_FACTOR_RATE]
        fi = 1.0 - qf * qf
        i_factor = fi if (fi > 0.0 or fi != fi) else 0.0  # np.maximum(0.0, .)
        S[_S_RATE_INT + i] = _clip(integ + i_factor * P[_P_KR_I + i] * e * dt, -P[_P_R_INT_LIM + i],
                                   P[_P_R_INT_LIM + i])
        if i == 0:
            tau0 = torque
        elif i == 1:
            tau1 = torque
        else:
            tau2 = torque

    # ---- FLU torque -> PX4's FRD-normalised mixer inputs; Px4Mixer.mix_with_status
    roll = tau0
    pitch = -tau1
    yawc = -tau2
    o_u = cmd_u(n)
    st = mix_with_status(P[_P_TABLE:_P_TABLE + 4 * n], n, P[_P_TMF], S[_S_OUT:_S_OUT + 2 * n],
                         cmd[o_u:o_u + n], roll, pitch, yawc, thrust)
    o_om = cmd_omega_ref(n)
    o_sat = cmd_saturated(n)
    mot_a = P[_P_MOT_A]
    mot_b = P[_P_MOT_B]
    for i in range(n):
        out = S[_S_OUT + i]
        linear = S[_S_OUT + n + i]
        changed = abs(out - linear) > 1e-12 or not (0.0 <= linear <= 1.0)
        cmd[o_sat + i] = 1.0 if changed else 0.0
        # steady_rotor_speed_rad_s(u, nominal)
        V = _pmax(cmd[o_u + i], 0.0) * P[_P_V_BAT]
        if mot_a > 0.0:
            cmd[o_om + i] = (-mot_b + math.sqrt(mot_b * mot_b + 4.0 * mot_a * V)) / (2.0 * mot_a)
        else:
            cmd[o_om + i] = V / mot_b
    # the rate controller's integrator freeze flags (Px4PidController._sat_pos/_sat_neg, FLU)
    S[_S_SAT_POS] = 1.0 if st & SAT_ROLL_POS else 0.0
    S[_S_SAT_POS + 1] = 1.0 if st & SAT_PITCH_NEG else 0.0
    S[_S_SAT_POS + 2] = 1.0 if st & SAT_YAW_NEG else 0.0
    S[_S_SAT_NEG] = 1.0 if st & SAT_ROLL_NEG else 0.0
    S[_S_SAT_NEG + 1] = 1.0 if st & SAT_PITCH_POS else 0.0
    S[_S_SAT_NEG + 2] = 1.0 if st & SAT_YAW_POS else 0.0
    # U = M @ (omega * omega): numpy's dgemv sums each 4-row as (m0 x0 + m2 x2) + (m1 x1 + m3 x3)
    mm = _P_TABLE + 4 * n
    o_U = cmd_U(n)
    w0s = cmd[o_om] * cmd[o_om]
    w1s = cmd[o_om + 1] * cmd[o_om + 1]
    w2s = cmd[o_om + 2] * cmd[o_om + 2]
    w3s = cmd[o_om + 3] * cmd[o_om + 3]
    for r in range(4):
        m = mm + 4 * r
        cmd[o_U + r] = (P[m] * w0s + P[m + 2] * w2s) + (P[m + 1] * w1s + P[m + 3] * w3s)

    # ---- telemetry
    tel[0] = vs0
    tel[1] = vs1
    tel[2] = vs2
    tel[3] = acc0
    tel[4] = acc1
    tel[5] = acc2
    tel[6] = t0
    tel[7] = t1
    tel[8] = t2
    tel[9] = qdw
    tel[10] = qdx
    tel[11] = qdy
    tel[12] = qdz
    tel[13] = math.atan2(2 * (qdw * qdx + qdy * qdz), 1 - 2 * (qdx * qdx + qdy * qdy))
    tel[14] = math.asin(_pmax(-1.0, _pmin(1.0, 2 * (qdw * qdy - qdz * qdx))))
    tel[15] = math.atan2(2 * (qdw * qdz + qdx * qdy), 1 - 2 * (qdy * qdy + qdz * qdz))
    tel[16] = rs0
    tel[17] = rs1
    tel[18] = rs2
    tel[19] = roll
    tel[20] = pitch
    tel[21] = yawc
    tel[22] = thrust
    for i in range(3):
        tel[23 + i] = S[_S_VEL_INT + i]
        tel[26 + i] = S[_S_RATE_INT + i]
    tel[29] = float(st)  # PX4's saturation_status value
