# Fault target 3 (issue 8): the offboard link goes down for 2 s of vehicle
# time mid-flight (everything both ways is lost from 3.0 s to 5.0 s of the
# simulator's clock; take-off is at ~1.4 s, the reference runs to ~7.4 s). Expected: the autopilot's
# failsafe (HOLD after COM_OF_LOSS_T = 0.5 s, then LAND), the companion does
# not fly on and hands the vehicle over, and the vehicle ends down and
# disarmed (summary.json "flight_end": landed_by_failsafe, "flight" holds
# the failsafe and the autopilot's modes with their vehicle times).
# 250 Hz, PX4 SITL's rate: the run is about failsafes, not precision, and
# the failsafe's 5 s hold (COM_FAIL_ACT_T) is flown 4x faster.
#   quadlink run scenarios/faults_offboard_outage.yaml --mode mock
extends: ci_smoke.yaml

name: faults_offboard_outage
description: The paper's step with the offboard link down from 3.0 s to 5.0 s of vehicle time.
duration_s: 6.0  # the reference outlasts the outage: the link comes back mid-flight
rates:
  controller_hz: 250.0

faults:
  offboard_link:
    outage_s: [3.0, 5.0]

expect:  # stated whole here, whatever ci_smoke.yaml expects of a clean run
  rms_position_error_m: null
  peak_tilt_deg: null
  final_position_error_m: null  # the flight is cut short on purpose
  crashed: {equals: false}
