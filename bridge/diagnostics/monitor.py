"""A terminal view of a live bus: every frame type, its latest values, rate, bus load, errors.

:class:`MonitorState` is the pure part (feed frames, render text; time comes from the
frames' own timestamps, so it is deterministic under test). :func:`run_monitor` drives it
from a python-can bus, refreshing in place with ANSI escapes on a terminal (like
``cantools monitor``), or printing one final snapshot when not interactive.

Rates and loads are measured over the last ``window_s`` seconds of frame timestamps::

    rate_i = (frames of type i in the window) / window_s
    load_b = Σ_frames in window on bus b  frame_time_s(len, fd, brs, extended; b's bitrates) / window_s

with worst-case bit stuffing (:mod:`protocols.busload`), so the load is an upper bound of
what the frames would take on a physical bus with the harness's bitrates.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

import can

from protocols.busload import frame_time_s
from protocols.decode import (
    DecodedFrame,
    FrameDecoder,
    FrameKind,
    StreamIndexTracker,
    harness_items,
)
from protocols.errors import FrameError
from protocols.wires import FD_LENGTHS, Harness

CLEAR_HOME = "\x1b[H\x1b[2J"
HIDE_CURSOR, SHOW_CURSOR = "\x1b[?25l", "\x1b[?25h"


@dataclass
class FrameStats:
    """What the monitor knows about one frame type."""

    name: str
    bus: str
    can_id: int
    count: int = 0
    times: deque[float] = field(default_factory=deque)
    last: DecodedFrame | None = None
    last_time: float | None = None


@dataclass
class ErrorCounters:
    error_frames: int = 0
    remote_frames: int = 0
    unknown_ids: int = 0
    bad_frames: int = 0
    last_problem: str = ""


def _fd_len(n: int) -> int:
    return next(x for x in FD_LENGTHS if x >= n)


class MonitorState:
    """Accumulates frames of one harness and renders the monitor table.

    Parameters
    ----------
    harness : the wires and frames to expect
    bus : harness bus the frames come from, or None to look IDs up on every bus
    window_s : averaging window for rates and load, s
    """

    def __init__(self, harness: Harness, bus: str | None = None, window_s: float = 1.0) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0 s, got {window_s}")
        if bus is not None:
            harness.bus(bus)  # HarnessError naming the buses if unknown
        self.harness = harness
        self.bus = bus
        self.window_s = window_s
        self.decoder = FrameDecoder(harness)
        self.reset()

    def reset(self) -> None:
        self.stats = {x.name: FrameStats(x.name, x.bus, x.can_id)
                      for x in harness_items(self.harness) if self.bus is None or x.bus == self.bus}
        self.tracker = StreamIndexTracker()
        self.errors = ErrorCounters()
        self.total = 0
        self.latest = 0.0
        self._busy: dict[str, deque[tuple[float, float]]] = {b.name: deque() for b in self.harness.buses}

    def feed(self, msg: can.Message) -> None:
        """Account for one received frame."""
        self.total += 1
        t = float(msg.timestamp)
        self.latest = max(self.latest, t)
        if msg.is_error_frame:
            self.errors.error_frames += 1
            return
        if msg.is_remote_frame:
            self.errors.remote_frames += 1
            return
        try:
            item = self.decoder.lookup(self.bus, msg.arbitration_id)
        except FrameError as exc:
            self.errors.unknown_ids += 1
            self.errors.last_problem = str(exc)
            if self.bus is not None:
                self._account(self.bus, msg, t)
            return
        try:
            frame = self.tracker.decode(self.decoder, item.bus, msg.arbitration_id, msg.data)
        except FrameError as exc:
            self.errors.bad_frames += 1
            self.errors.last_problem = str(exc)
            self._account(item.bus, msg, t)
            return
        st = self.stats[frame.name]
        st.count += 1
        st.times.append(t)
        st.last, st.last_time = frame, t
        self._account(frame.bus, msg, t)

    def _account(self, bus: str, msg: can.Message, t: float) -> None:
        spec = self.harness.bus(bus)
        n = len(msg.data)
        fd = bool(msg.is_fd) or n > 8
        dur = frame_time_s(_fd_len(n) if fd else min(n, 8), fd=fd, extended=bool(msg.is_extended_id),
                           brs=fd and bool(msg.bitrate_switch), bitrate=spec.bitrate, data_bitrate=spec.data_bitrate)
        self._busy[bus].append((t, dur))

    def _trim(self, now: float) -> None:
        lo = now - self.window_s
        for st in self.stats.values():
            while st.times and st.times[0] <= lo:
                st.times.popleft()
        for q in self._busy.values():
            while q and q[0][0] <= lo:
                q.popleft()

    def rate_hz(self, name: str) -> float:
        """Frames/s of ``name`` over the window ending at the latest frame."""
        self._trim(self.latest)
        return len(self.stats[name].times) / self.window_s

    def load(self, bus: str) -> float:
        """Busy fraction of ``bus`` over the window (worst-case stuffing)."""
        self._trim(self.latest)
        return sum(d for _, d in self._busy[bus]) / self.window_s

    def lost_samples(self) -> tuple[int, int, int]:
        c = self.tracker.counters.values()
        return sum(x.lost for x in c), sum(x.duplicated for x in c), sum(x.reordered for x in c)

    def render(self, title: str = "", width: int = 160) -> str:
        """The monitor screen as text (no escape codes)."""
        self._trim(self.latest)
        buses = [b.name for b in self.harness.buses if self.bus in (None, b.name)]
        loads = ", ".join(f"{b} {100 * self.load(b):.1f} %" for b in buses)
        e = self.errors
        lost, dup, reord = self.lost_samples()
        lines = [
            f"hilbridge monitor{' - ' + title if title else ''}",
            f"frames {self.total}   load (worst-case stuffing, {self.window_s:g} s window): {loads}",
            f"errors: {e.error_frames} error frames, {e.unknown_ids} unknown IDs, {e.bad_frames} bad frames, "
            f"{e.remote_frames} remote frames; samples lost {lost}, duplicated {dup}, reordered {reord}",
        ]
        if e.last_problem:
            lines.append(f"last problem: {e.last_problem}"[:width])
        lines.append("")
        lines.append(f"{'FRAME':<18} {'BUS':<8} {'ID':>5} {'COUNT':>8} {'RATE/s':>9}  VALUES")
        for st in self.stats.values():
            values = _format_values(st.last) if st.last is not None else "-"
            cid = f"0x{st.can_id:03X}"
            row = f"{st.name:<18} {st.bus:<8} {cid:>5} {st.count:>8} {self.rate_hz(st.name):>9.1f}  {values}"
            lines.append(row[:width])
        return "\n".join(lines) + "\n"


def _format_values(f: DecodedFrame) -> str:
    if f.kind is FrameKind.STREAM and f.samples is not None:
        unit = next((u for k, u in f.units.items() if k != "index"), "")
        last = f.samples[-1]
        idx = f"#{f.first_index + f.samples.shape[0] - 1}" if f.first_index is not None else ""
        return " ".join(f"{c}={v:.4g}" for c, v in zip(f.channels, last, strict=True)) + f" {unit} {idx}".rstrip()
    parts = []
    for k, v in f.values.items():
        label = f.labels.get(k)
        parts.append(f"{k}={label}" if label else f"{k}={v:g}")
    return " ".join(parts)


def run_monitor(
    bus: can.BusABC,
    state: MonitorState,
    *,
    out: TextIO | None = None,
    duration_s: float | None = None,
    max_frames: int | None = None,
    interactive: bool | None = None,
    refresh_s: float = 0.5,
    title: str = "",
    clock: Callable[[], float] = time.monotonic,
    tap: Callable[[can.Message], None] | None = None,
) -> int:
    """Receive from ``bus`` into ``state`` until ``duration_s`` (wall time) or ``max_frames``, or Ctrl-C.

    ``out`` defaults to sys.stdout. Interactive (default: ``out`` is a terminal): redraw in place every ``refresh_s``.
    Otherwise print one snapshot at the end. ``tap`` gets every frame too (the live view).
    Returns the number of frames received.
    """
    if out is None:
        out = sys.stdout
    if interactive is None:
        interactive = out.isatty()
    start = clock()
    next_draw = start
    n = 0
    if interactive:
        out.write(HIDE_CURSOR)
    try:
        while True:
            now = clock()
            if duration_s is not None and now - start >= duration_s:
                break
            if max_frames is not None and n >= max_frames:
                break
            if interactive and now >= next_draw:
                out.write(CLEAR_HOME + state.render(title))
                out.flush()
                next_draw = now + refresh_s
            timeout = refresh_s if duration_s is None else max(0.0, min(refresh_s, start + duration_s - now))
            msg = bus.recv(timeout=timeout)
            if msg is not None:
                state.feed(msg)
                if tap is not None:
                    tap(msg)
                n += 1
    except KeyboardInterrupt:
        pass
    finally:
        if interactive:
            out.write(CLEAR_HOME + SHOW_CURSOR)
        out.write(state.render(title))
        out.flush()
    return n
