"""The PMAC host link: the PMAC-style ASCII terminal on a pseudo-terminal and on loopback TCP.

A host program talks to the running controller as it would to a PMAC's serial port:
``serial.Serial("/dev/pts/N")`` or ``serial.serial_for_url("socket://127.0.0.1:N")``
(pyserial), or any terminal program (``python -m serial.tools.miniterm /dev/pts/N``).

Threads and safety
------------------
Each port has a reader thread (the pty; every TCP client) that splits the bytes into
lines and control characters (:class:`protocols.pmac_ascii.LineAssembler`). The
device is touched by one thread only, the node's: a command is handed to the node
loop with ``submit`` (:meth:`bridge.runtime.node.NodeRuntime.call_soon`), executed there by
:class:`firmware_sim.pmac_terminal.PmacTerminal` between two ``advance`` calls, and
the reply bytes are handed back and written by the reader thread. In virtual time
the node runs as fast as its inputs allow, so a command applies at the first poll of
the node loop after it arrives (between two advances; while the node is starved, after
the runtime's short bus wait; also during the boot barrier) and takes effect at the
PMAC's next loop tick after the virtual time reached then. :class:`Pacer` can hold the node to
real time (``--host-link-pace``) so that a 12 s groove takes 12 s on the terminal.

Robustness: a line longer than 255 characters, bytes above 127 and unassigned
control characters are answered ``<BELL>ERR003``/``ERR004`` and change nothing; a
client that vanishes mid-line leaves only its partial line, which is dropped (pty:
the master reports a hang-up; TCP: the connection closes). The controller runs on.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import termios
import threading
import time
import tty
from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING

from firmware_sim.base import Outputs
from firmware_sim.pmac import Pmac
from firmware_sim.pmac_terminal import PmacTerminal, Session
from protocols.errors import HilbridgeError
from protocols.pmac_ascii import BadLine, ControlChar, ErrorCode, Line, LineAssembler, format_reply

if TYPE_CHECKING:
    from bridge.runtime.node import NodeRuntime


log = logging.getLogger("hilbridge.host_link")

Submit = Callable[[Callable[[], None]], None]
_POLL_S = 0.05  # how often a waiting reader thread looks at the stop flag


class HostLinkError(HilbridgeError, RuntimeError):
    """The host link cannot open a port (the message says which and why)."""


class HostLink:
    """Serves one :class:`PmacTerminal` on a pty and/or loopback TCP ports.

    Parameters
    ----------
    terminal : the controller's command processor
    submit : runs a callable in the node loop (``NodeRuntime.call_soon``)
    now_ns : the device's virtual time so far (read inside the node loop)
    outputs : where notes go (the NodeRuntime)
    """

    def __init__(self, terminal: PmacTerminal, submit: Submit, now_ns: Callable[[], int], outputs: Outputs) -> None:
        self.terminal = terminal
        self.submit = submit
        self.now_ns = now_ns
        self.outputs = outputs
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self.pty_path: str | None = None
        self.tcp_address: tuple[str, int] | None = None
        self.lines_served = 0
        self.pty_hangups = 0  # pty clients seen going away (after they sent something)
        self._hangup = threading.Condition()

    @classmethod
    def for_node(cls, rt: NodeRuntime) -> HostLink:
        """A host link on the PMAC that ``rt`` runs."""
        if not isinstance(rt.device, Pmac):
            raise HostLinkError(f"the host link speaks to a PMAC; node {rt.name!r} runs a {type(rt.device).__name__}")
        return cls(PmacTerminal(rt.device), rt.call_soon, lambda: rt.t_done_ns, rt)

    # --- ports ---------------------------------------------------------------------------------

    def open_pty(self) -> str:
        """Open a pseudo-terminal; returns the path a host opens (``/dev/pts/N``)."""
        try:
            master, slave = os.openpty()
        except OSError as exc:
            raise HostLinkError(f"cannot open a pseudo-terminal: {exc}") from None
        path = os.ttyname(slave)
        tty.setraw(slave)  # no echo, no CR/LF translation: the PMAC's bytes as they are
        os.close(slave)  # held open only by clients, so the master sees their hang-up
        self.pty_path = path
        self._closers.append(lambda: os.close(master))
        self._start(f"host-link pty {path}", self._serve_pty, master, path)
        return path

    def open_tcp(self, port: int = 0, host: str = "127.0.0.1") -> tuple[str, int]:
        """Listen on loopback ``host:port`` (0 = any free port); returns the address."""
        if host not in ("127.0.0.1", "::1", "localhost"):
            raise HostLinkError(f"the host link listens on loopback only (127.0.0.1 or ::1), not {host!r}")
        family = socket.AF_INET6 if host == "::1" else socket.AF_INET
        srv = socket.socket(family, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            srv.bind((host, port))
        except OSError as exc:
            srv.close()
            raise HostLinkError(f"cannot listen on {host}:{port}: {exc} (choose another --host-link-port)") from None
        srv.listen(4)
        srv.settimeout(_POLL_S)
        addr = srv.getsockname()
        self.tcp_address = (str(addr[0]), int(addr[1]))
        self._closers.append(srv.close)
        self._start(f"host-link tcp {addr[0]}:{addr[1]}", self._accept, srv)
        return self.tcp_address

    def wait_pty_hangup(self, count: int, timeout_s: float = 10.0) -> bool:
        """Wait until the pty has seen ``count`` client hang-ups (True) or ``timeout_s`` passed.

        A pty cannot tell two clients apart: one that opens before the server saw the
        previous one hang up shares its partial line (as on a serial cable; PMAC host
        programs send <CTRL-X> first). Tests wait here instead.
        """
        with self._hangup:
            return self._hangup.wait_for(lambda: self.pty_hangups >= count, timeout_s)

    def close(self) -> None:
        """Stop serving: reader threads end, ports close. The controller is not touched."""
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        for c in self._closers:
            with contextlib.suppress(OSError):
                c()
        self._closers.clear()

    def __enter__(self) -> HostLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self, name: str, target: Callable[..., None], *args: object) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        # a client's thread ends with its connection: a host that reconnects for hours leaves no trail
        self._threads = [x for x in self._threads if x.is_alive()]
        self._threads.append(t)
        t.start()

    # --- executing -----------------------------------------------------------------------------

    def _execute(self, session: Session, event: Line | ControlChar | BadLine) -> bytes | None:
        """Run one event in the node loop; the reply, or None if the link stops first."""
        fut: Future[tuple[bytes, str]] = Future()
        term = self.terminal

        def job() -> None:
            try:
                reply = term.handle(session, event, self.now_ns(), self.outputs)
                fut.set_result((reply, term.last_error if not isinstance(event, BadLine) else event.message))
            except Exception as exc:  # a terminal bug must not stop the node: refuse the line
                log.exception("host link: %r failed", event)
                fut.set_result((format_reply([], ErrorCode.DATA_ERROR, i3=term.i3, i6=term.i6), repr(exc)))

        self.submit(job)
        while not self._stop.is_set():
            try:
                reply, why = fut.result(timeout=_POLL_S)
            except TimeoutError:
                continue
            self.lines_served += 1
            if why:
                log.info("host link: %r refused: %s", getattr(event, "text", event), why)
            return reply
        return None

    def _feed(self, session: Session, asm: LineAssembler, data: bytes, write: Callable[[bytes], bool]) -> None:
        for event in asm.feed(data):
            reply = self._execute(session, event)
            if reply is None or not write(reply):
                return

    # --- pty -----------------------------------------------------------------------------------

    def _serve_pty(self, master: int, path: str) -> None:
        session = self.terminal.new_session()
        asm = LineAssembler()
        poller = select.poll()
        poller.register(master, select.POLLIN)
        connected = False

        def write(data: bytes) -> bool:
            if _hung_up(poller):  # nobody to read it: drop it, never leave it queued for the next client
                return False
            try:
                os.write(master, data)
                return True
            except OSError:
                return False

        while not self._stop.is_set():
            events = poller.poll(_POLL_S * 1000)
            if not events:
                continue
            mask = events[0][1]
            if mask & select.POLLIN:
                try:
                    data = os.read(master, 4096)
                except OSError:
                    data = b""
                if data:
                    connected = True
                    self._feed(session, asm, data, write)
                    if not mask & select.POLLHUP:
                        continue
            if mask & (select.POLLHUP | select.POLLERR):
                if connected or asm.pending_chars:
                    log.info("host link: pty client on %s went away%s", path,
                             f" mid-line ({asm.pending_chars} chars dropped)" if asm.pending_chars else "")
                    _flush_slave(path)
                    with self._hangup:
                        self.pty_hangups += 1
                        self._hangup.notify_all()
                connected = False
                asm.reset()
                self._stop.wait(_POLL_S)  # no client: the master reports hang-up until one opens

    # --- tcp -----------------------------------------------------------------------------------

    def _accept(self, srv: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._start(f"host-link tcp client {peer}", self._serve_tcp, conn, peer)

    def _serve_tcp(self, conn: socket.socket, peer: object) -> None:
        session = self.terminal.new_session()
        asm = LineAssembler()
        conn.settimeout(_POLL_S)

        def write(data: bytes) -> bool:
            try:
                conn.sendall(data)
                return True
            except OSError:
                return False

        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                self._feed(session, asm, data, write)
        finally:
            if asm.pending_chars:
                log.info("host link: tcp client %s went away mid-line (%d chars dropped)", peer, asm.pending_chars)
            conn.close()
            self.submit(lambda: self.terminal.end_session(session))


def _hung_up(poller: select.poll) -> bool:
    return any(m & select.POLLHUP for _, m in poller.poll(0))


def _flush_slave(path: str) -> None:
    """Discard bytes queued toward a pty's slave side (replies nobody read)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return
    try:
        termios.tcflush(fd, termios.TCIOFLUSH)
    finally:
        os.close(fd)


