"""A rig: its parameters, which device plays each node, the hardware table, and running it (orchestration)."""
