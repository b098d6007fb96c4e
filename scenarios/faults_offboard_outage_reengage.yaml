# faults_offboard_outage.yaml with the companion allowed to re-engage: after the
# 2 s outage the autopilot's failsafe holds the vehicle (HOLD, armed); once the
# link is back the companion takes it back in OFFBOARD from there and flies the
# rest of the reference, instead of leaving it to the failsafe's landing.
extends: faults_offboard_outage.yaml

name: faults_offboard_outage_reengage
description: >-
  A 2 s outage of the offboard link mid-flight; the companion re-engages from
  the autopilot's HOLD once the link is back.

controller:
  reengage_after_link_loss: true

duration_s: 12.0  # time after the re-engagement to converge again

expect:
  final_position_error_m: {max: 0.05}
  crashed: {equals: false}
