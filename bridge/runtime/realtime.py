"""Real time: the node runtime paced by the wall clock, consuming whatever has arrived.

Virtual time (:mod:`bridge.runtime.node`) waits for every input; real hardware cannot. In real
time a node runs *cycles* on deadlines of ``CLOCK_MONOTONIC``::

    deadline_k = epoch + k · cycle            (ns; the epoch is shared by every node process)
    at deadline_k the device advances to t_k = k · cycle + 1 ns of simulated time

so simulated time equals wall time since the epoch in every process on one host, and
sample index ↔ wall time agree across processes (a stream sample ``i`` of a wire with
period ``T`` was taken at ``epoch + i·T``). A node sleeps until ``spin`` ns before the
deadline, spins on the clock, then reads every frame that has arrived (each carries its
receive stamp, so nothing needs waking for it).

Inputs have **latest-value semantics**, as a real D/A-to-A/D wire: the device reads sample
``(t − latency) // T`` as in virtual time when it has arrived, and the last received value
when it has not (the index is clipped; nothing waits). A gap in the sample counter is held
over with the last value. Events (control, conditions) apply at ``stamp + latency`` if that
is still ahead, else at once (counted as late).

**Block processing.** The cycle is the shortest frame period of the node's outputs, at least
1 ms (:data:`MIN_CYCLE_NS`; ``cycle_ns`` overrides it): the PMAC runs one loop tick per
cycle (1/752 Hz = 1.33 ms); the DAQ one daq_out frame, 1 ms, i.e. the 10 samples of the
last millisecond in one block; the machine 1 ms too: its 10 force ticks (one force frame)
and 2–3 encoder samples (frames) per cycle. A block adds up to one cycle of latency to its
first sample (the frame leaves when its last sample is computed): for a packed wire that is
the ``(samples_per_frame − 1)/rate`` the harness already models; for the encoder it is up to
1 ms more than on copper (600 µs on average).

Measured per node (:meth:`RealtimeRuntime.realtime_stats`, in the summary JSON under
``realtime``): loop period (wake_k − wake_{k−1}) and jitter (wake − deadline) p50/p99/max,
work per cycle, the loop's CPU use, overruns (cycle work finished after the next deadline), and per input
wire the link latency ``arrival − (epoch + i·T)`` of each frame's first sample ``i``
(arrival = the interface's receive stamp: for hub clients the hub's receive time),
samples lost / frames duplicated / out of order (a :class:`protocols.counters.SampleCounter`
per wire), stale reads (instants served by a held value), error frames and bus-off per bus,
heartbeat silences, link outages.

**Faults.** A peer whose periodic heartbeat is silent for more than ``heartbeat_misses``
periods of wall time (default 4 × 10 ms = 40 ms, while our own link to it is up) is lost:
the node notes it, sends its own ``fault_<node>`` frame (``HEARTBEAT_LOST``, detail = the
lost node's number, fatal), gives the same fault to its device (the PMAC kills its axes
and latches FAULT), runs one more cycle so the outputs of the fault state go out (the
PMAC's killed axes: 0 V) and stops once every producer it depends on has ended or is lost.
A hub that goes away is reconnected by :class:`ReconnectingBus`; the outage is logged and
frames that could not be sent are counted; heartbeat checks restart ``link_grace_ns`` after
the link is back.
"""

from __future__ import annotations

import logging
import select
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import can

from bridge.runtime.bounded import Distribution
from bridge.runtime.node import BusLink, NodeError, NodeRuntime, link_fds
from bridge.runtime.os_rt import (
    RtSetup,
    collect_young,
    quiet_gc,
    restore_gc,
    set_timer_slack,
    warm_up,
)
from bridge.runtime.streams import ArrivalStamp, LatestValueStore
from bridge.transports.reconnect import ReconnectingBus
from firmware_sim.base import Device, DeviceState, LogBook
from protocols.frames import (
    SEVERITY_FATAL,
    Fault,
    FaultCode,
    NodeState,
    event_stamp_us,
)
from protocols.wires import EventFrame, EventKind, Harness, Node, StreamWire

