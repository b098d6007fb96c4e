"""Gains of the frame (outer-loop) controllers, with their stability check.

Defaults are the paper's Section 5.2 gains (equations.md section 8). The paper
leaves several integral gains unstated; the values chosen here are marked
``chosen`` and explained where they are set. ``OuterLoopGains`` refuses gains
whose closed-loop error dynamics (paper Section 4.2) are not Hurwitz, so a
scenario file cannot load an unstable tuning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np

from sim.params import ParamError, require_finite, require_positive



@dataclass(frozen=True)
class PositionAxisGains:
    """One translational channel j (equations.md section 5).

    k1 [1/s] and k01 [1/s^2]: position error P and I gains (virtual velocity j_2,d);
    k2 [1/s] and k02 [1/s^2]: velocity error P and I gains (nu_j).
    """

    k1: float = 2.0
    k01: float = 0.5
    k2: float = 5.0
    k02: float = 0.5

    def __post_init__(self) -> None:
        # Signs are not checked here: check_hurwitz on the closed-loop polynomials is the criterion.
        require_finite(self, "k1", "k01", "k2", "k02")


@dataclass(frozen=True)
class AttitudeAxisGains:
    """One rotational channel k in {phi, theta, psi} (equations.md section 5).

    k1, k01: error of sin(angle) (yaw: of the angle) P and I gains;
    k2, k02: body-rate error P and I gains.
    """

    k1: float = 35.0
    k01: float = 25.0
    k2: float = 60.0
    k02: float = 25.0

    def __post_init__(self) -> None:
        # Signs are not checked here: check_hurwitz on the closed-loop polynomials is the criterion.
        require_finite(self, "k1", "k01", "k2", "k02")


@dataclass(frozen=True)
class EstimatorGains:
    """Super-twisting estimator of one channel (Theorem 1, equations.md section 6).

    lambda1 [sqrt(unit)/s], lambda2 [unit/s^2] where unit is the channel's
    e_2 unit (m/s or rad/s). Finite-time convergence needs
    lambda2 > 3 D + 2 D^2 / lambda1^2 with D >= |d delta / dt|.
    """

    lambda1: float = 9.0
    lambda2: float = 2.0

    def __post_init__(self) -> None:
        require_positive(self, "lambda1", "lambda2")

    def max_disturbance_rate(self) -> float:
        """Largest D = |d delta/dt| the theorem's condition admits (positive root of 2D^2/l1^2 + 3D - l2 = 0)."""
        l1sq = self.lambda1 * self.lambda1
        return (-3.0 + math.sqrt(9.0 + 8.0 * self.lambda2 / l1sq)) * l1sq / 4.0


