# The 5.3 conditions (paper_px4.yaml: the 5.2 reference, wind, plant and
# variations) flown by the PX4-style cascaded PID baseline in process
# (controllers/px4_pid.py: PX4's shape and default gains, normalised
# outputs through PX4's mixer to open-loop ESCs at PX4 SITL's 250 Hz): the
# comparison the paper's PX4 run invites, on the identical plant.
#   quadlink run scenarios/paper_px4_pid.yaml
#   quadlink compare scenarios/paper_px4.yaml --controllers robust,px4_pid
extends: paper_px4.yaml

name: paper_px4_pid
description: >-
  Paper Section 5.3 conditions flown by the PX4-style cascaded PID on
  open-loop ESCs at 250 Hz.

rates:
  controller_hz: 250.0  # PX4 SITL's rate loop (4000 us per HIL step)

esc:
  mode: open_loop  # PX4's outputs are normalised duty: V = u * V_bat

controller:
  name: px4_pid
  state_source: truth

expect:
  final_position_error_m: {max: 0.05}
  crashed: {equals: false}
