"""``HubBus``: the python-can interface ``hilbridge`` for the kernel-free hub.

    bus = can.Bus(interface="hilbridge", channel="sensor", host="127.0.0.1", port=29536,
                  fd=True, receive_own_messages=False)

It speaks the hub's socketcand raw-mode protocol plus the hilbridge extension (see
docs/transports.md): ``< hilbridge 1 >`` (no handshake grace, own frames marked),
``< recvown 0|1 >``, ``fdsend``/``fdframe`` for CAN FD with BRS/ESI, ``sendrtr``/``rtr``
for remote frames and ``senderror``/``error`` for error frames.

Reads are buffered: one ``recv`` returns many frames, parsed in one pass. Each ``send`` is
one ``send`` system call of one pre-formatted line.

Parameters (keyword arguments of ``can.Bus``)
---------------------------------------------
channel : str
    Hub channel name (1-64 of ``A-Z a-z 0-9 _ . : -``).
host, port : str, int
    Hub address (default 127.0.0.1:29536).
receive_own_messages : bool
    Receive the frames this bus sends (``is_rx`` False), in the hub's order.
fd : bool
    Allow sending and receiving CAN FD frames. Without it FD frames from others are
    dropped, as a Linux raw socket without ``CAN_RAW_FD_FRAMES`` drops them.
connect_timeout_s : float
    How long to wait for the connection and each handshake reply.
token : str, optional
    The hub's shared token (``hilbridge hub --token-file``), sent first as
    ``< hilbridge-auth TOKEN >``. Default: the environment variable ``HILBRIDGE_HUB_TOKEN``
    (so it never has to be on a command line); none if that is unset or empty.
"""

from __future__ import annotations

import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

import can
from can import CanProtocol

from protocols.socketcand import (
    DEFAULT_PORT,
    EXTENSION,
    HI,
    OK,
    RAWMODE,
    TOKEN_ENV,
    BadLine,
    HubRejected,
    UnsendableFrame,
    decode_line,
    format_auth,
    format_fdsend,
    format_ignore,
    format_open,
    format_recvown,
    format_send,
    format_senderror,
    format_sendrtr,
    split_messages,
)

# below glibc's mmap threshold (128 KiB): a larger recv buffer is mapped and unmapped on every
# call (~15 µs here instead of ~2 µs); the kernel holds the rest for the next call
_RECV_BYTES = 1 << 16
_MAX_PENDING_BYTES = 1 << 16  # a line from the hub is < 300 bytes; more means a broken stream
#: How long closing a connection waits for the hub to close its end (it does on reading EOF).
_CLOSE_WAIT_S = 2.0


