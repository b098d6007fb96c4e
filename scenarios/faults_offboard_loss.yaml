# Fault target 1 (issue 8): the paper run over a lossy, jittery offboard link.
# 10 % of the datagrams between the autopilot and the companion are lost, each
# way, independently, and every datagram waits 0-20 ms (uniform) of vehicle
# time. The companion then runs free of the mock's lockstep handshake, as
# against PX4 (bridge/mock_run.py). Expected: the run completes and ends
# within 2 cm of the reference.
#   quadlink run scenarios/faults_offboard_loss.yaml --mode mock
extends: ci_smoke.yaml

name: faults_offboard_loss
description: First 3 s of the paper's Section 5.2 run with 10 % loss and 0-20 ms jitter on the offboard link.

faults:
  offboard_link:
    loss_fraction: 0.1
    jitter_ms: 20.0

expect:  # stated whole here, whatever ci_smoke.yaml expects of a clean run
  final_position_error_m: {max: 0.02}
  rms_position_error_m: {max: 0.02}
  peak_tilt_deg: null
  crashed: {equals: false}
  completed: {equals: true}
