"""An emulated SLCAN (Lawicel / CANable) adapter on a pseudo-terminal and, optionally, TCP.

The adapter bridges any python-can bus to a serial line that python-can's stock ``slcan``
interface (or ``slcand``, or any Lawicel tool) opens exactly as it would a CANable::

    adapter = SlcanAdapter(can.Bus(interface="virtual", channel="sensor"), tcp_port=0)
    pty_path = adapter.start()              # e.g. "/dev/pts/7"
    host_bus = can.Bus(interface="slcan", channel=pty_path, sleep_after_open=0)

Each endpoint (the pty, and every TCP connection to ``tcp_port``) is one SLCAN session
with its own state, like a separate adapter on the same bus: a frame one session
transmits goes to the bus and to every other open session, never back to itself.

Interface
---------
inputs
    command lines from the host on each endpoint; frames from the bus.
outputs
    replies (``\r``, ``\a``, ``z\r``/``Z\r``, ``V…``, ``N…``, ``F…``) and frame lines
    to the host; frames to the bus.
parameters
    ``tcp_port`` (None: no TCP; 0: any free loopback port), ``max_queue_bytes`` (per
    session, outbound bytes the adapter holds when the host does not read: beyond it,
    frames from the bus are dropped and the ``F`` flags report a data overrun), the
    version and serial number reported.

The line format lives in :mod:`protocols.slcan`; this module only does state and I/O.
"""

from __future__ import annotations

import contextlib
import logging
import os
import selectors
import socket
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

import can

from protocols.slcan import (
    BEL,
    CR,
    MAX_LINE_BYTES,
    OK,
    CommandKind,
    SlcanError,
    SlcanFrame,
    StatusFlag,
    detailed_version_reply,
    encode_frame,
    parse_command,
    serial_number_reply,
    status_reply,
    transmit_ack,
    version_reply,
)

log = logging.getLogger(__name__)

#: Reported by ``V``: hardware 10, software 01.
HARDWARE_VERSION = 10
SOFTWARE_VERSION = 1


def frame_from_message(msg: can.Message) -> SlcanFrame:
    """The SLCAN view of a python-can message (error frames cannot be expressed)."""
    if msg.is_error_frame:
        raise SlcanError("SLCAN cannot carry error frames")
    return SlcanFrame(
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        data=b"" if msg.is_remote_frame else bytes(msg.data),
        is_remote=msg.is_remote_frame,
        remote_length=msg.dlc if msg.is_remote_frame else 0,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
    )


def message_from_frame(frame: SlcanFrame, timestamp_s: float = 0.0) -> can.Message:
    """A python-can message for ``frame``."""
    return can.Message(
        timestamp=timestamp_s,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote,
        is_fd=frame.is_fd,
        bitrate_switch=frame.bitrate_switch,
        dlc=frame.remote_length if frame.is_remote else len(frame.data),
        data=None if frame.is_remote else frame.data,
    )


@dataclass
class SessionSettings:
    """What the host configured (informational: the bridged bus is configured elsewhere)."""

    bitrate_bps: int | None = None
    data_bitrate_bps: int | None = None
    btr: int | None = None


