# Sensitivity row of the replication (docs/replication.md, `quadlink replicate`):
# the paper's Section 5.2 run with the paper's outer law as printed, i.e.
# without the large-signal readings of controllers/gains.py (square-root
# shaping, rate limits, reference governor, integrator clip):
# controller.outer.large_signal = LargeSignalGains.linear(). The ground hold
# (controller.outer.ground_hold, default true) stays on.
#
# This combination used to crash at 2.6 s (80 deg of tilt): the hold levelled
# the tilt references while landed, and with no governor each lift-off stepped
# them back to the demand (1-2 deg) inside a law that is linear only below
# ~0.01 rad; the vehicle hopped six times in 0.1 s, then rocked with growing
# amplitude. Fixed in controllers/outer_loop.py ("Ground hold": without the
# governor the references stay continuous on the ground). Now it flies.
# With the tilt-reference derivatives from paper_simulink.yaml's Levant
# differentiator (used here, since the governor is off) the motors saturate
# for ~1.8 s of the 20 (the differentiator's chatter).
extends: paper_simulink.yaml

name: paper_simulink_paper_law
description: >-
  Paper Section 5.2 with the paper's outer-loop law as printed (no shaping, no
  reference governor, no rate limits: LargeSignalGains.linear()), ground hold on.

controller:
  outer:
    large_signal:  # = controllers.gains.LargeSignalGains.linear()
      shaping: linear
      governor_rate_rad_s: 0.0
      max_rate_rad_s: 1000.0
      max_yaw_rate_rad_s: 1000.0
      integrator_clip_xy_m: 1000.0

# Within ~2-3x of what it measures (seed 0, after the fix): final 0.26 mm,
# RMS 1.21 mm, peak tilt 7.6 deg (a motor saturated for 1.8 s of the 20).
expect:
  final_position_error_m: {max: 0.0006}
  rms_position_error_m: {max: 0.003}
  peak_tilt_deg: {max: 15.0}
  crashed: {equals: false}
