"""The kernel-free CAN hub: a TCP bus server with vcan semantics, loopback by default.

Clients speak socketcand's raw-mode protocol (``< hi >``, ``< open CH >``, ``< rawmode >``,
``< send … >``, ``< frame … >``), so python-can's stock ``socketcand`` interface connects
unmodified; CAN FD, remote and error frames, per-client echo and the shared token go through
the documented extension that :class:`bridge.transports.hub_client.HubBus` (interface name
``hilbridge``) uses. The line codec is :mod:`protocols.socketcand`; docs/transports.md
specifies the protocol and the threat model.

Semantics (those of a Linux vcan device):

* a channel is the name given in ``< open CH >``; a hub serves any number of channels;
* every frame a client sends goes to every *other* client of the same channel that is in
  raw mode, in the order the hub received them (one global order per channel);
* the sender gets its own frame back only if it asked for it (``< recvown 1 >``, like
  ``receive_own_messages``) or the hub runs with ``echo=True``.

Bounds (nothing a client sends can stop the hub, grow it without limit or disturb the others):

* every byte waiting for a client — frames and replies, in the hub's queue and in the
  socket transport's buffer — counts against ``queue_bytes``; a client over it is
  disconnected, and that is logged once;
* a command longer than :data:`~protocols.socketcand.MAX_LINE_BYTES` gets ``< error … >``
  however it arrived; every malformed command gets ``< error … >`` and the rest of the read
  is still handled; after ``max_bad_lines`` of them the client is disconnected;
* at most ``max_clients`` connections: when full, the oldest connection that has not opened
  a channel makes room, else the new one is refused; a connection that opens no channel
  within ``idle_timeout_s`` is closed;
* log lines a client can cause (bad commands, drops, refusals, accept errors) are rate
  limited, the ones held back counted in the next;
* ``allow`` (networks) and ``token`` (a shared secret presented with ``< hilbridge-auth … >``)
  keep out hosts and users who have no business on the bus.

Interface
---------
parameters
    ``host`` (default 127.0.0.1), ``port`` (0: any free port), ``echo``, ``queue_bytes``,
    ``handshake_grace_s``, ``max_bad_lines``, ``max_clients``, ``idle_timeout_s``, ``allow``,
    ``token``.
outputs
    :meth:`HubServer.start` returns the bound port; :attr:`HubServer.addresses` every
    listening address; :attr:`HubServer.disconnects` the last clients the hub dropped or
    refused, ``(peer, channel, reason)``.

Implementation: one asyncio event loop (in a background thread with :meth:`HubServer.start`,
or the caller's thread with :meth:`HubServer.run_forever`); frames are re-encoded once per
batch received from a sender and the batch is written to each receiver in one call.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import errno
import hmac
import ipaddress
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from protocols.socketcand import (
    AUTH_VERB,
    CHANNEL_RE,
    DEFAULT_PORT,
    ECHO,
    EXTENSION_VERSION,
    FRAME_COMMANDS,
    HI,
    MAX_LINE_BYTES,
    OK,
    TOKEN_ENV,
    TOKEN_RE,
    BadCommand,
    command_tokens,
    error_reply,
    line_id,
    own_lines,
    parse_id,
    sanitize,
    split_messages,
    timestamp,
)

try:
    import resource
except ImportError:  # not POSIX: no file-descriptor limit to read
    resource = None  # type: ignore[assignment]

log = logging.getLogger(__name__)
#: Bytes queued for one client (frames and replies) before the hub drops it.
DEFAULT_QUEUE_BYTES = 4 << 20
#: Bytes asked for per socket read (kept below glibc's 128 KiB mmap threshold).
_READ_BYTES = 1 << 16
#: Malformed commands tolerated per connection before the hub disconnects it.
DEFAULT_MAX_BAD_LINES = 16
#: Delay before frames flow to a stock socketcand client after ``< rawmode >`` is
#: acknowledged (see :class:`HubServer`).
DEFAULT_HANDSHAKE_GRACE_S = 0.1
#: Connections at most (lowered to fit the process's file-descriptor limit).
DEFAULT_MAX_CLIENTS = 512
#: Connections the event loop accepts in one go (asyncio's accept loop); each holds a file
#: descriptor before the hub can admit or refuse it, and a storm of connects can have a few
#: bursts in flight.
_ACCEPT_BURST = 16
#: Connections the kernel holds for the hub to accept (the listen queue).
_LISTEN_QUEUE = 128
#: File descriptors kept free when the connection cap is derived from ``ulimit -n``: a few
#: accept bursts plus the process's own (listeners, event loop, standard streams, logs); at
#: most half of a small limit.
_RESERVED_FDS = 4 * _ACCEPT_BURST + 32
#: Seconds a connection may stay without opening a channel.
DEFAULT_IDLE_TIMEOUT_S = 30.0
#: Transport buffer above which the hub stops writing to a client and queues bytes itself.
_WRITE_HIGH_WATER_BYTES = 256 * 1024
#: Seconds a closing connection has to take its last replies before it is cut.
_CLOSE_GRACE_S = 5.0
#: Disconnects remembered for :attr:`HubServer.disconnects` (the count is kept in full).
_DISCONNECTS_KEPT = 1024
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
_NEEDS_CHANNEL = frozenset(
    (*FRAME_COMMANDS, b"rawmode", b"bcmmode", b"recvown")
)
Network = ipaddress.IPv4Network | ipaddress.IPv6Network


class ClientMode(enum.Enum):
    """socketcand modes a hub client can be in."""

    NO_BUS = "no bus"  # connected, no channel opened yet
    BCM = "bcm"  # channel opened: can send, receives nothing
    RAW = "raw"  # receives every frame of the channel


@dataclass(frozen=True)
class Disconnect:
    """A client the hub dropped or refused, and why."""

    peer: str
    channel: str | None
    reason: str


class LogThrottle:
    """Rate limit for one kind of log line: a burst of ``burst``, then one per ``interval_s``.

    A token bucket; lines held back are counted and the count goes into the next line that is
    let through, so a flood shows up as one line a second with how many it stands for.
    """

    def __init__(self, burst: int = 10, interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.burst = burst
        self.interval_s = interval_s
        self._clock = clock
        self._tokens = float(burst)
        self._last = clock()
        self.held = 0

    def log(self, level: int, msg: str, *args: object, exc_info: BaseException | None = None) -> None:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) / self.interval_s)
        self._last = now
        if self._tokens < 1.0:
            self.held += 1
            return
        self._tokens -= 1.0
        if self.held:
            msg += " (and %d more like this since the last one)"
            args = (*args, self.held)
            self.held = 0
        log.log(level, msg, *args, exc_info=exc_info)


def _peer_ip(peer: object) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """The IP address of a socket peer (IPv4-mapped IPv6 as IPv4), None if it has none."""
    if not isinstance(peer, tuple) or not peer:
        return None
    try:
        ip = ipaddress.ip_address(str(peer[0]).split("%", 1)[0])
    except ValueError:
        return None
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    return ip


class _Hub:
    """State shared by the clients of one server; lives in the event-loop thread."""

    def __init__(
        self,
        *,
        echo: bool,
        queue_bytes: int,
        handshake_grace_s: float,
        max_bad_lines: int,
        max_clients: int,
        idle_timeout_s: float,
        allow: tuple[Network, ...],
        token: bytes | None,
        on_event: Callable[[], None],
    ) -> None:
        self.echo = echo
        self.queue_bytes = queue_bytes
        self.handshake_grace_s = handshake_grace_s
        self.max_bad_lines = max_bad_lines
        self.max_clients = max_clients
        self.idle_timeout_s = idle_timeout_s
        self.allow = allow
        self.token = token
        self.channels: dict[str, list[_Client]] = {}
        self.clients: dict[_Client, None] = {}  # admitted connections, oldest first
        self.idle: dict[_Client, None] = {}  # admitted, no channel opened yet, oldest first
        self.disconnects: collections.deque[Disconnect] = collections.deque(maxlen=_DISCONNECTS_KEPT)
        self.disconnect_count = 0
        self.frames_in = 0
        self.stopping = False
        self._id_cache: dict[bytes, bytes] = {}
        self._on_event = on_event
        # one throttle per kind of line a client can cause
        self.log_bad = LogThrottle()
        self.log_drop = LogThrottle()
        self.log_refuse = LogThrottle()
        self.log_close = LogThrottle()
        self.log_loop = LogThrottle(burst=1)

    def norm_id(self, tok: bytes) -> bytes:
        cache = self._id_cache
        ident = cache.get(tok)
        if ident is None:
            ident = parse_id(tok)
            if len(cache) > 8192:
                cache.clear()
            cache[tok] = ident
        return ident

    def allowed(self, peer: object) -> bool:
        """Any peer if ``allow`` is empty, else only peers inside one of its networks."""
        if not self.allow:
            return True
        ip = _peer_ip(peer)
        return ip is not None and any(ip in net for net in self.allow)

    def record_disconnect(self, peer: str, channel: str | None, reason: str) -> None:
        self.disconnects.append(Disconnect(peer, channel, reason))
        self.disconnect_count += 1
        self._on_event()

    def on_loop_error(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        """Event-loop errors (accept failures when out of file descriptors), one line a second."""
        exc = context.get("exception")
        message = str(context.get("message", "event loop error"))
        if self.stopping:
            # asyncio's accept retries (scheduled after EMFILE) fire on the closed listener
            log.debug("hub: while stopping: %s: %s", message, exc)
            return
        if "accept" in message:
            self.log_loop.log(
                logging.WARNING,
                "hub: cannot accept a connection: %s (raise `ulimit -n` or lower --max-clients)",
                exc if exc is not None else message,
            )
        else:
            self.log_loop.log(logging.ERROR, "hub: %s", message,
                              exc_info=exc if isinstance(exc, BaseException) else None)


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
        self.authed = hub.token is None
        self.ignore: frozenset[bytes] = frozenset()  # IDs not delivered to it (< ignore … >)
        self.rest = b""
        self.discarding = False
        self.bad_lines = 0
        self.paused = False
        self.holding = False
        # one buffer, not a list of lines: what the bound counts is what the memory holds
        # (a list of 8-byte '< echo >' replies would cost ~6x their bytes in objects)
        self.backlog = bytearray()
        self.closing = False
        self.close_reason: str | None = None
        self._idle_timer: asyncio.TimerHandle | None = None

    # -- asyncio callbacks -------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        hub = self.hub
        peer = transport.get_extra_info("peername")
        self.peer = format_address(str(peer[0]), peer[1]) if isinstance(peer, tuple) else str(peer)
        if not hub.allowed(peer):
            # the log names the networks; the reply does not tell an outsider what they are
            self._refuse("its address is not in --allow", f" ({' '.join(map(str, hub.allow))})")
            return
        if len(hub.clients) >= hub.max_clients:
            if not hub.idle:
                self._refuse(f"the hub is full (--max-clients {hub.max_clients})")
                return
            oldest = next(iter(hub.idle))
            oldest._drop_idle(
                f"made room for a new connection: the hub is full (--max-clients "
                f"{hub.max_clients}) and this one had opened no channel"
            )
        transport.set_write_buffer_limits(high=min(_WRITE_HIGH_WATER_BYTES, hub.queue_bytes))
        # asyncio reads 256 KiB per recv by default; above glibc's mmap threshold that buffer is
        # mapped and unmapped on every read (~15 µs instead of ~2 µs per frame batch here)
        if hasattr(transport, "max_size"):
            transport.max_size = _READ_BYTES
        hub.clients[self] = None
        hub.idle[self] = None
        self._idle_timer = asyncio.get_running_loop().call_later(hub.idle_timeout_s, self._idle_expired)
        transport.write(HI)
        log.debug("hub: %s connected", self.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        self._leave_channel()
        self._not_idle()
        self.hub.clients.pop(self, None)
        if self.close_reason is None:
            reason = "closed the connection"
            if exc is not None:
                reason = f"connection lost: {exc}"
            if self.rest.strip():
                reason += f" with {len(self.rest)} bytes of an unfinished command discarded"
            self.hub.log_close.log(logging.INFO, "hub: %s (channel %r) %s", self.peer, self.channel, reason)
            self.close_reason = reason
        self.backlog = bytearray()
        self.hub._on_event()

    def pause_writing(self) -> None:
        self.paused = True

    def resume_writing(self) -> None:
        self.paused = False
        self._flush_backlog()

    # -- admission -----------------------------------------------------------------------
    def _refuse(self, reason: str, detail: str = "") -> None:
        """Turn a new connection away with one error reply (not admitted, not greeted)."""
        assert self.transport is not None
        self.closing = True
        self.close_reason = f"refused: {reason}"
        self.hub.log_refuse.log(logging.WARNING, "hub: refused %s: %s%s", self.peer, reason, detail)
        self.hub.record_disconnect(self.peer, None, self.close_reason)
        self.transport.write(error_reply(timestamp(time.time_ns() // 1000), reason.encode() + b"; closing"))
        self._close_transport()

    def _not_idle(self) -> None:
        self.hub.idle.pop(self, None)
        if self._idle_timer is not None:
            self._idle_timer.cancel()
            self._idle_timer = None

    def _idle_expired(self) -> None:
        self._idle_timer = None
        if self.mode is ClientMode.NO_BUS and not self.closing:
            self._drop_idle(f"opened no channel within {self.hub.idle_timeout_s:g} s (--idle-timeout)")

    def _drop_idle(self, reason: str) -> None:
        self._reply(error_reply(timestamp(time.time_ns() // 1000), reason.encode() + b"; closing"))
        self._close_after_reply(reason, self.hub.log_refuse)

    # -- output ------------------------------------------------------------------------
    def push(self, data: bytes) -> None:
        """Queue frame lines for this client (held during the handshake grace)."""
        transport = self.transport
        assert transport is not None
        # is_closing: the peer reset the connection and connection_lost is still to come
        if self.closing or transport.is_closing():
            return
        if self.paused or self.holding or self.backlog:
            self._enqueue(data)
        else:
            transport.write(data)

    def _reply(self, text: bytes) -> None:
        """Queue a reply: behind queued frames unless those are only held for the handshake."""
        transport = self.transport
        assert transport is not None
        if self.closing or transport.is_closing():
            return
        if self.paused or (self.backlog and not self.holding):
            self._enqueue(text)
        else:
            transport.write(text)

    def _enqueue(self, data: bytes) -> None:
        """Hold ``data`` in the hub; drop the client once more than ``queue_bytes`` wait for it.

        What waits is the hub's backlog plus the transport's buffer. The transport buffer is
        only written to when it is below its high-water mark, so a client that does not read
        ends up here whatever it is sent, frames or replies.
        """
        assert self.transport is not None
        self.backlog += data
        queued = len(self.backlog) + self.transport.get_write_buffer_size()
        if queued > self.hub.queue_bytes:
            self.kick(
                f"it stopped reading: {queued} bytes queued for it, more than --queue-bytes "
                f"{self.hub.queue_bytes}"
            )

    def _flush_backlog(self) -> None:
        if self.closing or self.paused or self.holding or not self.backlog:
            return
        data, self.backlog = self.backlog, bytearray()
        assert self.transport is not None
        self.transport.write(data)

    def _release_hold(self) -> None:
        self.holding = False
        self._flush_backlog()

    def kick(self, reason: str) -> None:
        """Disconnect this client now, dropping what is queued for it, and log why (once)."""
        if self._begin_disconnect(reason, self.hub.log_drop):
            self.backlog = bytearray()
            assert self.transport is not None
            self.transport.abort()

    def _begin_disconnect(self, reason: str, throttle: LogThrottle) -> bool:
        """Mark this client closing, leave the channel, log and record why; False if already closing."""
        if self.closing:
            return False
        self.closing = True
        self.close_reason = reason
        throttle.log(logging.WARNING, "hub: disconnecting %s on channel %r: %s", self.peer, self.channel, reason)
        self._leave_channel()
        self._not_idle()
        self.hub.record_disconnect(self.peer, self.channel, reason)
        return True

    def _reject(self, message: bytes, ts: bytes) -> None:
        """Answer a bad command; disconnect after too many."""
        self.bad_lines += 1
        self.hub.log_bad.log(
            logging.INFO, "hub: %s (channel %r): %s", self.peer, self.channel,
            message.decode("ascii", "replace"),
        )
        self._reply(error_reply(ts, message))
        if self.bad_lines >= self.hub.max_bad_lines:
            self._reply(error_reply(ts, b"too many bad commands, closing"))
            self._close_after_reply(f"sent {self.bad_lines} bad commands")

    def _close_after_reply(self, reason: str, throttle: LogThrottle | None = None) -> None:
        if self._begin_disconnect(reason, throttle or self.hub.log_drop):
            self._close_transport()

    def _close_transport(self) -> None:
        """Close after the queued replies are sent; cut it if they are not taken in time."""
        assert self.transport is not None
        self._flush_backlog_for_close()
        self.transport.close()
        asyncio.get_running_loop().call_later(_CLOSE_GRACE_S, self.transport.abort)

    def _flush_backlog_for_close(self) -> None:
        if self.backlog and not self.paused:
            assert self.transport is not None
            self.transport.write(self.backlog)
        self.backlog = bytearray()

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
    def data_received(self, data: bytes) -> None:  # the hot path, kept flat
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
        pieces, rest = split_messages(data)
        ts = timestamp(time.time_ns() // 1000)
        out: list[bytes] = []
        norm_id = self.hub.norm_id
        encoders = FRAME_COMMANDS if self.mode is not ClientMode.NO_BUS else {}
        for piece in pieces:
            try:
                toks = command_tokens(piece)
                encode = encoders.get(toks[0])
                if encode is not None:
                    out.append(encode(toks, ts, norm_id))
                    continue
                if out:
                    self._route(out)
                    out = []
                self._command(toks, ts)
                encoders = FRAME_COMMANDS if self.mode is not ClientMode.NO_BUS else {}
            except BadCommand as exc:
                if out:
                    self._route(out)
                    out = []
                self._reject(exc.args[0], ts)
            except Exception as exc:  # a bug here must cost one command, not the hub or the read
                if out:
                    self._route(out)
                    out = []
                self.hub.log_loop.log(logging.ERROR, "hub: internal error on a command from %s",
                                      self.peer, exc_info=exc)
                self._reject(b"internal error on this command (the hub logged it)", ts)
            if self.closing:
                return
        if out:
            self._route(out)
        if len(rest) > MAX_LINE_BYTES:
            rest = rest.lstrip()  # whitespace between commands is not part of one
            if len(rest) >= MAX_LINE_BYTES:  # it cannot end within the limit
                rest = b""
                self.discarding = True
                self._reject(
                    b"command longer than %d bytes without a closing angle bracket; discarded "
                    b"up to the next one" % MAX_LINE_BYTES,
                    ts,
                )
        self.rest = rest

    def _authenticate(self, toks: list[bytes], ts: bytes) -> None:
        """Before the token: ``< hilbridge-auth TOKEN >`` or the connection is closed."""
        token = self.hub.token
        assert token is not None
        if toks[0] != AUTH_VERB:
            self._reply(error_reply(
                ts,
                b"this hub needs a token first: 'hilbridge-auth TOKEN' (the hilbridge interface "
                b"sends $%b; python-can's stock socketcand client cannot join a hub with a "
                b"token); closing" % TOKEN_ENV.encode(),
            ))
            self._close_after_reply(f"sent {sanitize(toks[0], 20).decode()!r} without the token",
                                    self.hub.log_refuse)
        elif len(toks) == 2 and hmac.compare_digest(toks[1], token):
            self.authed = True
            self._reply(OK)
        else:
            self._reply(error_reply(ts, b"hilbridge-auth: wrong token; closing"))
            self._close_after_reply("presented a wrong token", self.hub.log_refuse)

    def _command(self, toks: list[bytes], ts: bytes) -> None:
        """Non-frame commands (handshake, mode changes, extensions)."""
        if not self.authed:
            self._authenticate(toks, ts)
            return
        verb = toks[0]
        args = toks[1:]
        mode = self.mode
        if verb == b"open":
            if mode is not ClientMode.NO_BUS:
                raise BadCommand(b"open: channel %b is already open" % self.channel.encode())  # type: ignore[union-attr]
            if len(args) != 1 or not CHANNEL_RE.match(args[0]):
                self._reply(error_reply(
                    ts,
                    b"open: expected 'open CHANNEL', CHANNEL 1-64 of A-Z a-z 0-9 _ . : -",
                ))
                self._close_after_reply("bad open command")
                return
            self.channel = args[0].decode()
            self.mode = ClientMode.BCM
            self._not_idle()
            self._reply(OK)
            log.debug("hub: %s opened channel %r", self.peer, self.channel)
        elif verb == b"echo" and not args:
            self._reply(ECHO)
        elif verb == b"hilbridge":
            if args != [b"%d" % EXTENSION_VERSION]:
                raise BadCommand(
                    b"hilbridge: this hub speaks extension version %d: 'hilbridge %d'"
                    % (EXTENSION_VERSION, EXTENSION_VERSION)
                )
            self.extended = True
            self._reply(OK)
        elif verb == AUTH_VERB:
            # after admission (or on a hub without a token) the token changes nothing, but a
            # wrong one is still refused, so a client never believes a bad token works
            token = self.hub.token
            if token is not None and not (len(args) == 1 and hmac.compare_digest(args[0], token)):
                self._authenticate(toks, ts)
                return
            self._reply(OK)
        elif mode is ClientMode.NO_BUS:
            if verb in _NEEDS_CHANNEL:
                raise BadCommand(b"%b: open a channel first with 'open CHANNEL'" % verb)
            raise BadCommand(b"unknown command '%b'" % sanitize(verb))
        elif verb == b"rawmode" and not args:
            self._join_raw()
            self._reply(OK)
        elif verb == b"bcmmode" and not args:
            self._leave_channel()
            self._reply(OK)
        elif verb == b"ignore":
            # extension: < ignore ID ... > (empty: none) — frames with these IDs are not sent to
            # this client; a node that never reads a wire saves the wake-up and the parse
            if not self.extended:
                raise BadCommand(b"ignore: an extension command; enable it first with 'hilbridge 1'")
            self.ignore = frozenset(self.hub.norm_id(t) for t in args)
            self._reply(OK)
        elif verb == b"recvown":
            if args not in ([b"0"], [b"1"]):
                raise BadCommand(b"recvown: expected 'recvown 0' or 'recvown 1'")
            self.recvown = args[0] == b"1"
            self._reply(OK)
        elif verb in _UNSUPPORTED:
            raise BadCommand(
                b"'%b' is a socketcand BCM/ISO-TP/control command; this hub implements raw "
                b"mode only" % verb
            )
        else:
            raise BadCommand(b"unknown command '%b'" % sanitize(verb))

    def _route(self, lines: list[bytes]) -> None:
        """Give one batch of frame lines from this client to the channel."""
        self.hub.frames_in += len(lines)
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
                            own = own_lines(batch)
                        c.push(own)
                    else:
                        c.push(batch)
            elif c.ignore:
                kept = [line for line in lines if line_id(line) not in c.ignore]
                if kept:
                    c.push(b"".join(kept))
            else:
                c.push(batch)


def _fd_limit() -> int | None:
    """The soft limit on open file descriptors (``ulimit -n``), None where there is none."""
    if resource is None:
        return None
    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    return None if soft == resource.RLIM_INFINITY else int(soft)


def _networks(allow: Iterable[str | Network]) -> tuple[Network, ...]:
    nets = []
    for item in allow:
        if isinstance(item, ipaddress.IPv4Network | ipaddress.IPv6Network):
            nets.append(item)
            continue
        try:
            nets.append(ipaddress.ip_network(str(item).strip(), strict=False))
        except ValueError:
            raise ValueError(
                f"allow: {item!r} is not a network; give an address or CIDR, e.g. 192.168.7.0/24"
            ) from None
    return tuple(nets)


class HubServer:
    """The hub, runnable in a background thread (tests, ``hilbridge run``) or in the foreground.

    Parameters
    ----------
    host : str
        Address or host name to bind; default loopback. ``""`` binds every interface. Every
        address it resolves to is bound on one port and listed in :attr:`addresses`; each one
        that is not loopback is logged as a warning.
    port : int
        TCP port; 0 picks a free one (:meth:`start` returns it).
    echo : bool
        Default for every client: receive its own frames back. A client overrides it with
        ``< recvown 0|1 >``.
    queue_bytes : int
        Bytes (frames and replies) waiting for one client before the hub disconnects it.
    handshake_grace_s : float
        python-can's stock socketcand client reads each handshake reply with a single
        ``recv`` and fails if a frame arrives in the same read as the ``< ok >`` of
        ``< rawmode >``. So for clients that did not declare ``< hilbridge 1 >``, frames are
        held (not dropped) for this long after that ``< ok >``.
    max_bad_lines : int
        Malformed commands tolerated per connection.
    max_clients : int, optional
        Connections at most. Default :data:`DEFAULT_MAX_CLIENTS`, lowered to fit
        ``ulimit -n``.
    idle_timeout_s : float
        A connection that has not opened a channel after this long is closed.
    allow : iterable of str
        Networks (``192.168.7.0/24``, ``10.0.0.5``, ``fd00::/8``) whose hosts may connect;
        loopback only if listed (``127.0.0.0/8``, ``::1``). Empty: any host that can reach
        the listening address.
    token : str, optional
        Shared secret: a client must send ``< hilbridge-auth TOKEN >`` before anything else.
        Stock socketcand clients cannot, so they are refused.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        echo: bool = False,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        handshake_grace_s: float = DEFAULT_HANDSHAKE_GRACE_S,
        max_bad_lines: int = DEFAULT_MAX_BAD_LINES,
        max_clients: int | None = None,
        idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S,
        allow: Iterable[str | Network] = (),
        token: str | None = None,
    ) -> None:
        if queue_bytes < MAX_LINE_BYTES:
            raise ValueError(f"queue_bytes must be >= {MAX_LINE_BYTES}, got {queue_bytes}")
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535, got {port}")
        if handshake_grace_s < 0:
            raise ValueError(f"handshake_grace_s must be >= 0 s, got {handshake_grace_s}")
        if max_bad_lines < 1:
            raise ValueError(f"max_bad_lines must be >= 1, got {max_bad_lines}")
        if not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s must be > 0 s, got {idle_timeout_s}")
        limit = _fd_limit()
        fits = None if limit is None else max(1, limit - min(_RESERVED_FDS, limit // 2))
        if max_clients is None:
            max_clients = DEFAULT_MAX_CLIENTS if fits is None else min(DEFAULT_MAX_CLIENTS, fits)
        elif max_clients < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        elif fits is not None and max_clients > fits:
            log.warning(
                "hub: --max-clients %d is more than `ulimit -n` %d allows (%d); accepting will "
                "fail when it runs out of file descriptors: raise `ulimit -n`",
                max_clients, limit, fits,
            )
        token_bytes = None
        if token is not None:
            token_bytes = token.encode("ascii", "replace")
            if not TOKEN_RE.match(token_bytes):
                raise ValueError(
                    "token: 16-256 printable ASCII characters without spaces, '<' or '>' expected"
                )
        self.host = host
        self.port = port
        self.max_clients = max_clients
        self._cond = threading.Condition()
        self._hub = _Hub(
            echo=echo,
            queue_bytes=queue_bytes,
            handshake_grace_s=handshake_grace_s,
            max_bad_lines=max_bad_lines,
            max_clients=max_clients,
            idle_timeout_s=idle_timeout_s,
            allow=_networks(allow),
            token=token_bytes,
            on_event=self._notify,
        )
        self._addresses: list[tuple[str, int]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._servers: list[asyncio.Server] = []
        self._thread: threading.Thread | None = None
        self._stopped: asyncio.Event | None = None
        self._start_error: BaseException | None = None
        self._ready = threading.Event()

    # -- observation (thread-safe snapshots) -------------------------------------------
    @property
    def addresses(self) -> list[tuple[str, int]]:
        """Every ``(address, port)`` the hub listens on, once it does."""
        return list(self._addresses)

    @property
    def disconnects(self) -> list[Disconnect]:
        """The last clients the hub dropped or refused (up to 1024), oldest first."""
        return list(self._hub.disconnects)

    @property
    def token_required(self) -> bool:
        """Clients must present the shared token."""
        return self._hub.token is not None

    @property
    def disconnect_count(self) -> int:
        """Clients dropped or refused so far."""
        return self._hub.disconnect_count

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

    def thread_cpu_s(self) -> float:
        """CPU seconds the event loop started by :meth:`start` has used so far (0.0 before it
        started, in the foreground, or once it has ended): what the benchmarks add to the nodes'."""
        ident = None if self._thread is None else self._thread.ident
        if ident is None:
            return 0.0
        try:
            return time.clock_gettime(time.pthread_getcpuclockid(ident))
        except (OSError, ValueError):  # the thread has ended
            return 0.0

    # -- running -----------------------------------------------------------------------
    def _bind(self, infos: list[tuple[Any, ...]]) -> list[socket.socket]:
        """One listening socket per resolved address, all on one port (the first one's if 0)."""
        socks: list[socket.socket] = []
        port = self.port
        try:
            for family, kind, proto, _, sockaddr in infos:
                s = socket.socket(family, kind, proto)
                try:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    if family == socket.AF_INET6:  # so that 0.0.0.0 and :: can share the port
                        s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
                    s.bind((sockaddr[0], port, *sockaddr[2:]))
                except OSError as exc:
                    s.close()
                    # a family this machine does not have (IPv6 off) is no reason to fail the rest
                    if len(infos) == 1 or exc.errno not in (errno.EAFNOSUPPORT, errno.EADDRNOTAVAIL):
                        raise
                    log.warning("hub: not listening on %s: %s", format_address(sockaddr[0], port), exc)
                    continue
                socks.append(s)
                if port == 0:
                    port = s.getsockname()[1]
                s.setblocking(False)
            if not socks:
                raise OSError(errno.EADDRNOTAVAIL, f"no address of {self.host!r} can be bound")
        except BaseException:
            for s in socks:
                s.close()
            raise
        return socks

    async def _open(self) -> None:
        self._loop = loop = asyncio.get_running_loop()
        loop.set_exception_handler(self._hub.on_loop_error)
        self._stopped = asyncio.Event()
        # "" is every interface (as for asyncio and socketserver); a name may give several
        infos = await loop.getaddrinfo(self.host or None, self.port, type=socket.SOCK_STREAM,
                                       flags=socket.AI_PASSIVE)
        unique = list({info[4][:2]: info for info in infos}.values())
        for attempt in range(8):  # port 0: a port free for the first address may be taken for the next
            try:
                socks = self._bind(unique)
                break
            except OSError:
                if self.port != 0 or len(unique) == 1 or attempt == 7:
                    raise
        for s in socks:
            # asyncio uses its backlog both for listen() and as the accept burst; the burst is
            # kept small (descriptors), the kernel queue is set back to its full length
            self._servers.append(await loop.create_server(lambda: _Client(self._hub), sock=s,
                                                          backlog=_ACCEPT_BURST))
            s.listen(_LISTEN_QUEUE)
        self._addresses = [(str(s.getsockname()[0]), int(s.getsockname()[1])) for s in socks]
        self.port = self._addresses[0][1]
        self._warn_exposure()

    def _warn_exposure(self) -> None:
        hub = self._hub
        guards = []
        if hub.allow:
            guards.append("only --allow " + " ".join(map(str, hub.allow)) + " may connect")
        if hub.token is not None:
            guards.append("a token required")
        for addr, port in self._addresses:
            ip = ipaddress.ip_address(addr.split("%", 1)[0])
            if ip.is_loopback:
                continue
            where = "every interface" if ip.is_unspecified else "a network interface"
            log.warning(
                "hub: listening on %s, which is not a loopback address (%s): %s",
                format_address(addr, port), where,
                "; ".join(guards) if guards else
                "any host that can reach it can join every channel; restrict it with --allow "
                "and --token-file (docs/transports.md, threat model)",
            )

    async def _close(self) -> None:
        self._hub.stopping = True
        for server in self._servers:
            server.close()
        for c in list(self._hub.clients):
            if c.transport is not None:
                c.transport.abort()
        for server in self._servers:
            await server.wait_closed()

    async def _main(self, ready: Callable[[list[tuple[str, int]]], None] | None) -> None:
        try:
            await self._open()
        except BaseException as exc:
            self._start_error = exc
            self._ready.set()
            raise
        self._ready.set()
        if ready is not None:
            ready(self.addresses)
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

    def run_forever(self, ready: Callable[[list[tuple[str, int]]], None] | None = None) -> None:
        """Run in the calling thread until SIGINT/SIGTERM; ``ready(addresses)`` once listening."""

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
        if isinstance(ipaddress.ip_address(host.split("%", 1)[0]), ipaddress.IPv6Address):
            return f"[{host}]:{port}"
    except ValueError:
        pass
    return f"{host}:{port}"
