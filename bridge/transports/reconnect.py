"""A python-can bus that survives its interface going away, and opening a node's buses on it."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import can

from bridge.transports.busmap import BusMap
from protocols.wires import Harness

log = logging.getLogger(__name__)


# -- reconnecting transport -------------------------------------------------------------------
@dataclass
class Outage:
    """A time the link was down (CLOCK_MONOTONIC ns)."""

    down_ns: int
    reason: str
    up_ns: int | None = None
    sends_dropped: int = 0
    reported: bool = False


class ReconnectingBus(can.BusABC):
    """A python-can bus that reopens itself when its connection fails (the hub restarted).

    While the link is down, ``send`` drops frames (counted in the current :class:`Outage`)
    and ``recv`` tries to reopen every ``retry_s``. Meant for real time, where a lost
    frame is a held value; in virtual time it would only turn into an input timeout.

    Parameters
    ----------
    open_bus : makes the underlying bus (called again to reconnect)
    name : for the log
    retry_s : seconds between reconnection attempts
    """

    def __init__(self, open_bus: Callable[[], can.BusABC], *, name: str = "bus", retry_s: float = 0.01,
                 clock_ns: Callable[[], int] = time.monotonic_ns, **kwargs: Any) -> None:
        self._open = open_bus
        self._name = name
        self._retry_ns = round(retry_s * 1e9)
        self._clock_ns = clock_ns
        self._bus: can.BusABC | None = open_bus()
        self._next_try = 0
        self._batch_depth = 0
        self._ignored: tuple[frozenset[int], bool] | None = None
        self.outages: list[Outage] = []
        self.up_since_ns = clock_ns()
        self.channel_info = f"reconnecting {self._bus.channel_info}"
        self._can_protocol = getattr(self._bus, "_can_protocol", can.CanProtocol.CAN_20)
        super().__init__(channel=name, **kwargs)

    def _down(self, exc: BaseException) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()
        now = self._clock_ns()
        self.outages.append(Outage(now, str(exc)))
        self.up_since_ns = -1
        self._next_try = now + self._retry_ns
        log.warning("%s: link lost (%s); reconnecting every %g ms", self._name, exc, self._retry_ns / 1e6)

    def _reconnect(self) -> can.BusABC | None:
        now = self._clock_ns()
        if now < self._next_try:
            return None
        self._next_try = now + self._retry_ns
        try:
            self._bus = self._open()
        except (can.CanError, OSError, ValueError) as exc:
            log.debug("%s: reconnect failed: %s", self._name, exc)
            return None
        now = self._clock_ns()
        self.up_since_ns = now
        if self._ignored is not None and hasattr(self._bus, "ignore_ids"):
            self._bus.ignore_ids(*self._ignored)  # the new connection filters as the old one did
        if self.outages and self.outages[-1].up_ns is None:
            o = self.outages[-1]
            o.up_ns = now
            log.warning("%s: link back after %.1f ms (%d frames could not be sent)", self._name,
                        (now - o.down_ns) / 1e6, o.sends_dropped)
        return self._bus

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        bus = self._bus or self._reconnect()
        if bus is None:
            if timeout is None or timeout > 0:
                time.sleep(self._retry_ns / 1e9 if timeout is None else min(timeout, self._retry_ns / 1e9))
            return None, False
        try:
            return bus.recv(timeout), False
        except (can.CanOperationError, OSError) as exc:
            self._down(exc)
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        bus = self._bus or self._reconnect()
        if bus is None:
            self.outages[-1].sends_dropped += 1
            return
        try:
            bus.send(msg, timeout)
        except (can.CanOperationError, OSError) as exc:
            self._down(exc)
            self.outages[-1].sends_dropped += 1

    def begin_batch(self) -> None:
        """Collect sends until :meth:`end_batch` (re-entrant; only if the link's bus can batch)."""
        self._batch_depth += 1
        bus = self._bus
        if self._batch_depth == 1 and bus is not None and hasattr(bus, "begin_batch"):
            bus.begin_batch()

    def end_batch(self, timeout: float | None = None) -> None:
        self._batch_depth = max(0, self._batch_depth - 1)
        bus = self._bus
        if self._batch_depth == 0 and bus is not None and hasattr(bus, "end_batch"):
            try:
                bus.end_batch(timeout)
            except (can.CanOperationError, OSError) as exc:
                self._down(exc)

    def ignore_ids(self, ids: Iterable[int], extended: bool = False) -> None:
        """Do not deliver these IDs (if the interface can filter; kept across reconnections)."""
        self._ignored = (frozenset(ids), extended)
        bus = self._bus
        if bus is not None and hasattr(bus, "ignore_ids"):
            try:
                bus.ignore_ids(*self._ignored)
            except (can.CanOperationError, OSError) as exc:
                self._down(exc)

    def fileno(self) -> int:
        if self._bus is None:
            raise NotImplementedError("link is down")
        return int(self._bus.fileno())

    def shutdown(self) -> None:
        super().shutdown()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None


def open_buses(busmap: BusMap, harness: Harness, names: Sequence[str], *,
               reconnect: bool | None = None) -> dict[str, can.BusABC]:
    """Open ``names`` like :meth:`BusMap.open`; hub (``hilbridge``) buses reconnect (:class:`ReconnectingBus`)."""
    if reconnect is None:
        reconnect = busmap.interface == "hilbridge"
    if not reconnect:
        return busmap.open(harness, list(names))
    by_channel: dict[str, can.BusABC] = {}
    out: dict[str, can.BusABC] = {}
    try:
        for name in names:
            ch = busmap.channels.get(name)
            if ch is None:
                raise ValueError(f"no channel given for harness bus {name!r} (use --bus {name}=CHANNEL)")
            if ch not in by_channel:
                fd = any(harness.bus(n).fd for n in names if busmap.channels.get(n) == ch)
                kwargs = busmap.bus_kwargs()

                def make(ch: str = ch, fd: bool = fd, kwargs: dict[str, Any] = kwargs) -> can.BusABC:
                    return can.Bus(interface=busmap.interface, channel=ch, fd=fd, **kwargs)

                by_channel[ch] = ReconnectingBus(make, name=f"{busmap.interface}:{ch}")
            out[name] = by_channel[ch]
    except BaseException:
        for b in by_channel.values():
            b.shutdown()
        raise
    return out
