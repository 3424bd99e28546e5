"""Frame → named engineering values, for every frame of a harness.

This module is pure (no I/O, no clocks). Parsing bytes is the codecs' job
(:class:`protocols.frames.StreamCodec`, :class:`protocols.frames.EventCodec`); here the
parsed counts are looked up, validated and turned into a :class:`DecodedFrame`, the
data model every inspection tool (``hilbridge decode``, ``hilbridge monitor``, the MCAP
recorder) shares.

Signal names are the DBC's (:mod:`protocols.dbc`): a stream frame has ``index`` (the
16-bit index of its first sample) and one signal per sample per channel, named
``<channel>`` when the wire packs one sample per frame and ``<channel>_<k>`` (k = sample
within the frame, 0-based) otherwise. Engineering value of a stream signal::

    value = counts · factor,   factor = StreamCodec.factor()
          = V_fs / 2**15 · units_per_volt   (analog, V_fs = 10 V)
          = units_per_count                 (encoder, discrete)

Event signals are the fields of :data:`protocols.frames.EVENT_FIELDS` with their scale
(e.g. ``feed_mm_per_min`` = raw · 0.1).

Sample times: sample ``k`` of a frame whose first sample has full index ``n`` was taken
by its producer at ``(n + k) · period_ns`` of producer time (the first sample of a
stream is at t = 0). A frame carries only ``n mod 2**16``; the full index needs a
reference (:class:`StreamIndexTracker` keeps one per wire).
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from protocols.counters import SampleCounter, unwrap
from protocols.errors import FrameError
from protocols.frames import (
    CONDITIONS_LAYOUT,
    CONTROL_LAYOUT,
    EVENT_FIELDS,
    FAULT_LAYOUT,
    HEARTBEAT_LAYOUT,
    Command,
    Event,
    EventCodec,
    FaultCode,
    Mode,
    NodeState,
    StreamCodec,
)
from protocols.wires import EventFrame, EventKind, Harness, StreamWire

#: Byte layout of each event kind (the same structs :class:`EventCodec` packs with).
EVENT_LAYOUTS: dict[EventKind, struct.Struct] = {
    EventKind.CONTROL: CONTROL_LAYOUT,
    EventKind.CONDITIONS: CONDITIONS_LAYOUT,
    EventKind.HEARTBEAT: HEARTBEAT_LAYOUT,
    EventKind.FAULT: FAULT_LAYOUT,
}

#: Event fields whose raw value is an enum, and whether a value outside the enum is an
#: error (closed) or allowed (open: fault codes may be vendor-specific).
EVENT_ENUMS: dict[EventKind, dict[str, tuple[type[enum.IntEnum], bool]]] = {
    EventKind.CONTROL: {"command": (Command, True), "mode": (Mode, True)},
    EventKind.CONDITIONS: {},
    EventKind.HEARTBEAT: {"state": (NodeState, True)},
    EventKind.FAULT: {"code": (FaultCode, False)},
}


class FrameKind(enum.Enum):
    """Which part of the harness a frame belongs to."""

    STREAM = "stream"
    EVENT = "event"


@dataclass(frozen=True)
class SignalInfo:
    """One named value of a frame: its unit and engineering units per raw count."""

    name: str
    unit: str
    scale: float


@dataclass(frozen=True, eq=False)
class DecodedFrame:
    """One frame as named engineering values.

    Attributes
    ----------
    name, bus, can_id : the wire or event frame, the bus it came from, its ID
    kind : stream or event
    values : every signal (DBC names) in engineering units; ``index`` is the raw 16-bit index
    units : unit of every signal in ``values``
    channels : stream frames: channel names (columns of ``samples``)
    samples : stream frames: engineering values, shape (samples_per_frame, channels)
    index_low : stream frames: the index field (first sample's index modulo 2**16)
    first_index : stream frames: full index of the first sample, if a reference was given
    sample_times_ns : producer time of each sample (integer ns), if ``first_index`` is known
    event : event frames: the decoded event
    labels : event frames: enum fields as names (``{"command": "START"}``)
    """

    name: str
    bus: str
    can_id: int
    kind: FrameKind
    values: Mapping[str, float]
    units: Mapping[str, str]
    channels: tuple[str, ...] = ()
    samples: npt.NDArray[np.float64] | None = None
    index_low: int | None = None
    first_index: int | None = None
    sample_times_ns: tuple[int, ...] | None = None
    event: Event | None = None
    labels: Mapping[str, str] = field(default_factory=dict)

    @property
    def sample_indices(self) -> range | None:
        """Full indices of the frame's samples, if known."""
        if self.first_index is None or self.samples is None:
            return None
        return range(self.first_index, self.first_index + self.samples.shape[0])


def stream_signals(wire: StreamWire) -> list[SignalInfo]:
    """Signals of a stream frame in frame order: ``index`` then each sample's channels."""
    factor = StreamCodec(wire).factor()
    return [SignalInfo("index", "", 1.0)] + [SignalInfo(n, wire.unit, factor) for n in wire.signal_names()]


def event_signals(frame: EventFrame) -> list[SignalInfo]:
    """Signals of an event frame in frame order."""
    return [SignalInfo(f.name, f.unit, f.scale) for f in EVENT_FIELDS[frame.kind]]


def signals_of(item: StreamWire | EventFrame) -> list[SignalInfo]:
    return stream_signals(item) if isinstance(item, StreamWire) else event_signals(item)


def harness_items(harness: Harness) -> list[StreamWire | EventFrame]:
    """Every stream wire then every event frame of ``harness``."""
    items: list[StreamWire | EventFrame] = [*harness.wires]
    items.extend(harness.events)
    return items


def _enum_choices(cls: type[enum.IntEnum]) -> str:
    return ", ".join(f"{m.value} {m.name}" for m in cls)


class FrameDecoder:
    """Decodes any frame of ``harness`` to a :class:`DecodedFrame`.

    ``decode(bus, can_id, data)`` looks the frame up by bus and ID. ``bus=None`` looks it
    up by ID alone, which works when the ID is used on one bus only (true of the thesis
    harness), and is what tools reading a log without bus names use.
    """

    def __init__(self, harness: Harness) -> None:
        self.harness = harness
        self._by_key: dict[tuple[str, int], StreamWire | EventFrame] = dict(harness.by_id)
        self._by_id: dict[int, list[StreamWire | EventFrame]] = {}
        for item in harness_items(harness):
            self._by_id.setdefault(item.can_id, []).append(item)
        self._stream_codecs = {w.name: StreamCodec(w) for w in harness.wires}
        self._event_codecs = {e.name: EventCodec(e) for e in harness.events}
        self._signals = {x.name: signals_of(x) for x in harness_items(harness)}

    # -- lookup ---------------------------------------------------------------------------
    def known_ids(self, bus: str | None = None) -> str:
        items = [x for x in harness_items(self.harness) if bus is None or x.bus == bus]
        items.sort(key=lambda x: (x.bus, x.can_id))
        return ", ".join(f"0x{x.can_id:03X} {x.name} ({x.bus})" for x in items)

    def lookup(self, bus: str | None, can_id: int) -> StreamWire | EventFrame:
        """The wire or event frame with ``can_id`` on ``bus``; FrameError if there is none."""
        if bus is not None:
            if bus not in {b.name for b in self.harness.buses}:
                raise FrameError(
                    f"frame ID 0x{can_id:03X}: bus {bus!r} is not in the harness "
                    f"(buses: {', '.join(b.name for b in self.harness.buses)})"
                )
            item = self._by_key.get((bus, can_id))
            if item is None:
                raise FrameError(
                    f"unknown frame ID 0x{can_id:03X} on bus {bus!r}; known IDs on {bus!r}: "
                    f"{self.known_ids(bus) or 'none'}"
                )
            return item
        found = self._by_id.get(can_id, [])
        if not found:
            raise FrameError(f"unknown frame ID 0x{can_id:03X} (any bus); known IDs: {self.known_ids()}")
        if len(found) > 1:
            raise FrameError(
                f"frame ID 0x{can_id:03X} is used on several buses "
                f"({', '.join(f'{x.name} on {x.bus!r}' for x in found)}): say which bus the frame came from"
            )
        return found[0]

    def signals(self, name: str) -> list[SignalInfo]:
        """Signals of the wire or event frame called ``name``."""
        try:
            return self._signals[name]
        except KeyError:
            raise FrameError(f"no wire or event frame called {name!r}") from None

    # -- decoding -------------------------------------------------------------------------
    def decode(
        self, bus: str | None, can_id: int, data: bytes | bytearray, *, index_reference: int | None = None
    ) -> DecodedFrame:
        """Decode one frame.

        Parameters
        ----------
        bus : bus the frame came from, or None to look the ID up on every bus
        can_id : arbitration ID
        data : payload bytes
        index_reference : stream frames: a full sample index near this frame's first sample
            (e.g. the index expected next); the 16-bit index field is unwrapped against it
            to give ``first_index`` and ``sample_times_ns``. None: those stay None.
        """
        item = self.lookup(bus, can_id)
        if isinstance(item, StreamWire):
            return self._decode_stream(item, bytes(data), index_reference)
        return self._decode_event(item, bytes(data))

    def _check_length(self, name: str, item: StreamWire | EventFrame, data: bytes, need: int, dlc: int) -> None:
        if not need <= len(data) <= dlc:
            used = f" ({need} used)" if need != dlc else ""
            raise FrameError(
                f"{name} (ID 0x{item.can_id:03X} on bus {item.bus!r}): expected a {dlc}-byte frame{used}, "
                f"got {len(data)} bytes"
            )

    def _decode_stream(self, wire: StreamWire, data: bytes, index_reference: int | None) -> DecodedFrame:
        codec = self._stream_codecs[wire.name]
        self._check_length(f"wire {wire.name!r}", wire, data, wire.payload_bytes, codec.dlc)
        low, counts = codec.decode(data)
        eng = codec.scale(counts)
        sigs = self._signals[wire.name]
        values: dict[str, float] = {"index": float(low)}
        flat = eng.reshape(-1)
        for info, v in zip(sigs[1:], flat, strict=True):
            values[info.name] = float(v)
        frame = DecodedFrame(
            name=wire.name, bus=wire.bus, can_id=wire.can_id, kind=FrameKind.STREAM,
            values=values, units={s.name: s.unit for s in sigs}, channels=wire.channels,
            samples=eng, index_low=low,
        )
        if index_reference is None:
            return frame
        return with_first_index(frame, wire, unwrap(low, index_reference))

    def _decode_event(self, frame: EventFrame, data: bytes) -> DecodedFrame:
        layout = EVENT_LAYOUTS[frame.kind]
        codec = self._event_codecs[frame.name]
        self._check_length(f"event frame {frame.name!r}", frame, data, layout.size, codec.dlc)
        raw = dict(zip((f.name for f in EVENT_FIELDS[frame.kind]), layout.unpack_from(data, 0), strict=True))
        labels: dict[str, str] = {}
        for fname, (cls, closed) in EVENT_ENUMS[frame.kind].items():
            value = raw[fname]
            try:
                labels[fname] = cls(value).name
            except ValueError:
                if closed:
                    raise FrameError(
                        f"event frame {frame.name!r} (ID 0x{frame.can_id:03X} on bus {frame.bus!r}): "
                        f"field {fname!r} = {value} is not a valid {cls.__name__} (valid: {_enum_choices(cls)})"
                    ) from None
                labels[fname] = f"0x{value:04X} (unknown {cls.__name__})"
        event = codec.decode(data)
        sigs = self._signals[frame.name]
        return DecodedFrame(
            name=frame.name, bus=frame.bus, can_id=frame.can_id, kind=FrameKind.EVENT,
            values=codec.fields(event), units={s.name: s.unit for s in sigs}, event=event, labels=labels,
        )


class StreamIndexTracker:
    """Full sample indices for a sequence of frames, one :class:`SampleCounter` per wire.

    The first frame of a wire defines its reference (its first full index is the 16-bit
    value it carries); later frames unwrap against the index expected next. Lost,
    duplicated and reordered samples are counted per wire (``counters[name]``).
    """

    def __init__(self) -> None:
        self.counters: dict[str, SampleCounter] = {}

    def reset(self) -> None:
        self.counters.clear()

    def reference(self, wire: StreamWire, index_low: int) -> int:
        """Reference to unwrap ``index_low`` against (the index expected next)."""
        c = self.counters.get(wire.name)
        return index_low if c is None else c.expected

    def accept(self, wire: StreamWire, index_low: int) -> int:
        """Register a frame of ``wire``; return the full index of its first sample."""
        c = self.counters.setdefault(wire.name, SampleCounter(expected=index_low))
        return c.accept(index_low, wire.samples_per_frame)

    def decode(self, decoder: FrameDecoder, bus: str | None, can_id: int, data: bytes | bytearray) -> DecodedFrame:
        """Decode with a full index for stream frames (updating this tracker's counters)."""
        frame = decoder.decode(bus, can_id, data)
        if frame.kind is not FrameKind.STREAM or frame.index_low is None:
            return frame
        wire = decoder.harness.wire(frame.name)
        return with_first_index(frame, wire, self.accept(wire, frame.index_low))


def with_first_index(frame: DecodedFrame, wire: StreamWire, first_index: int) -> DecodedFrame:
    """``frame`` with its full first index and per-sample producer times filled in."""
    p = wire.period_ns
    times = tuple((first_index + k) * p for k in range(wire.samples_per_frame))
    return replace(frame, first_index=first_index, sample_times_ns=times)
