# Sensitivity row of the replication (docs/replication.md): the paper's outer
# law as printed (paper_simulink_paper_law.yaml) and no ground hold: the
# integrators and estimators run on the ground too (the vehicle leaves the
# ground after ~33 ms, so they wind up little).
extends: paper_simulink_paper_law.yaml

name: paper_simulink_paper_law_no_hold
description: >-
  Paper Section 5.2 with the paper's outer-loop law as printed and no ground hold.

controller:
  outer:
    ground_hold: false

# Within ~2-3x of what it measures (seed 0): final 0.25 mm, RMS 1.27 mm, peak
# tilt 7.0 deg (a motor saturated for 1.5 s of the 20).
expect:
  final_position_error_m: {max: 0.0006}
  rms_position_error_m: {max: 0.003}
  peak_tilt_deg: {max: 14.0}
  crashed: {equals: false}
