# Eight fingers at 250 Hz on classic CAN, split layout: a control bus (host <-> MCUs; run.log) and a plant
# I/O bus (SYNC, Encoders, TipForce, ActuatorTorque; run-io.log), each at 1 Mbit/s. The default motion and
# the default seizure (joint 2 of finger 2 at 3 s).
name: split8
description: 8 fingers at 250 Hz on two classic buses move a disc 15 mm right and 10 mm up; finger 2 joint 2 seizes at 3 s
duration_s: 6.0
seed: 1
control_rate_hz: 250
mode: lockstep
bus: {layout: split, protocol: classic, bitrate: 1000000}
fingers:
  count: 8
  link_length_m: 0.04
trajectory:
  kind: line
  delta: [0.015, 0.010, 0.0]
  start_s: 0.5
  end_s: 5.5
faults:
  - {at_s: 3.0, kind: seize, finger: 2, joint: 2}