class SlcanSession:
    """State of one SLCAN session: the Lawicel command set, no I/O.

    Parameters
    ----------
    transmit : callable(SlcanFrame) -> None
        Puts a frame on the bus; raises ``can.CanError`` (or OSError) if it cannot.
    clock_ms : callable() -> int
        Milliseconds for ``Z1`` timestamps (monotonic, any origin).
    serial_number : str
        Four characters for ``N``.
    """

    def __init__(
        self,
        transmit: Callable[[SlcanFrame], None],
        clock_ms: Callable[[], int],
        serial_number: str = "HB01",
    ) -> None:
        self._transmit = transmit
        self._clock_ms = clock_ms
        self._serial_reply = serial_number_reply(serial_number)
        self.reset()

    def reset(self) -> None:
        """Power-on state: channel closed, timestamps off, no flags."""
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.flags = StatusFlag.NONE
        self.settings = SessionSettings()
        self.bad_lines = 0

    def handle_line(self, line: bytes) -> tuple[bytes, SlcanFrame | None]:
        """Execute one command line (no terminator).

        Returns the reply and the frame that was transmitted (None if none was). A line
        that cannot be parsed, or a command not allowed in the current state, gets BEL and
        changes nothing.
        """
        try:
            cmd = parse_command(line)
        except SlcanError as exc:
            self.bad_lines += 1
            log.debug("slcan: BEL for %s", exc)
            return BEL, None
        return self._execute(cmd.kind, cmd.value, cmd.frame)

    def _execute(
        self, kind: CommandKind, value: int | None, frame: SlcanFrame | None
    ) -> tuple[bytes, SlcanFrame | None]:
        if kind is CommandKind.TRANSMIT:
            assert frame is not None  # parse_command guarantees it for TRANSMIT
            if not self.is_open or self.listen_only:
                return BEL, None
            try:
                self._transmit(frame)
            except (can.CanError, OSError, ValueError) as exc:
                log.warning("slcan: transmit of %r failed: %s", frame, exc)
                self.flags |= StatusFlag.TX_FIFO_FULL
                return BEL, None
            return transmit_ack(frame), frame
        if kind in (CommandKind.OPEN, CommandKind.LISTEN):
            if self.is_open:
                return BEL, None
            self.is_open = True
            self.listen_only = kind is CommandKind.LISTEN
            return OK, None
        if kind is CommandKind.CLOSE:
            if not self.is_open:
                return BEL, None
            self.is_open = False
            self.listen_only = False
            return OK, None
        if kind is CommandKind.STATUS:
            if not self.is_open:
                return BEL, None
            reply = status_reply(self.flags)
            self.flags = StatusFlag.NONE
            return reply, None
        if kind is CommandKind.VERSION:
            return version_reply(HARDWARE_VERSION, SOFTWARE_VERSION), None
        if kind is CommandKind.DETAILED_VERSION:
            return detailed_version_reply(HARDWARE_VERSION, SOFTWARE_VERSION), None
        if kind is CommandKind.SERIAL_NUMBER:
            return self._serial_reply, None
        # The remaining commands configure the controller: only while the channel is closed.
        if self.is_open:
            return BEL, None
        if kind is CommandKind.SET_BITRATE:
            self.settings.bitrate_bps = value
        elif kind is CommandKind.SET_DATA_BITRATE:
            self.settings.data_bitrate_bps = value
        elif kind is CommandKind.SET_BTR:
            self.settings.btr = value
        elif kind is CommandKind.TIMESTAMPS:
            self.timestamps = bool(value)
        return OK, None

    def frame_line(self, frame: SlcanFrame) -> bytes | None:
        """The line to send the host for a frame from the bus, or None if the channel is closed."""
        if not self.is_open:
            return None
        return encode_frame(frame, self._clock_ms() if self.timestamps else None)

    def note_bus_error(self) -> None:
        """An error frame on the bus (SLCAN cannot forward it): raise the bus-error flag."""
        if self.is_open:
            self.flags |= StatusFlag.BUS_ERROR

    def note_overrun(self) -> None:
        """A frame was dropped because the host did not read."""
        self.flags |= StatusFlag.DATA_OVERRUN | StatusFlag.RX_FIFO_FULL


class _Endpoint:
    """One host connection: a pty master or a TCP socket, with its session and buffers."""

    def __init__(
        self, name: str, fd: int, sock: socket.socket | None, session: SlcanSession
    ) -> None:
        self.name = name
        self.fd = fd
        self.sock = sock
        self.session = session
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.discarding = False  # inside an oversize line: drop input up to the next CR

    def read(self) -> bytes:
        """Read what is available; b"" means the peer closed (TCP only)."""
        if self.sock is not None:
            return self.sock.recv(65536)
        return os.read(self.fd, 65536)

    def write_some(self) -> None:
        """Write as much of ``outbuf`` as the kernel takes without blocking."""
        while self.outbuf:
            try:
                n = (
                    self.sock.send(self.outbuf)
                    if self.sock is not None
                    else os.write(self.fd, self.outbuf)
                )
            except (BlockingIOError, InterruptedError):
                return
            del self.outbuf[:n]


