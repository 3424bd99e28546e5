"""A node's bus traffic: the frames it sent, per bus, 10 ms window of virtual time and frame kind.

Only the window being filled is counted in memory; each closed window goes to a log table
(``traffic``: one row per bus and frame kind that had frames in it), handed to a
:class:`~firmware_sim.base.LogStore` in bounded chunks like a device's logs, so a session of
hours costs no more memory than a run of seconds. The bus-load plots sum
``count · frame time`` per bus and window from these rows
(:func:`bridge.analysis.groove.bus_load_series`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from typing import Any

import numpy.typing as npt

from firmware_sim.base import LogBook, LogStore
from protocols.wires import Harness

TRAFFIC_WINDOW_NS = 10_000_000  # bus traffic is accounted in 10 ms windows of virtual time
#: Columns of the traffic table: the bus (its index in the harness's buses), the window
#: index (start = window · TRAFFIC_WINDOW_NS), the frame's data length, CAN FD and extended
#: ID flags (0/1), and how many such frames the node sent in that window.
TRAFFIC_COLUMNS = ("bus", "window", "dlc", "fd", "extended", "count")


class TrafficLog:
    """Frames sent by one node (module docstring); ``frames_by_bus`` totals the whole run."""

    def __init__(self, harness: Harness) -> None:
        self._bus_index = {b.name: i for i, b in enumerate(harness.buses)}
        self.book = LogBook()
        self._table = self.book.table("traffic", dict.fromkeys(TRAFFIC_COLUMNS))
        self._window = 0
        self._open: Counter[tuple[str, int, bool, bool]] = Counter()
        self._totals: Counter[str] = Counter()

    def attach(self, store: LogStore) -> None:
        """Send the closed windows to ``store`` (the node's, before the run)."""
        self.book.attach(store)

    def add(self, bus: str, t_ns: int, dlc: int, fd: bool, extended: bool, frames: int) -> None:
        """``frames`` frames of this kind sent on ``bus`` at virtual time ``t_ns``."""
        window = t_ns // TRAFFIC_WINDOW_NS
        if window != self._window:
            self._close()
            self._window = window
        self._open[(bus, dlc, fd, extended)] += frames
        self._totals[bus] += frames

    def _close(self) -> None:
        idx, w = self._bus_index, self._window
        for (bus, dlc, fd, ext), count in sorted(self._open.items()):
            self._table.append(idx[bus], w, dlc, int(fd), int(ext), count)
        self._open.clear()

    def frames_by_bus(self) -> dict[str, int]:
        return dict(self._totals)

    def result(self) -> Mapping[str, npt.NDArray[Any]]:
        """The traffic table so far (the open window included), columns :data:`TRAFFIC_COLUMNS`."""
        self._close()
        return self.book.result()
