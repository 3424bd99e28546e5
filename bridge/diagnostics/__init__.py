"""Looking at a rig from outside: ``hilbridge doctor`` (can it run here?) and ``hilbridge monitor`` (a live bus)."""
