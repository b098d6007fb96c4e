"""The paper's frame (outer-loop) controllers: nominal (section 3.1) and robust (Theorem 1).

How it works (equations.md sections 5 and 6; one ``step`` per controller tick):

1. Position channels j in {x, y, z}: e_j1 = j - j_ref, the virtual velocity
   j_2,d = j_ref' - k_j1 e_j1 - k_0,j1 I_ej1, e_j2 = j_2 - j_2,d, its analytic
   derivative j_2,d' = j_ref'' - k_j1 (j_2 - j_ref') - k_0,j1 e_j1, and
   nu_j = j_2,d' - k_j2 e_j2 - k_0,j2 I_ej2 - xi_j2 (x, y: k e shaped, below).
2. Thrust U1 = m (nu_z + g - F_z/m) / (cos theta cos phi), clamped to
   [min_thrust_fraction m g, full thrust]; tilt references through their sines
   (paper eq. for sin theta_d, sin phi_d), each clamped to +-sin(max_tilt).
   Integrators whose channel is clamped stop integrating in the clamped direction.
3. The tilt references go through the reference governor (below), whose
   output the attitude loop tracks and whose states are d/dt sin k_d and
   d^2/dt^2 sin k_d (with the governor off: a differentiator, see
   gains.DifferentiatorGains). The derivative of the virtual rate
   k_2,d = (d/dt sin k_d - k_k1 e_k1 - k_0,k1 I_ek1) / cos k_1 follows by
   the chain rule (no differentiation of measured signals):
       k_2,d' = (d2/dt2 sin k_d - k_k1 e_k1' - k_0,k1 e_k1) / cos k_1 + k_2,d tan k_1 k_1',
       e_k1'  = cos k_1 k_1' - d/dt sin k_d,  k_1' = k_2 (body rate, W ~ I reading).
   Yaw uses psi directly (wrapped error) with analytic derivatives.
4. Torques U2..U4 cancel the nominal rigid-body terms (Coriolis, rotor
   gyroscopic, measured aerodynamic torque) and add the PI-like feedback and
   -xi_k2.
5. Allocation (thrust kept, yaw then roll/pitch scaled under saturation),
   u = omega_ref / omega_max for a speed-loop ESC.
6. Robust only: six super-twisting estimators (``estimators``, implicit
   discretisation). Each is corrected with its e_c2 at this sample before its
   xi_c2 enters the law, then predicted over the coming period with
   f_c = (model acceleration of the allocated U) - j_2,d'.

Readings and deviations:
- Body rates (p, q, r) stand for (phi_2, theta_2, psi_2): the paper's
  small-angle model (W(eta) ~ I).
- Rotor gyroscopic term: written as the plant (sim/dynamics.py) has it,
  -omega x (0, 0, h_r) with h_r = I_r sum(s_i w_i), s_i = +1 for CCW. With the
  paper's Omega_r = -w1 - w2 + w3 + w4 = -sum(s_i w_i) this is
  +I_r q Omega_r in I_xx phi'' (the paper prints -I_r theta' Omega_r): the
  paper's sign corresponds to the opposite spin convention. The term is
  ~1e-4 N m here.
- The aerodynamic force/torque are the measured ones (paper assumption:
  pitot tubes) when the measurement carries them, else zero.
- The model acceleration uses the U the allocation achieved (after
  saturation), so saturation is not mistaken for a disturbance.
- Anti-windup: a clamped thrust or tilt stops its velocity integrator in
  the clamped direction, and when the allocation scales roll/pitch (yaw)
  torque down, the attitude (yaw) integrators hold in the direction that
  would push the demand further.

Large signals (gains.LargeSignalGains; ``LargeSignalGains.linear()`` is the
paper's law). The paper's gains ask for far more than the vehicle has: the
attitude loop demands k_k1 k_k2 e = 2100 e rad/s^2 against a roll/pitch
authority of l U1 / (sqrt(2) I_xx) = 19.5 rad/s^2 at hover, so it is linear
only for |e_k1| < ~0.01 rad; beyond, the allocation saturates, the cascade
overshoots and flips (test-local plant, the paper's law: a 0.2 rad roll
offset or a 0.2 m position offset turns the vehicle over). Every addition
below is the identity for small errors (the governor: a 50 rad/s filter):
- Square-root ("time-optimal") shaping: a proportional term k e becomes
  S(e) = k e for |e| <= e_lin = a / k^2 and sign(e) sqrt(2 a (|e| - e_lin/2))
  beyond (continuous with its slope), so that driving e to 0 along S asks for
  a rate of change of S of at most a; its derivative in the feed-forward is
  S'(e) e' (a / |S| beyond e_lin). Applied to e_k1 (k = k_k1, a = the planned
  angular acceleration: attitude_accel_fraction of the nominal model's
  authority l rho min(U1, U1_full - U1) / I at this step's U1, rho from the
  allocation's inverse, 1/sqrt(2) for quad X), to e_j1 of x, y (a =
  xy_accel_m_s2) and to e_j2 of x, y (a = the planned horizontal jerk
  J = xy_jerk_factor g sqrt(a_tilt sin(max_tilt))). Each integrator of a
  shaped error integrates the error clipped to the linear region, and its
  term in the feed-forward uses the same clipped error.
- Rate limits: k_2,d is limited to +-max_rate_rad_s (yaw: max_yaw_rate_rad_s,
  PX4's MC_ROLLRATE_MAX and MC_YAWRATE_MAX); while limited its derivative in
  the feed-forward is 0 and the angle integrator holds in the direction that
  would push further.
- Reference governor on sin phi_d, sin theta_d: Han's time-optimal tracking
  differentiator (fhan, Han 2009), x1' = x2, x2' = fhan(x1 - r, x2, a, h0),
  a the planned angular acceleration:
  the attitude loop is never handed a reference it cannot follow (a step in
  the tilt demand, at lift-off or from a gust, becomes a feasible ramp). For
  small changes it is a critically damped 2nd-order filter at 1/h0 =
  governor_bandwidth_rad_s. Its x2 and x2' are the derivatives fed forward
  (exact for the tracked x1, so the estimators' f_c stays exact), so it
  replaces the differentiator. The filter factor matters: with h0 = dt (the
  fastest tracker) the measured aerodynamic force's white noise keeps fhan
  switching between +-a and the torque demand chatters (paper 5.2 run, std
  of U2 over 10-20 s: 4.9 N); at 50 rad/s it is 0.24 N (0.9 N with the
  paper_simulink.yaml Levant differentiator on the raw reference, no
  governor). x2 limited to +-governor_rate_rad_s.
- Horizontal position integrators see the error clipped to
  +-integrator_clip_xy_m.
Measured (test-local plant, nominal vehicle, hover at 1 m): with the paper's
law a 0.2 rad roll offset or a 0.2 m position offset turns the vehicle over;
with the defaults 0.3 rad and 1 m recover (peak tilt 17 deg and 12 deg,
error 11 mm and 40 mm after 4 s; tests/test_outer_loop.py); 0.1 rad and 0.1 m
recover with both (peak tilt 5.7 deg for the roll offset with both; 5.6 deg
with the paper's law, 4.0 deg with the defaults for the position offset).
Full simulator: strong_wind.yaml (35 km/h Dryden, +-20 % parameters) crashes at 1.2 s with the
paper's law and ends 1.7 mm off with the defaults; paper_simulink.yaml ends
0.26 mm off (1.21 mm RMS) with the paper's law and the ground hold (0.25 mm,
1.27 mm without the hold) and 0.05 mm (2.19 mm RMS) with the defaults: the
paper's law tracks the shaped reference more closely there but keeps a motor
saturated for 1.8 s of the 20 (its Levant differentiator on the raw tilt
reference; docs/replication.md).

Ground hold (``FrameMeasurement.landed``, gains.ground_hold): while the
vehicle rests on the ground the gear holds it level, so a tilt or heading
demand cannot be met, and the integrators and the estimators (which converge
to the ground reaction: xi_z2 -> g - U1/m, xi_x2 -> -F_x/m for the held wind
force) would only wind up: the take-off would start with a controller tuned
to the ground. While landed the controller holds every integrator and
estimator (xi_2 kept, xi_1 restarted at e_2 so that lift-off is bumpless),
keeps the tilt references level (the governor at rest) and the
heading where it is, and lets U1 follow the z reference through the
proportional terms: the vehicle lifts off once the reference has climbed
enough (strong_wind.yaml: at t = 0.238 s, z_ref = 13 mm) and the hold ends at
that sample. Without the governor (``LargeSignalGains.linear()``, the
paper's law) the tilt references are *not* levelled on the ground: the
governor is what turns the step from level back to the demand at lift-off
into a feasible ramp, and without it that step went straight into a law
that is linear only below ~0.01 rad. That was a bug (fixed): paper_simulink.yaml
with the paper's law and the hold lifted off six times in 0.1 s (each
touch-down levelled the references, each lift-off stepped them back by
1-2 deg and saturated three motors), then rocked with growing amplitude
and crashed at 2.6 s at 80 deg of tilt (nominal controller: 3.0 s). Now the
references (and the Levant or filtered differentiator) stay continuous
through lift-off while the integrators and estimators are held as before:
it ends 0.26 mm off, 1.21 mm RMS (no hold: 0.25 mm, 1.27 mm; nominal
1.92 mm). The roll/pitch torques that this demands against the gear are
harmless there (the gear holds the frame level). With thrust near weight a
vertical gust can set the vehicle down again (strong_wind.yaml: once, for 6 ms, 4 ms after lift-off); the hold then
applies again at once, and the governor restarts from level at the next
lift-off. Measured, delaying the hold after a touch-down instead (a land
detector's trigger time of 0.1 s) was worse: the vehicle spent 95 ms on the
ground in flight mode, the attitude loop wound up against the gear, and the
flight ended 0.48 m off with 56 deg of peak tilt (2.0 mm and 16.5 deg
without the delay; both with the paper's estimator gains). Without any hold
the estimators lift off holding the ground reaction (xi_z2 = -11 m/s^2) and
the take-off's peak tilt is 24 deg instead of 19 (tests/test_outer_loop.py);
the nominal controller then crashes at 15.7 s (it flies with the hold). The
simulator's contact flag is the land detector here (the runner passes it);
other users of the controller leave ``landed`` False.
"""

