"""The plant emulator, the simulation clock, scenarios, the launcher and the command line."""
