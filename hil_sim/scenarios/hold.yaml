# Joints 2 and 3 of finger 1 seize mid-move: the finger can no longer follow, the coordinator holds the object.
name: hold
description: 20 mm line; joints 2 and 3 of finger 1 seize at 1 s -> HOLD
duration_s: 3.0
seed: 1
trajectory: {kind: line, delta: [0.02, 0.0, 0.0], start_s: 0.5, end_s: 2.5}
faults:
  - {at_s: 1.0, kind: seize, finger: 1, joint: 2}
  - {at_s: 1.0, kind: seize, finger: 1, joint: 3}
