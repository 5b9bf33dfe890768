# Issue 18 (links that avoid the object): the disc is pushed 30 mm towards finger 1 and back. Along the way
# the nearest IK solution of finger 1 (joints 2 and 3, the minimal motion) would turn its last link into the
# disc (1.3 mm deep); with the disc as an obstacle (the host's Obstacle frame) the MCU takes another
# solution of two moving joints (joints 1 and 2, last joint kept), whose links keep clear: 0 collisions.
name: avoid
description: disc pushed 30 mm towards finger 1 and back; finger 1's IK keeps its links off the disc
duration_s: 5.0
seed: 1
control_rate_hz: 250
mode: lockstep
fingers:
  count: 3
  link_length_m: 0.04
trajectory:
  kind: via
  via:
    - [0.5, 0.0, 0.0, 0.0]
    - [2.5, -0.03, 0.0, 0.0]
    - [4.5, 0.0, 0.0, 0.0]
