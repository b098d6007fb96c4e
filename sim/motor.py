"""Brushless DC motor with propeller load (paper eq. 4), one rotor.

    L di/dt   = V - R i - K_b w
    J_m dw/dt = K_m i - B_m w - tau_l,     tau_l = kappa_tau w |w|

(propeller drag ``kappa_tau w^2``, equations.md section 3, written ``w |w|`` so
it opposes the rotation in both directions). The linearised electromechanical
mode at hover is oscillatory, eigenvalues about -182 +- 332j rad/s, and the
electrical time constant L/R is 3.5 ms: classical RK4 at the ESC rate
(8 kHz, h |lambda| ~ 0.05) is accurate to well below 0.1 % (tests/test_motor.py
compares it to scipy's solve_ivp at rtol 1e-10).

The ESC's current limit acts on the voltage, as real ESCs do: at the limit the
applied voltage is reduced so that the current cannot rise further.

A disarmed ESC drives nothing (``EscConfig.disarmed``). ``freewheel``: the
bridge is open, no winding current flows (back-EMF drives none), and the rotor
slows by propeller drag and bearing friction alone, ``J_m dw/dt = -B_m w -
tau_l`` (the same RK4 with the electrical constants zeroed and i = 0; the
inductive energy at the cut is returned to the bus through the diodes in
~L i / V_bat < 1 ms, taken as instantaneous). ``brake``: the windings are
shorted (0 V), so the back-EMF drives a braking current, until the rotor stops;
the ESC then releases it at rest (i = 0). In both the speed never changes sign
while disarmed: a step that would cross zero ends at 0 (shorted, the lightly
damped electromechanical mode would otherwise swing a rotor from a steady
468 rad/s on through zero to -92 rad/s). Regeneration above V_bat (K_b w >
V_bat, w > ~1070 rad/s with the defaults, beyond omega_max) is not modelled.

``esc_tick`` is one ESC period of every motor (voltage clip, current limit,
RK4, the trapezoid sums the rigid body needs, battery sag) on float64 arrays,
compiled with numba for the simulator's 8 kHz loop. It does exactly what the
Python tick loop in ``Simulator._physics_step`` does, in the same order
(bit-identical, tests/test_compiled_kernels.py), and calls ``motor_rk4`` itself,
compiled from this file, so there is one RK4. numba is imported and the kernel
compiled (cached on disk in ``__pycache__``) only on the first call of
``compiled_esc_tick()``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .params import MotorParams


def motor_constants(motor: MotorParams, kappa_tau: float) -> tuple[float, ...]:
    """Flat tuple of the constants ``motor_rk4`` takes: (R/L, K_b/L, 1/L, K_m/J, B/J, kappa_tau/J)."""
    L, J = motor.L_H, motor.J_m_kg_m2
    return (motor.R_ohm / L, motor.K_b_V_s_rad / L, 1.0 / L, motor.K_m_N_m_A / J,
            motor.B_m_N_m_s_rad / J, kappa_tau / J)


def motor_derivative(i: float, w: float, V: float, c: tuple[float, ...]) -> tuple[float, float]:
    """(di/dt, dw/dt) of eq. 4 for the constants ``c`` of ``motor_constants``."""
    r_l, kb_l, inv_l, km_j, b_j, kt_j = c
    return (V * inv_l - r_l * i - kb_l * w, km_j * i - b_j * w - kt_j * w * abs(w))


def motor_rk4(i: float, w: float, V: float, dt: float, c: tuple[float, ...]) -> tuple[float, float]:
    """One RK4 step of ``dt`` seconds with the voltage held (ZOH, as a PWM average)."""
    r_l, kb_l, inv_l, km_j, b_j, kt_j = c
    vl = V * inv_l
    h2 = 0.5 * dt
    a1 = vl - r_l * i - kb_l * w
    b1 = km_j * i - b_j * w - kt_j * w * abs(w)
    i2, w2 = i + h2 * a1, w + h2 * b1
    a2 = vl - r_l * i2 - kb_l * w2
    b2 = km_j * i2 - b_j * w2 - kt_j * w2 * abs(w2)
    i3, w3 = i + h2 * a2, w + h2 * b2
    a3 = vl - r_l * i3 - kb_l * w3
    b3 = km_j * i3 - b_j * w3 - kt_j * w3 * abs(w3)
    i4, w4 = i + dt * a3, w + dt * b3
    a4 = vl - r_l * i4 - kb_l * w4
    b4 = km_j * i4 - b_j * w4 - kt_j * w4 * abs(w4)
    d6 = dt / 6.0
    return i + d6 * (a1 + 2.0 * (a2 + a3) + a4), w + d6 * (b1 + 2.0 * (b2 + b3) + b4)


def steady_state(V: float, motor: MotorParams, kappa_tau: float) -> tuple[float, float]:
    """Analytic equilibrium (i, w >= 0) of eq. 4 at a constant voltage V >= 0.

    From 0 = V - R i - K_b w and 0 = K_m i - B w - kappa_tau w^2:
    (R kappa_tau / K_m) w^2 + (R B / K_m + K_b) w - V = 0.
    """
    R, Km, B, Kb = motor.R_ohm, motor.K_m_N_m_A, motor.B_m_N_m_s_rad, motor.K_b_V_s_rad
    a = R * kappa_tau / Km
    b = R * B / Km + Kb
    w = (-b + math.sqrt(b * b + 4.0 * a * V)) / (2.0 * a) if a > 0 else V / b
    return (B * w + kappa_tau * w * w) / Km, w


def voltage_for_speed(w: float, motor: MotorParams, kappa_tau: float) -> float:
    """Steady-state voltage that holds the rotor at speed ``w`` (feed-forward, tests)."""
    i = (motor.B_m_N_m_s_rad * w + kappa_tau * w * w) / motor.K_m_N_m_A
    return motor.R_ohm * i + motor.K_b_V_s_rad * w


# Layout of esc_tick's arrays. M (5, n) rows; F (2, n) rows; prm.
M_CURRENT, M_SPEED, M_VOLTAGE, M_SUM_W2, M_SUM_W = range(5)
F_VOLTAGE_CLIPPED, F_CURRENT_LIMITED = 0, 1
# What the ESC's bridge does (prm[12]): drive the commanded voltage (armed), or, disarmed,
# leave the windings open (freewheel) or short them until the rotor stops (brake).
ESC_DRIVE, ESC_FREEWHEEL, ESC_BRAKE = 0, 1, 2
DISARMED_OUTPUT = {"freewheel": ESC_FREEWHEEL, "brake": ESC_BRAKE}


def open_circuit_constants(c: tuple[float, ...]) -> tuple[float, ...]:
    """``motor_constants`` with the electrical ones zeroed: with i = 0, ``motor_rk4`` then
    integrates the freewheeling rotor J dw/dt = -B w - kappa_tau w|w| and keeps di/dt = 0."""
    return (0.0, 0.0, 0.0, c[3], c[4], c[5])


def disarmed_step(i: float, w: float, dt: float, c: tuple[float, ...], brake: bool) -> tuple[float, float]:
    """(i, w) after one ESC period of a disarmed ESC (module docstring); never crosses w = 0.

    The simulator's Python ticks call it; ``_esc_tick`` has it inlined (same operations, same
    order: bit-identical).
    """
    if brake:
        i_new, w_new = motor_rk4(i, w, 0.0, dt, c)
    else:
        i_new, w_new = motor_rk4(0.0, w, 0.0, dt, open_circuit_constants(c))
        i_new = 0.0
    if w_new * w <= 0.0:  # reached (or was at) rest: stays there, no current
        i_new, w_new = 0.0, 0.0
    return i_new, w_new


def esc_tick_params(motor: MotorParams, kappa_tau: float, dt_s: float, V_oc: float,
                    R_int: float, output: int = ESC_DRIVE) -> np.ndarray:
    """``prm`` of ``esc_tick``: the 6 ``motor_constants``, then R [ohm], K_b [V s/rad], i_max [A],
    dt [s], battery open-circuit voltage V_oc [V], internal resistance R_int [ohm], and the
    bridge's ``output`` (ESC_DRIVE armed; ESC_FREEWHEEL or ESC_BRAKE disarmed: V_cmd ignored)."""
    if output not in (ESC_DRIVE, ESC_FREEWHEEL, ESC_BRAKE):
        raise ValueError(f"output: expected ESC_DRIVE, ESC_FREEWHEEL or ESC_BRAKE, found {output!r}")
    return np.array([*motor_constants(motor, kappa_tau), motor.R_ohm, motor.K_b_V_s_rad,
                     motor.current_limit_A, dt_s, V_oc, R_int, float(output)])