from __future__ import annotations

import importlib
import math
from typing import Callable, Protocol

import numpy as np

from sim.frames import wrap_angle
from sim.params import ParamError, VehicleParams

from .allocation import Allocator, rotor_layout
from .differentiators import make_differentiator
from .estimators import SuperTwistingEstimator
from .gains import OuterLoopGains
from .types import ActuatorCommand, FlatReference, FrameMeasurement

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")


# A measured step (from timestamps in integer microseconds) differs from the
# nominal period only beyond this; a gap longer than _DT_MAX_S (a lost link)
# is integrated as _DT_MAX_S, not as one huge step.
_DT_RESOLUTION_S = 1e-6
_DT_MAX_S = 0.05

class OuterLoop(Protocol):
    """What the runner needs from any frame controller."""

    def reset(self) -> None: ...

    def step(self, meas: FrameMeasurement, ref: FlatReference, t_s: float) -> ActuatorCommand: ...

    def telemetry_names(self) -> tuple[str, ...]: ...

    def telemetry(self) -> np.ndarray: ...


def _telemetry_names() -> tuple[str, ...]:
    names: list[str] = []
    for prefix in ("e2", "xi1", "xi2", "model_acc"):
        names.extend(f"{prefix}_{c}" for c in CHANNELS)
    names += ["phi_d_rad", "theta_d_rad", "sin_phi_d", "sin_theta_d", "dsin_phi_d", "dsin_theta_d",
              "U1_demand_N", "U2_demand_N", "U3_demand_N", "U4_demand_N_m", "alloc_yaw_scale",
              "alloc_roll_pitch_scale", "sin_phi_d_raw", "sin_theta_d_raw", "ground_hold",
              "accel_max_phi_rad_s2", "accel_max_theta_rad_s2", "rate_limited_phi", "rate_limited_theta",
              "rate_limited_psi"]
    return tuple(names)


