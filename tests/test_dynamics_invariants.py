"""Invariants of the rigid body that catch sign errors (equations.md section 2).

Each term of ``sim.dynamics.rigid_body_derivative`` is pinned by a physical
fact or by an independent formulation, so that flipping any single ``+``/``-``
in it fails at least one test here (tools/mutate_dynamics.py checks exactly
that):

- torque-free tumble of an asymmetric body, with and without rotor momentum:
  kinetic energy and world angular momentum ``R(q) (I w + (0, 0, h_r))`` are
  conserved (Euler's Coriolis and gyroscopic terms, quaternion kinematics);
- axisymmetric body: the body rates (p, q) rotate at the analytic rate
  ``Omega = (r (Izz - Ixx) + h_r) / Ixx`` (the signs of the precession);
- the whole derivative against a vector formulation written independently
  (numpy cross products, R(q) of sim.frames, a Hamilton product written here),
  the quaternion rate against a finite difference of the exact rotation, and
  the quaternion integrated against a rotation matrix ``R_dot = R [w]x``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.dynamics import rigid_body_derivative, rigid_body_rk4
from sim.frames import euler_to_quat, quat_to_rotation

E_Z = np.array([0.0, 0.0, 1.0])
# Hypothesis: reproducible examples in CI (no example database, fixed seed).
PROPERTY = settings(max_examples=150, deadline=None, derandomize=True)


# ----------------------------------------------------------------- independent references
def hamilton(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product in scalar-vector form: (a0 b0 - a.b, a0 b + b0 a + a x b).

    Written here on purpose, not sim.frames.quat_multiply: the reference must
    not share code with what it checks.
    """
    a0, av, b0, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate(([a0 * b0 - av @ bv], a0 * bv + b0 * av + np.cross(av, bv)))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v_world = q (0, v) q*, body -> world."""
    qc = np.array([q[0], -q[1], -q[2], -q[3]])
    return hamilton(hamilton(q, np.concatenate(([0.0], v))), qc)[1:]


def skew(w: np.ndarray) -> np.ndarray:
    """[w]x, so that skew(w) @ v = w x v."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def quat_exp(w: np.ndarray, t: float) -> np.ndarray:
    """exp((0, w t / 2)): the body-frame rotation after t seconds at constant body rates w."""
    n = float(np.linalg.norm(w))
    if n == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    a = 0.5 * n * t
    return np.concatenate(([math.cos(a)], math.sin(a) * w / n))


def omega_dot_reference(w, tau, h, I):
    """Euler's equations in vector form: I w_dot = tau - w x (I w) - w x (0, 0, h_r)."""
    return (tau - np.cross(w, I * w) - np.cross(w, h * E_Z)) / I


def derivative_reference(x, T, tau, F, h, m, I, g):
    """The 13-state derivative of equations.md section 2, written with vectors and matrices."""
    q, v, w = np.asarray(x[6:10]), np.asarray(x[3:6]), np.asarray(x[10:13])
    v_dot = quat_to_rotation(q) @ np.array([0.0, 0.0, T]) / m + np.asarray(F) / m - g * E_Z
    q_dot = 0.5 * hamilton(q, np.concatenate(([0.0], w)))
    return np.concatenate((v, v_dot, q_dot, omega_dot_reference(w, np.asarray(tau), h, np.asarray(I))))


# --------------------------------------------------------------------- helpers
def body_state(q, rates) -> list[float]:
    return [0.0, 0.0, 10.0, 0.0, 0.0, 0.0, *map(float, q), *map(float, rates)]


def kinetic_energy(x, I) -> float:
    w = np.asarray(x[10:13])
    return 0.5 * float(w @ (np.asarray(I) * w))


def world_momentum(x, I, h) -> np.ndarray:
    """L = R(q) (I w + (0, 0, h_r)) [N m s]: constant without external torque."""
    w = np.asarray(x[10:13])
    return quat_to_rotation(np.asarray(x[6:10])) @ (np.asarray(I) * w + h * E_Z)


