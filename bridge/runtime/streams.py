"""A node's input and output streams: samples stored at their instants, frames packed behind a sample index.

Input stores
------------
Every input wire of a node has one *input store*: it files the wire's stream frames as they
arrive and answers the device's reads. The node runtime (:class:`bridge.runtime.node.NodeRuntime`)
talks to a store only through the :class:`InputStore` protocol and takes the store class as a
parameter, so a runtime with other input semantics is a different store, not a subclass that
reaches into the runtime. Two stores exist:

* :class:`InStream` (virtual time): samples are held exactly, contiguous from index 0; a
  device reads sample ``floor((t − latency)/T)`` and never past what is held (the runtime
  only advances it that far), out-of-order frames wait in ``future`` until the gap fills.
* :class:`LatestValueStore` (real time): the same index rule, but a sample not yet received
  reads as the latest one that was (a real D/A-to-A/D wire), gaps are held over with the
  last value, late frames are dropped, and each frame's link latency is measured.

Both keep ``data[0]`` as the value before the oldest sample held, ``first`` (zero before sample
0), and sample k at ``data[k − first + 1]``. A store drops the samples its consumer can no
longer read (:meth:`SampleBuffer.make_room`: those before its device's last ``t_end`` minus
:data:`~firmware_sim.base.INPUT_LOOKBACK_NS`), so it holds about twice what can still be read,
whatever the length of the run; a read of a dropped sample is a :class:`StreamReadError`.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import can
import numpy as np
import numpy.typing as npt

from bridge.runtime.bounded import Distribution
from firmware_sim.base import INPUT_LOOKBACK_NS, ArrayF
from protocols.counters import SampleCounter
from protocols.errors import HilbridgeError
from protocols.frames import StreamCodec
from protocols.wires import INDEX_HEADER_BYTES, StreamWire

log = logging.getLogger("hilbridge.node")
INF = 1 << 62
#: Frames a virtual-time store holds after a gap before it takes the gap for a loss
#: (:class:`LostSamples` at once, not at the producer's end): a reordering link delivers the
#: missing frame within a few, and the frames waiting for it are a queue with this bound.
MAX_GAP_FRAMES = 4096
#: Reads of up to this many instants compute their rows in plain Python: one servo period's
#: reads are a few instants, where each numpy call costs more than the arithmetic.
SMALL_READ = 16


class StreamReadError(HilbridgeError, RuntimeError):
    """A device read an input past what the virtual-time store holds (a device bug)."""


class LostSamples(HilbridgeError, RuntimeError):
    """A producer ended while samples of its wire were missing (frames after them arrived)."""

    def __init__(self, wire: str, first: int, last: int) -> None:
        super().__init__(f"wire {wire!r} lost samples {first} to {last} on the link")
        self.wire, self.first, self.last = wire, first, last


class SecondSender(HilbridgeError, RuntimeError):
    """A producer ended, and frames of its wire cannot all have been its own: another sender uses its ID."""


class InputStore(Protocol):
    """What the node runtime needs of one input wire's store.

    ``wire`` is the wire, ``n`` the number of samples held (0..n−1), ``frames`` the frames
    filed, ``end_ns`` the producer's end (None while it runs).
    """

    wire: StreamWire
    n: int
    frames: int
    end_ns: int | None
    #: how far the consumer's device has advanced (set by the runtime; the store may drop what it
    #: can no longer read), None: keep every sample
    done_ns: Callable[[], int] | None

    def receive(self, data: bytes | bytearray) -> None:
        """File one stream frame (index header + payload); raise ``FrameError`` if malformed."""

    def horizon_ns(self) -> int:
        """Device ticks with t < horizon can be computed from what is held (INF: never wait)."""

    def sample(self, t_ns: npt.ArrayLike) -> ArrayF:
        """Values at the instants ``t_ns`` (int ns), shape (len(t_ns), channels)."""

    def at(self, t_ns: int) -> ArrayF:
        """Values at one instant, shape (channels,) (a copy)."""

    def end(self, t_ns: int) -> None:
        """The producer ended at ``t_ns``: hold the last value from then on.

        Raises :class:`LostSamples` if samples that can never arrive now are missing.
        """

    def counts(self) -> dict[str, int]:
        """Samples, frames, duplicates, reordered, gaps_open and foreign (frames the producer
        cannot have sent), for the node's statistics."""


