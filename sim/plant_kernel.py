"""The rigid body and the ground of ``sim.simulator`` as kernels over flat arrays (bridge.compiled_loop).

Same operations in the same order as ``sim.dynamics`` (rigid_body_derivative,
rigid_body_rk4), ``sim.frames`` (quat_to_rotation, quat_to_euler,
euler_to_quat) and ``Simulator._physics_step`` / ``_check_ground`` after the
ESC ticks, so the compiled loop reproduces the Python simulator (the tests
compare them). The plant state lives in one float64 array X (layout below),
the per-motor arrays in the ESC tick's M (sim.motor).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel

# X: the Simulator's state (X_SIZE + 3 n).
X_STATE = 0  # the 13-state of sim.dynamics
X_DERIV = 13  # its derivative after the last step (0 while landed)
X_T_US = 26  # clock [us] (exact in float64 below 2^53 us)
X_WIND = 27  # wind velocity held over the last step (3), world
X_FAERO = 30  # drag force (3), world
X_TAERO = 33  # drag torque (3), body
X_THRUST = 36
X_VBAT = 37
X_IBAT = 38
X_LANDED = 39
X_CRASHED = 40
X_CRASH_CODE = 41  # CRASH_* below
X_CRASH_VALUE = 42  # impact speed [m/s] or tilt [deg]
X_SIZE = 43
CRASH_NONE, CRASH_IMPACT, CRASH_TILT = 0.0, 1.0, 2.0

# PL: the plant's constants (PL_SIZE + 3 n: rotor x, y positions and spins).
PL_KB = 0
PL_KT = 1
PL_JM_DT = 2  # J_m / dt_phys
PL_IR = 3
PL_MASS = 4
PL_IXX = 5
PL_IYY = 6
PL_IZZ = 7
PL_G = 8
PL_DT = 9  # physics step [s]
PL_GROUND = 10  # ground enabled (0/1)
PL_CRASH_SPEED = 11
PL_COS_MAX_TILT = 12
PL_INV_NSUB = 13  # 1 / (ESC ticks per physics step)
PL_SIZE = 14


def pack_plant(sim) -> np.ndarray:
    """PL of a ``sim.simulator.Simulator`` (its precomputed constants, as it holds them)."""
    n = sim.n
    P = np.zeros(PL_SIZE + 3 * n)
    P[PL_KB], P[PL_KT], P[PL_JM_DT] = sim._kb, sim._kt, sim._Jm / sim._dt_phys
    P[PL_IR], P[PL_MASS] = sim._Ir, sim._mass
    P[PL_IXX:PL_IZZ + 1] = sim._inertia
    P[PL_G], P[PL_DT] = sim._g, sim._dt_phys
    g = sim.config.ground
    P[PL_GROUND], P[PL_CRASH_SPEED], P[PL_COS_MAX_TILT] = float(g.enabled), g.crash_speed_m_s, sim._cos_max_tilt
    P[PL_INV_NSUB] = 1.0 / sim._n_sub
    P[PL_SIZE:PL_SIZE + n] = sim._pos_x
    P[PL_SIZE + n:PL_SIZE + 2 * n] = sim._pos_y
    P[PL_SIZE + 2 * n:PL_SIZE + 3 * n] = sim._spin
    return P


def pack_state(sim) -> np.ndarray:
    """X of a Simulator at its present state (after ``reset``)."""
    X = np.zeros(X_SIZE)
    X[X_STATE:X_STATE + 13] = sim._x
    X[X_DERIV:X_DERIV + 13] = sim._deriv
    X[X_T_US] = sim._t_us
    X[X_WIND:X_WIND + 3] = sim._wind
    X[X_FAERO:X_FAERO + 3] = sim._f_aero
    X[X_TAERO:X_TAERO + 3] = sim._t_aero
    X[X_THRUST], X[X_VBAT], X[X_IBAT] = sim._thrust, sim._v_bat, sim._i_bat
    X[X_LANDED], X[X_CRASHED] = float(sim._landed), float(sim._crashed)
    return X


def crash_reason(X: np.ndarray, sim) -> str:
    """The Simulator's crash message for X's crash code ('' when none)."""
    from .simulator import impact_message, tilt_message

    g = sim.config.ground
    code, v = X[X_CRASH_CODE], float(X[X_CRASH_VALUE])
    if code == CRASH_IMPACT:
        return impact_message(v, g)
    if code == CRASH_TILT:
        return tilt_message(v, g)
    return ""


@kernel
def rigid_body_derivative(x, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, out):
    """sim.dynamics.rigid_body_derivative of x (13,) into out (13,)."""
    vx, vy, vz = x[3], x[4], x[5]
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    p, q, r = x[10], x[11], x[12]
    a = T / mass
    out[0] = vx
    out[1] = vy
    out[2] = vz
    out[3] = a * 2.0 * (qx * qz + qw * qy) + fx / mass
    out[4] = a * 2.0 * (qy * qz - qw * qx) + fy / mass
    out[5] = a * (1.0 - 2.0 * (qx * qx + qy * qy)) + fz / mass - gravity
    out[6] = 0.5 * (-qx * p - qy * q - qz * r)
    out[7] = 0.5 * (qw * p + qy * r - qz * q)
    out[8] = 0.5 * (qw * q - qx * r + qz * p)
    out[9] = 0.5 * (qw * r + qx * q - qy * p)
    out[10] = (tx + q * r * (Iyy - Izz) - q * h_rotor) / Ixx
    out[11] = (ty + p * r * (Izz - Ixx) + p * h_rotor) / Iyy
    out[12] = (tz + p * q * (Ixx - Iyy)) / Izz


@kernel
def rigid_body_rk4(x, dt, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, K, y):
    """sim.dynamics.rigid_body_rk4 of x (13,) into y (13,); K (5, 13) scratch."""
    h2 = 0.5 * dt
    k1, k2, k3, k4, tmp = K[0], K[1], K[2], K[3], K[4]
    rigid_body_derivative(x, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, k1)
    for j in range(13):
        tmp[j] = x[j] + h2 * k1[j]
    rigid_body_derivative(tmp, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, k2)
    for j in range(13):
        tmp[j] = x[j] + h2 * k2[j]
    rigid_body_derivative(tmp, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, k3)
    for j in range(13):
        tmp[j] = x[j] + dt * k3[j]
    rigid_body_derivative(tmp, T, tx, ty, tz, fx, fy, fz, h_rotor, mass, Ixx, Iyy, Izz, gravity, k4)
    d6 = dt / 6.0
    for j in range(13):
        y[j] = x[j] + d6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
    n = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
    y[6] /= n
    y[7] /= n
    y[8] /= n
    y[9] /= n


@kernel
def quat_to_rotation(w, x, y, z, R):
    """sim.frames.quat_to_rotation into R (9,), row-major."""
    R[0] = 1 - 2 * (y * y + z * z)
    R[1] = 2 * (x * y - w * z)
    R[2] = 2 * (x * z + w * y)
    R[3] = 2 * (x * y + w * z)
    R[4] = 1 - 2 * (x * x + z * z)
    R[5] = 2 * (y * z - w * x)
    R[6] = 2 * (x * z - w * y)
    R[7] = 2 * (y * z + w * x)
    R[8] = 1 - 2 * (x * x + y * y)


@kernel
def quat_to_euler(w, x, y, z, out, at):
    """sim.frames.quat_to_euler into out[at:at + 3]."""
    out[at] = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = 2 * (w * y - z * x)
    out[at + 1] = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    out[at + 2] = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@kernel
def yaw_of(w, x, y, z):
    """The psi of quat_to_euler."""
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@kernel
def rigid_body_step(X, PL, n, M_sum_w2, M_sum_w, w_now, w_start, K, y):
    """``Simulator._physics_step`` after the ESC ticks: rotor forces, lift-off, RK4, ground (X in place).

    M_sum_w2, M_sum_w (n,): the ticks' trapezoid sums; w_now, w_start (n,): rotor speeds at the end and
    start of the step. Does not advance the clock (the caller does, after the sensors).
    """
    inv = PL[PL_INV_NSUB]
    kb, kt, Jm_dt = PL[PL_KB], PL[PL_KT], PL[PL_JM_DT]
    thrust = 0.0
    tx = 0.0
    ty = 0.0
    tz = 0.0
    h_r = 0.0
    for k in range(n):
        fk = kb * M_sum_w2[k] * inv
        thrust += fk
        tx += PL[PL_SIZE + n + k] * fk
        ty -= PL[PL_SIZE + k] * fk
        s = PL[PL_SIZE + 2 * n + k]
        tz -= s * (kt * M_sum_w2[k] * inv + Jm_dt * (w_now[k] - w_start[k]))
        h_r += s * M_sum_w[k] * inv
    h_r *= PL[PL_IR]
    X[X_THRUST] = thrust
    tx = tx + X[X_TAERO]
    ty = ty + X[X_TAERO + 1]
    tz = tz + X[X_TAERO + 2]
    fx, fy, fz = X[X_FAERO], X[X_FAERO + 1], X[X_FAERO + 2]
    mass, g = PL[PL_MASS], PL[PL_G]
    Ixx, Iyy, Izz = PL[PL_IXX], PL[PL_IYY], PL[PL_IZZ]
    x = X[X_STATE:X_STATE + 13]
    if X[X_LANDED] != 0.0:
        bz = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
        if thrust * bz + fz - mass * g > 0.0:
            X[X_LANDED] = 0.0
    d = X[X_DERIV:X_DERIV + 13]
    if X[X_LANDED] != 0.0:
        d[:] = 0.0
        return
    rigid_body_rk4(x, PL[PL_DT], thrust, tx, ty, tz, fx, fy, fz, h_r, mass, Ixx, Iyy, Izz, g, K, y)
    rigid_body_derivative(y, thrust, tx, ty, tz, fx, fy, fz, h_r, mass, Ixx, Iyy, Izz, g, d)
    _check_ground(X, PL, y)
    x[:] = y


@kernel
def _check_ground(X, PL, x):
    if PL[PL_GROUND] != 0.0 and x[2] < 0.0:
        impact = -x[5]
        if impact > PL[PL_CRASH_SPEED]:
            _crash(X, CRASH_IMPACT, impact)
        x[2] = 0.0
        x[3] = 0.0
        x[4] = 0.0
        x[5] = 0.0
        x[10] = 0.0
        x[11] = 0.0
        x[12] = 0.0
        # The landing gear levels the frame; yaw is kept (sim.frames.euler_to_quat(0, 0, psi)).
        psi = yaw_of(x[6], x[7], x[8], x[9])
        cf, sf = math.cos(0.0 / 2), math.sin(0.0 / 2)
        ct, st = math.cos(0.0 / 2), math.sin(0.0 / 2)
        cp, sp = math.cos(psi / 2), math.sin(psi / 2)
        x[6] = cp * ct * cf + sp * st * sf
        x[7] = cp * ct * sf - sp * st * cf
        x[8] = cp * st * cf + sp * ct * sf
        x[9] = sp * ct * cf - cp * st * sf
        X[X_LANDED] = 1.0
        X[X_DERIV:X_DERIV + 13] = 0.0
    bz = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
    if X[X_CRASHED] == 0.0 and bz < PL[PL_COS_MAX_TILT]:
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, bz))))
        _crash(X, CRASH_TILT, tilt)


@kernel
def _crash(X, code, value):
    X[X_CRASHED] = 1.0
    X[X_CRASH_CODE] = code
    X[X_CRASH_VALUE] = value
