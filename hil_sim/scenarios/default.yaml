# The built-in default scenario: 3 fingers carry a disc along a line; joint 2 of finger 2 seizes half-way.
name: default
description: 3 fingers move a disc 15 mm right and 10 mm up; finger 2 joint 2 seizes at 3 s
duration_s: 6.0
seed: 1
control_rate_hz: 250
mode: lockstep
fingers:
  count: 3
  link_length_m: 0.04
trajectory:
  kind: line
  delta: [0.015, 0.010, 0.0]
  start_s: 0.5
  end_s: 5.5
faults:
  - {at_s: 3.0, kind: seize, finger: 2, joint: 2}
