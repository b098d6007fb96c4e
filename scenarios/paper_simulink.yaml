# The paper's Section 5.2 run (its Simulink simulation), as exactly as the paper
# states it; every value the paper does not give is marked "not in the paper"
# with the reason for the value chosen. Equations and readings:
# ../shared/equations.md beside the repository (cited as "eq.md N"). Units are SI; names carry them.
#
# The other scenarios extend this file and change only what differs.

name: paper_simulink
description: >-
  Paper Section 5.2: from rest on the ground at the origin, step to (1, 1, 1) m,
  yaw 0, under the paper's wind gust (V_w0 = 20 km/h, beta_0 = 7 pi/4,
  omega_w = 0.1 rad/s) with the true plant perturbed (m, Ixx, Iyy, Izz, K_m,
  B_m, J_m x1.05, L x1.10); robust controller and robust ESC loop.
duration_s: 20.0  # not in the paper (its figures span ~20 s); long enough to settle after the ~3 s shaped step
seed: 0  # the run's single seed: wind noise (and sensor noise) streams are derived from it

# The nominal model, which the controllers know (paper Section 5 / eq.md 8).
vehicle:
  airframe:
    mass_kg: 1.3
    arm_length_m: 0.175
    thrust_coefficient: 0.0048  # C_tau; kappa_b = C_tau rho D^4
    drag_coefficient: 0.0002351  # C_D; kappa_tau = C_D rho D^5 (reading: the paper's "A" is unstated, eq.md 8)
    air_density_kg_m3: 1.225
    rotor_diameter_m: 0.24
    Ixx_kg_m2: 0.081
    Iyy_kg_m2: 0.081
    Izz_kg_m2: 0.142
    rotor_inertia_kg_m2: 4.9e-6  # I_r: not in the paper; reading I_r = J_m (eq.md 8)
    gravity_m_s2: 9.81
    geometry: quad_x  # PX4 quad X motor order (eq.md 1)
  motor:
    K_b_V_s_rad: 0.01038
    K_m_N_m_A: 0.04
    R_ohm: 0.2
    B_m_N_m_s_rad: 0.0002
    J_m_kg_m2: 4.9e-6
    L_H: 0.7e-3
    current_limit_A: 30.0  # not in the paper: an ordinary 30 A ESC; hover draws 3.0 A a motor
    omega_max_rad_s: 850.0  # not in the paper: full-scale speed for u = 1, below the ~895 rad/s no-load speed at 11.1 V
  battery:
    voltage_V: 11.1  # not in the paper: a 3S LiPo (eq.md 3); hover needs 4.9 V, well under full throttle
    internal_resistance_ohm: 0.0  # not in the paper: an ideal source, as the paper's V enters eq. 4 directly

# Drag of the airframe (paper 5.1). The paper gives none of these values:
# they are the sim.wind.AeroParams defaults (F450-class frame; reasons there).
aero:
  area_x_m2: 0.05  # A_x, frontal area
  area_y_m2: 0.05  # A_y, side area (X frame: symmetric)
  drag_coefficient: 1.0  # C_d, a bluff body
  lever_x_m: 0.01  # l_cx: a small asymmetry, which gives the paper's non-zero T_psi
  lever_y_m: 0.01  # l_cy
  lever_z_m: 0.03  # l_cz: centre of pressure 3 cm below the centre of mass (battery and gear)
  air_density_kg_m3: 1.225

# True plant = nominal x factors (paper 5.2). The paper prints "J_m = 1.05 K_m",
# read as J_m x 1.05 like every other factor (a typo: J_m and K_m differ in units).
variations:
  m: 1.05
  Ixx: 1.05
  Iyy: 1.05
  Izz: 1.05
  K_m: 1.05
  B_m: 1.05
  J_m: 1.05
  L: 1.10
  K_b: 1.0
  R: 1.0
  C_tau: 1.0
  C_D: 1.0

rates:
  esc_hz: 8000.0  # the ESC law and the motor electrics (L/R = 3.5 ms: 28 steps per time constant)
  physics_hz: 1000.0  # rigid body; not in the paper (Simulink's solver step is unstated)
  controller_hz: 1000.0  # outer loop at 1 kHz; not in the paper

# ground, sensors: defaults (sim.config.GroundConfig, sim.sensors.SensorConfig).
# The controller reads the true state (controller.state_source: truth), as the
# paper's Simulink model does; sensors only feed the log and the MAVLink bridge.

