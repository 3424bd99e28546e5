"""The socketcand raw-mode line protocol as the hub and its client speak it: the whole codec.

Shared by the server (bridge/transports/hub.py) and the client (bridge/transports/hub_client.py),
neither of which imports the other: framing (a message is ``< verb arg … >``, at most
:data:`MAX_LINE_BYTES`), the default port, channel-name and CAN ID rules, the CAN FD flag bits,
the hilbridge extension (``hilbridge 1``, ``hilbridge-auth TOKEN``, ``ignore``, ``own…`` lines),
and, for each direction, the parser and the formatter:

=====================  ================================  ================================
direction              formatted by                      parsed by
=====================  ================================  ================================
client -> hub          :func:`format_send` and friends   :func:`command_tokens`, then
                                                         :data:`FRAME_COMMANDS` (frames)
hub -> client          :data:`FRAME_COMMANDS` (frames),  :func:`decode_line`
                       :func:`error_reply`, constants
=====================  ================================  ================================

docs/transports.md ("Protocol") is the prose contract; this module is its executable form.
Every parser here turns any input into a value or a :class:`BadCommand` / :class:`BadLine` (a
:class:`~protocols.errors.ProtocolError`): no other exception, whatever the bytes.
"""

from __future__ import annotations

import binascii
import re
from collections.abc import Callable, Iterable
from typing import NamedTuple

from protocols.errors import ProtocolError
from protocols.wires import FD_LENGTHS

#: socketcand's registered port.
DEFAULT_PORT = 29536
#: Longest command accepted, ``<`` to ``>`` inclusive (a 64-byte ``fdsend`` with
#: space-separated bytes is ~230).
MAX_LINE_BYTES = 512

CHANNEL_RE = re.compile(rb"[A-Za-z0-9_.:\-]{1,64}\Z")
STD_ID_MAX = 0x7FF
EXT_ID_MAX = 0x1FFFFFFF
#: Flag bits of ``fdsend``/``fdframe`` (those of Linux ``struct canfd_frame``).
FD_FLAG_BRS = 0x01
FD_FLAG_ESI = 0x02
FD_FLAG_FDF = 0x04
FD_FLAGS_ALLOWED = FD_FLAG_BRS | FD_FLAG_ESI | FD_FLAG_FDF

#: Version of the hilbridge extension (``< hilbridge 1 >``).
EXTENSION_VERSION = 1
#: The extension command that presents the shared token: ``< hilbridge-auth TOKEN >``.
AUTH_VERB = b"hilbridge-auth"
#: Environment variable the hilbridge client (and ``hilbridge hub``) read the token from, so it
#: never appears on a command line (``ps`` shows those to every local user).
TOKEN_ENV = "HILBRIDGE_HUB_TOKEN"
#: A token: 16-256 printable ASCII characters other than space, ``<`` and ``>``.
TOKEN_RE = re.compile(rb"[\x21-\x3b\x3d\x3f-\x7e]{16,256}\Z")

#: Replies of the hub.
HI = b"< hi >"
OK = b"< ok >"
ECHO = b"< echo >"
#: The marker that tells an error *reply* from an error *frame* (``< error 000 TS hub: … >``).
REPLY_MARKER = b"hub:"


class BadCommand(ProtocolError):
    """A malformed command from a client; ``args[0]`` (bytes) goes back in ``< error … >``."""


class BadLine(ProtocolError):
    """A line from the hub that is not in the protocol (the stream cannot be trusted)."""


class HubRejected(ProtocolError):
    """The hub answered ``< error 000 TS hub: … >``: it refused a command; the text says why."""


class UnsendableFrame(ProtocolError):
    """A frame the protocol cannot carry (ID out of range, too many bytes, FD remote frame)."""


# -- framing -------------------------------------------------------------------------------


def split_messages(data: bytes) -> tuple[list[bytes], bytes]:
    """Cut a byte stream at ``>``: the complete messages (without their ``>``) and the rest."""
    pieces = data.split(b">")
    rest = pieces.pop()
    return pieces, rest


