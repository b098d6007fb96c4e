# The harder case for comparisons: the Section 5.2 step under a stronger,
# turbulent wind and +-20 % parameter errors (four times the paper's 5 %).
extends: paper_simulink.yaml

name: strong_wind
description: >-
  Step to (1, 1, 1) m under a 35 km/h mean wind with Dryden turbulence and
  +-20 % errors in the mass, inertias and motor/propeller parameters.

wind:
  model: dryden
  speed_kmh: 35.0  # mean at 6 m (a "fresh breeze", Beaufort 5); drag ~2.9 N, ~11 deg of tilt
  direction_rad: 5.497787143782138  # 7 pi / 4, the paper's direction
  w20_m_s: null  # turbulence intensity from the mean wind (MIL-F-8785C low altitude, sim.wind.Dryden)
  turbulence_altitude_m: 6.0  # scale lengths evaluated at 6 m (the model's lower end); the flight is at 1 m
  airspeed_m_s: null  # frozen turbulence advected at the mean wind speed
  vertical_turbulence: true  # beyond the paper's Assumption 4 (x/y only): this case is meant to be harder

# Every parameter the plant has off by 20 % (four times the paper's 5 %), the
# directions mixed as a random draw would give them, with the two that matter
# most for a hover kept adverse: 20 % heavier and 20 % less thrust per rotor
# speed squared. Hover then needs ~495 rad/s (the model expects 404); the
# motors (K_b, R 0.8) still reach well over 850 rad/s at 11.1 V, so the
# vehicle keeps a thrust-to-weight ratio of ~2.9 at omega_max = 850.
variations:
  m: 1.20
  Ixx: 1.20
  Iyy: 0.80
  Izz: 1.20
  K_m: 0.80
  K_b: 0.80
  B_m: 1.20
  J_m: 1.20
  L: 1.20
  R: 0.80
  C_tau: 0.80
  C_D: 1.20

# +-20 % is four times what the paper's printed ESC estimator gains were shown
# with: use controllers.motor_loop's tuned super-twisting gains (reasons there).
motor_loop:
  lambda_omega1: 450.0
  lambda_omega2: 1.0e+5
  lambda_i1: 200.0
  lambda_i2: 2.0e+4

# The frame controller: the paper's gains (paper_simulink.yaml) except the
# position estimators' lambda2. Theorem 1 needs lambda2 > 3 D + 2 D^2 / lambda1^2,
# D >= |d delta / dt|. D measured from the logged true delta_c (runner) over
# 3-20 s, as the 99th percentile of |d/dt| of its 50 ms moving average (what a
# position loop of ~5 rad/s can use; the 1 ms differences are rotor ripple),
# seed 0, with the paper's gains: D_x = 3.5, D_y = 3.4, D_z = 24 m/s^3, so the
# paper's lambda2 = 2 slews (xi_2 ramps at 2 m/s^3 and lags delta by 0.28 m/s^2
# RMS in z). Chosen lambda2_x,y = 12 > 3 (3.5) + 2 (3.5)^2 / 9^2 = 10.8 and
# lambda2_z = 80 > 3 (24) + 2 (24)^2 / 15^2 = 77. Not a proof: delta here is
# mostly the thrust-coefficient and mass errors times the control itself
# (delta_z ~ (0.8 / 1.2 - 1) U1 / m), so it moves faster when the estimate
# does; measured again with these gains D_x,y,z = 6.8, 5.8, 50 m/s^3, and
# larger lambda2 (25, 25, 200) moved it further (9.3, 8.2, 67) without a better
# flight. With these gains, seed 0: RMS position error over 10-20 s 3.1 mm
# against 6.4 mm with the paper's (measured when these gains were chosen). The attitude channels keep the paper's
# values: their delta is the ESC's lag behind its speed reference (D ~ 450
# rad/s^3, std 6 rad/s^2), which an estimator inside the attitude loop would
# only feed back.
controller:
  outer:
    estimators:
      x: {lambda1: 9.0, lambda2: 12.0}
      y: {lambda1: 9.0, lambda2: 12.0}
      z: {lambda1: 15.0, lambda2: 80.0}

expect:
  # A comparison case (the nominal and px4_pid controllers fail it); the bounds
  # cover what the robust controller measures over seeds 0-4 (final 1.3-8.7 mm,
  # RMS 20-27 mm, peak tilt 16.8-20.4 deg: seed 4 reaches 20.4; seed 0 1.8 mm,
  # 26 mm, 19.6 deg) with a factor ~2 on the worst seed, so that a regression fails.
  final_position_error_m: {max: 0.02}
  rms_position_error_m: {max: 0.05}
  peak_tilt_deg: {max: 30.0}
  crashed: {equals: false}