esc:
  mode: speed_loop  # the paper's cascade: the frame controller commands rotor speeds, the ESC runs section 3.2
  law: robust  # Theorem 2's speed/current loop with super-twisting estimators
  idle_fraction: 0.0

# The ESC firmware's gains (eq.md 7). Paper: k_omega = 30, k_i = 1,
# lambda_omega1 = 10, lambda_omega2 = 5, lambda_i1 = 10, lambda_i2 = 15, no k0.
motor_loop:
  k_omega: 30.0  # paper
  k0_omega: 200.0  # not in the paper: s^2 + 30 s + 200 has roots -10, -20 (real, Hurwitz)
  k_i: 1000.0  # printed k_i = 1 gives a 1 s current time constant (eq.md 9): here it flies (2.0 mm final, but 315 mm RMS to the shaped reference, 0.35 A RMS current-tracking error after the first second; scenarios/paper_simulink_printed_ki.yaml); 1000 puts the current loop well above the speed loop
  k0_i: 10.0  # not in the paper (eq.md 9): s^2 + 1000 s + 10, Hurwitz, removes a constant current offset
  # Super-twisting gains: the paper's printed values. They are slow and the
  # estimators of the paper's Figs. 13-14 do not converge with them: lambda_omega2
  # = 5 rad/s^3 lets xi_omega2 move 5 rad/s^2 per second, so it ramps to 100 by
  # t = 20 s while delta_omega is 381 +- 24 rad/s^2 (the 5 % variations at hover),
  # and xi_i2 stays near 0 while delta_i (zero-mean, std ~10 A/s) moves at the
  # millisecond scale. The speed PI does the rejecting; the run still lands within
  # 0.1 mm. scenarios/paper_simulink_tuned_esc.yaml flies controllers.motor_loop's
  # tuned defaults (450, 1.0e+5, 200, 2.0e+4; reasons there), with which xi_omega2
  # follows delta_omega within ~10 rad/s^2 RMS (docs/replication.md, "Figs. 13-14");
  # strong_wind.yaml uses them beyond the paper's 5 %.
  lambda_omega1: 10.0  # paper
  lambda_omega2: 5.0  # paper
  lambda_i1: 10.0  # paper
  lambda_i2: 15.0  # paper
  reference_filter_rad_s: 300.0  # not in the paper: prefilter giving omega_ref and its derivatives (motor_loop docs)

# Paper 5.1 / eq.md 4.
wind:
  model: paper_gust
  speed_kmh: 20.0  # V_w0 = 20 km/h
  direction_rad: 5.497787143782138  # beta_0 = 7 pi / 4; the paper adds Delta beta_0 = 0.2 beta_0, so the gust blows at 1.2 * 7pi/4 = 18 deg (towards +x, +y), as printed
  omega_w_rad_s: 0.1  # omega_w
  delta_fraction: 0.1  # Delta V_w = 0.1 V_w0
  beta_fraction: 0.2  # Delta beta_0 = 0.2 beta_0
  noise_amplitude_m_s: 0.025  # 0.025 N, N uniform; the paper does not give N's range: reading U[-1, 1]
  noise_hold_us: 0  # not in the paper: a fresh N every physics step (a white-noise block at the solver step)

initial:  # paper 5.2: everything at rest at the origin, currents i(0) = 0
  position_m: [0.0, 0.0, 0.0]
  velocity_m_s: [0.0, 0.0, 0.0]
  euler_rad: [0.0, 0.0, 0.0]
  body_rates_rad_s: [0.0, 0.0, 0.0]
  rotor_speed_rad_s: 0.0  # resting on the ground, motors stopped (so i(0) = 0)

# Paper 5.2: x_ref = y_ref = z_ref = 1 m (yaw 0). A raw step violates
# Assumption 2 (bounded reference derivatives), so it goes through the smooth
# filter w^3 / (s + w)^3 (eq.md 9); w is not in the paper.
reference:
  type: step
  start_m: [0.0, 0.0, 0.0]
  target_m: [1.0, 1.0, 1.0]
  yaw_rad: 0.0
  start_yaw_rad: 0.0
  t0_s: 0.0
  bandwidth_rad_s: 2.0  # ~3 s to 95 %; peak 0.54 m/s and 0.9 m/s^2 per metre: well inside the tilt limit

