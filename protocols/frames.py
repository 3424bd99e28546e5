"""Encode and decode every frame of a harness.

Bit packing is kept apart from scaling: :class:`StreamCodec` packs counts (integers)
into bytes and back; :meth:`StreamCodec.scale` turns counts into engineering units.

Stream frame layout (little-endian)::

    byte 0..1   uint16  index of the first sample, modulo 2**16
    byte 2..    samples_per_frame x channels fields, sample-major:
                ch0[s0], ch1[s0], …, ch0[s1], …   (int16 analog, int32 encoder, uint8 discrete)

Event frames are 8 bytes, see the ``*_LAYOUT`` structs below.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from protocols.converter import Converter16
from protocols.errors import FrameError
from protocols.wires import (
    INDEX_HEADER_BYTES,
    EventFrame,
    EventKind,
    StreamWire,
    WireKind,
    fd_length,
)

CONVERTER = Converter16()


def event_stamp_us(t_ns: int) -> int:
    """µs stamp for an event sent at device time ``t_ns``: rounded up, never before its tick.

    (The runtime relies on it: a stream frame with a sample at t promises no later event
    stamped before t.)
    """
    return -(-t_ns // 1000)


class Command(enum.IntEnum):
    """Control-frame commands."""

    NOP = 0
    START = 1
    STOP = 2
    RESET_PEAK = 3
    SET_MODE = 4
    ABORT = 5


class Mode(enum.IntEnum):
    """Compensation modes (the DAQ's switch and the PMAC's error law)."""

    NONE = 0
    DEPTH = 1  # eq. 5: predicted depth
    DEFLECTION = 2  # eq. 6: predicted deflection
    PMAC_ONLY = 3  # force read on the PMAC's own A/D, filtered, times a factor
    DEPTH_PMAC = 4  # eq. 5 on the PMAC alone: predicted depth from its filtered force times a factor


class NodeState(enum.IntEnum):
    """Heartbeat states (CANopen NMT-like)."""

    BOOT = 0
    READY = 1
    RUNNING = 2
    STOPPED = 3
    FAULT = 4


#: Severity byte of a fault frame: a warning keeps the rig running, a fatal fault stops it.
SEVERITY_WARNING = 1
SEVERITY_FATAL = 2


class FaultCode(enum.IntEnum):
    """Fault-frame codes."""

    NONE = 0
    FOLLOWING_ERROR = 0x1001
    INPUT_TIMEOUT = 0x1002
    FRAME_ERROR = 0x1003
    SATURATION = 0x1004
    HEARTBEAT_LOST = 0x1005
    OVERLOAD = 0x2001  # feed-drive static torque above the limit
    SOFTWARE = 0x9000


@dataclass(frozen=True)
class StreamCodec:
    """Packs and unpacks one stream wire's frames."""

    wire: StreamWire

    @property
    def dlc(self) -> int:
        n = self.wire.payload_bytes
        return n if n <= 8 else fd_length(n)

    @property
    def is_fd(self) -> bool:
        return self.wire.payload_bytes > 8

    def encode(self, first_index: int, counts: npt.ArrayLike) -> bytes:
        """Frame payload for samples ``first_index …``; ``counts`` has shape (samples, channels)."""
        w = self.wire
        arr = np.asarray(counts)
        if arr.shape != (w.samples_per_frame, len(w.channels)):
            raise FrameError(
                f"wire {w.name!r}: expected counts of shape ({w.samples_per_frame}, {len(w.channels)}), "
                f"got {arr.shape}"
            )
        body = struct.pack("<H", first_index & 0xFFFF) + arr.astype(w.dtype).tobytes()
        return body.ljust(self.dlc, b"\x00")

    def decode(self, data: bytes | bytearray) -> tuple[int, npt.NDArray[np.int64]]:
        """(first index modulo 2**16, counts of shape (samples, channels))."""
        w = self.wire
        need = w.payload_bytes
        if len(data) < need:
            raise FrameError(
                f"wire {w.name!r} (ID 0x{w.can_id:03X}): frame has {len(data)} bytes, "
                f"needs {need} ({w.samples_per_frame} samples x {len(w.channels)} channels + index)"
            )
        (low,) = struct.unpack_from("<H", data, 0)
        counts = np.frombuffer(bytes(data[INDEX_HEADER_BYTES:need]), dtype=w.dtype)
        return low, counts.reshape(w.samples_per_frame, len(w.channels)).astype(np.int64)

    def count_range(self) -> tuple[float, int, int]:
        """(counts per wire unit, lowest count, highest count): ``to_counts`` is ``rint(v·k)`` clipped."""
        if self.wire.kind is WireKind.ANALOG:
            return 1.0 / CONVERTER.volts_per_count, CONVERTER.min_count, CONVERTER.max_count
        if self.wire.kind is WireKind.ENCODER:
            return 1.0, -(2**31), 2**31 - 1
        return 1.0, 0, 255

    def to_counts(self, values: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], bool]:
        """Wire values (volts for analog, counts otherwise) to counts; (counts, saturated?)."""
        arr = np.asarray(values, dtype=np.float64)
        k, lo, hi = self.count_range()
        raw = np.rint(arr * k) if self.wire.kind is WireKind.ANALOG else np.rint(arr)
        # NaN makes the min (and max) NaN, so the comparison fails and it is caught as well
        if raw.size and not (lo <= raw.min() and raw.max() <= hi):
            q = np.clip(np.nan_to_num(raw, nan=0.0), lo, hi)
            return q.astype(np.int64), True
        return raw.astype(np.int64), False

    def to_wire_values(self, counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Counts to what is on the wire: volts for analog, counts for encoder/discrete."""
        if self.wire.kind is WireKind.ANALOG:
            return CONVERTER.to_volts(counts)
        return np.asarray(counts, dtype=np.float64)

    def scale(self, counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Counts to engineering units (N, µm, …)."""
        w = self.wire
        if w.kind is WireKind.ANALOG:
            return CONVERTER.to_volts(counts) * w.units_per_volt
        return np.asarray(counts, dtype=np.float64) * w.units_per_count

    def factor(self) -> float:
        """Engineering units per count (the DBC scale)."""
        w = self.wire
        if w.kind is WireKind.ANALOG:
            return CONVERTER.volts_per_count * w.units_per_volt
        return w.units_per_count


# --- event frames --------------------------------------------------------------------------

CONTROL_LAYOUT = struct.Struct("<BBHI")  # command, mode, sequence, time_us
CONDITIONS_LAYOUT = struct.Struct("<HHI")  # spindle_rpm, feed (0.1 mm/min), time_us
HEARTBEAT_LAYOUT = struct.Struct("<BBHI")  # state, error flags, counter, time_us
FAULT_LAYOUT = struct.Struct("<HBBI")  # code, detail, severity, time_us

_EVENT_LAYOUTS = {
    EventKind.CONTROL: CONTROL_LAYOUT,
    EventKind.CONDITIONS: CONDITIONS_LAYOUT,
    EventKind.HEARTBEAT: HEARTBEAT_LAYOUT,
    EventKind.FAULT: FAULT_LAYOUT,
}

class EventField(NamedTuple):
    """One field of an event frame: its name, unit, engineering units per raw count, and what
    it means (the DBC's signal comment)."""

    name: str
    unit: str
    scale: float
    doc: str


_TIME_US = EventField("time_us", "us", 1.0, "producer's time stamp when the frame was sent, in us, modulo 2^32")

#: The fields of each event kind, in layout order (shared by the decoder, the DBC and the docs).
EVENT_FIELDS: dict[EventKind, tuple[EventField, ...]] = {
    EventKind.CONTROL: (
        EventField("command", "", 1.0, "what the PMAC asks of the other nodes (Command)"),
        EventField("mode", "", 1.0, "compensation mode in force (Mode): the DAQ's output and the PMAC's error law"),
        EventField("sequence", "", 1.0, "number of this control frame, +1 per frame, modulo 65536"),
        _TIME_US,
    ),
    EventKind.CONDITIONS: (
        EventField("spindle_rpm", "rpm", 1.0, "spindle speed the PMAC commands"),
        EventField("feed_mm_per_min", "mm/min", 0.1, "feed rate the PMAC commands"),
        _TIME_US,
    ),
    EventKind.HEARTBEAT: (
        EventField("state", "", 1.0, "the producer's state (NodeState)"),
        EventField("error_flags", "", 1.0, "error flags of the producer, 0 when none is set"),
        EventField("counter", "", 1.0, "number of this heartbeat, +1 per frame, modulo 65536"),
        _TIME_US,
    ),
    EventKind.FAULT: (
        EventField("code", "", 1.0, "what went wrong (FaultCode; other codes allowed)"),
        EventField("detail", "", 1.0, "code-specific detail, e.g. the motor number 1..3 of a following error"),
        EventField("severity", "", 1.0, "1 warning (the run goes on), 2 fatal (the producer stops)"),
        _TIME_US,
    ),
}


@dataclass(frozen=True)
class Control:
    command: Command
    mode: Mode
    sequence: int
    time_us: int


@dataclass(frozen=True)
class Conditions:
    spindle_rpm: int
    feed_mm_per_min: float
    time_us: int


@dataclass(frozen=True)
class Heartbeat:
    state: NodeState
    error_flags: int
    counter: int
    time_us: int


@dataclass(frozen=True)
class Fault:
    code: FaultCode | int
    detail: int
    severity: int
    time_us: int


Event = Control | Conditions | Heartbeat | Fault


@dataclass(frozen=True)
class EventCodec:
    frame: EventFrame

    dlc = 8

    def encode(self, event: Event) -> bytes:
        k = self.frame.kind
        t = event.time_us & 0xFFFFFFFF
        if k is EventKind.CONTROL and isinstance(event, Control):
            return CONTROL_LAYOUT.pack(int(event.command), int(event.mode), event.sequence & 0xFFFF, t)
        if k is EventKind.CONDITIONS and isinstance(event, Conditions):
            feed = round(event.feed_mm_per_min * 10)
            if not (0 <= event.spindle_rpm <= 0xFFFF and 0 <= feed <= 0xFFFF):
                raise FrameError(
                    f"{self.frame.name}: spindle {event.spindle_rpm} rpm or feed {event.feed_mm_per_min} "
                    "mm/min out of range (0..65535 rpm, 0..6553.5 mm/min)"
                )
            return CONDITIONS_LAYOUT.pack(event.spindle_rpm, feed, t).ljust(8, b"\x00")
        if k is EventKind.HEARTBEAT and isinstance(event, Heartbeat):
            return HEARTBEAT_LAYOUT.pack(int(event.state), event.error_flags & 0xFF, event.counter & 0xFFFF, t)
        if k is EventKind.FAULT and isinstance(event, Fault):
            return FAULT_LAYOUT.pack(int(event.code) & 0xFFFF, event.detail & 0xFF, event.severity & 0xFF, t)
        raise FrameError(f"{self.frame.name}: cannot encode a {type(event).__name__} as a {k.value} frame")

    def decode(self, data: bytes | bytearray) -> Event:
        k = self.frame.kind
        layout = _EVENT_LAYOUTS[k]
        if len(data) < layout.size:
            raise FrameError(
                f"{self.frame.name} (ID 0x{self.frame.can_id:03X}): frame has {len(data)} bytes, needs {layout.size}"
            )
        f = layout.unpack_from(bytes(data), 0)
        try:
            if k is EventKind.CONTROL:
                return Control(Command(f[0]), Mode(f[1]), f[2], f[3])
            if k is EventKind.CONDITIONS:
                return Conditions(f[0], f[1] / 10.0, f[2])
            if k is EventKind.HEARTBEAT:
                return Heartbeat(NodeState(f[0]), f[1], f[2], f[3])
        except ValueError as exc:
            raise FrameError(f"{self.frame.name} (ID 0x{self.frame.can_id:03X}): {exc}") from exc
        code: FaultCode | int
        try:
            code = FaultCode(f[0])
        except ValueError:
            code = f[0]
        return Fault(code, f[1], f[2], f[3])

    def fields(self, event: Event) -> dict[str, float]:
        """Event as named engineering values (for decode tools and cantools comparison)."""
        names = [f.name for f in EVENT_FIELDS[self.frame.kind]]
        return {n: float(getattr(event, n)) for n in names}
