"""Running several node runtimes in one process: cooperative, and on one shared in-process bus."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import can

from bridge.runtime.node import BusLink, NodeError, NodeRuntime
from firmware_sim.base import DeviceState
from protocols.wires import Harness, StreamWire


def run_cooperative(
    nodes: Sequence[NodeRuntime],
    *,
    progress: Callable[[int], None] | None = None,
    max_idle_rounds: int = 3,
) -> None:
    """Run several nodes in one process, round robin, until all finish.

    Works with buses whose ``send`` delivers immediately (python-can ``virtual``).
    A full round in which no node moves, repeated ``max_idle_rounds`` times, is a
    deadlock: the error says what every node waits for.
    """
    def step() -> bool:
        moved = False
        for n in nodes:
            if not n.finished:
                moved |= n.poll()
        return moved

    _schedule(nodes, step, progress, max_idle_rounds)


def _schedule(nodes: Sequence[NodeRuntime], step: Callable[[], bool],
              progress: Callable[[int], None] | None, max_idle_rounds: int) -> None:
    """Repeat ``step`` until every node finishes; rounds without movement mean deadlock."""
    for n in nodes:
        n.device.state = DeviceState.RUNNING
    idle = 0
    while not all(n.finished for n in nodes):
        moved = step()
        if progress is not None:
            progress(min(n.t_done_ns for n in nodes))
        if moved:
            idle = 0
            continue
        idle += 1
        if idle >= max_idle_rounds:
            waits = "; ".join(f"{n.name} at {n.t_done_ns / 1e9:.6f} s waits for {n.waiting_for()}"
                              for n in nodes if not n.finished)
            raise NodeError(f"deadlock: no node can advance ({waits})")


def run_shared_bus(
    nodes: Sequence[NodeRuntime],
    buses: Sequence[can.BusABC],
    harness: Harness,
    *,
    progress: Callable[[int], None] | None = None,
    max_idle_rounds: int = 3,
) -> None:
    """Run several nodes in one process on shared python-can buses.

    Every node sends on the same bus objects (opened with ``receive_own_messages=True``);
    this loop reads each frame once and hands it to every node on that bus except its
    producer — the fan-out a CAN bus does, without copying each frame per receiver.
    """
    # frame ID on a physical bus -> its producer, and the nodes that listen on that bus
    producer_by_bus: dict[int, dict[int, str]] = {}
    for n in nodes:
        for name, b in n.buses.items():
            ids = producer_by_bus.setdefault(id(b), {})
            for item in harness.on_bus(name):
                ids[item.can_id] = item.producer
    # Each node gets the frames it reads (or that carry promises to it), events and unknown IDs.
    # Per bus and frame ID, who gets a frame: (node, its wire for the fast path or None, link).
    Route = list[tuple[NodeRuntime, StreamWire | None, BusLink]]
    plain_routes: dict[int, dict[int, Route]] = {}  # standard-ID data frames
    other_routes: dict[int, dict[int, Route]] = {}  # extended, error and remote frames
    everyone: dict[int, Route] = {}  # IDs not in the harness: every node counts them
    for b in buses:
        lst = [(n, n.link_of(b), n.ignored_ids(b), n.stream_wires(b)) for n in nodes
               if any(x is b for x in n.buses.values())]
        everyone[id(b)] = [(n, None, link) for n, link, _, _ in lst]
        plain: dict[int, Route] = {}
        other: dict[int, Route] = {}
        for cid, src in producer_by_bus.get(id(b), {}).items():
            takers = [(n, link, streams) for n, link, ignored, streams in lst if cid not in ignored and n.name != src]
            plain[cid] = [(n, streams.get(cid) if n.on_frame is None else None, link) for n, link, streams in takers]
            other[cid] = [(n, None, link) for n, link, _ in takers]
        plain_routes[id(b)], other_routes[id(b)] = plain, other
    order = dataflow_order(nodes, harness)

    read = {id(b): 0 for b in buses}
    sent_by_bus: Counter[int] = Counter()  # one count for all nodes: they send only through these buses
    for n in nodes:
        n.sent_by_bus = sent_by_bus

    def drain() -> bool:
        got = False
        for b in buses:
            # frames appear on these in-process buses only when one of the nodes sends
            sent = sent_by_bus[id(b)]
            new = sent - read[id(b)]
            if not new:
                continue
            read[id(b)] = sent
            plain, other, unknown = plain_routes[id(b)], other_routes[id(b)], everyone[id(b)]
            recv = b.recv
            # exactly the frames sent since the last read: no empty read to learn the queue is dry
            for _ in range(new):
                msg = recv(0.0)
                if msg is None:
                    raise NodeError(f"in-process bus {getattr(b, 'channel_info', b)!r} lost a frame: "
                                    f"{new} were sent since the last read")
                got = True
                routes = (other if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame
                          else plain).get(msg.arbitration_id, unknown)
                for n, wire, link in routes:
                    if n.finished:
                        continue
                    if wire is None:
                        n.receive(msg, link)
                    else:  # a plain stream frame: receive()'s path without its lookups
                        n.deliver_stream(wire, msg.data)
        return got

    def step() -> bool:
        # Drain before every node, in data-flow order: each device then sees what the one
        # before it just produced, and the rig moves one servo period per round.
        moved = False
        for n in order:
            moved |= drain()
            if not n.finished:
                moved |= n.poll(drain=False)
        return moved

    _schedule(nodes, step, progress, max_idle_rounds)


def dataflow_order(nodes: Sequence[NodeRuntime], harness: Harness) -> list[NodeRuntime]:
    """The nodes in the order data flows between them (depth first along the stream wires).

    Scheduling only changes how fast a cooperative run goes, never its result (virtual time
    is conservative); polling producers before their consumers saves rounds.
    """
    by_name = {n.name: n for n in nodes}
    out: list[NodeRuntime] = []

    def visit(name: str) -> None:
        if name in by_name and by_name[name] not in out:
            out.append(by_name[name])
            for w in harness.outputs_of(name):
                for c in w.consumers:
                    visit(c)

    for n in nodes:
        visit(n.name)
    return out
