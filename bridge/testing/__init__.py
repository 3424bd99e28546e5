"""Integration tests of your own device against the emulated rig (docs/testing-your-device.md).

:class:`EmulatedRig` brings up every device of an experiment's rig but the one under test, in
real time, on vcan0 when the kernel has it, else on a kernel-free hub it starts; your device
(python-can + the rig's DBC) takes the missing device's place on the bus. The pytest plugin
(:mod:`bridge.testing.pytest_plugin`, entry point ``pytest11``) gives it as the ``hilbridge_rig``
fixture.
"""

from __future__ import annotations

from bridge.testing.emulated_rig import EmulatedRig, RigRunError

__all__ = ["EmulatedRig", "RigRunError"]