def tumble(x, steps, dt, h, I, torque=(0.0, 0.0, 0.0), thrust=0.0, mass=1.3, g=9.81):
    for _ in range(steps):
        x = rigid_body_rk4(x, dt, thrust, torque, (0.0, 0.0, 0.0), h, mass, I, g)
    return x


ASYMMETRIC = (0.05, 0.081, 0.142)  # Ixx < Iyy < Izz: every Coriolis term matters
TUMBLE_RATES = (4.0, -3.0, 6.0)  # rad/s: a fast tumble (|w| ~ 7.8 rad/s), far from any principal axis


# ------------------------------------------------------------- 1. conservation laws
@pytest.mark.parametrize("h_rotor", [0.0, 0.03, -0.03])
def test_torque_free_tumble_conserves_energy_and_world_angular_momentum(h_rotor):
    # With h_r constant the rotor adds no energy (w . (w x h) = 0) and I w + h e_z is the body's
    # total momentum: both invariants hold exactly for the ODE. RK4 at 1 kHz over 5 s
    # (5000 steps) keeps them to 1e-10 / 5e-10 relative (measured energy 1e-12..6e-12, momentum
    # 7e-11..1e-10: the attitude's RK4 error, (|w| dt)^5 per step); a sign error in any
    # Coriolis or gyroscopic term, or in the quaternion kinematics, breaks them at O(1).
    x0 = body_state(euler_to_quat(0.3, -0.5, 1.2), TUMBLE_RATES)
    E0, L0 = kinetic_energy(x0, ASYMMETRIC), world_momentum(x0, ASYMMETRIC, h_rotor)
    x = x0
    worst_E = worst_L = 0.0
    for _ in range(10):
        x = tumble(x, 500, 1e-3, h_rotor, ASYMMETRIC)
        worst_E = max(worst_E, abs(kinetic_energy(x, ASYMMETRIC) - E0) / E0)
        worst_L = max(worst_L, float(np.linalg.norm(world_momentum(x, ASYMMETRIC, h_rotor) - L0)
                                     / np.linalg.norm(L0)))
    print(f"h_r={h_rotor}: relative drift over 5 s, energy {worst_E:.1e}, world momentum {worst_L:.1e}")
    assert worst_E < 1e-10 and worst_L < 5e-10
    # The body really tumbled: the rates moved far from where they started.
    assert np.linalg.norm(np.subtract(x[10:13], TUMBLE_RATES)) > 1.0


def test_tumble_keeps_the_quaternion_unit_and_the_translation_in_free_fall():
    # Rotation and translation are decoupled without thrust: the centre of mass falls at g.
    x = tumble(body_state(euler_to_quat(0.0, 0.0, 0.0), TUMBLE_RATES), 1000, 1e-3, 0.03, ASYMMETRIC)
    assert abs(np.linalg.norm(x[6:10]) - 1.0) < 1e-14
    assert x[5] == pytest.approx(-9.81, rel=1e-12) and x[2] == pytest.approx(10.0 - 0.5 * 9.81, rel=1e-12)
    assert abs(x[3]) < 1e-12 and abs(x[4]) < 1e-12


# ------------------------------------------------------- 2. analytic gyroscopic precession
@pytest.mark.parametrize(
    "r0, h_rotor",
    [(10.0, 0.0),  # torque-free precession of an axisymmetric body: Omega = r (Izz - Ixx) / Ixx
     (0.0, 0.05),  # a spinning rotor alone: Omega = h_r / Ixx
     (-6.0, 0.05),  # both, opposing (Omega = (r (Izz - Ixx) + h_r) / Ixx)
     (3.0, -0.08)],
)
def test_axisymmetric_body_rates_precess_at_the_analytic_rate(r0, h_rotor):
    # Ixx = Iyy = I, Izz = J, no torque: r is constant and p + i q = A exp(i Omega t) with
    # Omega = (r (J - I) + h_r) / I (counter-clockwise in the (p, q) plane for Omega > 0).
    I, J = 0.081, 0.142
    inertia = (I, I, J)
    omega = (r0 * (J - I) + h_rotor) / I
    p0, q0 = 0.4, -0.25
    x = body_state(euler_to_quat(0.2, 0.1, -0.4), (p0, q0, r0))
    t, dt = 2.0, 1e-3
    x = tumble(x, 2000, dt, h_rotor, inertia)
    z = complex(p0, q0) * complex(math.cos(omega * t), math.sin(omega * t))
    err = abs(complex(x[10], x[11]) - z) / abs(z)
    print(f"r0={r0}, h_r={h_rotor}: Omega={omega:.4f} rad/s, body-rate error after {t} s {err:.1e}")
    assert err < 1e-9
    assert x[12] == pytest.approx(r0, abs=1e-12)
    assert abs(omega * t) > 0.2  # the rates turned through a measurable angle