def sanitize(text: bytes, limit: int = 60) -> bytes:
    """Make client bytes safe to quote inside ``< error … >`` (no ``<``/``>``, printable)."""
    cut = text[:limit]
    out = bytes(c if 0x20 <= c < 0x7F and c not in b"<>" else 0x3F for c in cut)
    return out + (b"..." if len(text) > limit else b"")


def timestamp(us: int) -> bytes:
    """``SECS.USECS`` (six digits) of a time in microseconds, as the hub stamps frames."""
    return b"%d.%06d" % (us // 1_000_000, us % 1_000_000)


def error_reply(ts: bytes, message: bytes) -> bytes:
    """``< error 000 TS hub: MESSAGE >``, with ``<``/``>`` in the message replaced (one frame)."""
    message = message.replace(b"<", b"(").replace(b">", b")")
    return b"< error 000 %b %b %b >" % (ts, REPLY_MARKER, message)


# -- client -> hub: parsing (the hub) ------------------------------------------------------


def command_tokens(piece: bytes) -> list[bytes]:
    """The verb and arguments of one command; ``piece`` is its text before the ``>``.

    The length limit applies here, to every command however it arrived (in one read or many).
    """
    if len(piece) >= MAX_LINE_BYTES:  # cheap test first; whitespace between commands is free
        n = len(piece.lstrip()) + 1  # from its "<" to its ">"
        if n > MAX_LINE_BYTES:
            raise BadCommand(
                b"command of %d bytes is longer than %d; discarded" % (n, MAX_LINE_BYTES)
            )
    toks = piece.split()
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
    return toks


def parse_id(tok: bytes) -> bytes:
    """Normalise a CAN ID token: 1-3 hex digits -> standard (3 digits), 8 -> extended."""
    n = len(tok)
    if n == 8:
        try:
            value = int.from_bytes(binascii.a2b_hex(tok), "big")
        except (binascii.Error, ValueError):
            raise BadCommand(b"CAN ID '%b' is not hexadecimal" % sanitize(tok)) from None
        if value > EXT_ID_MAX:
            raise BadCommand(b"extended CAN ID %b exceeds 1FFFFFFF" % tok)
        return b"%08X" % value
    if 1 <= n <= 3:
        try:
            value = int.from_bytes(binascii.a2b_hex(tok.rjust(4, b"0")), "big")
        except (binascii.Error, ValueError):
            raise BadCommand(b"CAN ID '%b' is not hexadecimal" % sanitize(tok)) from None
        if value > STD_ID_MAX:
            raise BadCommand(b"standard CAN ID %b exceeds 7FF" % tok)
        return b"%03X" % value
    raise BadCommand(
        b"CAN ID '%b' must have 1-3 hex digits (11-bit) or 8 (29-bit)" % sanitize(tok)
    )


def parse_data(toks: list[bytes], length: int, verb: bytes) -> bytes:
    """Upper-case hex of ``length`` data bytes given as one token or one token per byte."""
    if len(toks) == 1 and len(toks[0]) == 2 * length:
        hexd = toks[0]
    elif len(toks) == length:
        hexd = b"".join([t.zfill(2) for t in toks])
        if len(hexd) != 2 * length:
            raise BadCommand(b"%b: a data byte has more than 2 hex digits" % verb)
    else:
        raise BadCommand(
            b"%b: length says %d bytes but %d data fields follow" % (verb, length, len(toks))
        )
    try:
        binascii.a2b_hex(hexd)
    except (binascii.Error, ValueError):
        raise BadCommand(b"%b: data '%b' is not hexadecimal" % (verb, sanitize(hexd))) from None
    return hexd.upper()


def _small_decimal(tok: bytes, digits: int) -> int | None:
    """``tok`` as a decimal of at most ``digits`` digits, else None (never ``int()`` on a long one)."""
    if not 1 <= len(tok) <= digits or not tok.isdigit():
        return None
    return int(tok)


#: A CAN ID normaliser: :func:`parse_id`, or a caching wrapper around it (the hub's).
IdParser = Callable[[bytes], bytes]


def encode_send(toks: list[bytes], ts: bytes, norm_id: IdParser = parse_id) -> bytes:
    """``< send ID LEN B0 … >`` -> ``< frame ID TS DATA >``."""
    # the hot path of the hub: LEN checked inline (one ASCII digit 0-8), no helper call
    if len(toks) < 3 or len(toks[2]) != 1 or not toks[2].isdigit() or toks[2] > b"8":
        raise BadCommand(
            b"send: expected 'send ID LEN B0 ..' with LEN 0..8 (CAN FD frames use fdsend)"
        )
    length = toks[2][0] - 48
    ident = norm_id(toks[1])
    hexd = parse_data(toks[3:], length, b"send")
    return b"< frame %b %b %b >" % (ident, ts, hexd)


def encode_fdsend(toks: list[bytes], ts: bytes, norm_id: IdParser = parse_id) -> bytes:
    """``< fdsend ID FLAGS LEN B0 … >`` (FLAGS hex, LEN decimal, as socketcand) -> ``< fdframe … >``."""
    if len(toks) < 4:
        raise BadCommand(b"fdsend: expected 'fdsend ID FLAGS LEN B0 ..'")
    ident = norm_id(toks[1])
    flags_tok, len_tok = toks[2], toks[3]
    try:
        if len(flags_tok) > 2:
            raise ValueError
        flags = int.from_bytes(binascii.a2b_hex(flags_tok.zfill(2)), "big")
    except (binascii.Error, ValueError):
        raise BadCommand(b"fdsend: FLAGS '%b' is not 1-2 hex digits" % sanitize(flags_tok)) from None
    if flags & ~FD_FLAGS_ALLOWED:
        raise BadCommand(b"fdsend: FLAGS %02X has bits other than BRS 01, ESI 02, FDF 04" % flags)
    length = _small_decimal(len_tok, 2)
    if length is None or length not in FD_LENGTHS:
        raise BadCommand(
            b"fdsend: LEN '%b' is not a CAN FD length (0-8, 12, 16, 20, 24, 32, 48, 64)"
            % sanitize(len_tok)
        )
    hexd = parse_data(toks[4:], length, b"fdsend")
    return b"< fdframe %b %02X %b %b >" % (ident, flags | FD_FLAG_FDF, ts, hexd)


def encode_sendrtr(toks: list[bytes], ts: bytes, norm_id: IdParser = parse_id) -> bytes:
    """``< sendrtr ID DLC >`` -> ``< rtr ID TS DLC >``."""
    if len(toks) != 3 or _small_decimal(toks[2], 1) is None or toks[2] > b"8":
        raise BadCommand(b"sendrtr: expected 'sendrtr ID DLC' with DLC 0..8")
    return b"< rtr %b %b %b >" % (norm_id(toks[1]), ts, toks[2])


def encode_senderror(toks: list[bytes], ts: bytes, norm_id: IdParser = parse_id) -> bytes:
    """``< senderror CLASS [HEX] >`` (CLASS the ``CAN_ERR_*`` bits) -> ``< error CLASS TS DATA >``."""
    if len(toks) not in (2, 3):
        raise BadCommand(b"senderror: expected 'senderror CLASS [DATA]'")
    cls_tok = toks[1]
    try:
        if not 1 <= len(cls_tok) <= 8:
            raise ValueError
        cls = int.from_bytes(binascii.a2b_hex(cls_tok.rjust(8, b"0")), "big")
    except (binascii.Error, ValueError):
        raise BadCommand(b"senderror: CLASS '%b' is not 1-8 hex digits" % sanitize(cls_tok)) from None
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


#: The frame-sending commands, verb -> encoder of the line every receiver gets. A hub calls
#: ``FRAME_COMMANDS[verb](tokens, ts, norm_id)``; every other verb is a session command.
FRAME_COMMANDS: dict[bytes, Callable[[list[bytes], bytes, IdParser], bytes]] = {
    b"send": encode_send,
    b"fdsend": encode_fdsend,
    b"sendrtr": encode_sendrtr,
    b"senderror": encode_senderror,
}


def own_lines(lines: bytes) -> bytes:
    """Frame lines as echoed to their sender under the extension (``< frame`` -> ``< ownframe``)."""
    return lines.replace(b"< ", b"< own")


def line_id(line: bytes) -> bytes:
    """The ID field of a frame line the hub formatted (``< frame ID …``)."""
    return line.split(b" ", 3)[2]


# -- client -> hub: formatting (the client) -------------------------------------------------


def format_id(arbitration_id: int, extended: bool) -> bytes:
    """A CAN ID token: 3 hex digits (11-bit) or 8 (29-bit), range-checked."""
    if extended:
        if not 0 <= arbitration_id <= EXT_ID_MAX:
            raise UnsendableFrame(
                f"extended CAN ID {arbitration_id:#x} is out of range 0..0x1FFFFFFF"
            )
        return b"%08X" % arbitration_id
    if not 0 <= arbitration_id <= STD_ID_MAX:
        raise UnsendableFrame(
            f"standard CAN ID {arbitration_id:#x} is out of range 0..0x7FF "
            "(set is_extended_id=True for 29-bit IDs)"
        )
    return b"%03X" % arbitration_id


def format_send(arbitration_id: int, extended: bool, data: bytes) -> bytes:
    """``< send ID LEN DATA >`` for a classic data frame (0-8 bytes)."""
    if len(data) > 8:
        raise UnsendableFrame(
            f"classic CAN frame with {len(data)} data bytes; set is_fd=True for CAN FD"
        )
    return b"< send %b %d %b >" % (
        format_id(arbitration_id, extended), len(data), binascii.b2a_hex(data)
    )


def format_fdsend(
    arbitration_id: int, extended: bool, data: bytes, *, brs: bool, esi: bool
) -> bytes:
    """``< fdsend ID FLAGS LEN DATA >`` for a CAN FD frame (FDF implied)."""
    if len(data) not in FD_LENGTHS:
        raise UnsendableFrame(
            f"{len(data)} bytes is not a CAN FD length (0-8, 12, 16, 20, 24, 32, 48, 64)"
        )
    flags = (FD_FLAG_BRS if brs else 0) | (FD_FLAG_ESI if esi else 0)
    return b"< fdsend %b %X %d %b >" % (
        format_id(arbitration_id, extended), flags, len(data), binascii.b2a_hex(data)
    )


def format_sendrtr(arbitration_id: int, extended: bool, dlc: int) -> bytes:
    """``< sendrtr ID DLC >`` for a remote frame."""
    if not 0 <= dlc <= 8:
        raise UnsendableFrame(f"remote frame DLC {dlc} is not 0..8")
    return b"< sendrtr %b %d >" % (format_id(arbitration_id, extended), dlc)


def format_senderror(error_class: int, data: bytes) -> bytes:
    """``< senderror CLASS DATA >`` for an error frame (``CLASS`` the ``CAN_ERR_*`` bits)."""
    if len(data) > 8:
        raise UnsendableFrame(f"an error frame carries at most 8 data bytes, got {len(data)}")
    if not 0 <= error_class <= EXT_ID_MAX:
        raise UnsendableFrame(f"error class {error_class:#x} is out of range 0..0x1FFFFFFF")
    return b"< senderror %X %b >" % (error_class, binascii.b2a_hex(data))


def format_open(channel: str) -> bytes:
    """``< open CHANNEL >``."""
    name = channel.encode("ascii", "replace")
    if not CHANNEL_RE.match(name):
        raise UnsendableFrame(f"channel {channel!r}: 1-64 of A-Z a-z 0-9 _ . : - expected")
    return b"< open %b >" % name


def format_auth(token: str) -> bytes:
    """``< hilbridge-auth TOKEN >``."""
    raw = token.encode("ascii", "replace")
    if not TOKEN_RE.match(raw):
        raise UnsendableFrame(
            "a hub token is 16-256 printable ASCII characters without spaces, '<' or '>'"
        )
    return b"< %b %b >" % (AUTH_VERB, raw)


EXTENSION = b"< hilbridge %d >" % EXTENSION_VERSION
RAWMODE = b"< rawmode >"


def format_recvown(on: bool) -> bytes:
    """``< recvown 0|1 >``."""
    return b"< recvown %d >" % (1 if on else 0)


def format_ignore(ids: Iterable[int], extended: bool) -> bytes:
    """``< ignore ID … >``: frames with these IDs are not delivered to this client."""
    return b"< ignore %b >" % b" ".join(format_id(i, extended) for i in sorted(ids))


# -- hub -> client: parsing (the client) ----------------------------------------------------


class Received(NamedTuple):
    """One frame line from the hub, decoded (the fields of a python-can ``Message``)."""

    arbitration_id: int
    is_extended_id: bool
    timestamp: float
    data: bytes
    own: bool  # an ``own…`` line: the client's own frame echoed back
    is_fd: bool = False
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    is_remote_frame: bool = False
    dlc: int = 0  # remote frames only (others: len(data))
    is_error_frame: bool = False


def _hex_int(tok: bytes, max_digits: int) -> int:
    if not 1 <= len(tok) <= max_digits:
        raise ValueError(f"{tok[:20]!r} is not 1-{max_digits} hex digits")
    return int(tok, 16)


def _seconds(tok: bytes) -> float:
    if len(tok) > 32:
        raise ValueError(f"timestamp {tok[:20]!r}... is too long")
    return float(tok)


# a Received without the generated __new__ (a Python call): the client decodes every frame
_received = tuple.__new__


def decode_line(piece: bytes) -> Received | None:
    """One message from the hub (its text before the ``>``): a frame, or None (``ok``, ``echo``).

    Raises :class:`HubRejected` for an error reply and :class:`BadLine` for anything else
    that is not in the protocol.
    """
    t = piece.split()
    try:
        if t[0] != b"<":
            raise ValueError("a line starts with '< '")
        verb = t[1]
        own = verb[:3] == b"own"
        if own:
            verb = verb[3:]
        if verb == b"frame":  # the common case, inline
            ident, ts = t[2], t[3]
            if len(ident) > 8 or len(ts) > 32:
                raise ValueError("ID or timestamp too long")
            return _received(Received, (
                int(ident, 16), len(ident) == 8, float(ts),
                binascii.a2b_hex(t[4]) if len(t) > 4 else b"", own,
                False, False, False, False, 0, False,
            ))
        if verb == b"fdframe":
            ident = t[2]
            flags = _hex_int(t[3], 2)
            return _received(Received, (
                _hex_int(ident, 8), len(ident) == 8, _seconds(t[4]),
                binascii.a2b_hex(t[5]) if len(t) > 5 else b"", own,
                True, bool(flags & FD_FLAG_BRS), bool(flags & FD_FLAG_ESI), False, 0, False,
            ))
        if verb == b"rtr":
            ident = t[2]
            dlc = _hex_int(t[4], 1)
            if dlc > 8:
                raise ValueError(f"remote frame DLC {dlc} is not 0..8")
            return Received(
                _hex_int(ident, 8), len(ident) == 8, _seconds(t[3]), b"", own,
                is_remote_frame=True, dlc=dlc,
            )
        if verb == b"error":
            if len(t) > 4 and t[4] == REPLY_MARKER:
                raise HubRejected(b" ".join(t[5:]).decode("ascii", "replace"))
            return Received(  # is_extended_id: python-can's default for error frames
                _hex_int(t[2], 8), True, _seconds(t[3]),
                binascii.a2b_hex(t[4]) if len(t) > 4 else b"", own,
                is_error_frame=True,
            )
        if verb in (b"ok", b"echo", b"hi") and len(t) == 2 and not own:
            return None
        raise ValueError(f"unknown line type {verb[:20]!r}")
    except (IndexError, ValueError, binascii.Error) as exc:
        if isinstance(exc, ProtocolError):
            raise
        raise BadLine(str(exc)) from exc