controller:
  name: robust
  # Paper's assumption: the aerodynamic forces are measured (pitot tubes) and used
  # by the law. Its noise (the gust's 0.025 N term, fresh every millisecond) reaches
  # the rotor-speed commands: omega - omega_ref RMS 14 rad/s here, 0.16 rad/s without
  # the measurement. It is not what keeps the nominal controller flying: without it
  # the nominal run ends 9.9 mm off (20.8 mm RMS) instead of 1.9 mm (docs/replication.md).
  wind_measured: true
  state_source: truth
  outer:
    # Position channels (eq.md 5): k1, k2 are the paper's; the paper gives no
    # integral gains k01, k02 here. It prints undefined "k_d,x2 = k_d,y2 = 0.5",
    # read as k_0,x2 = k_0,y2 = 0.5; k01 = 0.5 chosen the same. Every factor
    # s^2 + k s + k0 is then Hurwitz with slow, real integral roots
    # (s^2 + 2 s + 0.5: -0.29, -1.71; s^2 + 5 s + 0.5: -0.10, -4.90), so they
    # only remove offsets and leave the paper's proportional response.
    x: {k1: 2.0, k01: 0.5, k2: 5.0, k02: 0.5}
    y: {k1: 2.0, k01: 0.5, k2: 5.0, k02: 0.5}
    z: {k1: 2.0, k01: 0.5, k2: 11.0, k02: 0.5}  # k01, k02 chosen as x/y (s^2 + 11 s + 0.5: -0.05, -10.95)
    # Attitude: all four gains are the paper's.
    phi: {k1: 35.0, k01: 25.0, k2: 60.0, k02: 25.0}
    theta: {k1: 35.0, k01: 25.0, k2: 60.0, k02: 25.0}
    # Yaw: paper k_psi1 = 5, k_psi2 = 5, k_0,psi2 = 0.5; its undefined
    # "k_d,psi1 = 0.5" is read as the missing k_0,psi1.
    psi: {k1: 5.0, k01: 0.5, k2: 5.0, k02: 0.5}
    estimators:  # super-twisting lambda1, lambda2 per channel: all the paper's (Theorem 1)
      x: {lambda1: 9.0, lambda2: 2.0}
      y: {lambda1: 9.0, lambda2: 2.0}
      z: {lambda1: 15.0, lambda2: 2.0}
      phi: {lambda1: 10.0, lambda2: 1.0}
      theta: {lambda1: 10.0, lambda2: 1.0}
      psi: {lambda1: 5.0, lambda2: 1.0}
    # d/dt sin(k_d) is not measured and the paper does not say how it is
    # obtained. Here they come from the tilt-reference governor (controller.outer.large_signal,
    # controllers/gains.py LargeSignalGains: a rate- and acceleration-limited tracking
    # differentiator whose own states are the derivatives); this differentiator setting is
    # used only with the governor off. Levant on the raw sin(k_d) amplified the xi_2
    # chatter into rotor-speed swings of ~150 rad/s std (controllers/gains.py).
    differentiator: {kind: levant, lipschitz_constant: 200.0, bandwidth_rad_s: 150.0}
    max_tilt_rad: 0.6  # not in the paper: saturates |sin k_d| with margin (eq.md 5); this run needs < 10 deg
    min_thrust_fraction: 0.1  # not in the paper: keeps U1 > 0 (eq.md 5)
    tilt_mapping: paper  # the paper's sin(theta_d), sin(phi_d) formulas (valid here: yaw stays near 0)

# The paper reports figures only (eq.md 8). Expectations within ~2-3x of what
# this run measures, so that a regression fails CI (docs/replication.md; the
# nominal and px4_pid controllers fail them, as they should). Measured, robust,
# seed 0: in process final 0.052 mm, RMS 2.19 mm, peak tilt 7.2 deg; through
# the mock (`make run`) 0.084 mm, 2.20 mm, 5.9 deg. The errors are to the
# shaped reference; to the raw 1 m step the RMS is 394 mm (the shaping's own
# ~3.8 s rise: summary.json rms_position_error_raw_m) and the vehicle settles
# 28 ms after its reference (settling_lag_s). Files that extend this one
# inherit the RMS and tilt bounds unless they set their own (step_no_wind
# measures 2.8 mm and 10.0 deg, waypoints_square 1.9 mm and 4.3 deg).
expect:
  final_position_error_m: {max: 0.00015}
  rms_position_error_m: {max: 0.005}
  peak_tilt_deg: {max: 14.0}
  crashed: {equals: false}