_TELEMETRY_NAMES = _telemetry_names()


class NominalController:
    """The cascade of the paper's section 3.1 (no estimators: xi_c2 = 0).

    ``step`` returns the same ActuatorCommand instance every call (its arrays
    are overwritten): copy what you keep.

    Telemetry (``telemetry_names()``): per channel c in x, y, z, phi, theta,
    psi: e2_c (velocity / body-rate error), xi1_c, xi2_c (zeros here),
    model_acc_c: the nominal model's acceleration of the allocated command
    over the coming period (world linear acceleration for x, y, z; body
    angular acceleration p', q', r' for phi, theta, psi), so that the true
    channel disturbance is delta_c = (true acceleration) - model_acc_c; then
    the tilt references and their sines (the tracked, governed ones), d/dt of
    the sines, the U demand before allocation, the allocation's yaw and
    roll/pitch scales, the sines demanded before the governor (``_raw``), the
    ground hold (0/1), the planned angular accelerations [rad/s^2] and which
    rate demands are limited (-1, 0, +1).
    """

    robust = False

    def __init__(self, nominal: VehicleParams, gains: OuterLoopGains | None = None,
                 rate_hz: float = 1000.0) -> None:
        if gains is None:
            gains = OuterLoopGains()
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ParamError("rate_hz", "a rate in Hz > 0", rate_hz)
        self.nominal = nominal
        self.gains = gains
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        a, mo = nominal.airframe, nominal.motor
        self._m, self._g, self._l = a.mass_kg, a.gravity_m_s2, a.arm_length_m
        self._I = (a.Ixx_kg_m2, a.Iyy_kg_m2, a.Izz_kg_m2)
        self._Ir = a.rotor_inertia_kg_m2
        self.allocator = Allocator.for_vehicle(nominal)
        self.n_rotors = self.allocator.n
        _, spins = rotor_layout(a.geometry, a.arm_length_m)
        self._spins = tuple(float(s) for s in spins)
        self._omega_max = mo.omega_max_rad_s
        self._inv_omega_max = 1.0 / mo.omega_max_rad_s
        self._U1_min = gains.min_thrust_fraction * self._m * self._g
        self._U1_max = self.n_rotors * a.kappa_b * mo.omega_max_rad_s ** 2
        self._s_max = math.sin(gains.max_tilt_rad)
        self._paper_tilt = gains.tilt_mapping == "paper"
        # Roll/pitch torque authority of the allocation at thrust U1 (thrust kept,
        # no motor below 0 or above omega_max): |U2| <= rho (min(U1, U1_full - U1)),
        # rho = min over motors of c_T,i / |c_R,i| (Minv columns); 1/sqrt(2) for quad X.
        rho_f = min(c[0] / abs(c[1]) for c in self.allocator._cols if abs(c[1]) > 1e-12 * abs(c[0]))
        rho_t = min(c[0] / abs(c[2]) for c in self.allocator._cols if abs(c[2]) > 1e-12 * abs(c[0]))
        ls = gains.large_signal
        eta = ls.attitude_accel_fraction
        self._auth = (eta * a.arm_length_m * rho_f / a.Ixx_kg_m2, eta * a.arm_length_m * rho_t / a.Iyy_kg_m2)
        self._shape = ls.shaping == "sqrt"
        self._rate_max = ls.max_rate_rad_s
        self._yaw_rate_max = ls.max_yaw_rate_rad_s
        self._clip_xy = ls.integrator_clip_xy_m
        self._governor = ls.governor_rate_rad_s > 0 and self._shape
        self._gov_rate = ls.governor_rate_rad_s
        self._gov_h0 = 1.0 / ls.governor_bandwidth_rad_s
        self._gov = [0.0] * 4  # (sin phi_d, its rate, sin theta_d, its rate)
        self._a_xy = ls.xy_accel_m_s2 if self._shape else math.inf
        self._lin_x, self._lin_y = self._a_xy / gains.x.k1 ** 2, self._a_xy / gains.y.k1 ** 2
        # Planned horizontal jerk J = c g sqrt(a_tilt sin(max_tilt)) (module docstring).
        self._j_fac = ls.xy_jerk_factor * self._g * math.sqrt(self._s_max)
        self._ground_hold = gains.ground_hold
        g = gains
        # (k1, k01, k2, k02) per channel as plain floats for the hot path.
        self._k = tuple((c.k1, c.k01, c.k2, c.k02) for c in (g.x, g.y, g.z, g.phi, g.theta, g.psi))
        d = g.differentiator
        self.differentiator = make_differentiator(d.kind, 2, self.dt, d.lipschitz_constant, d.bandwidth_rad_s,
                                                  d.filter_order)
        self._track_filtered = d.kind == "filtered"
        self._dt_used = self.dt  # the differentiator's current step
        self._t_prev: float | None = None
        self.cmd = ActuatorCommand.zeros(self.n_rotors, "speed_loop")
        self._tel: tuple[float, ...] = (0.0,) * len(_TELEMETRY_NAMES)
        self._tel_arr = np.zeros(len(_TELEMETRY_NAMES))
        self._I1 = [0.0] * 6  # integral of e_c1 per channel
        self._I2 = [0.0] * 6  # integral of e_c2 per channel
        self._hover_w = a.hover_rotor_speed_rad_s
        self._last_w = [self._hover_w] * self.n_rotors
        self._xi1 = [0.0] * 6
        self._xi2 = [0.0] * 6
        self.phi_d_rad = 0.0
        self.theta_d_rad = 0.0
        self.t_s = 0.0
        self.reset()

    # ------------------------------------------------------------------ API
    def reset(self) -> None:
        """Zero integrators, estimators and differentiator; forget the last command."""
        for i in range(6):
            self._I1[i] = self._I2[i] = self._xi1[i] = self._xi2[i] = 0.0
        self.differentiator.reset()
        for i in range(4):
            self._gov[i] = 0.0
        self._last_w = [self._hover_w] * self.n_rotors
        self._tel = (0.0,) * len(_TELEMETRY_NAMES)
        self.phi_d_rad = self.theta_d_rad = 0.0
        self._t_prev = None

    def telemetry_names(self) -> tuple[str, ...]:
        return _TELEMETRY_NAMES

    def telemetry(self) -> np.ndarray:
        """Values of ``telemetry_names()`` at the last step (array reused between calls)."""
        self._tel_arr[:] = self._tel
        return self._tel_arr

    # Estimator hooks (no-ops for the nominal controller). hold: on the ground,
    # keep xi_2 and restart xi_1 at the measured e_2 (no correction, no prediction).
    def _correct_position(self, e2x: float, e2y: float, e2z: float, hold: bool) -> None:
        pass

    def _correct_attitude(self, e2p: float, e2t: float, e2s: float, hold: bool) -> None:
        pass

    def _predict(self, f: tuple[float, ...], dt: float) -> None:
        pass

    def step(self, meas: FrameMeasurement, ref: FlatReference, t_s: float) -> ActuatorCommand:
        """One controller tick: measurement and reference at t_s -> actuator command.

        The step is the interval since the previous call's t_s (the
        measurement's own timestamps: over MAVLink the autopilot's message
        cadence, e.g. PX4's 125 Hz ODOMETRY, not the rate asked for), and
        1/rate_hz when that interval is within the 1 us timestamp resolution
        of it, on the first call and after reset(). Measured cost per call
        (timeit, allocation unsaturated, shared 2-core machine under load ~3):
        nominal ~52 us, robust ~60 us, against ~45 / ~53 us for the paper's
        law alone in the same session (the large-signal additions and the
        ground hold: +13 %, no numpy on the path). The lead measured ~40 us
        for the robust law on an idle machine.
        """
        dt = self.dt
        tp = self._t_prev
        if tp is not None:
            dm = t_s - tp
            if dm > 0.0 and abs(dm - dt) > _DT_RESOLUTION_S:
                dt = dm if dm < _DT_MAX_S else _DT_MAX_S
        self._t_prev = t_s
        if dt != self._dt_used:
            self.differentiator.set_dt(dt)
            self._dt_used = dt
        self.t_s = t_s
        landed = meas.landed and self._ground_hold
        m, grav, l = self._m, self._g, self._l
        Ixx, Iyy, Izz = self._I
        I1, I2, xi2 = self._I1, self._I2, self._xi2
        (kx1, kx01, kx2, kx02), (ky1, ky01, ky2, ky02), (kz1, kz01, kz2, kz02), \
            (kf1, kf01, kf2, kf02), (kt1, kt01, kt2, kt02), (ks1, ks01, ks2, ks02) = self._k

        px, py, pz = meas.position_m.tolist()
        vx, vy, vz = meas.velocity_m_s.tolist()
        phi, theta, psi = meas.euler_rad.tolist()
        p, q, r = meas.body_rates_rad_s.tolist()
        if meas.aero_force_N is not None:
            Fx, Fy, Fz = meas.aero_force_N.tolist()
        else:
            Fx = Fy = Fz = 0.0
        if meas.aero_torque_N_m is not None:
            Tf, Tt, Ts = meas.aero_torque_N_m.tolist()
        else:
            Tf = Tt = Ts = 0.0
        w_meas = meas.rotor_speed_rad_s
        w_rot = w_meas.tolist() if w_meas is not None else self._last_w
        h_r = 0.0
        for s_i, w_i in zip(self._spins, w_rot):
            h_r += s_i * w_i
        h_r *= self._Ir  # rotor angular momentum about body z [N m s]

        rx, ry, rz = ref.position_m.tolist()
        rvx, rvy, rvz = ref.velocity_m_s.tolist()
        rax, ray, raz = ref.acceleration_m_s2.tolist()

        # --- position channels (section 5) --------------------------------
        ex1, ey1, ez1 = px - rx, py - ry, pz - rz
        # The horizontal position integrators see the error clipped to
        # +-integrator_clip_xy_m (anti-windup, module docstring).
        cxy = self._clip_xy
        # Square-root shaping beyond the linear region |e| <= e_lin (_shape);
        # the common linear case is inlined (hot path).
        lx, ly = self._lin_x, self._lin_y
        if -lx <= ex1 <= lx:
            gx, dgx, exi = kx1 * ex1, kx1, ex1
        else:
            gx, dgx, exi = _shape(ex1, kx1, self._a_xy)
        if -ly <= ey1 <= ly:
            gy, dgy, eyi = ky1 * ey1, ky1, ey1
        else:
            gy, dgy, eyi = _shape(ey1, ky1, self._a_xy)
        exi = cxy if exi > cxy else (-cxy if exi < -cxy else exi)
        eyi = cxy if eyi > cxy else (-cxy if eyi < -cxy else eyi)
        ex2 = vx - (rvx - gx - kx01 * I1[0])
        ey2 = vy - (rvy - gy - ky01 * I1[1])
        ez2 = vz - (rvz - kz1 * ez1 - kz01 * I1[2])
        dx2d = rax - dgx * (vx - rvx) - kx01 * exi
        dy2d = ray - dgy * (vy - rvy) - ky01 * eyi
        dz2d = raz - kz1 * (vz - rvz) - kz01 * ez1
        self._correct_position(ex2, ey2, ez2, landed)
        nuz = dz2d - kz2 * ez2 - kz02 * I2[2] - xi2[2]

        sf, cf = math.sin(phi), math.cos(phi)
        st, ct = math.sin(theta), math.cos(theta)
        ss, cs = math.sin(psi), math.cos(psi)

        # --- thrust --------------------------------------------------------
        ctcf = ct * cf
        if ctcf < 0.3:  # beyond ~72 deg tilt the division would explode
            ctcf = 0.3
        U1 = m * (nuz + grav - Fz / m) / ctcf
        z_sat = 0
        if U1 < self._U1_min:
            U1, z_sat = self._U1_min, -1
        elif U1 > self._U1_max:
            U1, z_sat = self._U1_max, 1

        # Planned roll/pitch angular accelerations at this thrust: the nominal
        # model's torque authority, a fraction attitude_accel_fraction of it.
        # The horizontal jerk the velocity loop plans with follows from them.
        if self._shape:
            U1_full = self._U1_max
            u_auth = U1 if U1 < U1_full - U1 else U1_full - U1
            if u_auth < self._U1_min:
                u_auth = self._U1_min
            af, at = self._auth[0] * u_auth, self._auth[1] * u_auth
            jxy = self._j_fac * math.sqrt(af if af < at else at)
        else:
            af = at = jxy = math.inf

        lx, ly = jxy / (kx2 * kx2), jxy / (ky2 * ky2)
        if -lx <= ex2 <= lx:
            hx, ex2i = kx2 * ex2, ex2
        else:
            hx, _, ex2i = _shape(ex2, kx2, jxy)
        if -ly <= ey2 <= ly:
            hy, ey2i = ky2 * ey2, ey2
        else:
            hy, _, ey2i = _shape(ey2, ky2, jxy)
        nux = dx2d - hx - kx02 * I2[0] - xi2[0]
        nuy = dy2d - hy - ky02 * I2[1] - xi2[1]

        # --- tilt references through their sines ---------------------------
        if landed and self._governor:
            # On the ground the frame is held level: a tilt demand cannot be met
            # and would only wind up the attitude loop (module docstring, ground hold).
            # Only with the governor, which turns the step back to the demand at
            # lift-off into a feasible ramp; without it the demand stays continuous.
            s_td = s_fd = 0.0
        elif self._paper_tilt:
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
        smax = self._s_max
        x_sat = y_sat = 0
        # sin(theta_d) grows with nu_x (cos psi > 0), sin(phi_d) falls with nu_y.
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

        if self._governor:
            # Reference governor (Han's tracking differentiator): the attitude
            # loop tracks its output, whose rate and acceleration are its own
            # states, |d/dt sin k_d| <= governor rate, |d2/dt2| <= the planned
            # acceleration (module docstring). It replaces the differentiator.
            gs = self._gov
            if landed:
                gs[0] = gs[1] = gs[2] = gs[3] = 0.0
            h, h0, rg = dt, self._gov_h0, self._gov_rate
            x1, x2 = gs[0], gs[1]
            v2 = x2 + h * _fhan(x1 - s_fd, x2, af, h0)
            v2 = rg if v2 > rg else (-rg if v2 < -rg else v2)
            gs[0], gs[1] = x1 + h * x2, v2
            s_fd, ds_fd, dds_fd = x1, x2, (v2 - x2) / h
            x1, x2 = gs[2], gs[3]
            v2 = x2 + h * _fhan(x1 - s_td, x2, at, h0)
            v2 = rg if v2 > rg else (-rg if v2 < -rg else v2)
            gs[2], gs[3] = x1 + h * x2, v2
            s_td, ds_td, dds_td = x1, x2, (v2 - x2) / h
        else:
            # No governor: the differentiator keeps running on the ground too, so
            # the tracked tilt references have no step at lift-off (ground hold).
            diff = self.differentiator
            diff.step((s_fd, s_td))
            if self._track_filtered:
                # Command filter: track the filter's output, whose derivatives are exact.
                s_fd, s_td = diff.z0[0], diff.z0[1]
            ds_fd, ds_td = diff.z1[0], diff.z1[1]
            dds_fd, dds_td = diff.z2[0], diff.z2[1]

        # --- attitude: roll, pitch on sines, yaw on the angle ------------------
        # k_2,d = (d/dt sin k_d - S(e_k1) - k_0,k1 I_ek1) / cos k_1, limited to
        # +-max_rate; S is k_k1 e near 0 and the square-root (time-optimal) law
        # beyond e_lin = a / k_k1^2, a = the planned angular acceleration at this
        # thrust (module docstring, readings).
        rmax = self._rate_max

        ef1 = sf - s_fd
        lf = af / (kf1 * kf1)
        if -lf <= ef1 <= lf:
            gf, dgf, eif = kf1 * ef1, kf1, ef1
        else:
            gf, dgf, eif = _shape(ef1, kf1, af)
        f2d = (ds_fd - gf - kf01 * I1[3]) / cf
        rl_f = 0
        if f2d > rmax:
            f2d, rl_f = rmax, 1
        elif f2d < -rmax:
            f2d, rl_f = -rmax, -1
        ef2 = p - f2d
        # d/dt of the (limited) rate demand by the chain rule; 0 while limited.
        df2d = 0.0 if rl_f else (dds_fd - dgf * (cf * p - ds_fd) - kf01 * eif) / cf + f2d * (sf / cf) * p

        et1 = st - s_td
        lt = at / (kt1 * kt1)
        if -lt <= et1 <= lt:
            gt, dgt, eit = kt1 * et1, kt1, et1
        else:
            gt, dgt, eit = _shape(et1, kt1, at)
        t2d = (ds_td - gt - kt01 * I1[4]) / ct
        rl_t = 0
        if t2d > rmax:
            t2d, rl_t = rmax, 1
        elif t2d < -rmax:
            t2d, rl_t = -rmax, -1
        et2 = q - t2d
        dt2d = 0.0 if rl_t else (dds_td - dgt * (ct * q - ds_td) - kt01 * eit) / ct + t2d * (st / ct) * q

        if landed:  # hold the heading the vehicle rests at
            es1, ryr, rya = 0.0, 0.0, 0.0
        else:
            es1 = wrap_angle(psi - ref.yaw_rad)
            ryr, rya = ref.yaw_rate_rad_s, ref.yaw_acceleration_rad_s2
        s2d = ryr - ks1 * es1 - ks01 * I1[5]
        rl_s = 0
        ymax = self._yaw_rate_max
        if s2d > ymax:
            s2d, rl_s = ymax, 1
        elif s2d < -ymax:
            s2d, rl_s = -ymax, -1
        es2 = r - s2d
        ds2d = 0.0 if rl_s else rya - ks1 * (r - ryr) - ks01 * es1

        self._correct_attitude(ef2, et2, es2, landed)

        # --- torques (section 5; gyroscopic term as in the plant) --------------
        U2 = (Ixx / l) * (df2d - (Iyy - Izz) * q * r / Ixx + q * h_r / Ixx - Tf / Ixx
                          - kf2 * ef2 - kf02 * I2[3] - xi2[3])
        U3 = (Iyy / l) * (dt2d - (Izz - Ixx) * p * r / Iyy - p * h_r / Iyy - Tt / Iyy
                          - kt2 * et2 - kt02 * I2[4] - xi2[4])
        U4 = Izz * (ds2d - (Ixx - Iyy) * p * q / Izz - Ts / Izz - ks2 * es2 - ks02 * I2[5] - xi2[5])

        # --- allocation ---------------------------------------------------
        alloc = self.allocator
        alloc.allocate_scalars(U1, U2, U3, U4)
        w = alloc._w
        Ua1, Ua2, Ua3, Ua4 = alloc._U
        cmd = self.cmd
        cmd.U[:] = alloc._U
        cmd.rotor_speed_ref_rad_s[:] = w
        cmd.saturated[:] = alloc._sat
        inv = self._inv_omega_max
        cmd.u[:] = [wi * inv for wi in w]
        self._last_w = w  # the allocator's list: the rotor speeds when none are measured

        # --- model accelerations of the allocated command ----------------------
        a1 = Ua1 / m
        acc_x = (ss * sf + cs * st * cf) * a1 + Fx / m
        acc_y = (-cs * sf + ss * st * cf) * a1 + Fy / m
        acc_z = -grav + ct * cf * a1 + Fz / m
        acc_p = ((Iyy - Izz) * q * r - q * h_r + l * Ua2 + Tf) / Ixx
        acc_q = ((Izz - Ixx) * p * r + p * h_r + l * Ua3 + Tt) / Iyy
        acc_r = ((Ixx - Iyy) * p * q + Ua4 + Ts) / Izz
        if not landed:
            self._predict((acc_x - dx2d, acc_y - dy2d, acc_z - dz2d, acc_p - df2d, acc_q - dt2d, acc_r - ds2d),
                          dt)

        # --- telemetry (kept as a tuple; telemetry() turns it into the array) ---
        self.phi_d_rad = math.asin(s_fd)
        self.theta_d_rad = math.asin(s_td)
        info = alloc.info
        self._tel = (ex2, ey2, ez2, ef2, et2, es2, *self._xi1, *xi2,
                     acc_x, acc_y, acc_z, acc_p, acc_q, acc_r,
                     self.phi_d_rad, self.theta_d_rad, s_fd, s_td, ds_fd, ds_td, U1, U2, U3, U4,
                     info.yaw_scale, info.roll_pitch_scale, s_fd_raw, s_td_raw, 1.0 if landed else 0.0, af, at,
                     float(rl_f), float(rl_t), float(rl_s))
        if landed:
            return cmd  # ground hold: every integrator and estimator keeps its value

        # --- integrators (explicit Euler, conditional under saturation) ---------
        # A clamped channel integrates only errors that pull it out of the clamp
        # (a positive e2 lowers nu, so it unwinds a high clamp).
        if not (x_sat * exi < 0.0):
            I1[0] += dt * exi
        if not (y_sat * eyi < 0.0):
            I1[1] += dt * eyi
        I1[2] += dt * ez1
        if not (x_sat * ex2i < 0.0):
            I2[0] += dt * ex2i
        if not (y_sat * ey2i < 0.0):
            I2[1] += dt * ey2i
        if not (z_sat * ez2 < 0.0):
            I2[2] += dt * ez2
        # Torque saturation (the allocation scaled roll/pitch or yaw down): a
        # growing I_e1 or I_e2 lowers its U, so hold it when the error would
        # push the demand further into the limit (error * U < 0).
        # The angle integrators see the error clipped to the linear region of S
        # and hold while their rate demand is limited in the direction they push
        # (a growing I_ek1 lowers k_2,d).
        rp_free = info.roll_pitch_scale >= 1.0
        if (rp_free or eif * U2 >= 0.0) and not (rl_f * eif < 0.0):
            I1[3] += dt * eif
        if rp_free or ef2 * U2 >= 0.0:
            I2[3] += dt * ef2
        if (rp_free or eit * U3 >= 0.0) and not (rl_t * eit < 0.0):
            I1[4] += dt * eit
        if rp_free or et2 * U3 >= 0.0:
            I2[4] += dt * et2
        y_free = info.yaw_scale >= 1.0
        if (y_free or es1 * U4 >= 0.0) and not (rl_s * es1 < 0.0):
            I1[5] += dt * es1
        if y_free or es2 * U4 >= 0.0:
            I2[5] += dt * es2
        return cmd