log = logging.getLogger("hilbridge.realtime")

#: Shortest default cycle (ns): per-cycle overhead (waking, draining, numpy calls) is ~100 µs.
MIN_CYCLE_NS = 1_000_000
#: A log chunk (16 KiB: :data:`firmware_sim.base.LOG_CHUNK_BYTES_REALTIME`) is written after a
#: cycle only when at least this long is left before the next one (ns) …
FLUSH_SLACK_NS = 400_000
#: … and only a table whose chunk is expected to end this long before the next cycle (ns:
#: the wake-up and the spin). A chunk takes 0.1-0.9 ms here (its derived columns, one write
#: per column), the PMAC's 37-column loop table the longest; each table's own writes are
#: timed (:meth:`firmware_sim.base.LogBook.flush_due`).
FLUSH_MARGIN_NS = 100_000
#: Sleep until this long before a deadline, then spin (ns): a sleep with 1 µs timer
#: slack wakes within ~50 µs on an idle core of this VM.
DEFAULT_SPIN_NS = 50_000
#: The same under SCHED_FIFO, which wakes a sleeping node within ~10 µs: spinning 50 µs
#: per cycle cost the three nodes ~25 % of a core between them (docs/benchmarks.md).
FIFO_SPIN_NS = 10_000
#: After a cycle that ended past the next deadline, rest this fraction of a cycle before the
#: next one: a node that cannot keep up never holds its core for good. (A SCHED_FIFO task
#: that did would be throttled by the kernel, sched_rt_runtime_us: every real-time task on
#: that core would then stall for tens of ms.)
REST_FRACTION = 0.1
#: A peer is lost after this many heartbeat periods of silence.
HEARTBEAT_MISSES = 4
#: After our link comes back, peers get this long to be heard again (ns).
LINK_GRACE_NS = 250_000_000

#: Linux error-frame classes (``can_id`` bits of ``include/uapi/linux/can/error.h``).
ERROR_CLASSES = {
    0x001: "tx-timeout", 0x002: "lost-arbitration", 0x004: "controller", 0x008: "protocol",
    0x010: "transceiver", 0x020: "no-ack", 0x040: "bus-off", 0x080: "bus-error", 0x100: "restarted",
}
#: ``data[1]`` bits of a controller-problem error frame.
CONTROLLER_STATES = {
    0x01: "rx-overflow", 0x02: "tx-overflow", 0x04: "rx-warning", 0x08: "tx-warning",
    0x10: "rx-passive", 0x20: "tx-passive", 0x40: "active-again",
}
CAN_ERR_BUSOFF = 0x040


def flush_one(books: Sequence[LogBook], left_ns: int) -> bool:
    """Write one due log chunk of ``books`` that fits in ``left_ns`` before the next cycle (the
    real-time slack's work); False when none is due or none fits."""
    if left_ns <= FLUSH_SLACK_NS:
        return False
    budget = left_ns - FLUSH_MARGIN_NS
    return any(book.flush_due(budget) for book in books)


def node_number(name: str) -> int:
    """CANopen-style node number of a node name (0 if it has none)."""
    try:
        return int(Node[name.upper()].value)
    except KeyError:
        return 0


@dataclass
class _Watch:
    """Heartbeat watch of one peer."""

    bus: str
    period_ns: int
    last_ns: int | None = None
    max_silence_ns: int = 0
    lost_after_ns: int | None = None


