# The default scenario in 1 s: the same grasp, boot and carry, and the same seizure (joint 2 of finger 2)
# early, so the blocked joint, the coordinator's decision (CONTINUE) and every message kind of a run show
# up in 250 ticks. A smoke run for slow or emulated machines (the vcan system test runs it in a VM).
name: quick
description: 4 mm right and 3 mm up in 1 s; finger 2 joint 2 seizes at 0.3 s -> CONTINUE
duration_s: 1.0
seed: 1
control_rate_hz: 250
mode: lockstep
fingers:
  count: 3
  link_length_m: 0.04
trajectory:
  kind: line
  delta: [0.004, 0.003, 0.0]
  start_s: 0.2
  end_s: 0.9
faults:
  - {at_s: 0.3, kind: seize, finger: 2, joint: 2}
