"""Co-located real time: several emulated devices in one process, only the wires to the others on a real interface.

When a real (or otherwise external) device takes a place in the rig, the emulated rest must
keep its pace. Across processes every frame between two emulated devices costs a write, a
hub and a wake-up; in one process it costs an append. So the emulated devices of a run with
an external device share one process (``hilbridge node pmac,machine --realtime``):

* every logical harness bus has an in-process :class:`LocalFabric` bus: a frame one member
  sends is appended to every other member's :class:`LocalPort` on that bus (no copy, no
  system call), stamped with the wall clock of the moment it was sent;
* a frame whose ID a device *outside* the group consumes also goes out on the **uplink**,
  the real interface of that bus (hub, socketcan, slcan, any python-can interface); frames
  arriving on an uplink are handed to every member on that bus (:meth:`LocalFabric.pump`);
* one loop (:class:`RealtimeGroup`) sleeps until the earliest member deadline, reads the
  uplinks, then runs the members whose deadline has come, the most urgent first (the PMAC,
  then the DAQ, then the machine: :data:`bridge.runtime.os_rt.DEFAULT_PRIORITIES`). A cycle
  cannot be interrupted, so a member is not started when a more urgent one's deadline falls
  within its expected work (the decaying peak of its recent cycles): the loop waits for that
  deadline and runs the urgent one first, unless the deferred one is already half a cycle late.
  The PMAC's loop so keeps its own punctuality although it shares the process; a deferred
  member's cycle starts later (its next one catches up: latest-value inputs). A member sees at once what the one before it produced; its uplink
  frames leave in one write per interface when its cycle ends.
* the members share one cycle, the longest of their own (:meth:`RealtimeRuntime.default_cycle_ns`;
  the PMAC's servo period in the thesis rig), unless one was given explicitly
  (``--cycle-us``): two cycles in one thread beat against each other (a 1 ms machine cycle
  lands on every third 1.33 ms PMAC deadline), one cycle runs the members back to back in
  data-flow order right after the most urgent one, and every call of a device costs its fixed
  part once per group cycle. A member's frames then leave in bursts of up to one group cycle.

Each member is an ordinary :class:`~bridge.runtime.realtime.RealtimeRuntime` (its own cycle,
latest-value inputs, heartbeat watch, statistics); the group adds only the scheduling and
the fabric. Members' mutual link latency is that of memory (the harness's modelled latency
is still what each device reads at).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import can

from bridge.runtime.node import NodeError
from bridge.runtime.os_rt import (
    DEFAULT_PRIORITIES,
    RtSetup,
    collect_young,
    quiet_gc,
    restore_gc,
    set_timer_slack,
    warm_up,
)
from bridge.runtime.realtime import DEFAULT_SPIN_NS, RealtimeRuntime, flush_one
from bridge.runtime.schedulers import dataflow_order
from protocols.wires import Harness

#: Frames a member's port holds between two of its cycles before it drops the oldest (counted):
#: a member reads its ports every cycle, so this is only reached by a member that stopped.
PORT_FRAMES = 65536


class LocalPort(can.BusABC):
    """One member's end of one logical bus of a :class:`LocalFabric` (a python-can bus to the runtime).

    ``send`` goes to the fabric; ``recv`` returns the frames the others sent, oldest first.
    It has no file descriptor: the group's loop, not ``select``, decides when to read.
    """

    def __init__(self, fabric: LocalFabric, bus_name: str, owner: str) -> None:
        self._fabric = fabric
        self.bus_name = bus_name
        self.owner = owner
        self.queue: deque[can.Message] = deque(maxlen=PORT_FRAMES)
        self.ignored: frozenset[int] = frozenset()
        self.open = True
        self.overflowed = 0
        self.channel_info = f"in-process bus {bus_name} ({owner} co-located)"
        super().__init__(channel=bus_name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._fabric.publish(self, msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        q = self.queue
        return (q.popleft() if q else None), True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        q = self.queue
        return q.popleft() if q else None

    def ignore_ids(self, ids: Iterable[int], extended: bool = False) -> None:
        """Do not queue frames with these (standard) IDs for this member: it would only count them."""
        self.ignored = frozenset() if extended else frozenset(ids)

    def deliver(self, msg: can.Message) -> None:
        if self.open and msg.arbitration_id not in self.ignored:
            if len(self.queue) == PORT_FRAMES:
                self.overflowed += 1
            self.queue.append(msg)

    def shutdown(self) -> None:
        self.open = False
        self.queue.clear()
        super().shutdown()


class LocalFabric:
    """The in-process buses of a group of co-located devices, and their uplinks to the rest of the rig.

    Parameters
    ----------
    harness : the rig's wiring
    members : the devices in this process
    uplinks : logical bus name -> the real interface it continues on (only the buses that
        devices outside the group use; several names may share one interface object)
    """

    def __init__(self, harness: Harness, members: Sequence[str], uplinks: Mapping[str, can.BusABC]) -> None:
        self.harness = harness
        self.members = list(members)
        self.uplinks = dict(uplinks)
        self.ports: dict[str, list[LocalPort]] = {}
        # frame IDs a member sends that someone outside the group consumes, per logical bus
        self.crossing: dict[str, set[int]] = {}
        for b in harness.buses:
            out: set[int] = set()
            for item in harness.on_bus(b.name):
                if item.producer in self.members and any(c not in self.members for c in item.consumers):
                    out.add(item.can_id)
            self.crossing[b.name] = out
        missing = sorted(b for b, ids in self.crossing.items() if ids and b not in self.uplinks)
        if missing:
            raise NodeError(f"co-located {', '.join(self.members)}: bus {missing[0]!r} carries frames to a device "
                            "outside the group but has no interface (uplink)")
        # each physical uplink once, with the logical bus of each frame ID it may bring
        self._physical: list[tuple[can.BusABC, dict[int, str], str]] = []
        for name, bus in self.uplinks.items():
            entry = next((e for e in self._physical if e[0] is bus), None)
            if entry is None:
                entry = (bus, {}, name)
                self._physical.append(entry)
            for item in harness.on_bus(name):
                entry[1][item.can_id] = name
        self.frames_up = 0
        self.frames_up_by: Counter[str] = Counter()  # member -> its frames that went up
        self.frames_down = 0
        self._batching = [b for b, _, _ in self._physical if hasattr(b, "begin_batch") and hasattr(b, "end_batch")]

    def port(self, bus_name: str, owner: str) -> LocalPort:
        """A new member's end of ``bus_name``."""
        p = LocalPort(self, bus_name, owner)
        self.ports.setdefault(bus_name, []).append(p)
        return p

    def buses_for(self, member: str) -> dict[str, can.BusABC]:
        """Logical bus name -> port, for every bus ``member`` uses (what its runtime is given)."""
        return {b: self.port(b, member) for b in self.harness.buses_of(member)}

    def publish(self, sender: LocalPort, msg: can.Message) -> None:
        """``sender``'s frame: to every other member on its bus now, and up if it leaves the group."""
        msg.timestamp = time.time()  # "on the bus" now: the arrival stamp every receiver measures from
        for p in self.ports.get(sender.bus_name, ()):
            if p is not sender:
                p.deliver(msg)
        if msg.arbitration_id in self.crossing.get(sender.bus_name, ()):
            self.uplinks[sender.bus_name].send(msg)
            self.frames_up += 1
            self.frames_up_by[sender.owner] += 1

    def pump(self) -> int:
        """Hand every frame waiting on the uplinks to the members on its bus; the count."""
        got = 0
        for bus, logical, default in self._physical:
            try:
                msg = bus.recv(0.0)
                while msg is not None:
                    got += 1
                    for p in self.ports.get(logical.get(msg.arbitration_id, default), ()):
                        p.deliver(msg)
                    msg = bus.recv(0.0)
            except can.CanError as exc:
                raise NodeError(f"co-located {', '.join(self.members)}: uplink {bus.channel_info} failed: {exc}") from exc
        self.frames_down += got
        return got

    def begin_batch(self) -> None:
        for b in self._batching:
            b.begin_batch()

    def end_batch(self) -> None:
        for b in self._batching:
            try:
                b.end_batch()
            except can.CanError as exc:
                raise NodeError(f"co-located {', '.join(self.members)}: sending on {b.channel_info} failed: {exc}") \
                    from exc

    def close(self, member: str) -> None:
        """``member`` stopped: nothing more is queued for it."""
        for ports in self.ports.values():
            for p in ports:
                if p.owner == member:
                    p.open = False
                    p.queue.clear()

    def shutdown(self) -> None:
        """Close every port (the uplinks belong to whoever opened them)."""
        for ports in self.ports.values():
            for p in ports:
                p.shutdown()

    def stats(self) -> dict[str, Any]:
        return {"members": list(self.members), "uplinks": {n: b.channel_info for n, b in self.uplinks.items()},
                "frames_up": self.frames_up, "frames_up_by_member": dict(self.frames_up_by),
                "frames_down": self.frames_down,
                "port_overflows": sum(p.overflowed for ps in self.ports.values() for p in ps)}