@dataclass(frozen=True)
class EstimatorSet:
    """The six estimators of the robust outer loop (paper 5.2 values)."""

    x: EstimatorGains = field(default_factory=lambda: EstimatorGains(9.0, 2.0))
    y: EstimatorGains = field(default_factory=lambda: EstimatorGains(9.0, 2.0))
    z: EstimatorGains = field(default_factory=lambda: EstimatorGains(15.0, 2.0))
    phi: EstimatorGains = field(default_factory=lambda: EstimatorGains(10.0, 1.0))
    theta: EstimatorGains = field(default_factory=lambda: EstimatorGains(10.0, 1.0))
    psi: EstimatorGains = field(default_factory=lambda: EstimatorGains(5.0, 1.0))

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(lambda1, lambda2) as (6,) arrays in channel order x, y, z, phi, theta, psi."""
        ch = (self.x, self.y, self.z, self.phi, self.theta, self.psi)
        return np.array([c.lambda1 for c in ch]), np.array([c.lambda2 for c in ch])


@dataclass(frozen=True)
class DifferentiatorGains:
    """How the outer loop gets d/dt and d^2/dt^2 of sin(phi_d), sin(theta_d) (equations.md section 5).

    kind "filtered" (default): a command filter. The raw sin k_d goes through
        a critically damped filter w^n/(s + w)^n (w = bandwidth_rad_s,
        n = filter_order) and the attitude loop tracks the filter's output,
        whose first and second derivatives are the filter's own states
        (exact, no differencing).
    kind "levant": Levant's 2nd-order robust exact differentiator on the raw
        sin k_d (tracked unfiltered); lipschitz_constant [1/s^3] bounds
        |d^3/dt^3 sin k_d|.
    d/dt k_2,d then follows by the chain rule in both cases.

    Why the default: sin k_d contains xi_j2 and the velocity error, and xi_j2
    is only Lipschitz (xi_j2' = -lambda_j2 sgn), so d^2/dt^2 sin k_d does not
    exist and any differentiator of the raw signal amplifies its chatter.
    Measured in the full simulator (robust ESCs, paper 5.2 run: gust,
    variations, start on the ground; robust outer loop at 1 kHz, 20 s), over
    10-20 s: Levant (L = 200) U3 std 6.1 N, rotor speed std 154 rad/s,
    torque saturated in 4886 steps; 2nd-order filter at 40 rad/s U3 std 0.20 N,
    rotor std 2.9 rad/s; 3rd-order filter at 40 rad/s (default) U3 std 0.05 N,
    rotor std 1.0 rad/s, 90 saturated steps (lift-off). Final position errors
    0.5 mm (Levant) and 0.07 mm (filters); max tracking error 0.9, 1.1 and
    1.2 cm. 40 rad/s sits at the attitude loop's own bandwidth (closed-loop
    poles -34 and -60 rad/s); the 3rd-order filter adds 3/w = 75 ms of lag,
    and keeps z2 continuous when sin k_d steps (peak 0.23 w^2 instead of w^2).
    Used only without the reference governor (LargeSignalGains:
    governor_rate_rad_s = 0 or shaping "linear"); the governor's own states
    are the derivatives otherwise.
    """

    kind: Literal["levant", "filtered"] = "filtered"
    lipschitz_constant: float = 200.0
    bandwidth_rad_s: float = 40.0
    filter_order: int = 3

    def __post_init__(self) -> None:
        if self.kind not in ("levant", "filtered"):
            raise ParamError("kind", "one of levant, filtered", self.kind)
        require_positive(self, "lipschitz_constant", "bandwidth_rad_s")
        if self.filter_order not in (2, 3):
            raise ParamError("filter_order", "2 or 3", self.filter_order)


@dataclass(frozen=True)
class LargeSignalGains:
    """What the outer loop does beyond its linear region: the readings it adds to the paper.

    The paper's law is linear in its errors with gains far above this
    vehicle's authority: k_k1 k_k2 = 35 * 60 = 2100 s^-2 against a roll/pitch
    angular acceleration of l U1 / (sqrt(2) I_xx) = 19.5 rad/s^2 at hover
    (quad X, thrust kept), so the attitude loop is linear only for angle
    errors below ~0.01 rad; beyond, the allocation saturates and the cascade
    overshoots. These settings keep every demand within what the vehicle can
    do and reduce to the paper's law for small errors (module docstring of
    controllers.outer_loop, "Readings"; ``linear()`` switches all of them off).

    shaping "sqrt": square-root ("time-optimal") shaping of the proportional
        terms beyond their linear region (attitude angle, horizontal position
        and velocity errors); "linear": the paper's law (and no governor).
    attitude_accel_fraction: the angular acceleration the attitude shaping and
        the governor plan with, as a fraction of the nominal model's roll
        (pitch) authority at the present thrust, l rho min(U1, U1_full - U1) / I.
        0.3: half of it (roll and pitch share the motors: |U2| + |U3| <=
        U1 / sqrt(2) for quad X) times 0.6 for model error (thrust coefficient
        -20 % and inertia +20 % leave 0.8 / 1.2 = 0.67 of the model's
        authority) and for the rotor response (strong_wind.yaml's ESC reaches
        90 % of a speed step in ~55 ms). Measured in the full simulator (strong_wind.yaml,
        seed 0): peak tilt 40 deg at 0.5, 21.5 deg at 0.4, 19.3 deg at 0.3;
        seeds 0-4 all end within 9 mm at 0.3.
    max_rate_rad_s, max_yaw_rate_rad_s: body-rate demand limits (PX4
        MC_ROLLRATE_MAX 220 deg/s, MC_YAWRATE_MAX 200 deg/s).
    governor_rate_rad_s [1/s]: reference governor on sin(phi_d), sin(theta_d)
        (Han's tracking differentiator): the tracked tilt references move at
        most this fast (in sine per second) and accelerate at most at the
        planned attitude acceleration. 0: no governor (the ``differentiator``
        gives the derivatives). With it, the governor's states are the
        references' derivatives and ``differentiator`` is unused.
    governor_bandwidth_rad_s: the governor's small-signal bandwidth (Han's
        filter factor h0 = 1 / bandwidth): a critically damped 2nd-order
        filter at 50 rad/s (40 ms lag) for small changes, time-optimal for
        large ones.
    xy_accel_m_s2: horizontal deceleration the position-error shaping plans
        with (linear region |e| <= a / k_j1^2 = 0.375 m with k_j1 = 2).
    xy_jerk_factor: horizontal jerk the velocity-error shaping plans with,
        J = factor g sqrt(a_tilt sin(max_tilt)), a_tilt the planned attitude
        acceleration (a tilt swing of amplitude T at frequency w needs
        T w^2 <= a_tilt; the factor keeps the velocity loop's large-signal
        bandwidth below the governor's, measured: 0.2 still cycles at
        attitude_accel_fraction 0.3, 0.1 does not).
    integrator_clip_xy_m: the horizontal position integrators see the error
        clipped to +-this (test-local plant, 1 m offset: overshoot 4.2 cm, 11 cm
        without the clip, decaying at the 0.29 /s integral pole).
    """

    shaping: Literal["sqrt", "linear"] = "sqrt"
    attitude_accel_fraction: float = 0.3
    max_rate_rad_s: float = math.radians(220.0)
    max_yaw_rate_rad_s: float = math.radians(200.0)
    governor_rate_rad_s: float = 2.0
    governor_bandwidth_rad_s: float = 50.0
    xy_accel_m_s2: float = 1.5
    xy_jerk_factor: float = 0.1
    integrator_clip_xy_m: float = 0.1

    def __post_init__(self) -> None:
        if self.shaping not in ("sqrt", "linear"):
            raise ParamError("shaping", "one of sqrt, linear", self.shaping)
        require_positive(self, "attitude_accel_fraction", "max_rate_rad_s", "max_yaw_rate_rad_s",
                         "governor_bandwidth_rad_s", "xy_accel_m_s2", "xy_jerk_factor", "integrator_clip_xy_m")
        if self.attitude_accel_fraction > 1.0:
            raise ParamError("attitude_accel_fraction", "a fraction in (0, 1] of the torque authority",
                             self.attitude_accel_fraction)
        v = self.governor_rate_rad_s
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
            raise ParamError("governor_rate_rad_s", "a rate >= 0 (0: no reference governor)", v)

    @classmethod
    def linear(cls) -> "LargeSignalGains":
        """The paper's law: no shaping, no governor, rate and integrator limits out of reach.

        Scenario form (``controller.outer.large_signal``): ``{shaping: linear,
        governor_rate_rad_s: 0.0, max_rate_rad_s: 1000.0, max_yaw_rate_rad_s:
        1000.0, integrator_clip_xy_m: 1000.0}`` (scenarios/paper_simulink_paper_law.yaml).
        With the ground hold this used to crash paper_simulink.yaml at 2.6 s
        (80 deg): the hold levelled the tilt references on the ground and, with
        no governor, every lift-off stepped them back to the demand (six
        lift-offs in 0.1 s). Fixed in controllers.outer_loop (no levelling
        without the governor, "Ground hold"); it now ends 0.26 mm off
        (1.21 mm RMS), 0.25 mm (1.27 mm) without the hold.
        """
        return cls(shaping="linear", governor_rate_rad_s=0.0, max_rate_rad_s=1.0e3, max_yaw_rate_rad_s=1.0e3,
                   integrator_clip_xy_m=1.0e3)


def _default_psi() -> AttitudeAxisGains:
    # Paper: k_psi1 = 5, k_psi2 = 5, k_0,psi2 = 0.5. It also prints an undefined
    # "k_d,psi1 = 0.5"; read as the missing integral gain k_0,psi1 (chosen).
    return AttitudeAxisGains(k1=5.0, k01=0.5, k2=5.0, k02=0.5)


def _default_z() -> PositionAxisGains:
    # Paper: k_z1 = 2, k_z2 = 11, no integral gains. Chosen k_0,z1 = k_0,z2 = 0.5,
    # the same small value as x/y: s^2 + 2 s + 0.5 has roots -0.29, -1.71 and
    # s^2 + 11 s + 0.5 roots -0.046, -10.95, so the integral modes stay slow
    # and well damped and do not reshape the paper's proportional response;
    # they only remove a constant offset (the robust estimators do the fast work).
    return PositionAxisGains(k1=2.0, k01=0.5, k2=11.0, k02=0.5)


@dataclass(frozen=True)
class OuterLoopGains:
    """All gains and limits of the nominal/robust frame controller.

    Position x, y: paper k_j1 = 2, k_j2 = 5. The paper prints undefined
    "k_d,x2 = k_d,y2 = 0.5": read as k_0,x2 = k_0,y2 = 0.5; k_0,x1 = k_0,y1 =
    0.5 chosen (s^2 + 2 s + 0.5: roots -0.29, -1.71, real, Hurwitz). Attitude:
    paper's values. max_tilt_rad bounds |phi_d|, |theta_d| (through their sines);
    min_thrust_fraction bounds U1 >= fraction * m g (U1 > 0, equations.md
    section 5). tilt_mapping "paper" is the paper's sin(theta_d)/sin(phi_d)
    formula (singular at |psi| = 90 deg); "yaw_rotated" solves the same two
    equations after rotating the demand by -psi and is valid at any yaw.
    large_signal: the shaping, limits and reference governor that keep the
    demands within the vehicle's authority (LargeSignalGains). ground_hold:
    while the measurement says landed, hold every integrator and estimator, keep the attitude references
    level (with the reference governor; without it they stay continuous, so that
    lift-off steps nothing) and the heading where it is, and let the thrust follow the
    reference (controllers.outer_loop, "Ground hold").
    """

    x: PositionAxisGains = field(default_factory=PositionAxisGains)
    y: PositionAxisGains = field(default_factory=PositionAxisGains)
    z: PositionAxisGains = field(default_factory=_default_z)
    phi: AttitudeAxisGains = field(default_factory=AttitudeAxisGains)
    theta: AttitudeAxisGains = field(default_factory=AttitudeAxisGains)
    psi: AttitudeAxisGains = field(default_factory=_default_psi)
    estimators: EstimatorSet = field(default_factory=EstimatorSet)
    differentiator: DifferentiatorGains = field(default_factory=DifferentiatorGains)
    max_tilt_rad: float = 0.6  # ~34 deg; the section 5.2 run needs < 10 deg
    min_thrust_fraction: float = 0.1
    tilt_mapping: Literal["paper", "yaw_rotated"] = "paper"
    large_signal: LargeSignalGains = field(default_factory=LargeSignalGains)
    ground_hold: bool = True

    def __post_init__(self) -> None:
        require_positive(self, "max_tilt_rad", "min_thrust_fraction")
        if not isinstance(self.ground_hold, bool):
            raise ParamError("ground_hold", "true or false", self.ground_hold)
        if self.max_tilt_rad >= 1.4:
            raise ParamError("max_tilt_rad", "a tilt in (0, 1.4) rad (margin to 90 deg)", self.max_tilt_rad)
        if self.min_thrust_fraction >= 1.0:
            raise ParamError("min_thrust_fraction", "a fraction in (0, 1)", self.min_thrust_fraction)
        if self.tilt_mapping not in ("paper", "yaw_rotated"):
            raise ParamError("tilt_mapping", "one of paper, yaw_rotated", self.tilt_mapping)
        check_hurwitz(self)


# Subsystems of the paper's Section 4.2 and the loops (axis, layer) whose
# quadratic factors make up their characteristic polynomial.
SUBSYSTEMS: dict[str, tuple[str, ...]] = {
    "S1 (z)": ("z",),
    "S2 (x, theta)": ("x", "theta"),
    "S3 (y, phi)": ("y", "phi"),
    "S4 (psi)": ("psi",),
}


def closed_loop_polynomial(gains: OuterLoopGains, subsystem: str) -> np.ndarray:
    """Characteristic polynomial (highest power first) of one Section 4.2 subsystem.

    With the estimators converged (xi_c2 = delta_c) each loop layer obeys
        d/dt [I_e, e] = [[0, 1], [-k0, -k]] [I_e, e] + (next error),
    the next layer's error entering as an upper-triangular coupling (e_j2 in
    e_j1's equation, e_theta1 through cos(phi)cos(psi)U1/m in e_x2's, ...).
    The matrix is block triangular, so the polynomial is the product of the
    layers' s^2 + k s + k0 (paper eq. 36 and 38).
    """
    poly = np.array([1.0])
    for axis in SUBSYSTEMS[subsystem]:
        g = getattr(gains, axis)
        poly = np.polymul(poly, [1.0, g.k1, g.k01])
        poly = np.polymul(poly, [1.0, g.k2, g.k02])
    return poly


# Roots closer to the imaginary axis than this count as not Hurwitz: a zero
# proportional gain gives a root pair at +-j sqrt(k0) that numpy.roots returns
# with a real part of rounding size and either sign.
_MARGIN = 1e-9


def check_hurwitz(gains: OuterLoopGains) -> dict[str, np.ndarray]:
    """Roots of each subsystem's closed-loop polynomial; ParamError if one is not Hurwitz.

    The error names the subsystem and the gain (e.g. ``x.k01``) of the first
    layer factor with a root in the closed right half plane (Re >= -1e-9): a
    zero integral gain leaves a root at s = 0 and is refused as well.
    """
    roots: dict[str, np.ndarray] = {}
    for name, axes in SUBSYSTEMS.items():
        r = np.roots(closed_loop_polynomial(gains, name))
        roots[name] = r
        if np.all(r.real < -_MARGIN):
            continue
        # Locate the offending factor to name the gain.
        for axis in axes:
            g = getattr(gains, axis)
            for layer, (kp, ki, np_, ni) in (
                ("1", (g.k1, g.k01, "k1", "k01")),
                ("2", (g.k2, g.k02, "k2", "k02")),
            ):
                fr = np.roots([1.0, kp, ki])
                if np.any(fr.real >= -_MARGIN):
                    bad, val = (np_, kp) if not kp > 0 else (ni, ki)
                    raise ParamError(
                        f"{axis}.{bad}",
                        f"gains making subsystem {name} Hurwitz (factor s^2 + k{layer} s + k0{layer} of "
                        f"{axis} has roots {np.array2string(fr, precision=3)})",
                        val,
                    )
        raise ParamError(name, "a Hurwitz closed-loop polynomial", r)  # pragma: no cover
    return roots


def gain_fields(cls: type) -> tuple[str, ...]:
    """Field names of a gains dataclass (for loaders and reports)."""
    return tuple(f.name for f in fields(cls))
