"""Rigid-body dynamics of the multirotor (paper eq. 1-3, full nonlinear form).

Pure functions over a flat sequence of 13 floats:

    x[0:3]   position p, world (z up) [m]
    x[3:6]   velocity v, world [m/s]
    x[6:10]  attitude quaternion [w, x, y, z], body (FLU) -> world
    x[10:13] body rates omega = (p, q, r), FLU [rad/s]

Inputs held constant over a step: total rotor thrust along body +z [N], the
body torque [N m] (rotor thrust moments, rotor reaction torques, aerodynamic
torque), an external world force [N] (aerodynamic), and the rotors' total
angular momentum about body z, ``h_r = I_r sum(s_i w_i)`` [N m s], which gives
the gyroscopic torque ``-omega x (0, 0, h_r)``:

    p_dot       = v
    v_dot       = R(q) [0, 0, T]/m + F_ext/m - [0, 0, g]
    q_dot       = 1/2 q (x) [0, omega]
    I omega_dot = tau - omega x (I omega) - omega x (0, 0, h_r)

No small-angle approximation: the controller may use one, the plant does not.
Plain Python floats: at 13 states this is ~3x faster than numpy element
access, and the same code compiles unchanged under numba if needed.
"""

from __future__ import annotations

import math
from typing import Sequence

STATE_SIZE = 13
Vec3 = tuple[float, float, float]


def rigid_body_derivative(
    x: Sequence[float],
    thrust_N: float,
    torque_body: Vec3,
    force_world: Vec3,
    h_rotor: float,
    mass: float,
    inertia: Vec3,
    gravity: float,
) -> tuple[float, ...]:
    """Time derivative of the 13-state."""
    _, _, _, vx, vy, vz, qw, qx, qy, qz, p, q, r = x
    Ixx, Iyy, Izz = inertia
    a = thrust_N / mass
    return (
        vx,
        vy,
        vz,
        # R(q) e_z: the body z axis in the world frame, times T/m.
        a * 2.0 * (qx * qz + qw * qy) + force_world[0] / mass,
        a * 2.0 * (qy * qz - qw * qx) + force_world[1] / mass,
        a * (1.0 - 2.0 * (qx * qx + qy * qy)) + force_world[2] / mass - gravity,
        0.5 * (-qx * p - qy * q - qz * r),
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q - qx * r + qz * p),
        0.5 * (qw * r + qx * q - qy * p),
        # Euler's equations with the rotor gyroscopic term -omega x (0, 0, h_r).
        (torque_body[0] + q * r * (Iyy - Izz) - q * h_rotor) / Ixx,
        (torque_body[1] + p * r * (Izz - Ixx) + p * h_rotor) / Iyy,
        (torque_body[2] + p * q * (Ixx - Iyy)) / Izz,
    )


def rigid_body_rk4(
    x: Sequence[float],
    dt: float,
    thrust_N: float,
    torque_body: Vec3,
    force_world: Vec3,
    h_rotor: float,
    mass: float,
    inertia: Vec3,
    gravity: float,
) -> list[float]:
    """One classical Runge-Kutta step of ``dt`` seconds; the quaternion is renormalised."""
    args = (thrust_N, torque_body, force_world, h_rotor, mass, inertia, gravity)
    h2 = 0.5 * dt
    k1 = rigid_body_derivative(x, *args)
    k2 = rigid_body_derivative([xi + h2 * ki for xi, ki in zip(x, k1)], *args)
    k3 = rigid_body_derivative([xi + h2 * ki for xi, ki in zip(x, k2)], *args)
    k4 = rigid_body_derivative([xi + dt * ki for xi, ki in zip(x, k3)], *args)
    d6 = dt / 6.0
    y = [xi + d6 * (a1 + 2.0 * (a2 + a3) + a4) for xi, a1, a2, a3, a4 in zip(x, k1, k2, k3, k4)]
    n = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])  # correctly rounded (x ** 0.5 is libm pow)
    y[6] /= n
    y[7] /= n
    y[8] /= n
    y[9] /= n
    return y