def test_rotor_momentum_precesses_a_pitch_rate_into_roll_the_documented_way():
    # Gyroscopic torque -w x (0, 0, h_r): a pitch rate q with h_r > 0 (net rotor momentum up)
    # drives roll negative, a roll rate drives pitch positive, and yaw is untouched.
    h = 0.02
    d = rigid_body_derivative(body_state((1, 0, 0, 0), (0.0, 1.5, 0.0)), 0.0, (0, 0, 0), (0, 0, 0), h, 1.3,
                              ASYMMETRIC, 9.81)
    assert d[10] == pytest.approx(-1.5 * h / ASYMMETRIC[0]) and d[11] == 0.0 and d[12] == 0.0
    d = rigid_body_derivative(body_state((1, 0, 0, 0), (1.5, 0.0, 0.0)), 0.0, (0, 0, 0), (0, 0, 0), h, 1.3,
                              ASYMMETRIC, 9.81)
    assert d[11] == pytest.approx(1.5 * h / ASYMMETRIC[1]) and d[10] == 0.0 and d[12] == 0.0


# ------------------------------------------------ 3. independent formulations (properties)
unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternion = st.tuples(unit, unit, unit, unit).filter(lambda v: sum(c * c for c in v) > 0.01).map(
    lambda v: np.array(v) / math.sqrt(sum(c * c for c in v)))
vec3 = lambda lim: st.tuples(*(st.floats(-lim, lim, allow_nan=False),) * 3)  # noqa: E731
inertia = st.tuples(*(st.floats(0.01, 0.5),) * 3)


@PROPERTY
@given(q=quaternion, v=vec3(30.0), w=vec3(20.0), thrust=st.floats(0.0, 60.0), tau=vec3(2.0), force=vec3(30.0),
       h=st.floats(-0.05, 0.05), mass=st.floats(0.2, 5.0), I=inertia, g=st.floats(0.0, 20.0))
def test_derivative_equals_the_vector_form_of_the_equations(q, v, w, thrust, tau, force, h, mass, I, g):
    # v_dot = R(q) (0, 0, T)/m + F/m - g e_z; q_dot = 1/2 q (x) (0, w);
    # I w_dot = tau - w x I w - w x (0, 0, h_r): every input, every term, at once.
    x = [1.0, -2.0, 3.0, *v, *q, *w]
    got = np.array(rigid_body_derivative(x, thrust, tau, force, h, mass, I, g))
    ref = derivative_reference(x, thrust, tau, force, h, mass, I, g)
    np.testing.assert_allclose(got[0:3], v, rtol=0, atol=0)
    np.testing.assert_allclose(got[3:6], ref[3:6], rtol=1e-12, atol=1e-12 * (thrust + np.abs(force).max() + g * mass))
    np.testing.assert_allclose(got[6:10], ref[6:10], rtol=1e-12, atol=1e-13 * (1 + np.abs(w).max()))
    scale = (np.abs(tau).max() + np.abs(w).max() ** 2 * max(I) + np.abs(w).max() * abs(h)) / min(I)
    np.testing.assert_allclose(got[10:13], ref[10:13], rtol=1e-12, atol=1e-13 * scale)
    # sim.frames' R(q) is the rotation q (.) q* of the Hamilton product written here.
    for e in np.eye(3):
        np.testing.assert_allclose(quat_to_rotation(q) @ e, rotate(q, e), atol=1e-14)


