"""python-can ``virtual`` buses for one process, and closing a set of buses."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable

import can

from protocols.wires import Harness

log = logging.getLogger(__name__)


def open_virtual_buses(harness: Harness, channel_prefix: str) -> Callable[[], dict[str, can.BusABC]]:
    """Factory of python-can ``virtual`` buses, one channel per harness bus, for one node."""

    def make() -> dict[str, can.BusABC]:
        return {
            b.name: can.Bus(interface="virtual", channel=f"{channel_prefix}{b.name}", receive_own_messages=False)
            for b in harness.buses
        }

    return make


def shutdown_all(buses: Iterable[can.BusABC]) -> None:
    seen: set[int] = set()
    for b in buses:
        if id(b) not in seen:
            seen.add(id(b))
            try:
                b.shutdown()
            except Exception as exc:  # shutting down must not hide the run's own error
                log.debug("bus shutdown failed: %s", exc)
