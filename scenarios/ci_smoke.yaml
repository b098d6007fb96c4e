# A few seconds of the Section 5.2 run for CI: same plant, wind and gains,
# short enough to fly on every commit. Only checks that the loop runs and
# the vehicle follows the shaped reference during the transient.
extends: paper_simulink.yaml

name: ci_smoke
description: First 3 s of the paper's Section 5.2 run (CI smoke test).
duration_s: 3.0

expect:
  # Errors to the shaped reference (not to the target: that is still 107 mm
  # away at t = 3 s) in the transient, within ~2-3x of what it measures (robust,
  # seed 0): in process final 1.2 mm, RMS 5.6 mm, peak tilt 7.2 deg; through the
  # mock (tests/test_mock_mode.py) 2.8 mm, 5.3 mm, 5.9 deg.
  final_position_error_m: {max: 0.006}
  rms_position_error_m: {max: 0.012}
  peak_tilt_deg: {max: 14.0}
  crashed: {equals: false}
  completed: {equals: true}