class HubBus(can.BusABC):
    """python-can bus on a hilbridge hub channel (interface name ``hilbridge``)."""

    def __init__(
        self,
        channel: str,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        receive_own_messages: bool = False,
        fd: bool = False,
        connect_timeout_s: float = 5.0,
        token: str | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        if not isinstance(channel, str) or not channel:
            raise can.CanInitializationError(
                f"hilbridge: channel must be a non-empty hub channel name, got {channel!r}"
            )
        self.channel = channel
        self.channel_info = f"hilbridge hub {host}:{port} channel {channel}"
        self._fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if self._fd else CanProtocol.CAN_20
        self._queue: deque[can.Message] = deque()
        self._rest = b""
        self._error: can.CanOperationError | None = None
        self._send_lock = threading.Lock()
        self._batch: list[bytes] | None = None
        if token is None:
            token = os.environ.get(TOKEN_ENV) or None
        try:
            commands = [format_open(channel), EXTENSION, format_recvown(receive_own_messages),
                        RAWMODE]
        except UnsendableFrame as exc:
            raise can.CanInitializationError(f"hilbridge: {exc}") from None
        # (command, how an error names it): the token itself never goes into a message
        handshake = [(c, c.decode()) for c in commands]
        if token is not None:
            try:
                handshake.insert(0, (format_auth(token), "< hilbridge-auth … >"))
            except UnsendableFrame as exc:
                raise can.CanInitializationError(
                    f"hilbridge: the token (token= or ${TOKEN_ENV}): {exc}"
                ) from None
        try:
            sock = socket.create_connection((host, int(port)), timeout=connect_timeout_s)
        except OSError as exc:
            raise can.CanInitializationError(
                f"hilbridge: cannot connect to the hub at {host}:{port} ({exc}); "
                "start one with `hilbridge hub`"
            ) from exc
        self._sock = sock
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect(HI, "greeting")
            for command, what in handshake:
                sock.sendall(command)
                self._expect(OK, what)
        except (OSError, can.CanInitializationError) as exc:
            sock.close()
            if isinstance(exc, can.CanInitializationError):
                raise
            raise can.CanInitializationError(
                f"hilbridge: handshake with {host}:{port} failed: {exc}"
            ) from exc
        sock.setblocking(False)
        rest, self._rest = self._rest, b""
        if rest:  # frames that arrived right behind the last < ok >
            self._parse(rest)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -- handshake ---------------------------------------------------------------------
    def _expect(self, reply: bytes, what: str) -> None:
        """Read one ``< … >`` reply during the handshake; anything else is an error."""
        while b">" not in self._rest:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise can.CanInitializationError(
                    f"hilbridge: the hub closed the connection during {what!r}"
                    + (f" after {self._rest.decode('ascii', 'replace')!r}" if self._rest else "")
                )
            self._rest += chunk
        end = self._rest.index(b">") + 1
        got, self._rest = self._rest[:end].strip(), self._rest[end:]
        if got != reply:
            raise can.CanInitializationError(
                f"hilbridge: the hub answered {got.decode('ascii', 'replace')!r} to {what!r}, "
                f"expected {reply.decode()!r}"
            )

    # -- receiving ---------------------------------------------------------------------
    def _parse(self, chunk: bytes) -> None:
        pieces, self._rest = split_messages(self._rest + chunk if self._rest else chunk)
        if len(self._rest) > _MAX_PENDING_BYTES:
            raise can.CanOperationError(
                f"hilbridge: {len(self._rest)} bytes from the hub without '>'; the stream is broken"
            )
        append = self._queue.append
        Message = can.Message
        channel = self.channel
        fd = self._fd
        for piece in pieces:
            try:
                r = decode_line(piece)
            except HubRejected as exc:
                self._error = can.CanOperationError(
                    f"hilbridge: the hub rejected a command from this bus: {exc}"
                )
                return
            except BadLine as exc:
                err = can.CanOperationError(
                    f"hilbridge: cannot parse {piece.strip().decode('ascii', 'replace')!r}> "
                    f"from the hub: {exc}"
                )
                err.__cause__ = exc
                # Frames before the bad line are delivered first; the rest of this read is
                # dropped because the stream can no longer be trusted.
                self._error = err
                return
            if r is None:
                continue  # a reply
            if not (r.is_fd or r.is_remote_frame or r.is_error_frame):  # classic: the hot path
                append(
                    Message(
                        timestamp=r.timestamp,
                        arbitration_id=r.arbitration_id,
                        is_extended_id=r.is_extended_id,
                        data=r.data,
                        is_rx=not r.own,
                        channel=channel,
                    )
                )
            elif r.is_fd and not fd:
                continue  # an FD frame this bus did not ask for (as without CAN_RAW_FD_FRAMES)
            else:
                append(
                    Message(
                        timestamp=r.timestamp,
                        arbitration_id=r.arbitration_id,
                        is_extended_id=r.is_extended_id,
                        data=r.data,
                        is_fd=r.is_fd,
                        bitrate_switch=r.bitrate_switch,
                        error_state_indicator=r.error_state_indicator,
                        is_remote_frame=r.is_remote_frame,
                        dlc=r.dlc if r.is_remote_frame else None,
                        is_error_frame=r.is_error_frame,
                        is_rx=not r.own,
                        channel=channel,
                    )
                )

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        queue = self._queue
        if queue:
            return queue.popleft(), False
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        sock = self._sock
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                chunk = sock.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                wait = None if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    readable, _, _ = select.select([sock], [], [], wait)
                except (OSError, ValueError) as exc:
                    raise can.CanOperationError(f"hilbridge: receive failed: {exc}") from exc
                if not readable:
                    return None, False
                continue
            except OSError as exc:
                raise can.CanOperationError(f"hilbridge: receive failed: {exc}") from exc
            if not chunk:
                raise can.CanOperationError(
                    f"hilbridge: the hub closed the connection ({self.channel_info})"
                )
            self._parse(chunk)
            if queue:
                return queue.popleft(), False
            if self._error is not None:
                err, self._error = self._error, None
                raise err
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    # -- sending -----------------------------------------------------------------------
    def _format(self, msg: can.Message) -> bytes:
        data = bytes(msg.data)
        if msg.is_error_frame:
            return format_senderror(msg.arbitration_id, data)
        if msg.is_remote_frame:
            if msg.is_fd:
                raise UnsendableFrame("CAN FD has no remote frames")
            return format_sendrtr(msg.arbitration_id, msg.is_extended_id, msg.dlc)
        if msg.is_fd:
            if not self._fd:
                raise can.CanOperationError(
                    "hilbridge: a CAN FD frame on a bus opened without fd=True"
                )
            return format_fdsend(
                msg.arbitration_id, msg.is_extended_id, data,
                brs=msg.bitrate_switch, esi=msg.error_state_indicator,
            )
        return format_send(msg.arbitration_id, msg.is_extended_id, data)

    def begin_batch(self) -> None:
        """Collect the following sends and write them in one go at :meth:`end_batch`.

        One socket write instead of one per frame: the node runtime sends all frames of a
        device step this way, which saves a system call and a hub wake-up per frame.
        """
        self._batch = []

    def end_batch(self, timeout: float | None = None) -> None:
        batch, self._batch = self._batch, None
        if batch:
            self._write(b"".join(batch), timeout)

    def ignore_ids(self, ids: Iterable[int], extended: bool = False) -> None:
        """Ask the hub not to deliver frames with these IDs to this bus (replaces the last set).

        The hub-side counterpart of a reader that would drop them anyway: no wake-up, no parse.
        Frames of any other ID, including unknown ones, still arrive.
        """
        self._write(format_ignore(ids, extended), None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg``. ``timeout`` bounds the wait for socket space before the first byte."""
        line = self._format(msg)
        if self._batch is not None:
            self._batch.append(line)
            return
        self._write(line, timeout)

    def _write(self, line: bytes, timeout: float | None) -> None:
        sock = self._sock
        with self._send_lock:
            try:
                sent = sock.send(line)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                raise can.CanOperationError(f"hilbridge: send failed: {exc}") from exc
            if sent == len(line):
                return
            self._send_rest(line, sent, timeout)

    def _send_rest(self, line: bytes, sent: int, timeout: float | None) -> None:
        """Slow path: wait for socket space. A line once started is always finished."""
        sock = self._sock
        deadline = None if timeout is None else time.monotonic() + timeout
        view = memoryview(line)
        while sent < len(line):
            wait = None
            if sent == 0 and deadline is not None:
                wait = deadline - time.monotonic()
                if wait <= 0:
                    raise can.CanOperationError(
                        f"hilbridge: send timed out after {timeout} s (hub not reading)"
                    )
            try:
                _, writable, _ = select.select([], [sock], [], wait)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"hilbridge: send failed: {exc}") from exc
            if not writable:
                continue
            try:
                sent += sock.send(view[sent:])
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                raise can.CanOperationError(f"hilbridge: send failed: {exc}") from exc

    def fileno(self) -> int:
        """The connection's socket: readable when the hub sent something.

        Frames already read may wait in this bus's queue: call ``recv(0)`` until it returns
        None before waiting on the descriptor (``select``).
        """
        return self._sock.fileno()

    def shutdown(self) -> None:
        """Close the connection to the hub, after the hub has read everything sent.

        Closing a TCP socket that still holds unread frames from the hub makes the kernel
        send a reset, and a reset can make the hub lose the last lines it had not read yet
        (a node's final heartbeat, sent just before its process exits). So: half-close,
        read and drop what still comes until the hub closes its end (at most
        ``_CLOSE_WAIT_S``), then close.
        """
        super().shutdown()
        sock = self._sock
        try:
            sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + _CLOSE_WAIT_S
            while (left := deadline - time.monotonic()) > 0:
                readable, _, _ = select.select([sock], [], [], left)
                if not readable:
                    break
                try:
                    if not sock.recv(_RECV_BYTES):
                        break  # the hub closed its end: it has read all we sent
                except (BlockingIOError, InterruptedError):
                    continue
        except (OSError, ValueError):  # already reset or closed: nothing left to deliver
            pass
        sock.close()
