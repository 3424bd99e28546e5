"""The kernel-free CAN hub: a loopback TCP bus server with vcan semantics.

Clients speak socketcand's raw-mode protocol (``< hi >``, ``< open CH >``, ``< rawmode >``,
``< send … >``, ``< frame … >``), so python-can's stock ``socketcand`` interface connects
unmodified; CAN FD, remote and error frames, and per-client echo go through the documented
extension that :class:`bridge.transports.hub_client.HubBus` (interface name ``hilbridge``) uses.
docs/transports.md specifies the protocol precisely.

Semantics (those of a Linux vcan device):

* a channel is the name given in ``< open CH >``; a hub serves any number of channels;
* every frame a client sends goes to every *other* client of the same channel that is in
  raw mode, in the order the hub received them (one global order per channel);
* the sender gets its own frame back only if it asked for it (``< recvown 1 >``, like
  ``receive_own_messages``) or the hub runs with ``echo=True``;
* a client that stops reading is disconnected, with the reason logged, once more than
  ``queue_frames`` frames wait for it in the hub; the others keep going and the hub's
  memory stays bounded;
* a malformed command gets an ``< error … >`` reply that says what was wrong; after
  ``max_bad_lines`` of them, or on a handshake error, the client is disconnected. Nothing a
  client sends can stop the hub or disturb the other clients.

Interface
---------
parameters
    ``host`` (default 127.0.0.1: loopback only), ``port`` (0: any free port), ``echo``,
    ``queue_frames``, ``handshake_grace_s``, ``max_bad_lines``.
outputs
    :meth:`HubServer.start` returns the bound port; :attr:`HubServer.disconnects` lists
    ``(peer, channel, reason)`` of every client the hub dropped.

Implementation: one asyncio event loop (in a background thread with :meth:`HubServer.start`,
or the caller's thread with :meth:`HubServer.run_forever`); frames are re-encoded once per
batch received from a sender and the batch is written to each receiver in one call.
"""

from __future__ import annotations

import asyncio
import binascii
import contextlib
import enum
import ipaddress
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from protocols.socketcand import (
    CHANNEL_RE,
    DEFAULT_PORT,
    EXT_ID_MAX,
    FD_FLAG_FDF,
    FD_FLAGS_ALLOWED,
    MAX_LINE_BYTES,
    BadCommand,
    parse_data,
    parse_id,
    sanitize,
)
from protocols.wires import FD_LENGTHS

log = logging.getLogger(__name__)
#: Frames the hub holds for one client that does not read before it drops the client.
DEFAULT_QUEUE_FRAMES = 65536
#: Bytes asked for per socket read (kept below glibc's 128 KiB mmap threshold).
_READ_BYTES = 1 << 16
#: Malformed commands tolerated per connection before the hub disconnects it.
DEFAULT_MAX_BAD_LINES = 16
#: Delay before frames flow to a stock socketcand client after ``< rawmode >`` is
#: acknowledged (see :class:`HubServer`).
DEFAULT_HANDSHAKE_GRACE_S = 0.1
#: Transport buffer above which the hub stops writing to a client and queues frames itself.
_WRITE_HIGH_WATER_BYTES = 256 * 1024
_UNSUPPORTED = frozenset(
    (
        b"add",
        b"update",
        b"delete",
        b"filter",
        b"muxfilter",
        b"subscribe",
        b"unsubscribe",
        b"controlmode",
        b"isotpmode",
        b"isotpconf",
        b"sendpdu",
        b"statistics",
    )
)


class ClientMode(enum.Enum):
    """socketcand modes a hub client can be in."""

    NO_BUS = "no bus"  # connected, no channel opened yet
    BCM = "bcm"  # channel opened: can send, receives nothing
    RAW = "raw"  # receives every frame of the channel


@dataclass(frozen=True)
class Disconnect:
    """A client the hub dropped, and why."""

    peer: str
    channel: str | None
    reason: str