class RobustController(NominalController):
    """The robust cascade of Theorem 1: the nominal law plus six super-twisting estimators.

    xi_c2 estimates delta_c (parameter variations and unmodelled disturbance
    in e_c2' = f_c + delta_c) and is subtracted in nu_j and in U2..U4.
    """

    robust = True

    def __init__(self, nominal: VehicleParams, gains: OuterLoopGains | None = None,
                 rate_hz: float = 1000.0) -> None:
        if gains is None:
            gains = OuterLoopGains()
        e = gains.estimators
        self.est_position = SuperTwistingEstimator(
            [e.x.lambda1, e.y.lambda1, e.z.lambda1], [e.x.lambda2, e.y.lambda2, e.z.lambda2])
        self.est_attitude = SuperTwistingEstimator(
            [e.phi.lambda1, e.theta.lambda1, e.psi.lambda1], [e.phi.lambda2, e.theta.lambda2, e.psi.lambda2])
        super().__init__(nominal, gains, rate_hz)

    def reset(self) -> None:
        self.est_position.reset()
        self.est_attitude.reset()
        super().reset()

    def _correct_position(self, e2x: float, e2y: float, e2z: float, hold: bool) -> None:
        est = self.est_position
        if hold:
            _hold(est, (e2x, e2y, e2z))
        else:
            est.update((e2x, e2y, e2z))
        self._xi1[0:3] = est._xi1
        self._xi2[0:3] = est._xi2

    def _correct_attitude(self, e2p: float, e2t: float, e2s: float, hold: bool) -> None:
        est = self.est_attitude
        if hold:
            _hold(est, (e2p, e2t, e2s))
        else:
            est.update((e2p, e2t, e2s))
        self._xi1[3:6] = est._xi1
        self._xi2[3:6] = est._xi2

    def _predict(self, f: tuple[float, ...], dt: float) -> None:
        self.est_position.predict(f[0:3], dt)
        self.est_attitude.predict(f[3:6], dt)


