# Sensitivity row of the replication (docs/replication.md, `quadlink replicate`):
# the paper's Section 5.2 run with the motor current gain as printed, k_i = 1,
# and the unstated k0 at 1 (the paper gives none; MotorLoopGains.as_printed()).
# Everything else is paper_simulink.yaml. Same as
#   quadlink run scenarios/paper_simulink.yaml --set motor_loop.k_i=1 --set motor_loop.k0_i=1 --set motor_loop.k0_omega=1
# It flies: the speed prefilter gives the law analytic reference derivatives,
# so the slow current loop is carried by its feed-forward; but the current
# follows its reference with a one-second time constant (i_ref - i RMS ~0.35 A
# after the first second, ~45x the tuned loop's), the rotor speeds lag (RMS
# ~95 rad/s) and the shaped step is tracked ~0.3 m RMS before it settles.
extends: paper_simulink.yaml

name: paper_simulink_printed_ki
description: >-
  Paper Section 5.2 with the printed motor current gain k_i = 1 (k0_i = k0_omega = 1,
  unstated in the paper): the sensitivity of the cascade to the printed value.

motor_loop:
  k_i: 1.0  # paper (printed)
  k0_i: 1.0  # not in the paper: 1, as MotorLoopGains.as_printed()
  k0_omega: 1.0  # not in the paper: 1, as MotorLoopGains.as_printed()

# Within ~2-3x of what it measures (seed 0): final 2.0 mm, RMS 315 mm (the
# transient: the rotors lag their commands), peak tilt 12.7 deg, current error
# 0.35 A RMS after the first second.
expect:
  final_position_error_m: {max: 0.005}
  rms_position_error_m: {max: 0.6}
  peak_tilt_deg: {max: 25.0}
  rms_current_error_A: {max: 0.8}
  crashed: {equals: false}
