"""A python-can message that is cheap to build and to copy (shared by the runtime and the hub client)."""

from __future__ import annotations

from typing import Any

import can


class WireMessage(can.Message):
    """A :class:`can.Message` that is cheap to build and to copy.

    Buses that copy every frame they deliver (python-can's ``virtual`` does a ``deepcopy``
    per receiver) spend most of a frame's cost in the generic copy; this one copies its
    slots directly. It is a plain ``can.Message`` to every bus and reader.
    """

    __slots__ = ()

    @classmethod
    def frame(cls, can_id: int, extended: bool, data: bytes | bytearray, fd: bool) -> WireMessage:
        m = cls.__new__(cls)
        m.timestamp = 0.0
        m.arbitration_id = can_id
        m.is_extended_id = extended
        m.is_remote_frame = False
        m.is_error_frame = False
        m.channel = None
        m.data = bytearray(data)
        m.dlc = len(data)
        m.is_fd = fd
        m.is_rx = True  # python-can's default for a new message
        m.bitrate_switch = fd
        m.error_state_indicator = False
        return m

    @classmethod
    def received(cls, timestamp: float, can_id: int, extended: bool, data: bytes | bytearray, fd: bool, brs: bool,
                 esi: bool, is_rx: bool, channel: str | None) -> WireMessage:
        """A data frame read from an interface (what ``can.Message(...)`` would build, ~3x faster)."""
        m = cls.__new__(cls)
        m.timestamp = timestamp
        m.arbitration_id = can_id
        m.is_extended_id = extended
        m.is_remote_frame = False
        m.is_error_frame = False
        m.channel = channel
        m.data = bytearray(data)
        m.dlc = len(data)
        m.is_fd = fd
        m.is_rx = is_rx
        m.bitrate_switch = brs
        m.error_state_indicator = esi
        return m

    def __deepcopy__(self, memo: dict[int, Any] | None) -> WireMessage:
        m = WireMessage.__new__(WireMessage)
        m.timestamp = self.timestamp
        m.arbitration_id = self.arbitration_id
        m.is_extended_id = self.is_extended_id
        m.is_remote_frame = self.is_remote_frame
        m.is_error_frame = self.is_error_frame
        m.channel = self.channel
        m.data = bytearray(self.data)
        m.dlc = self.dlc
        m.is_fd = self.is_fd
        m.is_rx = self.is_rx
        m.bitrate_switch = self.bitrate_switch
        m.error_state_indicator = self.error_state_indicator
        return m
