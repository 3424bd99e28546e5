"""A python-can listener on every bus of a harness, for recording what a run sends."""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Callable, Mapping

import can

from bridge.transports.busmap import BusMap
from protocols.frames import EventCodec, StreamCodec
from protocols.wires import Harness, StreamWire


def frame_shapes(harness: Harness) -> frozenset[tuple[int, bool, int]]:
    """(ID, extended, data length) of every frame ``harness`` defines (stream frames at their
    DLC length, event frames at theirs)."""
    out: set[tuple[int, bool, int]] = set()
    for item in harness.items():
        if isinstance(item, StreamWire):
            out.add((item.can_id, item.extended, StreamCodec(item).dlc))
        else:
            out.add((item.can_id, False, EventCodec(item).dlc))
    return frozenset(out)


# --- multi-process runs: a listener in the orchestrator ---------------------------------------

class FrameListener:
    """Receives every frame of a multi-process run in the orchestrating process.

    Opens the run's buses with the same :class:`~bridge.transports.busmap.BusMap` as the nodes
    (a hub channel or a vcan socket receives every frame the others send), one receiver
    thread per physical bus, and calls ``on_frame(bus_name, msg, True)`` (serialised by a
    lock) with the logical bus the frame's ID belongs to. Start it before the nodes, call
    :meth:`finish` with the number of frames the nodes reported sending.

    Every frame heard goes to ``on_frame``, but only a frame the harness defines (its ID, ID
    format and length) counts towards the nodes' frames: a frame someone else put on the bus
    (``cansend``, another tool) is counted in :attr:`foreign` instead, so it can neither end
    the wait early nor hide a frame of the run that went missing.
    """

    def __init__(self, busmap: BusMap, harness: Harness, on_frame: Callable[[str, can.Message, bool], None], *,
                 idle_timeout_s: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.busmap = busmap
        self.harness = harness
        self.on_frame = on_frame
        self.idle_timeout_s = idle_timeout_s
        self.clock = clock
        self.received = 0  # frames of the harness's shape
        self.foreign = 0  # other frames heard on the run's buses
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._target: int | None = None
        self._last_rx = clock()
        self._threads: list[threading.Thread] = []
        self._buses: dict[str, can.BusABC] = {}
        self.errors: list[str] = []

    def start(self) -> None:
        self._buses = self.busmap.open(self.harness)
        physical: dict[int, tuple[can.BusABC, dict[int, str], str]] = {}
        for name, bus in self._buses.items():
            entry = physical.setdefault(id(bus), (bus, {}, name))
            for item in self.harness.on_bus(name):
                entry[1][item.can_id] = name
        shapes = frame_shapes(self.harness)
        for bus, by_id, default in physical.values():
            t = threading.Thread(target=self._receive, args=(bus, by_id, default, shapes), daemon=True,
                                 name=f"listener {default}")
            t.start()
            self._threads.append(t)

    def _receive(self, bus: can.BusABC, by_id: Mapping[int, str], default: str,
                 shapes: frozenset[tuple[int, bool, int]]) -> None:
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except Exception as exc:  # a broken bus: stop listening, say so at finish()
                self.errors.append(f"bus {default}: {exc}")
                return
            if msg is None:
                continue
            with self._lock:
                self.on_frame(by_id.get(msg.arbitration_id, default), msg, True)
                if (msg.arbitration_id, msg.is_extended_id, len(msg.data)) in shapes and not (
                        msg.is_error_frame or msg.is_remote_frame):
                    self.received += 1
                else:
                    self.foreign += 1
                self._last_rx = self.clock()
                if self._target is not None and self.received >= self._target:
                    self._done.set()

    def finish(self, expected_frames: int) -> int:
        """Wait until ``expected_frames`` arrived (or none for ``idle_timeout_s``); stop; return how many are missing."""
        with self._lock:
            self._target = expected_frames
            if self.received >= expected_frames:
                self._done.set()
        while not self._done.wait(0.1):
            if self.clock() - self._last_rx > self.idle_timeout_s or not any(t.is_alive() for t in self._threads):
                break
        self.close()
        for text in self.errors:
            warnings.warn(f"recording listener: {text}", RuntimeWarning, stacklevel=2)
        return max(0, expected_frames - self.received)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5)
        from bridge.transports.virtual import shutdown_all

        shutdown_all(self._buses.values())
        self._buses = {}
