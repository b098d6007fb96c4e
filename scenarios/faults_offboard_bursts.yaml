# Fault target 2 (issue 8): 30 % of the offboard link's datagrams lost, in
# bursts of 10 on average (Gilbert-Elliott: 10 ms of a 1 kHz stream at a
# time). Expected: the flight completes, or ends in a controlled landing
# (summary.json "flight_end": completed | landed_by_failsafe); never a crash.
#   quadlink run scenarios/faults_offboard_bursts.yaml --mode mock
extends: ci_smoke.yaml

name: faults_offboard_bursts
description: First 3 s of the paper's Section 5.2 run with 30 % of the offboard datagrams lost in bursts.

faults:
  offboard_link:
    loss_fraction: 0.3
    burst_length: 10.0

expect:  # stated whole here, whatever ci_smoke.yaml expects of a clean run
  rms_position_error_m: null
  peak_tilt_deg: null
  final_position_error_m: null  # not a precision run: what matters is how it ends
  crashed: {equals: false}
