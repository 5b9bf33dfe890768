"""The wire protocol: gripper.dbc, its loader, the fixed-point codec and E2E protection."""
