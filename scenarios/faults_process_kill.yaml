# Fault target 4 (issue 8): kill -9 of one of the run's programs (the
# simulator, the mock autopilot or the companion) in the middle of the
# flight. Nothing to configure: tests/test_faults.py starts this run, waits
# for the flight and kills one child. Expected: the other programs stop,
# and summary.json says who died, how and when ("early_exit": process,
# exit_code, signal, vehicle_time_s, wall_s). A dead companion leaves the
# vehicle to the autopilot's failsafe, which lands it ("flight_end").
# By hand:
#   quadlink run scenarios/faults_process_kill.yaml --mode mock --out runs/kill &
#   sleep 8; pkill -9 -f 'bridge.cli offboard .*runs/kill'
# 250 Hz (PX4 SITL's rate) to keep the run short.
extends: ci_smoke.yaml

name: faults_process_kill
description: The paper's step, for killing a program of the MAVLink chain mid-flight.
duration_s: 4.0
rates:
  controller_hz: 250.0

expect:  # stated whole here, whatever ci_smoke.yaml expects of a clean run
  rms_position_error_m: null
  peak_tilt_deg: null
  final_position_error_m: null
  completed: null  # the run fails by design: a program is killed
  crashed: {equals: false}
