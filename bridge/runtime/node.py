"""The node runtime: binds one device to its buses and advances it in virtual time.

Virtual time (the default) is conservative and deterministic:

* every stream frame carries its producer's sample index, so a consumer knows exactly
  which instant each value belongs to;
* a node advances its device to ``t`` only once it holds every input up to
  ``t - latency`` of that link (and every event its producers might still send
  before ``t - latency``); arrival order and host speed cannot change a result.

Event frames (control, conditions, heartbeat, fault) carry their producer's time in µs.
A frame of producer P stamped ``s`` *promises* that P will send no event stamped before
``s`` on that bus (frames of one producer on one bus arrive in order), so events are
applied at exactly ``stamp + latency``. Heartbeats keep promises moving when a producer
has nothing else to say, and a final heartbeat in state STOPPED or FAULT ends its streams.

The same runtime runs one node per process (``run()``, blocking on the bus it is
starved on) or many nodes cooperatively in one process (:mod:`bridge.runtime.schedulers`).

Extension points
----------------
A runtime with other rules (real time, :mod:`bridge.runtime.realtime`) is built from the
documented parts below, never from this module's private names:

* the **input store** (``input_store``, a class or factory following
  :class:`bridge.runtime.streams.InputStore`): how an input wire files its frames and answers
  the device's reads;
* three **frame hooks**, called by :meth:`NodeRuntime.receive` for every frame read from a
  bus, in the manner of python-can's ``BusABC._recv_internal`` (the base calls them, a
  subclass overrides them and calls ``super()``): :meth:`NodeRuntime.handle_stream_frame`,
  :meth:`NodeRuntime.handle_event_frame`, :meth:`NodeRuntime.handle_error_frame`;
* the **stepping primitives** a loop is made of: :meth:`NodeRuntime.run_soon_calls`,
  :meth:`NodeRuntime.apply_events`, :meth:`NodeRuntime.advance_to`,
  :meth:`NodeRuntime.end_producer`, :meth:`NodeRuntime.inputs_ended`,
  :meth:`NodeRuntime.finish`, and the node's physical buses, :attr:`NodeRuntime.links`.

A scheduler that reads frames itself hands them over with :meth:`NodeRuntime.deliver`
(any frame) or :meth:`NodeRuntime.deliver_stream` (a stream frame whose wire it looked up).
"""

from __future__ import annotations

import logging
import queue
import select
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import can
import numpy as np
import numpy.typing as npt

from bridge.runtime.bounded import FAULTS_KEPT, NoteLog
from bridge.runtime.streams import (
    INF,
    MAX_GAP_FRAMES,
    InputStore,
    InStream,
    LostSamples,
    OutStream,
    SecondSender,
    StreamReadError,
)
from bridge.runtime.traffic import TrafficLog
from bridge.transports.message import WireMessage
from firmware_sim.base import ArrayF, Device, DeviceState, Inputs, LogBook, Outputs
from protocols.counters import unwrap
from protocols.errors import FrameError, HilbridgeError
from protocols.frames import (
    SEVERITY_FATAL,
    Event,
    EventCodec,
    Fault,
    FaultCode,
    Heartbeat,
    NodeState,
    StreamCodec,
)
from protocols.wires import EventFrame, EventKind, Harness, StreamWire

log = logging.getLogger("hilbridge.node")
#: The boot barrier waits at least this many times this node's own start-up and the slowest peer heard.
BOOT_SCALE = 4.0

#: (frame ID, extended?) -> (logical bus name, the wire or event frame with that ID there)
DispatchTable = dict[tuple[int, bool], tuple[str, StreamWire | EventFrame]]


class NodeError(HilbridgeError, RuntimeError):
    """A node cannot go on; the message says which wire or frame and why."""


class InputTimeout(NodeError):
    """A node waited too long for an input (its producer stopped sending)."""


@dataclass
class BusLink:
    """One physical bus of a node: the python-can bus and the logical harness buses it carries.

    ``table`` maps a frame's (ID, extended?) to its logical bus and wire or event frame.
    """

    bus: can.BusABC
    names: list[str] = field(default_factory=list)
    table: DispatchTable = field(default_factory=dict)

    @property
    def label(self) -> str:
        """The logical buses it carries, ``+``-joined (``control+sensor`` on one interface)."""
        return "+".join(sorted(self.names)) or "?"


def link_fds(links: list[BusLink]) -> list[int] | None:
    """The file descriptors of the links' buses, or None if one has none (python-can ``virtual``,
    an adapter without one, a link that is down): then a loop cannot ``select`` on them all."""
    fds: list[int] = []
    for link in links:
        try:
            fd = int(link.bus.fileno())
        except (NotImplementedError, AttributeError, OSError, ValueError):
            return None
        if fd < 0:
            return None
        fds.append(fd)
    return fds


