"""A bus-free in-process link: the baseline the real buses are measured against.

:class:`DirectBus` has the two methods the node runtime uses (``send`` and ``recv``) and
nothing else: frames go into a deque, with no copy, no lock and no python-can in the way.
The devices, codecs and virtual-time rules are the same as on a real bus, so a run on it
is bit-identical to a run on python-can's ``virtual`` bus — only faster. Used by
``benchmarks/rig_speed.py`` and by tests that need many short runs.
"""

from __future__ import annotations

from collections import deque

import can


class DirectBus:
    """Shared in-memory bus: every ``send`` is seen once by the scheduler that reads it."""

    def __init__(self, name: str) -> None:
        self.channel_info = f"direct:{name}"
        self._frames: deque[can.Message] = deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._frames.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._frames.popleft() if self._frames else None

    def shutdown(self) -> None:
        self._frames.clear()