class RealtimeRuntime(NodeRuntime):
    """:class:`~bridge.runtime.node.NodeRuntime` paced by the wall clock (module docstring).

    Parameters
    ----------
    device, harness, buses : as :class:`~bridge.runtime.node.NodeRuntime`
    epoch_ns : ``CLOCK_MONOTONIC`` ns of simulated t = 0, shared by all nodes (None: 100 ms
        after :meth:`run` starts)
    cycle_ns : cycle period (None: the shortest frame period of the node's outputs)
    spin_ns : spin this long before each deadline instead of sleeping
    heartbeat_misses : heartbeat periods of silence after which a peer is lost
    link_grace_ns : time after our own link comes back before peers can be declared lost
    max_duration_s : stop after this much simulated time (None: when the device finishes)
    wake_on_frames : wait in ``select`` and read frames as they arrive (default: sleep, read
        once per cycle; arrival times come from the frames' receive stamps either way)
    clock_ns : monotonic clock in ns (injectable for tests)
    **kwargs : passed to :class:`~bridge.runtime.node.NodeRuntime` (``heartbeat_hz``, ``on_frame``, …)
    """

    waits_for_inputs: ClassVar[bool] = False  # nothing waits: frames it does not read are dropped at the bus

    def __init__(
        self,
        device: Device,
        harness: Harness,
        buses: Mapping[str, can.BusABC],
        *,
        epoch_ns: int | None = None,
        cycle_ns: int | None = None,
        spin_ns: int = DEFAULT_SPIN_NS,
        heartbeat_misses: int = HEARTBEAT_MISSES,
        link_grace_ns: int = LINK_GRACE_NS,
        max_duration_s: float | None = None,
        wake_on_frames: bool = False,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        **kwargs: Any,
    ) -> None:
        self._arrival = ArrivalStamp()
        self._latest: dict[str, LatestValueStore] = {}

        def store(wire: StreamWire) -> LatestValueStore:
            self._latest[wire.name] = LatestValueStore(wire, self._arrival)
            return self._latest[wire.name]

        super().__init__(device, harness, buses, input_store=store, **kwargs)
        if cycle_ns is not None and cycle_ns <= 0:
            raise NodeError(f"{self.name}: cycle must be > 0 ns, got {cycle_ns}")
        if heartbeat_misses < 1:
            raise NodeError(f"{self.name}: heartbeat_misses must be >= 1, got {heartbeat_misses}")
        if spin_ns < 0:
            raise NodeError(f"{self.name}: spin must be >= 0 ns, got {spin_ns}")
        self.epoch_ns = epoch_ns
        self.cycle_ns = cycle_ns or self.default_cycle_ns()
        self.spin_ns = spin_ns
        self.wake_on_frames = wake_on_frames
        self.heartbeat_misses = heartbeat_misses
        self.link_grace_ns = link_grace_ns
        self.max_duration_ns = None if max_duration_s is None else round(max_duration_s * 1e9)
        self._clock_ns = clock_ns
        # loop measurements (ns)
        self._jitter = Distribution()  # bounded (bridge.runtime.bounded): percentiles to within 0.8 %
        self._period = Distribution()
        self._work = Distribution()
        self.overruns = 0
        self.skipped_deadlines = 0
        self.late_start_ns = 0
        self.cycles = 0
        self.last_work_ns = 0  # the work of the latest cycle (ns)
        self._rest_until_ns = 0
        # links
        self.error_frames: dict[str, Counter[str]] = {}
        self.bus_off: Counter[str] = Counter()
        self._link_up_since: dict[str, int] = {}
        self._outages_seen: dict[int, int] = {}
        self.outages: list[dict[str, Any]] = []
        self._watch: dict[str, _Watch] = {
            e.producer: _Watch(e.bus, round(1e9 / e.rate_hz))
            for e in harness.events
            if e.kind is EventKind.HEARTBEAT and self.name in e.consumers and e.rate_hz > 0 and e.bus in self.buses
        }
        self.lost_peers: dict[str, float] = {}
        self.faults_sent: list[dict[str, Any]] = []
        self.stop_reason = ""
        self._fault_cycle_done = False
        self.loop_cpu_s = 0.0
        self.loop_wall_s = 0.0
        #: What the process got of Linux's real-time facilities (set by the node process), reported.
        self.os_setup: RtSetup | None = None
        #: The group's figures when this node ran co-located (bridge.runtime.colocated), reported.
        self.colocated: dict[str, Any] | None = None
        self._cycle_batching = [x.bus for x in self.links if isinstance(x.bus, ReconnectingBus)
                                or (hasattr(x.bus, "begin_batch") and hasattr(x.bus, "end_batch"))]

    @property
    def epoch_ns(self) -> int | None:
        """``CLOCK_MONOTONIC`` ns of simulated t = 0 (None until it is known)."""
        return self._arrival.epoch_ns

    @epoch_ns.setter
    def epoch_ns(self, value: int | None) -> None:
        self._arrival.epoch_ns = value

    def default_cycle_ns(self) -> int:
        """Shortest frame period of the outputs (of the inputs for a pure consumer), at least
        :data:`MIN_CYCLE_NS`: faster outputs leave in bursts, a few frames per cycle."""
        wires = [o.wire for o in self.outputs.values()] or [s.wire for s in self._latest.values()]
        if not wires:
            return MIN_CYCLE_NS
        return max(MIN_CYCLE_NS, min(w.period_ns * w.samples_per_frame for w in wires))

    # -- the frame hooks --------------------------------------------------------------------
    def handle_event_frame(self, ef: EventFrame, data: bytes | bytearray) -> None:
        """Heartbeats of watched peers are timed on arrival; then as in virtual time."""
        w = self._watch.get(ef.producer)
        if ef.kind is EventKind.HEARTBEAT and w is not None and ef.bus == w.bus:
            arrival = self._arrival.ns
            if w.last_ns is not None:
                w.max_silence_ns = max(w.max_silence_ns, arrival - w.last_ns)
            w.last_ns = arrival
        super().handle_event_frame(ef, data)

    def handle_error_frame(self, link: BusLink, msg: can.Message) -> None:
        """Classify an interface's error frame (Linux ``can/error.h`` classes); note bus-off."""
        bus = link.label
        cls = msg.arbitration_id & 0x1FFFFFFF
        names = [n for bit, n in ERROR_CLASSES.items() if cls & bit] or [f"class 0x{cls:X}"]
        if cls & 0x004 and len(msg.data) > 1:
            names += [n for bit, n in CONTROLLER_STATES.items() if msg.data[1] & bit]
        counts = self.error_frames.setdefault(bus, Counter())
        first = [n for n in names if counts[n] == 0]
        counts.update(names)
        if cls & CAN_ERR_BUSOFF:
            self.bus_off[bus] += 1
            self.note(self.t_done_ns, f"bus {bus}: BUS-OFF reported by the interface (error frame "
                                      f"0x{cls:X}): the controller stopped sending; check wiring, termination, "
                                      "bitrate")
        elif first:
            self.note(self.t_done_ns, f"bus {bus}: error frame ({', '.join(names)}) from the interface")

    # -- receiving ------------------------------------------------------------------------
    def _receive(self, link: BusLink, timeout: float) -> int:
        """Read everything ``bus`` holds; a frame's arrival is its receive stamp if that is wall-clock time.

        The hub stamps each frame with the time it received it (the instant it was on the
        bus), SocketCAN with the kernel's receive time, python-can ``virtual`` with the send
        time: all ``time.time()`` seconds, converted here to ``CLOCK_MONOTONIC`` ns. A stamp
        more than 5 s from now (an adapter's own clock) is not used: the arrival is then the
        time this node read the frame (at most one cycle late).
        """
        got = 0
        now_ns = self._clock_ns()
        wall_minus_mono = time.time() - now_ns / 1e9
        arrival = self._arrival
        bus = link.bus
        try:
            msg = bus.recv(timeout)
            while msg is not None:
                stamp = msg.timestamp - wall_minus_mono  # monotonic seconds
                mono = round(stamp * 1e9)
                arrival.ns = mono if abs(mono - now_ns) < 5_000_000_000 else self._clock_ns()
                got += 1
                self.receive(msg, link)
                msg = bus.recv(0.0)
        except can.CanError as exc:
            raise NodeError(f"{self.name}: bus {link.label} failed: {exc}") from exc
        return got

    def _drain_all(self) -> int:
        return sum(self._receive(link, 0.0) for link in self.links)

    def _wait_until(self, deadline_ns: int) -> None:
        """Sleep until ``spin_ns`` before ``deadline_ns``, then spin on the clock.

        Frames wait in the buses meanwhile and are read once per cycle (their arrival time
        is the interface's receive stamp, see :meth:`_receive`): waking for every frame
        costs a wake-up per frame (~4,500/s on the sensor bus). With ``wake_on_frames`` the
        node waits in ``select`` on its buses instead and reads frames as they come.
        """
        clock = self._clock_ns
        if self.wake_on_frames:
            self._drain_all()
            while True:
                left = deadline_ns - clock()
                if left <= self.spin_ns:
                    break
                self._block((left - self.spin_ns) / 1e9)
        else:
            left = deadline_ns - clock()
            if left > self.spin_ns:
                time.sleep((left - self.spin_ns) / 1e9)
        while clock() < deadline_ns:
            pass

    def _block(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for frames and read them (``select`` on the buses when possible)."""
        fds = link_fds(self.links)
        if fds is not None:
            try:
                readable, _, _ = select.select(fds, [], [], timeout_s)
            except (OSError, ValueError, InterruptedError):
                return
            for i, link in enumerate(self.links):
                if fds[i] in readable:
                    self._receive(link, 0.0)
            return
        share = timeout_s / len(self.links)
        for link in self.links:
            if self._receive(link, share):
                return

    # -- links and heartbeats -------------------------------------------------------------
    def _check_links(self, now_ns: int) -> None:
        for link in self.links:
            bus = link.bus
            outages = getattr(bus, "outages", None)
            if outages is None:
                continue
            label = link.label
            seen = self._outages_seen.get(id(bus), 0)
            for o in outages[seen:]:
                self.note(self.t_done_ns, f"bus {label}: link down ({o.reason})")
            if len(outages) > seen:
                self._outages_seen[id(bus)] = len(outages)
            for o in outages:
                if o.up_ns is not None and not o.reported:
                    o.reported = True
                    gap_ms = (o.up_ns - o.down_ns) / 1e6
                    self.note(self.t_done_ns, f"bus {label}: link back after {gap_ms:.1f} ms, "
                                              f"{o.sends_dropped} frames could not be sent")
                    self.outages.append({"bus": label, "down_s": (o.down_ns - (self.epoch_ns or 0)) / 1e9,
                                         "gap_ms": round(gap_ms, 1), "sends_dropped": o.sends_dropped,
                                         "reason": o.reason})
            up = getattr(bus, "up_since_ns", None)
            for name in link.names:
                if up is None:
                    self._link_up_since[name] = 0
                elif up < 0:
                    self._link_up_since[name] = -1  # down now
                else:
                    self._link_up_since[name] = up

    def _check_heartbeats(self, now_ns: int) -> None:
        for peer, w in self._watch.items():
            if w.last_ns is None or peer in self.ended_producers or peer in self.lost_peers:
                continue
            up = self._link_up_since.get(w.bus, 0)
            if up < 0:
                continue  # our own link is down: we cannot hear anyone
            since = max(w.last_ns, up + self.link_grace_ns if up else w.last_ns)
            silence = now_ns - since
            if silence > self.heartbeat_misses * w.period_ns:
                w.lost_after_ns = now_ns - w.last_ns
                self._peer_lost(peer, w)

    def _peer_lost(self, peer: str, w: _Watch) -> None:
        t = self.t_done_ns
        silent_ms = (w.lost_after_ns or 0) / 1e6
        self.lost_peers[peer] = silent_ms
        self.note(t, f"heartbeat of {peer} lost: silent for {silent_ms:.1f} ms "
                     f"(> {self.heartbeat_misses} x {w.period_ns / 1e6:g} ms): FAULT")
        fault = Fault(FaultCode.HEARTBEAT_LOST, node_number(peer), SEVERITY_FATAL, event_stamp_us(t))
        frame = f"fault_{self.name}"
        if self.produces(frame):
            self.send(frame, fault)
            self.faults_sent.append({"frame": frame, "code": "HEARTBEAT_LOST", "peer": peer, "t_s": t / 1e9,
                                     "silent_ms": round(silent_ms, 1)})
        self.device.on_event(t, fault, self)
        self.end_producer(peer, t, NodeState.FAULT)

    # -- the loop -------------------------------------------------------------------------
    def _begin_batch(self) -> None:
        """All frames of a cycle leave in one write per bus (hub clients): one wake-up, not one per frame."""
        for b in self._cycle_batching:
            b.begin_batch()

    def _end_batch(self) -> None:
        for b in self._cycle_batching:
            try:
                b.end_batch()
            except can.CanError as exc:
                raise NodeError(f"{self.name}: sending on {b.channel_info} failed: {exc}") from exc

    def _step(self, t_target: int) -> None:
        """Apply the events that are due and advance the device to ``t_target``."""
        self.run_soon_calls()
        self.apply_events(t_target)
        if not self.device.finished:
            self.advance_to(t_target)
        elif self.device.state is DeviceState.FAULT and not self._fault_cycle_done:
            self._fault_cycle_done = True  # one more cycle: the outputs of the fault state go out
            self.advance_to(max(t_target, self.t_done_ns + 1))

    def should_stop(self) -> bool:
        """True (and ``stop_reason`` set) once the device finished, its inputs ended or the duration is up."""
        if self.device.finished:
            self.stop_reason = f"device {self.device.state.value}"
            return True
        if self.inputs_ended() and not self.has_pending_events:
            self.note(self.t_done_ns, "all inputs ended or lost: stopping")
            self.device.state = DeviceState.DONE
            self.stop_reason = "inputs ended"
            return True
        if self.max_duration_ns is not None and self.t_done_ns >= self.max_duration_ns:
            self.note(self.t_done_ns, f"{self.max_duration_ns / 1e9:g} s reached: stopping")
            self.device.state = DeviceState.DONE
            self.stop_reason = "duration"
            return True
        return False

    # -- the loop, in parts (a scheduler of several nodes calls them: bridge.runtime.colocated) --
    def start(self, now_ns: int) -> None:
        """The loop begins (at or after the epoch): the device runs from here."""
        assert self.epoch_ns is not None  # internal: set before the loop starts
        self._cpu0, self._wall0 = time.process_time(), now_ns
        self.late_start_ns = max(0, now_ns - self.epoch_ns)
        if self.late_start_ns > self.cycle_ns:
            self.note(0, f"started {self.late_start_ns / 1e6:.1f} ms after the epoch: catching up")
        self.device.state = DeviceState.RUNNING
        self._k = 0
        self._prev_wake: int | None = None

    @property
    def next_deadline_ns(self) -> int:
        """``CLOCK_MONOTONIC`` ns of the next cycle's deadline."""
        assert self.epoch_ns is not None  # internal: set before the loop starts
        return self.epoch_ns + self._k * self.cycle_ns

    @property
    def ready_ns(self) -> int:
        """When the next cycle may start: its deadline, or later if the last one overran (the rest,
        :data:`REST_FRACTION` of a cycle after it ended)."""
        return max(self.next_deadline_ns, self._rest_until_ns)

    def cycle(self, wake_ns: int) -> None:
        """One cycle, woken at ``wake_ns`` (at or after :attr:`next_deadline_ns`): read what arrived,
        check links and heartbeats, apply due events, advance the device to the cycle's time, send.

        Deadlines already passed are skipped (counted), not worked off one by one.
        """
        epoch, cycle, k = self.epoch_ns, self.cycle_ns, self._k
        assert epoch is not None  # internal: set before the loop starts
        clock = self._clock_ns
        self._jitter.append(wake_ns - (epoch + k * cycle))
        if self._prev_wake is not None:
            self._period.append(wake_ns - self._prev_wake)
        self._prev_wake = wake_ns
        k_now = max(k, (wake_ns - epoch) // cycle)
        self.skipped_deadlines += k_now - k
        self._drain_all()
        self._check_links(wake_ns)
        self._begin_batch()
        try:
            self._check_heartbeats(wake_ns)
            self._step(k_now * cycle + 1)
        finally:
            self._end_batch()
        done = clock()
        self.last_work_ns = done - wake_ns
        self._work.append(self.last_work_ns)
        if done > epoch + (k_now + 1) * cycle:
            self.overruns += 1  # and the loop rests before the next cycle
            self._rest_until_ns = done + round(cycle * REST_FRACTION)
        self.cycles += 1
        self._k = k_now + 1

    def stop(self, now_ns: int, *, finish: bool = True) -> None:
        """The loop ended: loop CPU and wall time taken; with ``finish`` the final frames and heartbeat sent."""
        self.loop_cpu_s = time.process_time() - self._cpu0
        self.loop_wall_s = (now_ns - self._wall0) / 1e9
        if finish:
            self.finish()

    def run(self, progress: Callable[[int], None] | None = None, *, barrier: bool = False) -> None:
        """Run the device in real time until it finishes, its inputs end, or the duration is up."""
        self.ignore_unread()
        if barrier:
            self.boot_barrier()
        set_timer_slack()
        clock = self._clock_ns
        if self.epoch_ns is None:
            warm_up(self.device)
            self.epoch_ns = clock() + 100_000_000
        gc_mode = quiet_gc()
        if self.os_setup is not None:
            self.os_setup.gc = gc_mode
        books = self.log_books
        for book in books:
            book.defer_flushes()
        self._wait_until(self.epoch_ns)
        self.start(clock())
        ended = False
        try:
            while True:
                self._wait_until(self.ready_ns)
                self.cycle(clock())
                collect_young()  # in the slack after the cycle's work, never a full pass
                # likewise: one log chunk at most, when it fits before the next cycle (the
                # traffic log's too: a 1 MiB chunk of it took 3-9 ms inside a cycle)
                flush_one(books, self.ready_ns - clock())
                if progress is not None:
                    progress(self.t_done_ns)
                if self.should_stop():
                    break
            ended = True
        finally:
            restore_gc()
            self.stop(clock(), finish=ended)

    # -- results --------------------------------------------------------------------------
    def realtime_stats(self) -> dict[str, Any]:
        """Loop timing, link latency and loss, errors and faults (units in the keys)."""
        links: dict[str, Any] = {}
        for name, s in self._latest.items():
            c = s.counter
            spf = s.wire.samples_per_frame
            links[name] = {
                "from": s.wire.producer,
                "frames": s.frames,
                "latency_us": s.latency.percentiles_us(),
                "model_latency_us": round(s.wire.latency_ns / 1e3, 1),
                "lost_samples": c.lost,
                "lost_frames": c.lost // spf,
                "duplicated_frames": c.duplicated,
                "out_of_order_frames": c.reordered,
                "held_samples": s.held_samples,
                "stale_reads": s.stale_reads,
            }
        return {
            "cycle_us": round(self.cycle_ns / 1e3, 3),
            "cycles": self.cycles,
            "late_start_ms": round(self.late_start_ns / 1e6, 3),
            "period_us": self._period.percentiles_us(),
            "jitter_us": self._jitter.percentiles_us(),
            "work_us": self._work.percentiles_us(),
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped_deadlines,
            "cpu_percent": round(100 * self.loop_cpu_s / self.loop_wall_s, 1) if self.loop_wall_s else None,
            "late_events": self.late_events,
            "links": links,
            "error_frames": {b: dict(c) for b, c in self.error_frames.items()},
            "bus_off": dict(self.bus_off),
            "heartbeats": {
                p: {"max_silence_ms": round(w.max_silence_ns / 1e6, 2), "lost": p in self.lost_peers,
                    "lost_after_ms": None if w.lost_after_ns is None else round(w.lost_after_ns / 1e6, 2)}
                for p, w in self._watch.items()
            },
            "faults_sent": list(self.faults_sent),
            "outages": list(self.outages),
            "stop_reason": self.stop_reason,
            "os": None if self.os_setup is None else self.os_setup.as_dict(),
            "colocated": self.colocated,
        }

    def fault_report(self) -> list[dict[str, str]]:
        """As in virtual time, and each peer whose heartbeat this node lost."""
        lost = [{"source": peer, "kind": "heartbeat",
                 "text": f"heartbeat of {peer} lost after {silent_ms:.1f} ms of silence "
                         f"(> {self.heartbeat_misses} x {self._watch[peer].period_ns / 1e6:g} ms)"}
                for peer, silent_ms in self.lost_peers.items()]
        return lost + super().fault_report()

    def stats(self) -> dict[str, object]:
        out = super().stats()
        out["mode"] = "realtime"
        out["realtime"] = self.realtime_stats()
        return out


def format_realtime(name: str, rt: Mapping[str, Any]) -> str:
    """A few lines for a terminal: one node's :meth:`RealtimeRuntime.realtime_stats`."""
    def f(d: Mapping[str, Any]) -> str:
        return "/".join("-" if d[k] is None else f"{d[k]:g}" for k in ("p50", "p99", "max"))

    lines = [f"{name}: cycle {rt['cycle_us']:g} us x {rt['cycles']}, period {f(rt['period_us'])} us, "
             f"jitter {f(rt['jitter_us'])} us, work {f(rt['work_us'])} us (p50/p99/max), "
             f"{rt['overruns']} overruns, {rt['skipped_deadlines']} deadlines skipped, "
             f"CPU {rt.get('cpu_percent')} % of a core"]
    for wire, ln in rt["links"].items():
        lines.append(f"  {wire} from {ln['from']}: latency {f(ln['latency_us'])} us (model {ln['model_latency_us']:g}), "
                     f"{ln['frames']} frames, lost {ln['lost_frames']}, duplicated {ln['duplicated_frames']}, "
                     f"out of order {ln['out_of_order_frames']}, stale reads {ln['stale_reads']}")
    for bus, counts in rt["error_frames"].items():
        lines.append(f"  bus {bus}: error frames {dict(counts)}")
    for p, h in rt["heartbeats"].items():
        if h["lost"]:
            lines.append(f"  heartbeat of {p} LOST after {h['lost_after_ms']} ms of silence")
    for o in rt["outages"]:
        lines.append(f"  bus {o['bus']}: link down {o['gap_ms']} ms ({o['sends_dropped']} frames not sent)")
    return "\n".join(lines)


def realtime_summary(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The ``realtime`` entry of a run's summary: each node's real-time statistics."""
    return {n: s["realtime"] for n, s in stats.items() if isinstance(s.get("realtime"), Mapping)}


@dataclass(frozen=True)
class RealtimeOptions:
    """Real-time settings the orchestrator passes to every node (``hilbridge node`` options).

    ``cycle_us``, ``faults``, ``rt_priority`` and ``cpus`` are per node name (``hub`` for the
    hub's priority and CPUs); None/empty keeps the default. ``ordinary``: no SCHED_FIFO and no
    mlockall anywhere (by default each process takes them where permitted).
    """

    heartbeat_misses: int | None = None
    spin_us: float | None = None
    cycle_us: Mapping[str, float] = field(default_factory=dict)
    faults: Mapping[str, str] = field(default_factory=dict)
    max_duration_s: float | None = None
    rt_priority: Mapping[str, int] = field(default_factory=dict)
    cpus: Mapping[str, str] = field(default_factory=dict)
    ordinary: bool = False

    def node_args(self, node: str) -> list[str]:
        """The options of ``hilbridge node NODE`` (``NODE`` may be ``a,b``: devices co-located in one process)."""
        members = node.split(",")
        args: list[str] = []
        if self.heartbeat_misses is not None:
            args += ["--heartbeat-misses", str(self.heartbeat_misses)]
        if self.spin_us is not None:
            args += ["--spin-us", repr(float(self.spin_us))]
        for m in members:
            if m in self.cycle_us:
                us = repr(float(self.cycle_us[m]))
                args += ["--cycle-us", us if len(members) == 1 else f"{m}={us}"]
        if self.faults.get(node):
            args += ["--faults", self.faults[node]]
        if self.max_duration_s is not None:
            args += ["--max-duration", repr(float(self.max_duration_s))]
        prio = [self.rt_priority[m] for m in members if m in self.rt_priority]
        if node in self.rt_priority:
            prio.append(self.rt_priority[node])
        if prio:
            args += ["--rt-priority", str(int(max(prio)))]
        cpus = self.cpus.get(node) or next((self.cpus[m] for m in members if m in self.cpus), None)
        if cpus:
            args += ["--cpus", cpus]
        if self.ordinary:
            args.append("--ordinary-scheduling")
        return args