def _shape(e: float, k: float, a: float) -> tuple[float, float, float]:
    """Square-root ("time-optimal") shaping of a proportional law k e.

    Returns (S(e), dS/de, e clipped to the linear region). S(e) = k e for
    |e| <= e_lin = a / k^2 and sign(e) sqrt(2 a (|e| - e_lin / 2)) beyond
    (continuous with its slope at e_lin): driving e to 0 along S then needs
    a rate of change of S of at most a. a = inf gives the linear law.
    """
    lin = a / (k * k)
    if e > lin:
        g = math.sqrt(2.0 * a * (e - 0.5 * lin))
        return g, a / g, lin
    if e < -lin:
        g = math.sqrt(2.0 * a * (-e - 0.5 * lin))
        return -g, a / g, -lin
    return k * e, k, e


def _fhan(x1: float, x2: float, r: float, h: float) -> float:
    """Han's time-optimal synthesis function fhan(x1, x2, r, h) (J. Han, "From PID to active
    disturbance rejection control", IEEE Trans. Ind. Electron. 56(3), 2009).

    The acceleration in [-r, r] that brings the double integrator (x1 error,
    x2 rate) sampled at h to the origin fastest without overshoot.
    """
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


def _hold(est: SuperTwistingEstimator, e2: tuple[float, float, float]) -> None:
    """Ground hold of an estimator: xi_2 kept, xi_1 = e_2, nothing pending.

    The estimator is left as after reset() but with its xi_2: the first update
    after lift-off starts xi_1 at the e_2 measured then (a bumpless restart).
    (estimators.SuperTwistingEstimator has no public hold; its state is set here.)
    """
    est._xi1[:] = e2
    est._sigma[:] = (0.0,) * est.n
    est._h = 0.0
    est._started = False