def _esc_tick(V_cmd: np.ndarray, M: np.ndarray, F: np.ndarray, prm: np.ndarray, bat: np.ndarray) -> float:
    """One ESC period of ``dt`` for every motor, in place (compiled by ``compiled_esc_tick``).

    V_cmd (n,) [V]: the ESC's voltage commands. M (5, n): current i [A], speed w
    [rad/s] (advanced by one RK4 step), applied voltage [V] (out), and the
    running sums of the trapezoids 0.5 (w|w| + w'|w'|) [rad^2/s^2] and
    0.5 (w + w') [rad/s]. F (2, n) bool (out): voltage clipped to [0, v_bat],
    current limit active. prm: ``esc_tick_params``; with a disarmed ``output``
    V_cmd is ignored and each motor takes ``disarmed_step`` (applied voltage 0).
    bat (2,): battery voltage v_bat [V] seen during this period and current [A];
    updated for the next.
    Returns the new v_bat (as a float: cheaper for the caller than bat[0]).
    """
    c = (prm[0], prm[1], prm[2], prm[3], prm[4], prm[5])
    c_open = (0.0, 0.0, 0.0, prm[3], prm[4], prm[5])  # open_circuit_constants(c)
    R_ohm, Kb, imax, dt, V_oc, R_int = prm[6], prm[7], prm[8], prm[9], prm[10], prm[11]
    output = prm[12]
    vbat = bat[0]
    p_bat = 0.0
    for k in range(V_cmd.shape[0]):
        ik, wk = M[M_CURRENT, k], M[M_SPEED, k]
        if output == ESC_DRIVE:
            v = V_cmd[k]
            vs = False
            if v > vbat:
                v, vs = vbat, True
            elif v < 0.0:
                v, vs = 0.0, True
            # ESC current limit: do not let the winding current grow past the limit.
            cs = False
            if ik >= imax and v > R_ohm * ik + Kb * wk:
                v, cs = R_ohm * ik + Kb * wk, True
            i_new, w_new = _motor_rk4_compiled(ik, wk, v, dt, c)
        else:  # disarmed: disarmed_step, inlined (numba cannot call the Python motor_rk4 it uses)
            v, vs, cs = 0.0, False, False
            if output == ESC_BRAKE:
                i_new, w_new = _motor_rk4_compiled(ik, wk, 0.0, dt, c)
            else:
                i_new, w_new = _motor_rk4_compiled(0.0, wk, 0.0, dt, c_open)
                i_new = 0.0
            if w_new * wk <= 0.0:
                i_new, w_new = 0.0, 0.0
        M[M_SUM_W2, k] += 0.5 * (wk * abs(wk) + w_new * abs(w_new))
        M[M_SUM_W, k] += 0.5 * (wk + w_new)
        M[M_CURRENT, k] = i_new
        M[M_SPEED, k] = w_new
        M[M_VOLTAGE, k] = v
        F[F_VOLTAGE_CLIPPED, k] = vs
        F[F_CURRENT_LIMITED, k] = cs
        # Ideal ESC: battery power equals motor terminal power (PWM average).
        p_bat += v * i_new
    # max() as Python's builtin evaluates it (the first argument unless the second is larger).
    p_pos = 0.0 if 0.0 > p_bat else p_bat
    i_bat = p_pos / vbat if vbat > 0 else 0.0
    v_new = V_oc - R_int * i_bat
    v_new = 0.0 if 0.0 > v_new else v_new
    bat[0], bat[1] = v_new, i_bat
    return v_new


_motor_rk4_compiled = None
_ESC_TICK = None


def compiled_esc_tick() -> Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], float]:
    """``esc_tick(V_cmd, M, F, prm, bat)``: ``_esc_tick`` compiled by numba (on first use; cached on disk)."""
    global _motor_rk4_compiled, _ESC_TICK
    if _ESC_TICK is None:
        import numba

        _motor_rk4_compiled = numba.njit(cache=True)(motor_rk4)
        _ESC_TICK = numba.njit(cache=True)(_esc_tick)
    return _ESC_TICK