class SlcanAdapter:
    """An SLCAN adapter emulator bridging ``bus`` to a pty (and optionally TCP).

    Parameters
    ----------
    bus : can.BusABC
        The bus frames go to and come from. The adapter does not shut it down.
    tcp_port : int | None
        Also listen on 127.0.0.1:``tcp_port`` (0: any free port) for pyserial
        ``socket://`` URLs. None: pty only.
    max_queue_bytes : int
        Per session, bytes of replies and frames held for a host that does not read.
    serial_number : str
        Four characters reported by ``N``.
    clock_ms : callable() -> int, optional
        Time source of ``Z1`` timestamps (default: monotonic clock in ms).
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        tcp_port: int | None = None,
        max_queue_bytes: int = 4 << 20,
        serial_number: str = "HB01",
        clock_ms: Callable[[], int] | None = None,
    ) -> None:
        if max_queue_bytes < 4 * MAX_LINE_BYTES:
            raise ValueError(
                f"max_queue_bytes must be >= {4 * MAX_LINE_BYTES}, got {max_queue_bytes}"
            )
        self._bus = bus
        self._tcp_port_requested = tcp_port
        self._max_queue_bytes = max_queue_bytes
        self._serial_number = serial_number
        serial_number_reply(serial_number)  # validate now, not in the I/O thread
        self._clock_ms = clock_ms or (lambda: time.monotonic_ns() // 1_000_000)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._endpoints: list[_Endpoint] = []
        self._threads: list[threading.Thread] = []
        self._selector: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r = self._wake_w = -1
        self._master = self._slave = -1
        self.pty_path: str | None = None
        self.tcp_port: int | None = None
        self.frames_to_bus = 0
        self.frames_from_bus = 0
        self.frames_dropped = 0
        #: Why the bus stopped delivering frames (None while it works).
        self.bus_error: str | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> str:
        """Create the pty (and TCP listener), start the I/O threads; returns the pty path."""
        if self._threads:
            raise RuntimeError("SlcanAdapter.start() called twice")
        self._master, self._slave = os.openpty()
        # Raw mode before anyone writes: no echo, no CR/LF translation. The adapter keeps
        # the slave open so that a host closing and reopening the pty does not hang it up.
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.pty_path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        pty_ep = _Endpoint(f"pty {self.pty_path}", self._master, None, self._new_session())
        self._endpoints.append(pty_ep)
        self._selector.register(self._master, selectors.EVENT_READ, pty_ep)
        if self._tcp_port_requested is not None:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(("127.0.0.1", self._tcp_port_requested))
            listener.listen(8)
            listener.setblocking(False)
            self._listener = listener
            self.tcp_port = listener.getsockname()[1]
            self._selector.register(listener, selectors.EVENT_READ, "listen")
        for target, name in ((self._io_loop, "slcan-io"), (self._bus_loop, "slcan-bus")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self.pty_path

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the threads and close the pty and sockets (the bus stays open)."""
        self._stop.set()
        self._wake()
        for t in self._threads:
            t.join(timeout_s)
        self._threads.clear()
        if self._selector is not None:
            self._selector.close()
            self._selector = None
        for ep in self._endpoints:
            if ep.sock is not None:
                ep.sock.close()
        self._endpoints.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = self._wake_r = self._wake_w = -1

    def __enter__(self) -> SlcanAdapter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def sessions_open(self) -> int:
        """How many sessions have their channel open (``O`` or ``L``)."""
        with self._lock:
            return sum(ep.session.is_open for ep in self._endpoints)

    # -- internals -------------------------------------------------------------------------
    def _new_session(self) -> SlcanSession:
        return SlcanSession(self._transmit, self._clock_ms, self._serial_number)

    def _transmit(self, frame: SlcanFrame) -> None:
        self._bus.send(message_from_frame(frame, time.time()))
        self.frames_to_bus += 1

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._wake_w, b"x")

    def _queue(self, ep: _Endpoint, data: bytes) -> None:
        """Append to an endpoint's output and write what the kernel takes (lock held)."""
        was_empty = not ep.outbuf
        ep.outbuf += data
        with contextlib.suppress(OSError):
            ep.write_some()
        if was_empty and ep.outbuf:
            self._wake()  # let the I/O thread wait for writability

    def _deliver(self, frame: SlcanFrame, exclude: _Endpoint | None) -> None:
        """Send a bus frame to every open session except ``exclude`` (lock held)."""
        for ep in self._endpoints:
            if ep is exclude:
                continue
            line = ep.session.frame_line(frame)
            if line is None:
                continue
            if len(ep.outbuf) + len(line) > self._max_queue_bytes:
                ep.session.note_overrun()
                self.frames_dropped += 1
                continue
            self._queue(ep, line)

    def _bus_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.05)
            except can.CanError as exc:
                self.bus_error = str(exc)
                log.error("slcan adapter: bus receive failed: %s; adapter stops reading", exc)
                return
            if msg is None:
                continue
            with self._lock:
                if msg.is_error_frame:
                    for ep in self._endpoints:
                        ep.session.note_bus_error()
                    continue
                try:
                    frame = frame_from_message(msg)
                except SlcanError as exc:
                    log.warning("slcan adapter: cannot forward %s: %s", msg, exc)
                    continue
                self.frames_from_bus += 1
                self._deliver(frame, exclude=None)

    def _handle_input(self, ep: _Endpoint, data: bytes) -> None:
        """Split input into lines, execute them, queue replies (lock held)."""
        ep.inbuf += data
        while True:
            cr = ep.inbuf.find(CR)
            if cr < 0:
                if len(ep.inbuf) > MAX_LINE_BYTES + 1:
                    # No terminator within the longest valid line: reject it once and drop
                    # everything up to the next CR.
                    if not ep.discarding:
                        log.info(
                            "slcan %s: line longer than %d bytes, BEL", ep.name, MAX_LINE_BYTES
                        )
                        self._queue(ep, BEL)
                        ep.session.bad_lines += 1
                    ep.discarding = True
                    ep.inbuf.clear()
                return
            line = bytes(ep.inbuf[:cr])
            del ep.inbuf[: cr + 1]
            if ep.discarding:
                ep.discarding = False
                continue
            was_open = ep.session.is_open
            reply, sent = ep.session.handle_line(line)
            if was_open and not ep.session.is_open:
                ep.outbuf.clear()  # closing the channel discards frames not yet sent
            if sent is not None:
                self._deliver(sent, exclude=ep)
            self._queue(ep, reply)

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        try:
            conn, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        ep = _Endpoint(f"tcp {addr[0]}:{addr[1]}", conn.fileno(), conn, self._new_session())
        with self._lock:
            self._endpoints.append(ep)
        self._selector.register(conn, selectors.EVENT_READ, ep)
        log.info("slcan adapter: %s connected", ep.name)

    def _drop(self, ep: _Endpoint) -> None:
        assert self._selector is not None and ep.sock is not None
        with self._lock:
            self._endpoints.remove(ep)
        self._selector.unregister(ep.sock)
        ep.sock.close()
        log.info("slcan adapter: %s disconnected", ep.name)

    def _update_interest(self, watching_write: set[int]) -> None:
        """Watch for writability exactly on the endpoints with pending output."""
        assert self._selector is not None
        with self._lock:
            endpoints = list(self._endpoints)
            pending = {id(ep) for ep in endpoints if ep.outbuf}
        for ep in endpoints:
            key = id(ep)
            want = key in pending
            if want == (key in watching_write):
                continue
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want else 0)
            with contextlib.suppress(KeyError, ValueError):
                self._selector.modify(ep.sock if ep.sock is not None else ep.fd, events, ep)
            if want:
                watching_write.add(key)
            else:
                watching_write.discard(key)

    def _service(self, ep: _Endpoint, events: int, watching_write: set[int]) -> None:
        """Handle readiness of one endpoint."""
        if events & selectors.EVENT_WRITE:
            with self._lock, contextlib.suppress(OSError):
                ep.write_some()
        if not events & selectors.EVENT_READ:
            return
        try:
            chunk = ep.read()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            chunk = b""
            log.info("slcan adapter: %s: %s", ep.name, exc)
        if not chunk:
            if ep.sock is not None:  # TCP peer gone (the pty never ends: we hold its slave)
                watching_write.discard(id(ep))
                self._drop(ep)
            return
        with self._lock:
            self._handle_input(ep, chunk)

    def _io_loop(self) -> None:
        sel = self._selector
        assert sel is not None
        watching_write: set[int] = set()
        while not self._stop.is_set():
            self._update_interest(watching_write)
            for key, events in sel.select(timeout=0.5):
                if key.data is None:
                    with contextlib.suppress(BlockingIOError, OSError):
                        os.read(self._wake_r, 4096)
                elif key.data == "listen":
                    self._accept()
                else:
                    self._service(key.data, events, watching_write)
