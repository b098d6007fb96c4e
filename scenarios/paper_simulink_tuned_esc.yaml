# The variant of the paper's Section 5.2 run in which the ESC's estimators
# converge (docs/replication.md, "Figs. 13-14"): paper_simulink.yaml with the
# super-twisting gains of the motor loop at controllers.motor_loop's tuned
# defaults instead of the printed ones. Theorem 2 needs
# lambda_2 > 3 D + 2 D^2 / lambda_1^2 with D >= |d delta / dt|, and xi_2 can
# move at most lambda_2 per second: the printed lambda_omega2 = 5 rad/s^3
# needs ~80 s to reach the ~380 rad/s^2 that the 5 % variations put into
# delta_omega at hover (xi_omega2 is at 100 at 20 s); 1.0e+5 gets there in
# ~4 ms. Reasons for each value: controllers/motor_loop.py MotorLoopGains.
#
# With these gains xi_omega2 follows delta_omega within ~10 rad/s^2 RMS
# (delta_omega: 381 rad/s^2 mean, 24 std) and xi_omega1 follows the law's own
# speed error to < 0.01 rad/s. delta_i is different: it is zero-mean and
# fast (std ~10 A/s, most of its power above 250 Hz: the L error times the
# di/dt of the ESC's tick-to-tick voltage changes), so xi_i2 can follow only
# part of it (RMS error ~7 A/s); raising lambda_i makes it worse
# (lambda_i1, lambda_i2 = 1000, 5e5: 10 A/s; 3000, 5e6: 10 A/s).
extends: paper_simulink.yaml

name: paper_simulink_tuned_esc
description: >-
  Paper Section 5.2 with the ESC's super-twisting gains tuned (controllers.motor_loop
  defaults) instead of printed: the estimators of Figs. 13-14 converge.

motor_loop:
  lambda_omega1: 450.0  # printed 10
  lambda_omega2: 1.0e+5  # printed 5
  lambda_i1: 200.0  # printed 10
  lambda_i2: 2.0e+4  # printed 15

# Within ~2-3x of what it measures (seed 0): final 0.065 mm, RMS 2.9 mm, peak
# tilt 7.7 deg; the estimator errors (summary.json esc_estimator_rms_error_*)
# are in docs/replication.md.
expect:
  final_position_error_m: {max: 0.0002}
  rms_position_error_m: {max: 0.006}
  peak_tilt_deg: {max: 15.0}
  crashed: {equals: false}
