# bus faults in a short run (tests/test_busfaults.py, tests/test_report_schema.py): a host frame bit-flipped
# twice, finger 2 crashed for 0.2 s (and restarted)
name: bf
duration_s: 1.0
seed: 11
trajectory: {kind: line, delta: [0.004, 0.0, 0.0], start_s: 0.2, end_s: 0.9}
bus_faults:
  - {kind: bitflip, node: host, rate: 0.05, count: 2}
  - {kind: crash, node: finger2, at_s: 0.5, duration_s: 0.2}
