"""The socketcand raw-mode line protocol as the hub and its client speak it.

Shared by the server (bridge/transports/hub.py) and the client (bridge/transports/hub_client.py):
the default port, the command-length limit, channel-name and CAN ID rules, the CAN FD flag bits
of the hilbridge extension, and the token parsers that turn a command's fields into a frame.
"""

from __future__ import annotations

import binascii
import re

from protocols.errors import ProtocolError

#: socketcand's registered port.
DEFAULT_PORT = 29536
#: Longest command accepted (a 64-byte ``fdsend`` with space-separated bytes is ~230).
MAX_LINE_BYTES = 512

CHANNEL_RE = re.compile(rb"[A-Za-z0-9_.:\-]{1,64}\Z")
STD_ID_MAX = 0x7FF
EXT_ID_MAX = 0x1FFFFFFF
#: Flag bits of ``fdsend``/``fdframe`` (those of Linux ``struct canfd_frame``).
FD_FLAG_BRS = 0x01
FD_FLAG_ESI = 0x02
FD_FLAG_FDF = 0x04
FD_FLAGS_ALLOWED = FD_FLAG_BRS | FD_FLAG_ESI | FD_FLAG_FDF


class BadCommand(ProtocolError):
    """A malformed command; the message goes back to the client in ``< error … >``."""


def sanitize(text: bytes, limit: int = 60) -> bytes:
    """Make client bytes safe to quote inside ``< error … >`` (no ``<``/``>``, printable)."""
    cut = text[:limit]
    out = bytes(c if 0x20 <= c < 0x7F and c not in b"<>" else 0x3F for c in cut)
    return out + (b"..." if len(text) > limit else b"")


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