class _Hub:
    """State shared by the clients of one server; lives in the event-loop thread."""

    def __init__(
        self,
        *,
        echo: bool,
        queue_frames: int,
        handshake_grace_s: float,
        max_bad_lines: int,
        on_event: Callable[[], None],
    ) -> None:
        self.echo = echo
        self.queue_frames = queue_frames
        self.handshake_grace_s = handshake_grace_s
        self.max_bad_lines = max_bad_lines
        self.channels: dict[str, list[_Client]] = {}
        self.clients: set[_Client] = set()
        self.disconnects: list[Disconnect] = []
        self.frames_in = 0
        self._id_cache: dict[bytes, bytes] = {}
        self._on_event = on_event

    def norm_id(self, tok: bytes) -> bytes:
        cache = self._id_cache
        ident = cache.get(tok)
        if ident is None:
            ident = parse_id(tok)
            if len(cache) > 8192:
                cache.clear()
            cache[tok] = ident
        return ident

    def record_disconnect(self, peer: str, channel: str | None, reason: str) -> None:
        self.disconnects.append(Disconnect(peer, channel, reason))
        self._on_event()


class _Client(asyncio.Protocol):
    """One TCP connection to the hub."""

    def __init__(self, hub: _Hub) -> None:
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.mode = ClientMode.NO_BUS
        self.channel: str | None = None
        self.members: list[_Client] = []  # raw-mode clients of our channel (shared list)
        self.recvown = hub.echo
        self.extended = False  # the client declared "< hilbridge 1 >"
        self.ignore: frozenset[bytes] = frozenset()  # IDs not delivered to it (< ignore … >)
        self.rest = b""
        self.discarding = False
        self.bad_lines = 0
        self.paused = False
        self.holding = False
        self.backlog: list[bytes] = []
        self.backlog_frames = 0
        self.closing = False
        self.close_reason: str | None = None

    # -- asyncio callbacks -------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        transport.set_write_buffer_limits(high=_WRITE_HIGH_WATER_BYTES)
        # asyncio reads 256 KiB per recv by default; above glibc's mmap threshold that buffer is
        # mapped and unmapped on every read (~15 µs instead of ~2 µs per frame batch here)
        if hasattr(transport, "max_size"):
            transport.max_size = _READ_BYTES
        self.hub.clients.add(self)
        transport.write(b"< hi >")
        log.debug("hub: %s connected", self.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        self._leave_channel()
        self.hub.clients.discard(self)
        if self.close_reason is None:
            reason = "closed the connection"
            if exc is not None:
                reason = f"connection lost: {exc}"
            if self.rest.strip():
                reason += f" with {len(self.rest)} bytes of an unfinished command discarded"
            log.info("hub: %s (channel %r) %s", self.peer, self.channel, reason)
            self.close_reason = reason
        self.backlog.clear()
        self.hub._on_event()

    def pause_writing(self) -> None:
        self.paused = True

    def resume_writing(self) -> None:
        self.paused = False
        self._flush_backlog()

    # -- output ------------------------------------------------------------------------
    def push(self, data: bytes, n_frames: int) -> None:
        """Queue ``data`` (``n_frames`` frame lines) for this client."""
        if self.closing:
            return
        if self.paused or self.holding or self.backlog:
            self.backlog.append(data)
            self.backlog_frames += n_frames
            if self.backlog_frames > self.hub.queue_frames:
                self.kick(
                    f"it stopped reading: {self.backlog_frames} frames queued, more than "
                    f"--queue-frames {self.hub.queue_frames}"
                )
        else:
            assert self.transport is not None
            self.transport.write(data)

    def _flush_backlog(self) -> None:
        if self.closing or self.paused or self.holding or not self.backlog:
            return
        data = b"".join(self.backlog)
        self.backlog.clear()
        self.backlog_frames = 0
        assert self.transport is not None
        self.transport.write(data)

    def _release_hold(self) -> None:
        self.holding = False
        self._flush_backlog()

    def kick(self, reason: str) -> None:
        """Disconnect this client now, dropping what is queued for it, and log why."""
        if self._begin_disconnect(reason):
            self.backlog.clear()
            assert self.transport is not None
            self.transport.abort()

    def _begin_disconnect(self, reason: str) -> bool:
        """Mark this client closing, leave the channel, log and record why; False if already closing."""
        if self.closing:
            return False
        self.closing = True
        self.close_reason = reason
        log.warning("hub: disconnecting %s on channel %r: %s", self.peer, self.channel, reason)
        self._leave_channel()
        self.hub.record_disconnect(self.peer, self.channel, reason)
        return True

    def _reply(self, text: bytes) -> None:
        if not self.closing:
            assert self.transport is not None
            self.transport.write(text)

    def _reject(self, message: bytes, ts: bytes) -> None:
        """Answer a bad command; disconnect after too many."""
        self.bad_lines += 1
        message = message.replace(b"<", b"(").replace(b">", b")")  # keep the reply one frame
        log.info(
            "hub: %s (channel %r): %s", self.peer, self.channel, message.decode("ascii", "replace")
        )
        self._reply(b"< error 000 %b hub: %b >" % (ts, message))
        if self.bad_lines >= self.hub.max_bad_lines:
            self._reply(b"< error 000 %b hub: too many bad commands, closing >" % ts)
            self._close_after_reply(f"sent {self.bad_lines} bad commands")

    def _close_after_reply(self, reason: str) -> None:
        if self._begin_disconnect(reason):
            assert self.transport is not None
            self.transport.close()  # flushes the replies first

    # -- channel membership --------------------------------------------------------------
    def _join_raw(self) -> None:
        if self.mode is ClientMode.RAW:
            return
        assert self.channel is not None
        self.members = self.hub.channels.setdefault(self.channel, [])
        self.members.append(self)
        self.mode = ClientMode.RAW
        if not self.extended and self.hub.handshake_grace_s > 0:
            self.holding = True
            asyncio.get_running_loop().call_later(self.hub.handshake_grace_s, self._release_hold)
        self.hub._on_event()

    def _leave_channel(self) -> None:
        if self.mode is ClientMode.RAW:
            with contextlib.suppress(ValueError):
                self.members.remove(self)
            if not self.members and self.channel is not None:
                self.hub.channels.pop(self.channel, None)
            self.mode = ClientMode.BCM

    # -- input ---------------------------------------------------------------------------
    def data_received(self, data: bytes) -> None:  # the hot path, kept inline
        if self.closing:
            return
        if self.discarding:
            gt = data.find(b">")
            if gt < 0:
                return
            data = data[gt + 1 :]
            self.discarding = False
        if self.rest:
            data = self.rest + data
        pieces = data.split(b">")
        rest = pieces.pop()
        us = time.time_ns() // 1000
        ts = b"%d.%06d" % (us // 1_000_000, us % 1_000_000)
        out: list[bytes] = []
        hub = self.hub
        norm_id = hub.norm_id
        can_send = self.mode is not ClientMode.NO_BUS
        for piece in pieces:
            toks = piece.split()
            try:
                if not toks or toks[0][:1] != b"<":
                    raise BadCommand(
                        b"'%b' is not a command: a command is a verb and its arguments in "
                        b"angle brackets, e.g. 'send 123 2 11 22'" % sanitize(piece.strip())
                    )
                if toks[0] == b"<":
                    del toks[0]
                else:
                    toks[0] = toks[0][1:]
                if not toks:
                    raise BadCommand(b"empty command: nothing between the angle brackets")
                verb = toks[0]
                if verb == b"send" and can_send:
                    if (
                        len(toks) < 3
                        or len(toks[2]) != 1
                        or not toks[2].isdigit()
                        or toks[2] > b"8"
                    ):
                        raise BadCommand(
                            b"send: expected 'send ID LEN B0 ..' with LEN 0..8 "
                            b"(CAN FD frames use fdsend)"
                        )
                    length = toks[2][0] - 48
                    ident = norm_id(toks[1])
                    hexd = parse_data(toks[3:], length, b"send")
                    out.append(b"< frame %b %b %b >" % (ident, ts, hexd))
                elif verb == b"fdsend" and can_send:
                    out.append(self._fdsend(toks, ts))
                elif verb == b"sendrtr" and can_send:
                    if (
                        len(toks) != 3
                        or len(toks[2]) != 1
                        or not toks[2].isdigit()
                        or toks[2] > b"8"
                    ):
                        raise BadCommand(b"sendrtr: expected 'sendrtr ID DLC' with DLC 0..8")
                    out.append(b"< rtr %b %b %b >" % (norm_id(toks[1]), ts, toks[2]))
                elif verb == b"senderror" and can_send:
                    out.append(self._senderror(toks, ts))
                else:
                    if out:
                        self._route(out)
                        out = []
                    self._command(toks, ts)
                    can_send = self.mode is not ClientMode.NO_BUS
                    if self.closing:
                        return
            except BadCommand as exc:
                if out:
                    self._route(out)
                    out = []
                self._reject(exc.args[0], ts)
                if self.closing:
                    return
        if out:
            self._route(out)
        if len(rest) > MAX_LINE_BYTES:
            self.rest = b""
            self.discarding = True
            self._reject(
                b"command longer than %d bytes without a closing angle bracket; discarded "
                b"up to the next one" % MAX_LINE_BYTES,
                ts,
            )
        else:
            self.rest = rest

    def _fdsend(self, toks: list[bytes], ts: bytes) -> bytes:
        # < fdsend ID FLAGS LEN data >, FLAGS hex, LEN decimal (as socketcand)
        if len(toks) < 4:
            raise BadCommand(b"fdsend: expected 'fdsend ID FLAGS LEN B0 ..'")
        ident = self.hub.norm_id(toks[1])
        flags_tok, len_tok = toks[2], toks[3]
        try:
            if len(flags_tok) > 2:
                raise ValueError
            flags = int.from_bytes(binascii.a2b_hex(flags_tok.zfill(2)), "big")
        except (binascii.Error, ValueError):
            raise BadCommand(
                b"fdsend: FLAGS '%b' is not 1-2 hex digits" % sanitize(flags_tok)
            ) from None
        if flags & ~FD_FLAGS_ALLOWED:
            raise BadCommand(
                b"fdsend: FLAGS %02X has bits other than BRS 01, ESI 02, FDF 04" % flags
            )
        if not len_tok.isdigit() or int(len_tok) not in FD_LENGTHS:
            raise BadCommand(
                b"fdsend: LEN '%b' is not a CAN FD length (0-8, 12, 16, 20, 24, 32, 48, 64)"
                % sanitize(len_tok)
            )
        length = int(len_tok)
        hexd = parse_data(toks[4:], length, b"fdsend")
        return b"< fdframe %b %02X %b %b >" % (ident, flags | FD_FLAG_FDF, ts, hexd)

    def _senderror(self, toks: list[bytes], ts: bytes) -> bytes:
        # < senderror CLASS [HEX] >: an error frame, CLASS the error class bits (CAN_ERR_*)
        if len(toks) not in (2, 3):
            raise BadCommand(b"senderror: expected 'senderror CLASS [DATA]'")
        cls_tok = toks[1]
        try:
            if not 1 <= len(cls_tok) <= 8:
                raise ValueError
            cls = int.from_bytes(binascii.a2b_hex(cls_tok.rjust(8, b"0")), "big")
        except (binascii.Error, ValueError):
            raise BadCommand(
                b"senderror: CLASS '%b' is not 1-8 hex digits" % sanitize(cls_tok)
            ) from None
        if cls > EXT_ID_MAX:
            raise BadCommand(b"senderror: CLASS exceeds 1FFFFFFF")
        data = b""
        if len(toks) == 3:
            data = toks[2]
            if len(data) > 16 or len(data) % 2:
                raise BadCommand(b"senderror: DATA must be 0-8 bytes as contiguous hex")
            try:
                binascii.a2b_hex(data)
            except (binascii.Error, ValueError):
                raise BadCommand(b"senderror: DATA is not hexadecimal") from None
        return b"< error %03X %b %b >" % (cls, ts, data.upper())

    def _command(self, toks: list[bytes], ts: bytes) -> None:
        """Non-frame commands (handshake, mode changes, extensions)."""
        verb = toks[0]
        args = toks[1:]
        mode = self.mode
        if verb == b"open":
            if mode is not ClientMode.NO_BUS:
                raise BadCommand(b"open: channel %b is already open" % self.channel.encode())  # type: ignore[union-attr]
            if len(args) != 1 or not CHANNEL_RE.match(args[0]):
                self._reply(
                    b"< error 000 %b hub: open: expected 'open CHANNEL', CHANNEL 1-64 of "
                    b"A-Z a-z 0-9 _ . : - >" % ts
                )
                self._close_after_reply("bad open command")
                return
            self.channel = args[0].decode()
            self.mode = ClientMode.BCM
            self._reply(b"< ok >")
            log.debug("hub: %s opened channel %r", self.peer, self.channel)
        elif verb == b"echo" and not args:
            self._reply(b"< echo >")
        elif verb == b"hilbridge":
            if args != [b"1"]:
                raise BadCommand(b"hilbridge: this hub speaks extension version 1: 'hilbridge 1'")
            self.extended = True
            self._reply(b"< ok >")
        elif mode is ClientMode.NO_BUS:
            if verb in (
                b"send",
                b"fdsend",
                b"sendrtr",
                b"senderror",
                b"rawmode",
                b"bcmmode",
                b"recvown",
            ):
                raise BadCommand(b"%b: open a channel first with 'open CHANNEL'" % verb)
            raise BadCommand(b"unknown command '%b'" % sanitize(verb))
        elif verb == b"rawmode" and not args:
            self._join_raw()
            self._reply(b"< ok >")
        elif verb == b"bcmmode" and not args:
            self._leave_channel()
            self._reply(b"< ok >")
        elif verb == b"ignore":
            # extension: < ignore ID ... > (empty: none) — frames with these IDs are not sent to
            # this client; a node that never reads a wire saves the wake-up and the parse
            if not self.extended:
                raise BadCommand(b"ignore: an extension command; enable it first with 'hilbridge 1'")
            self.ignore = frozenset(self.hub.norm_id(t) for t in args)
            self._reply(b"< ok >")
        elif verb == b"recvown":
            if args not in ([b"0"], [b"1"]):
                raise BadCommand(b"recvown: expected 'recvown 0' or 'recvown 1'")
            self.recvown = args[0] == b"1"
            self._reply(b"< ok >")
        elif verb in _UNSUPPORTED:
            raise BadCommand(
                b"'%b' is a socketcand BCM/ISO-TP/control command; this hub implements raw "
                b"mode only" % verb
            )
        else:
            raise BadCommand(b"unknown command '%b'" % sanitize(verb))

    def _route(self, lines: list[bytes]) -> None:
        """Give one batch of frame lines from this client to the channel."""
        n = len(lines)
        self.hub.frames_in += n
        if self.mode is ClientMode.RAW:
            members = self.members
        elif self.channel is not None:
            members = self.hub.channels.get(self.channel, [])
        else:
            return
        if not members:
            return
        batch = b"".join(lines)
        own: bytes | None = None
        for c in tuple(members):  # a copy: push() may kick a client out of the list
            if c is self:
                if self.recvown:
                    if self.extended:
                        if own is None:
                            own = batch.replace(b"< ", b"< own")
                        c.push(own, n)
                    else:
                        c.push(batch, n)
            elif c.ignore:
                kept = [line for line in lines if line.split(b" ", 3)[2] not in c.ignore]
                if kept:
                    c.push(b"".join(kept), len(kept))
            else:
                c.push(batch, n)


class HubServer:
    """The hub, runnable in a background thread (tests, ``hilbridge run``) or in the foreground.

    Parameters
    ----------
    host : str
        Address to bind; default loopback. A non-loopback address is allowed but logged.
    port : int
        TCP port; 0 picks a free one (:meth:`start` returns it).
    echo : bool
        Default for every client: receive its own frames back. A client overrides it with
        ``< recvown 0|1 >``.
    queue_frames : int
        Frames held for a client that does not read before the hub disconnects it.
    handshake_grace_s : float
        python-can's stock socketcand client reads each handshake reply with a single
        ``recv`` and fails if a frame arrives in the same read as the ``< ok >`` of
        ``< rawmode >``. So for clients that did not declare ``< hilbridge 1 >``, frames are
        held (not dropped) for this long after that ``< ok >``.
    max_bad_lines : int
        Malformed commands tolerated per connection.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        echo: bool = False,
        queue_frames: int = DEFAULT_QUEUE_FRAMES,
        handshake_grace_s: float = DEFAULT_HANDSHAKE_GRACE_S,
        max_bad_lines: int = DEFAULT_MAX_BAD_LINES,
    ) -> None:
        if queue_frames < 1:
            raise ValueError(f"queue_frames must be >= 1, got {queue_frames}")
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535, got {port}")
        if handshake_grace_s < 0:
            raise ValueError(f"handshake_grace_s must be >= 0 s, got {handshake_grace_s}")
        if max_bad_lines < 1:
            raise ValueError(f"max_bad_lines must be >= 1, got {max_bad_lines}")
        self.host = host
        self.port = port
        self._cond = threading.Condition()
        self._hub = _Hub(
            echo=echo,
            queue_frames=queue_frames,
            handshake_grace_s=handshake_grace_s,
            max_bad_lines=max_bad_lines,
            on_event=self._notify,
        )
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self._start_error: BaseException | None = None
        self._ready = threading.Event()

    # -- observation (thread-safe snapshots) -------------------------------------------
    @property
    def disconnects(self) -> list[Disconnect]:
        """Clients the hub dropped (slow readers, bad input), oldest first."""
        return list(self._hub.disconnects)

    @property
    def frames_in(self) -> int:
        """Frames accepted from all clients so far."""
        return self._hub.frames_in

    def raw_clients(self, channel: str) -> int:
        """Clients currently receiving on ``channel``."""
        return len(self._hub.channels.get(channel, ()))

    def connections(self) -> int:
        """Open TCP connections."""
        return len(self._hub.clients)

    def wait_until(self, predicate: Callable[[HubServer], bool], timeout_s: float = 5.0) -> bool:
        """Block until ``predicate(self)`` holds (re-checked on every connect/disconnect)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    def _notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    @property
    def thread_id(self) -> int | None:
        """The OS thread id of the event loop started by :meth:`start` (None before, or in the
        foreground): what a real-time run gives SCHED_FIFO and CPU affinity."""
        return None if self._thread is None else self._thread.native_id

    # -- running -----------------------------------------------------------------------
    async def _open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        self._server = await self._loop.create_server(
            lambda: _Client(self._hub), self.host, self.port, reuse_address=True
        )
        sock = self._server.sockets[0]
        self.port = sock.getsockname()[1]
        with contextlib.suppress(ValueError):
            if not ipaddress.ip_address(self.host).is_loopback:
                log.warning("hub: listening on %s, which is not a loopback address", self.host)

    async def _close(self) -> None:
        assert self._server is not None
        self._server.close()
        for c in list(self._hub.clients):
            if c.transport is not None:
                c.transport.abort()
        await self._server.wait_closed()

    async def _main(self, ready: Callable[[str, int], None] | None) -> None:
        try:
            await self._open()
        except BaseException as exc:
            self._start_error = exc
            self._ready.set()
            raise
        self._ready.set()
        if ready is not None:
            ready(self.host, self.port)
        assert self._stopped is not None
        try:
            await self._stopped.wait()
        finally:
            await self._close()

    def start(self, timeout_s: float = 5.0) -> int:
        """Run the hub in a daemon thread; returns the bound port once it listens."""
        if self._thread is not None:
            raise RuntimeError("HubServer.start() called twice")

        def run() -> None:
            with contextlib.suppress(Exception):
                asyncio.run(self._main(None))

        self._thread = threading.Thread(target=run, name="hilbridge-hub", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(
                f"hub did not start listening on {self.host}:{self.port} in {timeout_s} s"
            )
        if self._start_error is not None:
            raise OSError(
                f"hub cannot listen on {self.host}:{self.port}: {self._start_error}"
            ) from self._start_error
        return self.port

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every connection and the listener; join the thread."""
        loop, stopped = self._loop, self._stopped
        if loop is not None and stopped is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stopped.set)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> HubServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run_forever(self, ready: Callable[[str, int], None] | None = None) -> None:
        """Run in the calling thread until SIGINT/SIGTERM; ``ready(host, port)`` once listening."""

        def request_stop() -> None:
            if self._stopped is not None:
                self._stopped.set()

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, request_stop)
            await self._main(ready)

        asyncio.run(main())


def format_address(host: str, port: int) -> str:
    """``HOST:PORT``, with brackets around an IPv6 host."""
    try:
        if isinstance(ipaddress.ip_address(host), ipaddress.IPv6Address):
            return f"[{host}]:{port}"
    except ValueError:
        pass
    return f"{host}:{port}"