@PROPERTY
@given(q=quaternion, w=vec3(10.0))
def test_quaternion_rate_is_the_time_derivative_of_the_exact_body_rotation(q, w):
    # At constant body rates the attitude is q(t) = q (x) exp((0, w t/2)) exactly; the
    # derivative's q_dot must be its central finite difference at t = 0 (body rates act on
    # the right: a left product, world rates, would be a different motion).
    w = np.array(w)
    d = np.array(rigid_body_derivative([0.0] * 6 + [*q, *w], 0.0, (0, 0, 0), (0, 0, 0), 0.0, 1.0,
                                       (0.1, 0.1, 0.1), 0.0))
    eps = 1e-5
    fd = (hamilton(q, quat_exp(w, eps)) - hamilton(q, quat_exp(w, -eps))) / (2 * eps)
    # central difference: truncation ~ eps^2 |w|^3 / 24, rounding ~ 1e-16 / eps
    np.testing.assert_allclose(d[6:10], fd, rtol=0, atol=1e-9 + eps**2 * float(np.linalg.norm(w)) ** 3 / 12)
    # the body rate is the rate of the rotation that R(q) applies: dR/dt = R [w]x
    dR = (quat_to_rotation(q + eps * d[6:10]) - quat_to_rotation(q - eps * d[6:10])) / (2 * eps)
    np.testing.assert_allclose(dR, quat_to_rotation(q) @ skew(w), atol=1e-8 * (1 + np.abs(w).max()))


def rotation_matrix_rk4(R, w, dt, tau, h, I):
    """One RK4 step of (R, w) with R_dot = R [w]x and Euler's equations in vector form."""

    def f(R, w):
        return R @ skew(w), omega_dot_reference(w, tau, h, I)

    k1 = f(R, w)
    k2 = f(R + 0.5 * dt * k1[0], w + 0.5 * dt * k1[1])
    k3 = f(R + 0.5 * dt * k2[0], w + 0.5 * dt * k2[1])
    k4 = f(R + dt * k3[0], w + dt * k3[1])
    return (R + dt / 6 * (k1[0] + 2 * (k2[0] + k3[0]) + k4[0]),
            w + dt / 6 * (k1[1] + 2 * (k2[1] + k3[1]) + k4[1]))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(q=quaternion, w=vec3(5.0), tau=vec3(0.05), h=st.floats(-0.03, 0.03), I=inertia,
       thrust=st.floats(5.0, 30.0))
def test_quaternion_integration_agrees_with_a_rotation_matrix_integrated_alongside(q, w, tau, h, I, thrust):
    # 0.2 s with a torque and rotor momentum: the quaternion (sim.dynamics) and a rotation
    # matrix R_dot = R [w]x (here) must describe the same attitude and the same body rates,
    # and the velocity gained must be the integral of the thrust direction R e_z (T/m) - g.
    tau, I_arr = np.array(tau), np.array(I)
    mass, g, dt = 1.3, 9.81, 1e-3
    x = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *q, *w]
    R, wm = quat_to_rotation(q), np.array(w, dtype=float)
    v_ref = np.zeros(3)
    for _ in range(200):
        R_prev = R
        R, wm = rotation_matrix_rk4(R, wm, dt, tau, h, I_arr)
        # the thrust direction is R e_z = R[:, 2]: trapezoid of it (second order, checked loosely)
        v_ref += dt * (0.5 * (R_prev[:, 2] + R[:, 2]) * thrust / mass - g * E_Z)
        x = rigid_body_rk4(x, dt, thrust, tuple(tau), (0.0, 0.0, 0.0), h, mass, I, g)
    np.testing.assert_allclose(quat_to_rotation(np.array(x[6:10])), R, atol=1e-9)
    np.testing.assert_allclose(x[10:13], wm, rtol=1e-9, atol=1e-9)
    # trapezoid error ~ dt^2 t |R_ddot| T/m / 12 < 1e-5 m/s here, far below a sign error's O(1)
    np.testing.assert_allclose(x[3:6], v_ref, atol=1e-4)
