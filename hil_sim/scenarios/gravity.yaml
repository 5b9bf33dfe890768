# A vertical gripper: gravity along -y. The rig's fixture holds the disc while the fingers boot (they are
# pre-operational, zero torque, for the first ticks) and releases it once every finger is operational;
# the grasp then holds the disc against its weight and carries it up and to the right.
name: gravity
description: vertical plane (gravity -y); boot fixture until every finger is operational; 12 mm carried up and right
duration_s: 4.0
seed: 1
gravity: true
object: {shape: disc, radius_m: 0.025, mass_kg: 0.1, friction: 0.8, fixture: operational, fixture_s: 0.0}
trajectory: {kind: line, delta: [0.010, 0.006, 0.0], start_s: 0.5, end_s: 3.5}