class Pacer:
    """Holds a node's virtual time to at most ``factor`` × wall time (1 = real time).

    Re-submits itself to the node loop and sleeps there when virtual time is ahead,
    which paces every node that waits on this one's frames. Time lost while the node
    could not advance (booting, starved) is not made up in a burst beyond ``max_lag_s``.

    Parameters
    ----------
    submit : NodeRuntime.call_soon
    now_ns : the node's virtual time, ns
    factor : simulated seconds per wall second, > 0
    clock, sleep : injectable wall clock (s) and sleep (for tests)
    max_sleep_s : longest single sleep, s (keeps the node responsive to host commands)
    max_lag_s : largest wall-time debt kept, s (behind by more: re-anchor)
    """

    def __init__(self, submit: Submit, now_ns: Callable[[], int], factor: float, *,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 max_sleep_s: float = 0.02, max_lag_s: float = 0.1) -> None:
        if not factor > 0:
            raise ValueError(f"Pacer: factor must be > 0 simulated s per wall s, got {factor!r}")
        self.submit = submit
        self.now_ns = now_ns
        self.factor = float(factor)
        self.clock = clock
        self.sleep = sleep
        self.max_sleep_s = max_sleep_s
        self.max_lag_s = max_lag_s
        self._t0: float | None = None
        self._sim0 = 0
        self.stopped = False

    def start(self) -> None:
        self.submit(self)

    def stop(self) -> None:
        self.stopped = True

    def __call__(self) -> None:
        if self.stopped:
            return
        if self._t0 is None:
            self._t0, self._sim0 = self.clock(), self.now_ns()
        ahead_s = (self.now_ns() - self._sim0) * 1e-9 / self.factor - (self.clock() - self._t0)
        if ahead_s < -self.max_lag_s:  # keep a debt of max_lag_s at most
            self._t0 += -ahead_s - self.max_lag_s
        elif ahead_s > 0:
            self.sleep(min(ahead_s, self.max_sleep_s))
        self.submit(self)
