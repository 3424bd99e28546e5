"""A node's input and output streams: samples stored at their instants, frames packed behind a sample index."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from protocols.frames import (
    StreamCodec,
)
from protocols.wires import INDEX_HEADER_BYTES, StreamWire

INF = 1 << 62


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


def append_samples(store: Any, values: npt.NDArray[np.float64]) -> None:
    """Append samples to a stream store (``data``, ``n``), growing it geometrically.

    ``data[0]`` is the value before the first sample (zero); sample k lives at ``data[k + 1]``.
    Shared by the virtual-time and the real-time input stores.
    """
    k = len(values)
    n = store.n
    if n + k + 1 > len(store.data):
        grown = np.zeros((max(2 * len(store.data), n + k + 1), store.data.shape[1]))
        grown[: n + 1] = store.data[: n + 1]
        store.data = grown
    store.data[n + 1 : n + k + 1] = values
    store.n = n + k


@dataclass
class InStream:
    """Received samples of one input wire, contiguous from index 0."""

    wire: StreamWire
    codec: StreamCodec
    data: npt.NDArray[np.float64]
    n: int = 0  # samples 0..n-1 are held
    future: dict[int, npt.NDArray[np.float64]] = field(default_factory=dict)
    duplicates: int = 0
    reordered: int = 0
    frames: int = 0
    end_ns: int | None = None  # producer finished: hold the last value until end_ns + latency

    def __post_init__(self) -> None:
        w = self.wire
        self.need = w.payload_bytes
        self.dtype = np.dtype(w.dtype)
        self.count = w.samples_per_frame * len(w.channels)
        self.shape = (w.samples_per_frame, len(w.channels))
        # counts -> what is on the wire: volts for analog, counts otherwise
        self.scale = float(self.codec.to_wire_values(np.ones(1))[0])
        # Frames that arrived in order are kept as bytes and decoded together when a device
        # reads (one numpy decode per read instead of one per frame); n counts them already.
        self.raw: list[bytes | bytearray] = []

    def push_raw(self, data: bytes | bytearray) -> None:
        """The next frame, in order: hold its payload undecoded."""
        self.frames += 1
        self.raw.append(data[INDEX_HEADER_BYTES:self.need])
        self.n += self.shape[0]

    def materialize(self) -> None:
        """Decode the held payloads into ``data`` (the last len(raw) frames' samples, up to n − 1)."""
        raw = self.raw
        k = len(raw) * self.shape[0]
        self.raw = []
        body = raw[0] if len(raw) == 1 else b"".join(raw)
        n0 = self.n - k  # the held samples before these
        if self.n + 1 > len(self.data):
            grown = np.zeros((max(2 * len(self.data), self.n + 1), self.data.shape[1]))
            grown[: n0 + 1] = self.data[: n0 + 1]
            self.data = grown
        # decode and scale straight into the store (same values as frombuffer(...) * scale)
        np.multiply(np.frombuffer(body, self.dtype).reshape(k, self.shape[1]), self.scale,
                    out=self.data[n0 + 1 : self.n + 1])

    def horizon_ns(self) -> int:
        """Device ticks with t < horizon can be computed from what is held."""
        if self.end_ns is not None:
            return max(self.n * self.wire.period_ns, self.end_ns) + self.wire.latency_ns
        return self.n * self.wire.period_ns + self.wire.latency_ns

    def store(self, index: int, values: npt.NDArray[np.float64]) -> None:
        if self.raw:
            self.materialize()
        self.frames += 1
        if index < self.n:
            self.duplicates += 1
            return
        if index > self.n:
            if index in self.future:
                self.duplicates += 1
            else:
                self.reordered += 1
                self.future[index] = values
            return
        self._append(values)
        while self.n in self.future:
            self._append(self.future.pop(self.n))

    def _append(self, values: npt.NDArray[np.float64]) -> None:
        append_samples(self, values)


@dataclass
class OutStream:
    wire: StreamWire
    codec: StreamCodec
    bus: can.BusABC
    pending: list[npt.NDArray[np.float64]] = field(default_factory=list)
    pending_n: int = 0
    next_index: int = 0  # index of the first pending sample
    saturated: int = 0

    def __post_init__(self) -> None:
        self.dlc = self.codec.dlc
        self.is_fd = self.codec.is_fd
        self.pad = b"\x00" * (self.dlc - self.wire.payload_bytes)
        self.counts_per_unit, self.count_lo, self.count_hi = self.codec.count_range()
        self.samples_per_frame = self.wire.samples_per_frame
        self.period_ns = self.wire.period_ns

    def end_time_ns(self) -> int:
        """Samples with time < this have been emitted."""
        return (self.next_index + self.pending_n) * self.wire.period_ns