class SampleBuffer:
    """Samples of one wire by index: ``data[0]`` is the value before sample ``first``, sample k is
    ``data[k − first + 1]`` (``first`` = 0: zero before sample 0).

    ``n`` samples have been received; the ones before ``first`` were dropped (:meth:`make_room`).
    ``done_ns`` (set by the runtime) says how far the consumer's device has advanced; without it
    every sample is kept. Frames that arrive in order are kept as bytes (:meth:`_push_raw`) and
    decoded together when a device reads (:meth:`materialize`): one numpy decode per read
    instead of one per frame; ``n`` counts them already.
    """

    def __init__(self, wire: StreamWire) -> None:
        self.wire = wire
        self.codec = StreamCodec(wire)
        self.data: ArrayF = np.zeros((4096, len(wire.channels)))
        self.n = 0
        self.first = 0  # oldest sample held
        self.done_ns: Callable[[], int] | None = None  # the consumer's progress (None: keep every sample)
        self.frames = 0
        self.end_ns: int | None = None
        self.need = wire.payload_bytes
        self.dtype = np.dtype(wire.dtype)
        self.count = wire.samples_per_frame * len(wire.channels)
        self.shape = (wire.samples_per_frame, len(wire.channels))
        self.period_ns = wire.period_ns
        self.latency_ns = wire.latency_ns
        self._row_shift = wire.period_ns - wire.latency_ns
        # counts -> what is on the wire: volts for analog, counts otherwise
        self.scale = float(self.codec.to_wire_values(np.ones(1))[0])
        self.raw: list[bytes | bytearray] = []

    def _push_raw(self, data: bytes | bytearray) -> None:
        """The next frame, in order: hold its payload undecoded."""
        self.raw.append(data[INDEX_HEADER_BYTES:self.need])
        self.n += self.shape[0]

    def materialize(self) -> None:
        """Decode the held payloads into ``data`` (the last len(raw) frames' samples, up to n − 1)."""
        raw = self.raw
        k = len(raw) * self.shape[0]
        self.raw = []
        body = raw[0] if len(raw) == 1 else b"".join(raw)
        n0 = self.n - k  # the held samples before these
        self.make_room(n0, self.n)
        r0 = n0 - self.first + 1
        # decode and scale straight into the store (same values as frombuffer(...) * scale)
        np.multiply(np.frombuffer(body, self.dtype).reshape(k, self.shape[1]), self.scale,
                    out=self.data[r0 : r0 + k])

    def keep_from(self) -> int:
        """Oldest sample the consumer can still read: the one at its device's last ``t_end`` minus
        :data:`~firmware_sim.base.INPUT_LOOKBACK_NS` (the first one held, without ``done_ns``)."""
        if self.done_ns is None:
            return self.first
        return max(self.first, (self.done_ns() - INPUT_LOOKBACK_NS - self.latency_ns) // self.period_ns)

    def make_room(self, held: int, total: int) -> None:
        """Let ``data`` hold samples up to ``total`` − 1 (those up to ``held`` − 1 are in it).

        When it is full, the samples before :meth:`keep_from` are dropped if that frees half
        of it, else it doubles: it stays within about twice what the consumer can still read.
        """
        data = self.data
        if total - self.first + 1 <= len(data):
            return
        keep = min(self.keep_from(), held)
        shift = keep - self.first
        if shift >= len(data) // 2:
            live = held - self.first + 1
            data[: live - shift] = data[shift:live]
            self.first = keep
        need = total - self.first + 1
        if need > len(data):
            live = held - self.first + 1
            grown = np.zeros((max(2 * len(data), need), data.shape[1]))
            grown[:live] = data[:live]
            self.data = grown

    def _append(self, values: ArrayF) -> None:
        k = len(values)
        self.make_room(self.n, self.n + k)
        r = self.n - self.first + 1
        self.data[r : r + k] = values
        self.n += k

    def _dropped(self, row: int) -> StreamReadError:
        """A read of sample ``row − 1 + first`` (row < 0): dropped, the consumer cannot read it any more."""
        return StreamReadError(
            f"device read {self.wire.name!r} sample {row + self.first - 1}, older than the oldest held "
            f"({self.first - 1}): a device reads no earlier than {INPUT_LOOKBACK_NS} ns before its last "
            "t_end (a device bug)")

    def _values(self, data: bytes | bytearray) -> ArrayF:
        """One frame's samples in wire units (volts or counts)."""
        return np.frombuffer(data, self.dtype, self.count, INDEX_HEADER_BYTES).reshape(self.shape) * self.scale


class InStream(SampleBuffer):
    """Virtual time: received samples of one input wire, contiguous from index 0."""

    def __init__(self, wire: StreamWire) -> None:
        super().__init__(wire)
        self.future: dict[int, ArrayF] = {}
        self.duplicates = 0
        self.reordered = 0
        self.foreign = 0  # frames that cannot be the producer's (see store), dropped
        self.conflicts = 0  # of those, another frame for samples already held: which one is right is unknown

    # -- filing ------------------------------------------------------------------------------
    def receive(self, data: bytes | bytearray) -> None:
        if len(data) < self.need:
            self.codec.decode(data)  # raises FrameError naming the wire and the lengths
        # unwrap(low, n) inlined: this runs for every frame
        n = self.n
        delta = ((data[0] | (data[1] << 8)) - n) & 0xFFFF
        index = n + (delta - 0x10000 if delta >= 0x8000 else delta)
        if index == n and not self.future:  # the usual case: the next frame, in order
            self.frames += 1
            self._push_raw(data)
        else:
            self.store(index, self._values(data))

    def store(self, index: int, values: ArrayF) -> None:
        """File the samples of a frame whose first sample is ``index`` (any order).

        A producer's frames start at multiples of the samples per frame from 0, and a
        duplicate (a bus retransmission, a fault injector) repeats the same values: a frame
        that breaks either came from another sender using the same ID, and is counted in
        ``foreign`` and dropped. Another frame for samples already held is also a
        ``conflict``: the values held may be the other sender's.
        """
        if self.raw:
            self.materialize()
        self.frames += 1
        if index < 0 or index % self.shape[0]:
            self._foreign(index, conflict=False)
            return
        if index < self.n:
            row = index - self.first + 1
            # samples dropped already (older than the consumer can read) cannot be compared
            if row < 0 or np.array_equal(self.data[row : row + len(values)], values):
                self.duplicates += 1
            else:
                self._foreign(index, conflict=True)
            return
        if index > self.n:
            if index in self.future:
                if np.array_equal(self.future[index], values):
                    self.duplicates += 1
                else:
                    self._foreign(index, conflict=True)
            else:
                if len(self.future) >= MAX_GAP_FRAMES:  # so many frames after a gap: it is a loss
                    if self.foreign or self.conflicts:
                        self._second_sender(self.n * self.period_ns)
                    raise LostSamples(self.wire.name, self.n, min(self.future) - 1)
                self.reordered += 1
                self.future[index] = values
            return
        self._append(values)
        while self.n in self.future:
            self._append(self.future.pop(self.n))

    def _foreign(self, index: int, *, conflict: bool) -> None:
        self.foreign += 1
        self.conflicts += conflict
        if self.foreign == 1:
            w = self.wire
            log.warning("wire %r (ID 0x%X) carries a frame %s cannot have sent (%s sample %d): another sender uses "
                        "its ID", w.name, w.can_id, w.producer,
                        "other values for" if conflict else "starting at", index)

    # -- reading -----------------------------------------------------------------------------
    def horizon_ns(self) -> int:
        if self.end_ns is not None:
            return max(self.n * self.period_ns, self.end_ns) + self.latency_ns
        return self.n * self.period_ns + self.latency_ns

    def sample(self, t_ns: npt.ArrayLike) -> ArrayF:
        if self.raw:
            self.materialize()
        # row of sample floor((t − latency)/T) in data, which holds the value before sample 0
        # in row 0: floor((t − latency + T)/T); rows below 0 read row 0, rows past n (an ended
        # producer) the last one
        t = np.asarray(t_ns, dtype=np.int64)
        first = self.first
        n = self.n - first  # the last row
        if t.size <= SMALL_READ:
            shift, period = self._row_shift, self.period_ns
            rows = [(x + shift) // period - first for x in t.reshape(-1).tolist()]
            hi = max(rows, default=0)
            lo = min(rows, default=0)
            if hi > n and self.end_ns is None:
                self._past_end(t, hi + first)
            if lo < 0 and first:
                raise self._dropped(lo)
            if hi > n or lo < 0:
                rows = [0 if r < 0 else n if r > n else r for r in rows]
            return self.data.take(rows, axis=0)
        row = (t + self._row_shift) // self.period_ns - first
        if self.end_ns is None and int(row.max()) > n:
            self._past_end(t, int(row.max()) + first)
        if first and int(row.min()) < 0:
            raise self._dropped(int(row.min()))
        return self.data[: n + 1].take(row, axis=0, mode="clip")

    def _past_end(self, t: npt.NDArray[np.int64], row: int) -> None:
        raise StreamReadError(
            f"device read {self.wire.name!r} at t={int(np.max(t))} ns, sample {row - 1}, "
            f"but only {self.n} samples are held (device read past t_end: a device bug)")

    def at(self, t_ns: int) -> ArrayF:
        if self.raw:
            self.materialize()
        idx = (t_ns - self.latency_ns) // self.period_ns
        if idx >= self.n:
            if self.end_ns is None:
                raise StreamReadError(f"device read {self.wire.name!r} at t={t_ns} ns, sample {idx}, but only "
                                      f"{self.n} samples are held (device read past t_end: a device bug)")
            idx = self.n - 1
        row = max(idx, -1) + 1 - self.first
        if row < 0:
            raise self._dropped(row)
        return self.data[row].copy()

    # -- the end -----------------------------------------------------------------------------
    def end(self, t_ns: int) -> None:
        if self.future or self.conflicts:
            self._second_sender(t_ns)
        if self.future:
            # Frames after a gap arrived but the gap never filled: in virtual time that is a
            # lost frame, and holding the last value would be a silently wrong result.
            raise LostSamples(self.wire.name, self.n, min(self.future) - 1)
        self.end_ns = t_ns

    def _second_sender(self, end_ns: int) -> None:
        """Raise SecondSender if the frames held cannot all be the producer's.

        One producer sends its frames' first samples at multiples of the samples per frame
        from index 0, never two different frames for one index, and nothing that starts at
        or after its end. Misplaced frames alone were dropped and change nothing; a
        conflict, frames beyond the end, or a gap beside misplaced frames mean that the
        values held may be the other sender's.
        """
        w = self.wire
        beyond = sum(1 for i in self.future if i * w.period_ns >= end_ns)
        if not (self.conflicts or beyond or (self.future and self.foreign)):
            return
        what = []
        if self.foreign:
            what.append(f"{self.foreign} frames with sample indexes {w.producer} cannot have sent (not a frame "
                        f"boundary, or a second, different frame for the same samples)")
        if beyond:
            what.append(f"{beyond} frames for samples after {w.producer} ended")
        raise SecondSender(
            f"wire {w.name!r} (ID 0x{w.can_id:X} on bus {w.bus!r}) has a second sender besides {w.producer}: "
            f"{'; '.join(what)}. Its values cannot be trusted: take the other sender off the bus (hilbridge "
            "monitor shows the traffic) and rerun")

    def counts(self) -> dict[str, int]:
        return {"samples": self.n, "frames": self.frames, "duplicates": self.duplicates,
                "reordered": self.reordered, "gaps_open": len(self.future), "foreign": self.foreign}


@dataclass
class ArrivalStamp:
    """When the frame being filed arrived (``CLOCK_MONOTONIC`` ns), and the run's epoch (None before it is known).

    Owned by the real-time runtime, which sets ``ns`` before it hands a frame over; read
    by its :class:`LatestValueStore` s to measure each frame's link latency.
    """

    ns: int = 0
    epoch_ns: int | None = None


class LatestValueStore(SampleBuffer):
    """Real time: one input wire's received samples, the last value held over gaps and for samples not yet received."""

    def __init__(self, wire: StreamWire, arrival: ArrivalStamp) -> None:
        super().__init__(wire)
        self.arrival = arrival
        self.counter = SampleCounter()
        self.latency = Distribution()  # ns, bounded: a session of hours costs what one of seconds does
        self.stale_reads = 0
        self.late_frames = 0  # arrived after a later frame: their samples were already held over
        self.held_samples = 0  # samples never received, held at the last value

    @property
    def duplicates(self) -> int:
        return self.counter.duplicated

    @property
    def reordered(self) -> int:
        return self.counter.reordered

    def receive(self, data: bytes | bytearray) -> None:
        if len(data) < self.need:
            self.codec.decode(data)  # raises FrameError naming the wire and the lengths
        index = self.counter.accept(data[0] | (data[1] << 8), self.shape[0])
        epoch = self.arrival.epoch_ns
        if epoch is not None:
            self.latency.append(self.arrival.ns - epoch - index * self.period_ns)
        if index == self.n:  # the usual case: the next frame, in order
            self.frames += 1
            self._push_raw(data)
        else:
            self.store(index, self._values(data))

    def store(self, index: int, values: ArrayF) -> None:
        """File the samples of a frame whose first sample is ``index``: hold gaps, drop late frames."""
        if self.raw:
            self.materialize()
        self.frames += 1
        if index < self.n:
            self.late_frames += 1
            return
        if index > self.n:
            gap = index - self.n
            self._append(np.repeat(self.data[self.n - self.first][None, :], gap, axis=0))  # hold the last value
            self.held_samples += gap
        self._append(values)

    def horizon_ns(self) -> int:
        return INF  # nothing waits in real time

    def read(self, idx: npt.NDArray[np.int64]) -> ArrayF:
        """Values of samples ``idx``: zero before the first, the latest one for those not received."""
        if self.raw:
            self.materialize()
        n, first = self.n, self.first
        if idx.size and int(idx.max()) >= n:
            self.stale_reads += int(np.count_nonzero(idx >= n))
        if first and idx.size and int(idx.min()) + 1 - first < 0:
            raise self._dropped(int(idx.min()) + 1 - first)
        # row idx + 1 − first of data, clipped to [0, n − first]: zero before the first, the latest after it
        return self.data[: n - first + 1].take(idx + 1 - first, axis=0, mode="clip")

    def sample(self, t_ns: npt.ArrayLike) -> ArrayF:
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if t.size > SMALL_READ:
            return self.read((t - self.latency_ns) // self.period_ns)
        if self.raw:
            self.materialize()
        first = self.first
        n, shift, period = self.n - first, self._row_shift, self.period_ns
        rows = [(x + shift) // period - first for x in t.tolist()]  # sample index + 1 − first
        if rows and (max(rows) > n or min(rows) < 0):
            if first and min(rows) < 0:
                raise self._dropped(min(rows))
            stale = sum(1 for r in rows if r > n)
            self.stale_reads += stale
            rows = [0 if r < 0 else n if r > n else r for r in rows]
        return self.data.take(rows, axis=0)

    def at(self, t_ns: int) -> ArrayF:
        if self.raw:
            self.materialize()
        idx = (t_ns - self.latency_ns) // self.period_ns
        if idx >= self.n:
            self.stale_reads += 1
            idx = self.n - 1
        row = max(idx, -1) + 1 - self.first
        if row < 0:
            raise self._dropped(row)
        return self.data[row].copy()

    def end(self, t_ns: int) -> None:
        self.end_ns = t_ns  # gaps are already held over

    def counts(self) -> dict[str, int]:
        return {"samples": self.n, "frames": self.frames, "duplicates": self.duplicates,
                "reordered": self.reordered, "gaps_open": 0, "foreign": 0}


#: Blocks of up to this many values (samples × channels) are encoded in plain Python: on
#: the few samples of one servo period that is several times cheaper than numpy's per-call cost.
SMALL_BLOCK_VALUES = 16


@dataclass
class OutStream:
    """One output wire: samples the device emitted, packed into frames once a frame is complete.

    ``take_frames`` encodes every complete frame pending, all at once (one servo period's
    worth per call): counts = ``rint(value · counts_per_unit)`` as the converter does
    (:meth:`protocols.frames.StreamCodec.to_counts`), clipped at the rails (then saturated);
    each frame is the 16-bit index of its first sample, the counts, and CAN FD padding.
    """

    wire: StreamWire
    codec: StreamCodec
    bus: can.BusABC
    pending: list[ArrayF] = field(default_factory=list)
    pending_n: int = 0
    next_index: int = 0  # index of the first pending sample
    saturated: int = 0

    def __post_init__(self) -> None:
        w = self.wire
        self.dlc = self.codec.dlc
        self.is_fd = self.codec.is_fd
        self.pad = b"\x00" * (self.dlc - w.payload_bytes)
        self.counts_per_unit, self.count_lo, self.count_hi = self.codec.count_range()
        self.samples_per_frame = w.samples_per_frame
        self.period_ns = w.period_ns
        self.values_per_frame = w.samples_per_frame * len(w.channels)
        self._symmetric = self.count_lo == -self.count_hi - 1  # two's complement: one |x| test
        # index, counts, padding: one struct per frame for the small-block path
        self._frame = struct.Struct("<H" + np.dtype(w.dtype).char * self.values_per_frame + "x" * len(self.pad))

    def end_time_ns(self) -> int:
        """Samples with time < this have been emitted."""
        return (self.next_index + self.pending_n) * self.wire.period_ns

    def take_frames(self) -> tuple[list[bytes], bool]:
        """The data bytes of every complete frame pending (removed from ``pending``), and whether
        a value was clipped at the converter's rails."""
        spf = self.samples_per_frame
        pending = self.pending
        block = np.concatenate(pending) if len(pending) > 1 else pending[0]
        n_frames = len(block) // spf
        full = n_frames * spf
        part = block if full == len(block) else block[:full]
        first = self.next_index
        frames = self._pack_small(part, first, n_frames) if part.size <= SMALL_BLOCK_VALUES else None
        saturated = False
        if frames is None:
            frames, saturated = self._pack(part, first, n_frames)
        self.next_index = first + full
        rest = block[full:]
        self.pending = [rest] if len(rest) else []
        self.pending_n = len(rest)
        return frames, saturated

    def _pack_small(self, part: ArrayF, first: int, n_frames: int) -> list[bytes] | None:
        """Python floats: the same IEEE product and round-half-even as numpy's ``rint``; None
        if a value is not finite or off the rails (the general path saturates it)."""
        flat = part.ravel().tolist()
        k = self.counts_per_unit
        try:
            vals = [round(x * k) for x in flat] if k != 1.0 else [round(x) for x in flat]
        except (ValueError, OverflowError):  # NaN, inf
            return None
        if not (self.count_lo <= min(vals) and max(vals) <= self.count_hi):
            return None
        pack, per, spf = self._frame.pack, self.values_per_frame, self.samples_per_frame
        return [pack((first + j * spf) & 0xFFFF, *vals[j * per:(j + 1) * per]) for j in range(n_frames)]

    def _pack(self, part: ArrayF, first: int, n_frames: int) -> tuple[list[bytes], bool]:
        # StreamCodec.to_counts inlined for the in-range case (the same rint and limits)
        k = self.counts_per_unit
        raw = np.rint(part * k) if k != 1.0 else np.rint(part)
        if self._symmetric:
            ok = float(np.abs(raw).max()) <= self.count_hi  # NaN compares False
        else:
            ok = self.count_lo <= raw.min() and raw.max() <= self.count_hi
        if ok:
            counts, saturated = raw, False
        else:
            counts, saturated = self.codec.to_counts(part)
        payload = counts.astype(self.wire.dtype).tobytes()
        size = len(payload) // n_frames
        spf, pad = self.samples_per_frame, self.pad
        return [((first + j * spf) & 0xFFFF).to_bytes(2, "little") + payload[j * size:(j + 1) * size] + pad
                for j in range(n_frames)], saturated