class NodeRuntime(Inputs, Outputs):
    """Runs one :class:`~firmware_sim.base.Device` on python-can buses.

    ``waits_for_inputs`` (class attribute): True for virtual time, where a stream frame of a
    producer that sends us events is a promise we wait on even if we do not read the wire;
    a runtime that never waits (real time) sets it False and is not sent such frames.

    Parameters
    ----------
    device : the device to run
    harness : the wiring (which wires it consumes and produces, on which buses)
    buses : logical bus name -> python-can bus. Several logical buses may share one
        physical bus object (IDs are unique across the harness).
    input_timeout_s : wall-clock seconds without progress before :class:`InputTimeout`
    heartbeat_hz : heartbeat rate in virtual time
    clock : monotonic clock in seconds (injectable for tests)
    on_frame : optional callback ``(bus_name, message, sent)`` for recorders/monitors
    input_store : the store of each input wire, ``input_store(wire)`` (an
        :class:`~bridge.runtime.streams.InputStore`; default the virtual-time
        :class:`~bridge.runtime.streams.InStream`)
    boot_timeout_s : wall-clock seconds the boot barrier waits for peers at least (``inf``: for ever);
        see :meth:`boot_barrier`
    booted_s : wall-clock seconds this node took to start (process start to here), which the
        boot barrier scales with
    """

    waits_for_inputs: ClassVar[bool] = True

    def __init__(
        self,
        device: Device,
        harness: Harness,
        buses: Mapping[str, can.BusABC],
        *,
        input_timeout_s: float = 10.0,
        heartbeat_hz: float = 100.0,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[str, can.Message, bool], None] | None = None,
        input_store: Callable[[StreamWire], InputStore] = InStream,
        boot_timeout_s: float = 60.0,
        booted_s: float = 0.0,
    ) -> None:
        self.device = device
        self.boot_timeout_s = boot_timeout_s
        self.booted_s = booted_s
        self._boot_limit_s = 0.0  # what the boot barrier allowed in the end (check_timeout's first frames)
        self.name = device.name
        self.harness = harness
        self.input_timeout_s = input_timeout_s
        self.clock = clock
        self.on_frame = on_frame
        self.t_done_ns = 0
        self.frames_sent = 0
        self.sent_by_bus: Counter[int] = Counter()  # id(physical bus) -> frames sent on it
        self.frames_received = 0
        #: Frames this node sent: (bus, 10 ms window of virtual time, dlc, fd, extended) -> count.
        self.traffic = TrafficLog(harness)  # bounded: the open 10 ms window in memory, the rest a log table
        self.frame_errors: list[str] = []  # the first 1000 texts
        self.frame_error_count = 0
        #: Frames with this node's own IDs, from someone else (a second sender as us), by frame name.
        self.foreign_frames: Counter[str] = Counter()
        self.notes = NoteLog()  # bounded: the first and the latest notes of a long session
        self.faults: list[tuple[str, Fault]] = []
        #: Events applied after their instant had passed (real time only; 0 in virtual time).
        self.late_events = 0
        #: CPU and wall seconds of :meth:`run`'s loop (one node per process; 0 otherwise).
        self.loop_cpu_s = 0.0
        self.loop_wall_s = 0.0
        self._hb_period_ns = round(1e9 / heartbeat_hz)
        self._next_hb_ns = 0
        self._hb_counter = 0
        self._finished_sent = False
        self._last_progress = clock()

        needed = harness.buses_of(self.name)
        missing = [b for b in needed if b not in buses]
        if missing:
            raise NodeError(f"node {self.name!r} needs buses {sorted(missing)} that were not given")
        self.buses = {b: buses[b] for b in needed}
        #: The node's physical buses; a shared physical bus carries several logical ones.
        self.links: list[BusLink] = []
        for bus_name, bus in self.buses.items():
            link = next((x for x in self.links if x.bus is bus), None)
            if link is None:
                link = BusLink(bus)
                self.links.append(link)
            link.names.append(bus_name)
            for item in harness.on_bus(bus_name):
                link.table[(item.can_id, item.extended if isinstance(item, StreamWire) else False)] = (bus_name, item)

        # Buses that can write several frames in one go (the hub client): used per device step.
        self._batching = [x.bus for x in self.links if hasattr(x.bus, "begin_batch") and hasattr(x.bus, "end_batch")]
        self.inputs: dict[str, InputStore] = {w.name: input_store(w) for w in harness.inputs_of(self.name)}
        for store in self.inputs.values():  # a store keeps what the device can still read from here on
            store.done_ns = self._done_ns
        self.outputs = {
            w.name: OutStream(w, StreamCodec(w), self.buses[w.bus]) for w in harness.outputs_of(self.name)
        }
        self._event_codecs = {e.name: EventCodec(e) for e in harness.events}
        hb = f"heartbeat_{self.name}"
        self._hb_frame = hb if hb in self._event_codecs else None  # our heartbeat, if the harness has one
        self._event_frames = {e.name: e for e in harness.events}
        self._my_events = {e.name for e in harness.events if self.name in e.consumers}
        # Producers whose events this node consumes: (producer, bus) -> latency of their events.
        self._promisers: dict[tuple[str, str], int] = {}
        for e in harness.events:
            if self.name in e.consumers and e.kind in (EventKind.CONTROL, EventKind.CONDITIONS):
                key = (e.producer, e.bus)
                self._promisers[key] = max(self._promisers.get(key, 0), e.latency_ns)
        self._promise_ns: dict[tuple[str, str], int] = {k: 0 for k in self._promisers}
        self._promising_wires = {w.name for w in harness.wires if (w.producer, w.bus) in self._promisers}
        # Stream wires whose frames promise one sample period more (events aligned to them).
        self._aligned = {e.aligned_to for e in harness.events if e.aligned_to}
        # Do others wait on events of ours that no stream frame of ours promises? Then send
        # null messages (heartbeats carrying our time) whenever we are starved.
        self._null_messages = any(
            e.producer == self.name and e.consumers and e.aligned_to is None
            and e.kind in (EventKind.CONTROL, EventKind.CONDITIONS)
            for e in harness.events
        )
        self._last_promise_us = -1
        self._ended: set[str] = set()
        self._pending_events: list[tuple[int, int, str, Event]] = []  # (t_eff, seq, frame, event)
        self._event_seq = 0
        self._soon: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn()`` in this node's loop at its next :meth:`poll`, between two advances.

        Thread-safe: the way another thread (the PMAC host link) acts on the device. ``fn``
        must not raise; a callable queued by a running one waits for the following poll.
        """
        self._soon.put(fn)

    def run_soon_calls(self) -> None:
        """Run the callables queued by :meth:`call_soon` (a loop does this between two advances)."""
        for _ in range(self._soon.qsize()):  # host-link commands (call_soon), between advances
            self._soon.get_nowait()()

    # -- Inputs ----------------------------------------------------------------------------
    def sample(self, wire: str, t_ns: npt.ArrayLike) -> ArrayF:
        try:
            return self.inputs[wire].sample(t_ns)
        except StreamReadError as exc:
            raise NodeError(f"{self.name}: {exc}") from None

    def at(self, wire: str, t_ns: int) -> ArrayF:
        try:
            return self.inputs[wire].at(t_ns)
        except StreamReadError as exc:
            raise NodeError(f"{self.name}: {exc}") from None

    # -- Outputs ---------------------------------------------------------------------------
    def emit(self, wire: str, values: npt.ArrayLike) -> None:
        o = self.outputs.get(wire)
        if o is None:
            raise NodeError(f"{self.name}: emits {wire!r}, which the harness does not give it as an output")
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.shape[1] != len(o.wire.channels):
            raise NodeError(f"{self.name}: {wire!r} has {len(o.wire.channels)} channels, got {arr.shape[1]}")
        o.pending.append(arr)
        o.pending_n += len(arr)
        # Frames leave after advance() returns, so events sent during a tick always precede
        # the stream frames of that tick (what makes a stream frame a promise).

    def _flush(self, o: OutStream) -> None:
        """Send every complete frame ``o`` holds (one servo period's worth, encoded at once)."""
        if o.pending_n < o.samples_per_frame:
            return
        first = o.next_index
        frames, saturated = o.take_frames()
        if saturated:
            o.saturated += 1
            if o.saturated == 1:
                self.note(first * o.period_ns, f"{o.wire.name}: output saturated at the converter rails")
        wire = o.wire
        can_id, ext, fd, bus_name = wire.can_id, wire.extended, o.is_fd, wire.bus
        send, on_frame, make = o.bus.send, self.on_frame, WireMessage.frame
        for data in frames:
            msg = make(can_id, ext, data, fd)
            send(msg)
            if on_frame is not None:
                on_frame(bus_name, msg, True)
        n_frames = len(frames)
        self.frames_sent += n_frames
        self.sent_by_bus[id(o.bus)] += n_frames
        self.traffic.add(bus_name, self.t_done_ns, o.dlc, fd, ext, n_frames)

    def send(self, frame: str, event: Event) -> None:
        ef = self._event_frames.get(frame) or self.harness.event(frame)  # the latter raises for unknown names
        if ef.producer != self.name:
            raise NodeError(f"{self.name}: sends {frame!r}, which belongs to {ef.producer!r}")
        data = self._event_codecs[frame].encode(event)
        self._send(self.buses[ef.bus], ef.bus, WireMessage.frame(ef.can_id, False, data, False))

    def produces(self, frame: str) -> bool:
        """True if the harness has an event frame ``frame`` and this node is its producer."""
        ef = self._event_frames.get(frame)
        return ef is not None and ef.producer == self.name

    def note(self, t_ns: int, text: str) -> None:
        self.notes.append((t_ns, text))
        log.info("%s t=%.6f s: %s", self.name, t_ns / 1e9, text)

    def _send(self, bus: can.BusABC, bus_name: str, msg: can.Message) -> None:
        bus.send(msg)
        self.frames_sent += 1
        self.sent_by_bus[id(bus)] += 1
        self.traffic.add(bus_name, self.t_done_ns, len(msg.data), msg.is_fd, msg.is_extended_id, 1)
        if self.on_frame is not None:
            self.on_frame(bus_name, msg, True)

    # -- receiving -------------------------------------------------------------------------
    def drain(self, link: BusLink, timeout: float = 0.0) -> int:
        """Read every frame ``link`` holds (waiting up to ``timeout`` s for the first); the count."""
        got = 0
        bus = link.bus
        msg = bus.recv(timeout)
        while msg is not None:
            got += 1
            self.receive(msg, link)
            msg = bus.recv(0.0)
        return got

    def receive(self, msg: can.Message, link: BusLink) -> None:
        """One frame read from ``link``: counted, looked up and handed to its hook.

        Error frames go to :meth:`handle_error_frame`, stream frames to
        :meth:`handle_stream_frame`, event frames to :meth:`handle_event_frame`; remote
        frames and unknown IDs are counted (the latter named in ``frame_errors``). A
        malformed frame is counted and named, never raised.
        """
        self.frames_received += 1
        if msg.is_error_frame:
            self.handle_error_frame(link, msg)
            return
        if msg.is_remote_frame:
            return
        entry = link.table.get((msg.arbitration_id, msg.is_extended_id))
        if entry is None:
            self._frame_error(f"unknown ID 0x{msg.arbitration_id:X} (not in the harness): ignored")
            return
        bus_name, item = entry
        if self.on_frame is not None:
            self.on_frame(bus_name, msg, False)
        try:
            if isinstance(item, StreamWire):
                self.handle_stream_frame(item, msg.data)
            else:
                self.handle_event_frame(item, msg.data)
        except FrameError as exc:
            self._frame_error(str(exc))

    def deliver_stream(self, wire: StreamWire, data: bytes | bytearray) -> None:
        """A stream frame of ``wire`` read by someone else (a scheduler that looked the wire up itself).

        Same as :meth:`receive` for a plain stream frame, without the lookups; a node with
        an ``on_frame`` callback must get the frame through :meth:`receive` instead.
        """
        self.frames_received += 1
        try:
            self.handle_stream_frame(wire, data)
        except FrameError as exc:
            self._frame_error(str(exc))

    # -- the frame hooks ---------------------------------------------------------------------
    def handle_stream_frame(self, wire: StreamWire, data: bytes | bytearray) -> None:
        """Hook: a stream frame of ``wire`` arrived (``data``: index header + payload).

        The base takes the promise the frame carries (if its producer sends us events) and
        files it in the wire's input store. Raise ``FrameError`` for a malformed frame.
        Override to observe frames; call ``super().handle_stream_frame(wire, data)``.
        """
        if wire.name in self._promising_wires:
            self._promise(wire.producer, wire.bus, None, wire, data)
        s = self.inputs.get(wire.name)
        if s is not None:
            try:
                s.receive(data)
            except SecondSender as exc:
                raise NodeError(f"{self.name}: {exc}") from None
            except LostSamples as exc:
                raise NodeError(f"{self.name}: wire {exc.wire!r} lost samples {exc.first} to {exc.last} on the "
                                f"link ({MAX_GAP_FRAMES} frames after them arrived): the run cannot be "
                                "reproduced; check the bus for dropped frames (hilbridge monitor) and rerun") from None
        elif wire.producer == self.name:
            self._own_id_from_elsewhere(wire)

    def handle_event_frame(self, ef: EventFrame, data: bytes | bytearray) -> None:
        """Hook: an event frame ``ef`` (control, conditions, heartbeat, fault) arrived.

        The base decodes it, takes the promise it carries, ends its producer's streams on a
        final heartbeat (STOPPED or FAULT), records faults and queues the events this node
        consumes at ``stamp + latency``. Raise ``FrameError`` for a malformed frame.
        Override to observe events; call ``super().handle_event_frame(ef, data)``.
        """
        if ef.producer == self.name:
            self._own_id_from_elsewhere(ef)
            return
        event = self._event_codecs[ef.name].decode(data)
        stamp_ns = event.time_us * 1000
        if ef.kind is EventKind.HEARTBEAT:
            assert isinstance(event, Heartbeat)
            self._promise(ef.producer, ef.bus, stamp_ns)
            if event.state in (NodeState.STOPPED, NodeState.FAULT) and ef.producer not in self._ended:
                self.end_producer(ef.producer, stamp_ns, event.state)
            return
        if ef.kind is EventKind.FAULT:
            assert isinstance(event, Fault)
            if len(self.faults) < FAULTS_KEPT:  # every fault is noted; the first ones are kept as events
                self.faults.append((ef.producer, event))
            self.note(stamp_ns, f"fault from {ef.producer}: code 0x{int(event.code):04X} detail {event.detail}")
        if ef.name in self._my_events:
            self._event_seq += 1
            self._pending_events.append((stamp_ns + ef.latency_ns, self._event_seq, ef.name, event))
            self._pending_events.sort()
        self._promise(ef.producer, ef.bus, stamp_ns)

    def handle_error_frame(self, link: BusLink, msg: can.Message) -> None:
        """Hook: the interface of ``link`` reported an error frame (``msg.is_error_frame``).

        The base ignores it (it is counted in ``frames_received``); the real-time runtime
        classifies it and notes bus-off.
        """

    def _frame_error(self, text: str) -> None:
        self.frame_error_count += 1
        if len(self.frame_errors) < 1000:
            self.frame_errors.append(text)
        if len(self.frame_errors) <= 10:
            log.warning("%s: %s", self.name, text)

    def _own_id_from_elsewhere(self, item: StreamWire | EventFrame) -> None:
        """A frame with one of our own IDs arrived: nobody but us may send it (buses do not echo
        a sender's frames), so another sender uses our ID. Counted, named once, ignored."""
        self.foreign_frames[item.name] += 1
        if self.foreign_frames[item.name] == 1:
            log.warning("%s: received a frame with its own ID 0x%X (%s) on bus %r: another sender on the bus "
                        "uses %s's IDs (ignored; hilbridge monitor shows the bus)", self.name, item.can_id,
                        item.name, item.bus, self.name)

    def _promise(self, producer: str, bus: str, t_ns: int | None, wire: StreamWire | None = None,
                 data: bytes | bytearray | None = None) -> None:
        key = (producer, bus)
        if key not in self._promise_ns:
            return
        if t_ns is None:  # a stream frame promises up to its last sample's time
            assert wire is not None and data is not None  # internal: called by handle_stream_frame
            low = int.from_bytes(bytes(data[:2]), "little")
            approx = self._promise_ns[key] // wire.period_ns
            last = unwrap(low, approx) + wire.samples_per_frame - 1
            t_ns = (last + (1 if wire.name in self._aligned else 0)) * wire.period_ns
        if t_ns > self._promise_ns[key]:
            self._promise_ns[key] = t_ns

    # -- producers ending ------------------------------------------------------------------
    def end_producer(self, producer: str, t_ns: int, state: NodeState) -> None:
        """``producer`` ended at ``t_ns`` (its final heartbeat, or lost): its inputs hold their last value.

        Raises :class:`NodeError` if one of its wires has samples missing that can no longer arrive.
        """
        self._ended.add(producer)
        for s in self.inputs.values():
            if s.wire.producer == producer:
                try:
                    s.end(t_ns)
                except SecondSender as exc:
                    raise NodeError(f"{self.name}: {producer} ended, but {exc}") from None
                except LostSamples as exc:
                    raise NodeError(
                        f"{self.name}: {producer} ended, but wire {exc.wire!r} lost samples {exc.first} to "
                        f"{exc.last} on the link (frames after them arrived): the run cannot be "
                        "reproduced; check the bus for dropped frames (hilbridge monitor) and rerun"
                    ) from None
        for key in self._promise_ns:
            if key[0] == producer:
                self._promise_ns[key] = max(self._promise_ns[key], t_ns)
        self.note(t_ns, f"{producer} ended ({state.name})")

    @property
    def ended_producers(self) -> frozenset[str]:
        """The producers whose streams have ended (final heartbeat, or declared lost)."""
        return frozenset(self._ended)

    # -- advancing -------------------------------------------------------------------------
    def horizon_ns(self) -> tuple[int, str]:
        """How far the device may advance now, and what limits it."""
        h, why, _ = self._horizon()
        return h, why

    def _horizon(self) -> tuple[int, str, str | None]:
        h, limit, promiser = self._limit()
        if promiser is not None:
            return h, f"events from {promiser[0]} on bus {promiser[1]!r}", promiser[1]
        if limit is not None:
            w = limit.wire
            return h, f"wire {w.name!r} from {w.producer} (holding {limit.n} samples)", w.bus
        return h, "nothing", None

    def _limit(self) -> tuple[int, InputStore | None, tuple[str, str] | None]:
        """(horizon, the input that sets it or None, the event promiser that sets it or None)."""
        h, limit, promiser = INF, None, None
        for s in self.inputs.values():
            hs = s.horizon_ns()
            if hs < h:
                h, limit = hs, s
        for key, lat in self._promisers.items():
            hp = self._promise_ns[key] + lat
            if hp < h:
                h, promiser = hp, key
        return h, limit, promiser

    def inputs_ended(self) -> bool:
        """True if every producer this node reads from (streams or events) has ended."""
        producers = {s.wire.producer for s in self.inputs.values()} | {k[0] for k in self._promisers}
        return bool(producers) and producers <= self._ended

    @property
    def has_pending_events(self) -> bool:
        """Events received and not yet applied to the device."""
        return bool(self._pending_events)

    def advance_available(self) -> bool:
        """Advance the device as far as its inputs allow; True if it moved."""
        if self.device.finished:
            return False
        h = self._limit()[0]
        if h <= self.t_done_ns:
            if self.inputs_ended() and not self._pending_events:
                self.note(self.t_done_ns, "all inputs ended: stopping")
                self.device.state = DeviceState.DONE
                self.finish()
                return True
            return False
        moved = self.apply_events(h) > 0
        if not self.device.finished and h < INF:
            self.advance_to(h)
            moved = True
        if self.device.finished:
            self.finish()
        return moved

    def apply_events(self, before_ns: int) -> int:
        """Apply every queued event due before ``before_ns``, in order; the number applied.

        The device is advanced to each event's instant first. An event whose instant has
        already passed (real time only) is applied at once and counted in ``late_events``.
        """
        pending = self._pending_events
        applied = 0
        while pending and pending[0][0] < before_ns and not self.device.finished:
            t_eff, _, _frame, event = pending.pop(0)
            if t_eff > self.t_done_ns:
                self.advance_to(t_eff)
            elif t_eff < self.t_done_ns:
                self.late_events += 1
            self.device.on_event(t_eff, event, self)
            applied += 1
        return applied

    def advance_to(self, t_ns: int) -> None:
        """Run the device to ``t_ns`` and send what it produced (frames, heartbeats that fell due).

        Every output must then hold each sample with time < ``t_ns`` (a device contract).
        """
        self.device.advance(t_ns, self, self)
        self.t_done_ns = t_ns
        if not self.device.finished:
            for o in self.outputs.values():
                need = -(-t_ns // o.period_ns)  # samples with k*T < t_ns
                if o.next_index + o.pending_n < need:
                    raise NodeError(
                        f"{self.name}: after advancing to {t_ns} ns, wire {o.wire.name!r} holds "
                        f"{o.next_index + o.pending_n} samples, needs {need} "
                        "(a device must emit every sample with t < t_end)"
                    )
        # everything one step produced leaves in one write per bus (hub clients): one wake-up
        # of each receiver per step, not one per frame
        batching = self._batching
        for b in batching:
            b.begin_batch()
        try:
            for o in self.outputs.values():
                if o.pending_n >= o.samples_per_frame:  # else _flush has nothing to send
                    self._flush(o)
            while self._next_hb_ns <= self.t_done_ns:
                self._heartbeat(NodeState.RUNNING, self._next_hb_ns)
                self._next_hb_ns += self._hb_period_ns
        finally:
            for b in batching:
                b.end_batch()

    def next_output_ns(self) -> int:
        """How far the device must advance before anything new leaves this node: the end of
        the next frame of any output wire, or the next heartbeat (ns)."""
        t = self._next_hb_ns + 1 if self._hb_frame is not None else INF
        for o in self.outputs.values():
            # frames are flushed after every step: the next one ends at sample next_index + spf − 1
            t = min(t, (o.next_index + o.samples_per_frame - 1) * o.period_ns + 1)
        return t

    def needed_sources(self) -> set[tuple[str, str]]:
        """The (producer, logical bus) pairs, producers still running, whose frames this node
        needs before it can reach :meth:`next_output_ns` (an advance short of it sends nothing)."""
        target = self.next_output_ns()
        need = {(s.wire.producer, s.wire.bus) for s in self.inputs.values() if s.horizon_ns() < target}
        need.update(k for k, lat in self._promisers.items() if self._promise_ns[k] + lat < target)
        return {k for k in need if k[0] not in self._ended}

    def _heartbeat(self, state: NodeState, t_ns: int) -> None:
        name = self._hb_frame
        if name is None:
            return
        self._hb_counter += 1
        self._last_promise_us = max(self._last_promise_us, t_ns // 1000)
        self.send(name, Heartbeat(state, 0, self._hb_counter, t_ns // 1000))

    def _null_message(self) -> bool:
        """When starved, tell others how far we got (Chandy-Misra null message)."""
        if not self._null_messages or self.t_done_ns // 1000 <= self._last_promise_us:
            return False
        self._heartbeat(NodeState.RUNNING, self.t_done_ns)
        return True

    def finish(self) -> None:
        """End this node's streams: pad and send the last partial frames, send the final heartbeat (once)."""
        if self._finished_sent:
            return
        self._finished_sent = True
        for o in self.outputs.values():
            if o.pending_n:
                self._pad_and_flush(o)
        state = NodeState.FAULT if self.device.state is DeviceState.FAULT else NodeState.STOPPED
        self._heartbeat(state, self.t_done_ns)

    def _pad_and_flush(self, o: OutStream) -> None:
        """Complete the last partial frame by holding the last value (the DAC keeps its output)."""
        n = o.wire.samples_per_frame - o.pending_n % o.wire.samples_per_frame
        if n < o.wire.samples_per_frame:
            last = o.pending[-1][-1:]
            o.pending.append(np.repeat(last, n, axis=0))
            o.pending_n += n
        self._flush(o)

    # -- loops -----------------------------------------------------------------------------
    def link_of(self, bus: can.BusABC) -> BusLink:
        """The :class:`BusLink` of one of this node's physical buses."""
        for link in self.links:
            if link.bus is bus:
                return link
        raise NodeError(f"{self.name}: bus {bus!r} is not one of this node's buses")

    def deliver(self, bus: can.BusABC, msg: can.Message) -> None:
        """Hand over a frame read from ``bus`` by someone else (the shared in-process scheduler)."""
        self.receive(msg, self.link_of(bus))

    def ignored_ids(self, bus: can.BusABC) -> frozenset[int]:
        """Stream IDs on ``bus`` this node neither reads nor takes promises from.

        Handing such a frame over would only count it; a scheduler that fans frames out
        itself may skip them (:func:`bridge.runtime.schedulers.run_shared_bus`).
        """
        promising = self._promising_wires if self.waits_for_inputs else set()
        return frozenset(
            cid for (cid, _ext), (_bus, item) in self.link_of(bus).table.items()
            if isinstance(item, StreamWire) and item.name not in self.inputs and item.name not in promising
            and item.producer != self.name  # our own IDs only arrive from another sender: count those
        )

    def stream_wires(self, bus: can.BusABC) -> dict[int, StreamWire]:
        """Standard-ID stream wires on ``bus`` by frame ID (the fan-out's fast path)."""
        return {cid: item for (cid, ext), (_bus, item) in self.link_of(bus).table.items()
                if not ext and isinstance(item, StreamWire)}

    def ignore_unread(self) -> None:
        """Ask every bus of ours that can filter (``ignore_ids``: the hub client, an in-process port)
        to drop the stream IDs we neither read nor take promises from. Only for buses that are ours
        alone (one node per process, or a co-located member's port)."""
        for link in self.links:
            if hasattr(link.bus, "ignore_ids"):
                link.bus.ignore_ids(self.ignored_ids(link.bus))

    def poll(self, drain: bool = True) -> bool:
        """Drain every bus without blocking and advance; True if anything happened."""
        self.run_soon_calls()
        got = 0
        if drain:
            for link in self.links:
                got += self.drain(link)
        moved = self.advance_available()
        if not got and not moved:
            moved = self._null_message()
        if got or moved:
            self._last_progress = self.clock()
        return bool(got or moved)

    @property
    def finished(self) -> bool:
        """The device finished and this node's final frames and heartbeat went out."""
        return self.device.finished and self._finished_sent

    def waiting_for(self) -> str:
        _, why = self.horizon_ns()
        return why

    def check_timeout(self) -> None:
        """Raise InputTimeout if nothing moved for the input timeout.

        Until every input has its first sample, the wait is still the start of the run (a
        producer's first step can cost seconds more than the others: lazy imports, compiling
        its kernels on a busy machine), so the boot allowance applies as well: the longer of
        ``run.input_timeout_s`` and the boot barrier's limit.
        """
        waited = self.clock() - self._last_progress
        starting = any(s.n == 0 and s.end_ns is None for s in self.inputs.values())
        limit = max(self.input_timeout_s, self._boot_limit_s) if starting else self.input_timeout_s
        if waited > limit:
            _, why = self.horizon_ns()
            setting = "run.input_timeout_s or run.boot_timeout_s (its first frames)" if starting else \
                "run.input_timeout_s"
            raise InputTimeout(
                f"node {self.name!r} waited {limit:g} s at t = {self.t_done_ns / 1e9:.6f} s "
                f"for {why}: is its producer running and on the same bus? If it is only slow (a busy "
                f"machine), raise {setting}"
            )

    def _link_named(self, bus_name: str | None) -> BusLink:
        if bus_name is not None:
            return self.link_of(self.buses[bus_name])
        return self.links[0]

    def peers(self) -> dict[str, set[str]]:
        """Bus name -> the other nodes that send something on it."""
        out: dict[str, set[str]] = {}
        for name in self.buses:
            out[name] = {x.producer for x in self.harness.on_bus(name) if x.producer != self.name}
        return out

    def boot_barrier(self, timeout_s: float | None = None, announce_every_s: float = 0.02) -> None:
        """Wait until every peer has been heard on every shared bus, announcing ourselves.

        Frames sent before a peer has joined its bus would be lost to it; a peer that has
        sent a frame is on the bus. Frames received meanwhile are kept (a peer that passed
        its barrier first may already be sending data).

        This waits for boot announcements, not inputs: its limit is its own
        (``timeout_s``, default :attr:`boot_timeout_s` = ``run.boot_timeout_s``; ``inf``
        waits for ever), not the in-run input timeout. It scales with what it observes:
        peers run the same software on the same machine, so the wait lasts at least
        :data:`BOOT_SCALE` times this node's own start-up (:attr:`booted_s`) and
        :data:`BOOT_SCALE` times the longest a peer heard so far took to be heard. The
        error names the setting to raise.
        """
        base = self.boot_timeout_s if timeout_s is None else timeout_s
        wanted = {(p, b) for b, ps in self.peers().items() for p in ps}
        producer_of = {(x.bus, x.can_id): x.producer for x in self.harness.items()}
        announce = [e for e in self.harness.events
                    if e.producer == self.name and e.kind is EventKind.HEARTBEAT and e.bus in self.buses]
        heard: dict[tuple[str, str], float] = {}  # (peer, bus) -> seconds into the barrier it was first heard
        start = self.clock()
        next_announce = start
        while not wanted <= heard.keys():
            now = self.clock()
            limit_s = max(base, BOOT_SCALE * self.booted_s, BOOT_SCALE * max(heard.values(), default=0.0))
            if now - start > limit_s:
                raise InputTimeout(self._boot_timeout_text(wanted, heard, now - start, base))
            if now >= next_announce:
                for e in announce:
                    self.send(e.name, Heartbeat(NodeState.BOOT, 0, 0, 0))
                next_announce = now + announce_every_s
            self.run_soon_calls()  # a host link answers while the peers boot
            for link in self.links:
                msg = link.bus.recv(0.005)
                while msg is not None:
                    for name in link.names:
                        src = producer_of.get((name, msg.arbitration_id))
                        if src is not None and src != self.name:
                            heard.setdefault((src, name), self.clock() - start)
                    self.receive(msg, link)
                    msg = link.bus.recv(0.0)
        self._boot_limit_s = max(base, BOOT_SCALE * self.booted_s, BOOT_SCALE * max(heard.values(), default=0.0))
        # One more announcement so peers still in their barrier hear us on every bus.
        for e in announce:
            self.send(e.name, Heartbeat(NodeState.READY, 0, 0, 0))

    def _boot_timeout_text(self, wanted: set[tuple[str, str]], heard: Mapping[tuple[str, str], float],
                           waited_s: float, base_s: float) -> str:
        missing = ", ".join(f"{p} on {b}" for p, b in sorted(wanted - heard.keys()))
        got = ", ".join(f"{p} on {b} after {t:.1f} s" for (p, b), t in sorted(heard.items()))
        return (f"node {self.name!r} waited {waited_s:.1f} s at boot and never heard {missing}"
                f"{f' (heard {got})' if got else ''}; this node took {self.booted_s:.1f} s to start. If those "
                f"nodes are running on the same buses, they are slow to start (a slow or busy machine): raise "
                f"run.boot_timeout_s (now {base_s:g} s; --set run.boot_timeout_s={max(2 * base_s, 120):g}); else "
                "start them, or check that they are on the same buses")

    def run(self, progress: Callable[[int], None] | None = None, *, barrier: bool = True) -> None:
        """Run this node alone until its device finishes (one node per process)."""
        self.ignore_unread()
        if barrier:
            self.boot_barrier()
        self.device.state = DeviceState.RUNNING
        self._last_progress = self.clock()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        try:
            if link_fds(self.links) is None:
                self._run_polling(progress)
            else:
                self._run_selecting(progress)
        finally:
            self.loop_cpu_s = time.process_time() - cpu0
            self.loop_wall_s = time.perf_counter() - wall0

    def _run_polling(self, progress: Callable[[int], None] | None) -> None:
        """Buses without descriptors: poll them all, block on the one that carries what we wait for."""
        while not self.finished:
            if self.poll():
                if progress is not None:
                    progress(self.t_done_ns)
                continue
            _, _, bus_name = self._horizon()
            if self.drain(self._link_named(bus_name), timeout=0.005):
                self._last_progress = self.clock()
            self.check_timeout()

    def _run_selecting(self, progress: Callable[[int], None] | None) -> None:
        """One wake-up per batch of the frames we wait for: advance as far as the inputs allow,
        then sleep in ``select`` on the bus that carries what limits us, or on the bus that woke
        us for the last step when what we need before our next frame comes on several (frames
        on the others are read with it, or after 5 ms at the latest), and read each readable
        bus once (one system call; a bus that holds more is readable again at once)."""
        fds = link_fds(self.links)
        assert fds is not None  # internal: chosen by run()
        by_fd = dict(zip(fds, self.links, strict=True))
        fd_of = {id(link): fd for fd, link in by_fd.items()}
        quiet = 0  # consecutive waits that timed out: then read every bus
        # Several buses: after a step, the frames we need next may come on more than one of them
        # (the DAQ: the PMAC's promise on control, the machine's force on sensor), from senders
        # that answer one after the other. Sleeping on the bus whose frames let us move last
        # time (``mover``) is one wake-up a step instead of one per bus; the frames on the
        # others wait in their sockets and are read with it. Not for a node that sends null
        # messages: its consumers need each partial step it can make.
        carries = {fd: {(item.producer, bus_name) for bus_name, item in link.table.values()}
                   for fd, link in by_fd.items()}
        mover: int | None = None
        woke_on: int | None = None
        for link in self.links:
            self.drain(link)  # what arrived during the barrier
        while not self.finished:
            self.run_soon_calls()
            moved = self.advance_available()
            if not moved:
                moved = self._null_message()
            if moved:
                mover = woke_on if woke_on is not None else mover
                woke_on = None
                self._last_progress = self.clock()
                if progress is not None:
                    progress(self.t_done_ns)
                continue
            woke_on = None
            _, _, bus_name = self._horizon()
            if quiet or bus_name is None:
                wait_on = fds
            elif mover is not None and not self._null_messages and self._needed_elsewhere(mover, carries):
                wait_on = [mover]
            else:
                wait_on = [fd_of[id(self._link_named(bus_name))]]
            try:
                readable = select.select(wait_on, [], [], 0.005)[0]
            except (OSError, ValueError):  # a bus closed under us: its recv says why
                readable = fds
            quiet = 0 if readable else quiet + 1
            if readable and len(wait_on) < len(fds):
                woke_on = wait_on[0]
                readable = fds  # woken by what we wait for: read what the others brought as well
            for fd in readable:
                link = by_fd[fd]
                read_ready = getattr(link.bus, "drain_ready", None)
                got = 0
                if read_ready is not None:
                    for msg in read_ready():
                        got += 1
                        self.receive(msg, link)
                else:
                    got = self.drain(link)
                if got:
                    self._last_progress = self.clock()
            self.check_timeout()

    def _needed_elsewhere(self, fd: int, carries: Mapping[int, set[tuple[str, str]]]) -> bool:
        """True if bus ``fd`` carries a source we need before our next output, and another bus does too."""
        need = self.needed_sources()
        if not need & carries[fd]:
            return False
        return any(need & c for other, c in carries.items() if other != fd)

    def fault_report(self) -> list[dict[str, str]]:
        """What ended this node's run in a fault, in words: ``[{"source", "kind", "text"}]`` (empty if nothing).

        ``kind`` is ``device`` (our device latched FAULT), ``frame`` (a fatal fault frame
        from ``source``) or ``heartbeat`` (real time: ``source``'s heartbeat was lost).
        """
        out: list[dict[str, str]] = []
        if self.device.state is DeviceState.FAULT:
            out.append({"source": self.name, "kind": "device",
                        "text": f"FAULT: {self.device.fault_text or 'latched (the device gave no reason)'}"})
        for producer, f in self.faults:
            if f.severity >= SEVERITY_FATAL:
                try:
                    code = FaultCode(f.code).name
                except ValueError:
                    code = "unknown code"
                out.append({"source": producer, "kind": "frame",
                            "text": f"fatal fault {code} (0x{int(f.code):04X}, detail {f.detail}) from {producer} "
                                    f"at {f.time_us / 1e6:.4f} s"})
        return out

    def frames_by_bus(self) -> dict[str, int]:
        return self.traffic.frames_by_bus()

    @property
    def log_books(self) -> tuple[LogBook, ...]:
        """Every log this node writes as it runs: the device's and its own traffic's (a real-time
        loop defers their chunks to the slack after a cycle, all of them)."""
        return (self.device.logbook, self.traffic.book)

    def _done_ns(self) -> int:
        """How far the device has advanced (its input stores keep what it can still read from here)."""
        return self.t_done_ns

    def stats(self) -> dict[str, object]:
        return {
            "node": self.name,
            "t_done_s": self.t_done_ns / 1e9,
            "frames_sent": self.frames_sent,
            "frames_received": self.frames_received,
            "frame_errors": self.frame_error_count,
            "foreign_frames": sum(self.foreign_frames.values()) + sum(s.counts()["foreign"] for s in self.inputs.values()),
            "foreign_by_frame": {**self.foreign_frames,
                                 **{k: f for k, s in self.inputs.items() if (f := s.counts()["foreign"])}},
            "state": self.device.state.value,
            "faults": self.fault_report(),
            "loop_cpu_s": round(self.loop_cpu_s, 4),
            "loop_wall_s": round(self.loop_wall_s, 4),
            "inputs": {k: s.counts() for k, s in self.inputs.items()},
            "saturated_frames": {k: o.saturated for k, o in self.outputs.items()},
            "frames_by_bus": self.frames_by_bus(),
            "notes": [(t / 1e9, text) for t, text in self.notes],
            "notes_dropped": self.notes.dropped,
        }