# ---------------------------------------------------------------- registry
OuterLoopFactory = Callable[..., OuterLoop]
_REGISTRY: dict[str, OuterLoopFactory] = {"nominal": NominalController, "robust": RobustController}
# Controllers living in their own module, imported on first use (hook for
# controllers/px4_pid.py): that module calls register_outer_loop("px4_pid",
# factory) at import, factory(nominal, gains, rate_hz) -> OuterLoop.
_LAZY: dict[str, str] = {"px4_pid": "controllers.px4_pid"}


def register_outer_loop(name: str, factory: OuterLoopFactory) -> None:
    """Make ``make_outer_loop(name, ...)`` build ``factory(nominal, gains, rate_hz)``."""
    _REGISTRY[name] = factory


def outer_loop_names() -> tuple[str, ...]:
    return tuple(sorted(set(_REGISTRY) | set(_LAZY)))


def make_outer_loop(name: str, nominal: VehicleParams, gains: object | None = None,
                    rate_hz: float = 1000.0) -> OuterLoop:
    """A frame controller by name: "nominal" | "robust" | "px4_pid" (when controllers/px4_pid.py exists)."""
    if name not in _REGISTRY and name in _LAZY:
        importlib.import_module(_LAZY[name])
    factory = _REGISTRY.get(name)
    if factory is None:
        raise ParamError("name", f"one of {', '.join(outer_loop_names())}", name)
    return factory(nominal, gains, rate_hz)