class RealtimeGroup:
    """Several :class:`RealtimeRuntime` s in one loop on the wall clock (module docstring).

    Parameters
    ----------
    nodes : the members' runtimes, built on :meth:`LocalFabric.buses_for` (one shared epoch)
    fabric : their in-process buses and uplinks
    spin_ns : spin this long before each deadline instead of sleeping
    """

    def __init__(self, nodes: Sequence[RealtimeRuntime], fabric: LocalFabric, harness: Harness, *,
                 spin_ns: int = DEFAULT_SPIN_NS, clock_ns: Callable[[], int] = time.monotonic_ns,
                 fixed_cycles: Iterable[str] = ()) -> None:
        if not nodes:
            raise NodeError("a co-located group needs at least one device")
        self.nodes = [n for n in dataflow_order(list(nodes), harness) if isinstance(n, RealtimeRuntime)]
        if len(self.nodes) != len(nodes):
            raise NodeError("every member of a co-located group must be a RealtimeRuntime")
        fixed = set(fixed_cycles)
        shared = max(n.default_cycle_ns() for n in self.nodes)
        for n in self.nodes:
            if n.name not in fixed:
                n.cycle_ns = shared
        self.fabric = fabric
        self.spin_ns = spin_ns
        self._clock_ns = clock_ns
        self.os_setup: RtSetup | None = None
        self.wakes = 0  # times the loop waited for a deadline
        self.deferred = 0  # cycles started later so that a more urgent member's came first
        self.loop_cpu_s = 0.0
        self.loop_wall_s = 0.0

    @property
    def epoch_ns(self) -> int | None:
        return self.nodes[0].epoch_ns

    @epoch_ns.setter
    def epoch_ns(self, value: int | None) -> None:
        for n in self.nodes:
            n.epoch_ns = value

    def _wait_until(self, deadline_ns: int) -> None:
        clock = self._clock_ns
        left = deadline_ns - clock()
        if left > 0:
            self.wakes += 1
        if left > self.spin_ns:
            time.sleep((left - self.spin_ns) / 1e9)
        while clock() < deadline_ns:
            pass

    def run(self, progress: Callable[[int], None] | None = None) -> None:
        """Run every member until each has stopped (device finished, inputs ended, duration up)."""
        clock = self._clock_ns
        set_timer_slack()
        if self.epoch_ns is None:
            for n in self.nodes:
                warm_up(n.device)
            self.epoch_ns = clock() + 100_000_000
        assert self.epoch_ns is not None  # set just above
        gc_mode = quiet_gc()
        if self.os_setup is not None:
            self.os_setup.gc = gc_mode
        for n in self.nodes:
            n.os_setup = self.os_setup
            n.ignore_unread()
        logbooks = [book for n in self.nodes for book in n.log_books]
        for book in logbooks:
            book.defer_flushes()
        self._wait_until(self.epoch_ns)
        now = clock()
        for n in self.nodes:
            n.start(now)
        # most urgent first; each member's expected work: the decaying peak of its cycles (ns)
        active = sorted(self.nodes, key=lambda n: -DEFAULT_PRIORITIES.get(n.name, 0))
        expected = {n.name: 0 for n in active}
        fabric = self.fabric
        cpu0, wall0 = time.process_time(), now
        try:
            while active:
                self._wait_until(min(n.ready_ns for n in active))
                while active:
                    now = clock()
                    due = next((n for n in active if n.ready_ns <= now), None)
                    if due is None:
                        break
                    # A cycle runs to its end: do not start one that would delay a more urgent
                    # member, unless this one is already half a cycle late (it is never starved).
                    finish = now + expected[due.name]
                    urgent = [m.next_deadline_ns for m in active[: active.index(due)] if m.next_deadline_ns < finish]
                    if urgent and now - due.next_deadline_ns < due.cycle_ns // 2:
                        self.deferred += 1
                        self._wait_until(min(urgent))
                        continue
                    wake = clock()  # the cycle's own start: reading the uplinks is part of its work
                    fabric.pump()
                    fabric.begin_batch()
                    try:
                        due.cycle(wake)
                    finally:
                        fabric.end_batch()
                    expected[due.name] = max(due.last_work_ns, expected[due.name] * 63 // 64)
                    if due.should_stop():
                        due.stop(clock())
                        fabric.close(due.name)
                        active.remove(due)
                collect_young()
                if active:
                    flush_one(logbooks, min(n.ready_ns for n in active) - clock())  # one chunk at most, in the slack
                if progress is not None:
                    progress(max(n.t_done_ns for n in self.nodes))
        finally:
            restore_gc()
            self.loop_cpu_s = time.process_time() - cpu0
            self.loop_wall_s = (clock() - wall0) / 1e9
            for n in active:  # an error ended the loop: their loop times still count
                n.stop(clock(), finish=False)

    def stats(self) -> dict[str, Any]:
        """The group's own figures (each member's are in its ``realtime_stats``)."""
        return {**self.fabric.stats(), "wakes": self.wakes, "deferred": self.deferred,
                "cpu_percent": round(100 * self.loop_cpu_s / self.loop_wall_s, 1) if self.loop_wall_s else None}
