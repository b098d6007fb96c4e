# The paper's Section 5.3 run: its controller flown through PX4 ("the simulated
# PX4 Autopilot environment"), with "identical flight references, initial
# conditions, UAV parameters, parametric variations and external disturbances
# ... consistent with those utilized in the Simulink simulations". So the
# reference (step to (1, 1, 1) m), the initial state (at rest on the ground),
# the plant, its variations and the wind are inherited from paper_simulink.yaml;
# the robust outer loop runs in a companion computer and PX4 is in the loop:
#
#   quadlink run scenarios/paper_px4.yaml --mode px4 --free-run    # PX4 v1.13 nolockstep, actuators
#   quadlink run scenarios/paper_px4.yaml --mode px4               # PX4 v1.13 lockstep, rates
#   quadlink run scenarios/paper_px4.yaml --mode px4 --v1.15       # PX4 v1.15 lockstep, rates
#   quadlink run scenarios/paper_px4.yaml --mode mock              # the mock autopilot instead of PX4
#
# (PX4 is started from $QUADLINK_PX4_SITL or --px4-sitl; docs/px4.md.)
#
# Gains printed for 5.3 (the extraction garbles subscripts: "k_0,z2 = 0.2"
# appears twice between k_x2 and k_y2, read as k_0,x2 and k_0,y2):
#   k_x1 = k_y1 = 0.5, k_z1 = 315, k_0,z1 = 0.014,
#   k_x2 = k_y2 = 222, k_0,x2 = k_0,y2 = 0.2, k_z2 = 138, k_0,z2 = 2.15,
#   k_d,z2 = 0.45 (undefined, as k_d in 5.2), k_phi1 = k_theta1 = 30.6, k_psi1 = 115.
# Readings (docs/px4.md "The paper's 5.3 gains"):
# - taken: k_phi1 = k_theta1 = 30.6 (the attitude law; used on the actuators
#   interface, where the paper's whole cascade flies; the rates interface
#   replaces it by PX4's attitude and rate loops);
# - not taken: the position gains. k_z1 = 315 and k_x2 = 222 rad/s are beyond
#   2/dt = 250 rad/s, the stability limit of a discrete integration at the
#   8 ms ODOMETRY period PX4 gives a companion (125 Hz), and 1.5x the Nyquist
#   rate; the paper's own PX4 model ran its controller inside PX4, on another
#   scaling (normalised thrust), which the paper does not state. k_psi1 = 115
#   with 5.2's k_psi2 = 5 is also left out (5.2's k_psi1 = 5 kept).
#   scenarios/paper_px4_printed_gains.yaml flies them all, to show it.
# - unchanged from 5.2 (the paper lists no new value): every integral gain but
#   the position ones listed above, k_phi2 = k_theta2 = 60, k_psi2, every
#   estimator lambda, the motor loop.
extends: paper_simulink.yaml

name: paper_px4
description: >-
  Paper Section 5.3: the robust controller as a PX4 companion (offboard),
  same step to (1, 1, 1) m, wind, plant and variations as Section 5.2, the
  paper's motor loop in the simulated ESCs, flying on PX4's EKF2 estimate
  with the simulator's pose fused as vision.

controller:
  name: robust
  # No airframe-drag ("pitot") measurement reaches a PX4 companion: the wind is
  # left to the disturbance estimators.
  wind_measured: false
  # What the companion flies on: EKF2 fusing the simulator's pose as vision
  # (bridge/px4/airframes: QUADLINK_EKF2_VISION). ekf2 = GPS/baro only (0.1-0.3 m
  # estimate error: docs/px4.md gives both figures).
  state_source: ekf2_vision
  outer:
    phi: {k1: 30.6, k01: 25.0, k2: 60.0, k02: 25.0}  # k_phi1 = 30.6 (5.3); the rest 5.2's
    theta: {k1: 30.6, k01: 25.0, k2: 60.0, k02: 25.0}

expect:
  # Within ~2-3x of what PX4 gives (docs/px4.md, "Measured"): final 3-15 mm,
  # RMS 9-16 mm, peak tilt 9-11 deg on both PX4 paths and in the mock. Issue
  # 7's targets (actuators: final < 2 cm, RMS < 5 cm; rates: final < 5 cm)
  # are asserted per path by tests/test_px4_sitl.py.
  final_position_error_m: {max: 0.03}
  rms_position_error_m: {max: 0.04}
  peak_tilt_deg: {max: 20.0}
  crashed: {equals: false}
