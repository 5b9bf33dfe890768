# Joint 1 of finger 1 seizes early on a long move: the coordinator shrinks the rest of the motion to what it can reach.
name: replan
description: 30 mm line; joint 1 of finger 1 seizes at 0.3 s -> REPLAN (scaled motion)
duration_s: 3.0
seed: 1
trajectory: {kind: line, delta: [0.03, 0.0, 0.0], start_s: 0.5, end_s: 2.5}
faults:
  - {at_s: 0.3, kind: seize, finger: 1, joint: 1}
