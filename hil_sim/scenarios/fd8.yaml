# Eight fingers on one CAN FD bus at 500 Hz (1 Mbit/s arbitration, 5 Mbit/s data; the FD profile
# gripper_fd.dbc): the default motion and the default seizure (joint 2 of finger 2 at 3 s).
# `cangrip busload --protocol fd --fingers 8 --rate 500` predicts the load this run measures.
name: fd8
description: 8 fingers on CAN FD at 500 Hz move a disc 15 mm right and 10 mm up; finger 2 joint 2 seizes at 3 s
duration_s: 6.0
seed: 1
control_rate_hz: 500
mode: lockstep
bus: {protocol: fd, bitrate: 1000000, data_bitrate: 5000000}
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
