"""The SLCAN (Lawicel / CANable) serial line format: pure encode and parse functions.

A host talks to an SLCAN adapter over a serial line (here: a pseudo-terminal or a TCP
socket). Every command and every frame is a line of printable ASCII terminated by a
carriage return ``\\r`` (0x0D). The adapter answers each command with ``\\r`` (OK) or
``\\a`` (BEL, 0x07: error), transmit commands with ``z\\r`` (standard ID) or ``Z\\r``
(extended ID), and queries with a payload line (``V1001\\r``, ``NHB01\\r``, ``F00\\r``).
Frames received from the bus go to the host as lines of the same shape as the transmit
commands::

    tIIIL<data>       classic frame, 11-bit ID (3 hex digits), L = data length 0..8
    TIIIIIIIIL<data>  classic frame, 29-bit ID (8 hex digits)
    rIIIL / RIIIIIIIIL          remote frame (no data; L = requested length 0..8)
    dIIIC<data> / DIIIIIIIIC<data>  CAN FD frame without bit-rate switch
    bIIIC<data> / BIIIIIIIIC<data>  CAN FD frame with bit-rate switch (BRS)

``<data>`` is two hex digits per byte. For FD frames ``C`` is the DLC code, one hex
digit 0..F, mapping to 0..8, 12, 16, 20, 24, 32, 48, 64 bytes. With timestamps on
(``Z1``) the adapter appends four hex digits: milliseconds modulo 60000.

Nothing here does I/O; ``bridge.transports.slcan_adapter`` binds these functions to a pty.
"""

from __future__ import annotations

import binascii
import enum
from dataclasses import dataclass, field

from protocols.errors import ProtocolError

#: Reply to a successful command.
OK = b"\r"
#: Reply to a command that failed or was not understood (ASCII BEL).
BEL = b"\a"
#: Line terminator of commands and frames.
CR = b"\r"
#: Longest valid line, without the terminator: ``B`` + 8 ID + 1 DLC + 128 data + 4 timestamp.
MAX_LINE_BYTES = 1 + 8 + 1 + 128 + 4

#: ``Sn`` bit-rate codes (Lawicel), in bit/s.
BITRATE_CODES_BPS: dict[int, int] = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 800_000,
    8: 1_000_000,
}
#: ``Yn`` CAN FD data-phase bit-rate codes (CANable 2 firmware), in bit/s.
DATA_BITRATE_CODES_BPS: dict[int, int] = {
    1: 1_000_000,
    2: 2_000_000,
    4: 4_000_000,
    5: 5_000_000,
    8: 8_000_000,
}
#: CAN FD DLC code -> data length in bytes (ISO 11898-1).
FD_DLC_TO_LEN: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_LEN_TO_DLC: dict[int, int] = {n: code for code, n in enumerate(FD_DLC_TO_LEN)}
#: Timestamps (``Z1``) count milliseconds modulo this value, as the Lawicel CAN232 does.
TIMESTAMP_MODULO_MS = 60_000

_STD_ID_MAX = 0x7FF
_EXT_ID_MAX = 0x1FFFFFFF


class SlcanError(ProtocolError):
    """An SLCAN line that cannot be parsed or a frame that cannot be encoded."""


class CommandKind(enum.Enum):
    """What an SLCAN command line asks the adapter to do."""

    SET_BITRATE = "S"  # Sn: nominal bit rate from BITRATE_CODES_BPS (channel closed)
    SET_BTR = "s"  # sxxyy: SJA1000 BTR0/BTR1 registers (channel closed)
    SET_DATA_BITRATE = "Y"  # Yn: CAN FD data bit rate (channel closed)
    OPEN = "O"  # open the channel
    LISTEN = "L"  # open the channel listen-only (no transmit, no ACK)
    CLOSE = "C"  # close the channel
    VERSION = "V"  # hardware and software version: VHHSS
    DETAILED_VERSION = "v"  # firmware version: vMMmm
    SERIAL_NUMBER = "N"  # serial number: NXXXX
    STATUS = "F"  # status flags: FXX (channel open)
    TIMESTAMPS = "Z"  # Z0 / Z1: timestamps off / on (channel closed)
    TRANSMIT = "t"  # t/T/r/R/d/D/b/B: transmit a frame (channel open, not listen-only)


class StatusFlag(enum.IntFlag):
    """Bits of the ``F`` status reply (SJA1000 interrupt flags, as the CAN232 reports them)."""

    NONE = 0
    RX_FIFO_FULL = 0x01
    TX_FIFO_FULL = 0x02
    ERROR_WARNING = 0x04
    DATA_OVERRUN = 0x08
    ERROR_PASSIVE = 0x20
    ARBITRATION_LOST = 0x40
    BUS_ERROR = 0x80


@dataclass(frozen=True, slots=True)
class SlcanFrame:
    """One CAN frame as SLCAN carries it.

    Parameters
    ----------
    arbitration_id : int
        0..0x7FF for standard, 0..0x1FFFFFFF for extended IDs.
    is_extended_id : bool
        29-bit ID (upper-case line letters ``T R D B``).
    data : bytes
        Payload; empty for remote frames. 0..8 bytes classic, an FD length for FD.
    is_remote : bool
        Remote transmission request (classic only).
    remote_length : int
        Requested data length of a remote frame, 0..8.
    is_fd : bool
        CAN FD frame.
    bitrate_switch : bool
        FD data phase at the data bit rate (BRS); only with ``is_fd``.
    """

    arbitration_id: int
    is_extended_id: bool = False
    data: bytes = b""
    is_remote: bool = False
    remote_length: int = 0
    is_fd: bool = False
    bitrate_switch: bool = False

    def __post_init__(self) -> None:
        id_max = _EXT_ID_MAX if self.is_extended_id else _STD_ID_MAX
        kind = "extended" if self.is_extended_id else "standard"
        if not (0 <= self.arbitration_id <= id_max):
            raise SlcanError(
                f"{kind} CAN ID {self.arbitration_id:#x} is out of range 0..{id_max:#x}"
            )
        if self.is_fd:
            if self.is_remote:
                raise SlcanError("CAN FD has no remote frames (is_fd and is_remote both set)")
            if len(self.data) not in _FD_LEN_TO_DLC:
                raise SlcanError(
                    f"CAN FD data length {len(self.data)} is not one of "
                    f"{', '.join(map(str, FD_DLC_TO_LEN))} bytes"
                )
        else:
            if self.bitrate_switch:
                raise SlcanError("bit-rate switch (BRS) is only possible on a CAN FD frame")
            if len(self.data) > 8:
                raise SlcanError(
                    f"classic CAN data length {len(self.data)} > 8 bytes; set is_fd for CAN FD"
                )
            if self.is_remote:
                if self.data:
                    raise SlcanError("a remote frame carries no data")
                if not (0 <= self.remote_length <= 8):
                    raise SlcanError(f"remote frame length {self.remote_length} is not 0..8")


@dataclass(frozen=True, slots=True)
class SlcanCommand:
    """A parsed command line from the host.

    ``value`` holds the argument of ``S`` (bit rate in bit/s), ``Y`` (data bit rate in
    bit/s), ``s`` (BTR0 << 8 | BTR1) and ``Z`` (0 or 1); ``frame`` that of a transmit.
    """

    kind: CommandKind
    value: int | None = None
    frame: SlcanFrame | None = field(default=None)


def fd_len_to_dlc(length: int) -> int:
    """DLC code 0..15 of a CAN FD payload of ``length`` bytes (must be an FD length)."""
    try:
        return _FD_LEN_TO_DLC[length]
    except KeyError:
        raise SlcanError(
            f"{length} bytes is not a CAN FD length ({', '.join(map(str, FD_DLC_TO_LEN))})"
        ) from None


def _printable(line: bytes, limit: int = 40) -> str:
    text = line[:limit].decode("ascii", "backslashreplace")
    text = "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text)
    return text + ("..." if len(line) > limit else "")


def _hex_int(digits: bytes, what: str, line: bytes) -> int:
    """Parse upper- or lower-case hex digits strictly (no sign, prefix or underscore)."""
    padded = digits if len(digits) % 2 == 0 else b"0" + digits
    try:
        return int.from_bytes(binascii.a2b_hex(padded), "big")
    except (binascii.Error, ValueError):
        raise SlcanError(
            f"{what} {_printable(digits)!r} is not hexadecimal in line {_printable(line)!r}"
        ) from None


def _hex_bytes(digits: bytes, what: str, line: bytes) -> bytes:
    try:
        return binascii.a2b_hex(digits)
    except (binascii.Error, ValueError):
        raise SlcanError(
            f"{what} {_printable(digits)!r} is not hexadecimal in line {_printable(line)!r}"
        ) from None


_FRAME_LETTERS = frozenset(b"tTrRdDbB")


def _parse_frame(line: bytes, *, timestamp: bool) -> tuple[SlcanFrame, int | None]:
    """Parse a frame line (no terminator); with ``timestamp`` expect 4 trailing hex digits."""
    letter = chr(line[0])
    extended = letter.isupper()
    id_digits = 8 if extended else 3
    head = 1 + id_digits + 1
    if len(line) < head:
        shape = f"{letter}{'I' * id_digits}L"
        raise SlcanError(
            f"frame line {_printable(line)!r} is too short: expected {shape!r} followed by "
            f"the data ({len(line)} characters given, at least {head} needed)"
        )
    arbitration_id = _hex_int(line[1 : 1 + id_digits], "CAN ID", line)
    id_max = _EXT_ID_MAX if extended else _STD_ID_MAX
    if arbitration_id > id_max:
        raise SlcanError(
            f"CAN ID {arbitration_id:#x} in {_printable(line)!r} exceeds {id_max:#x} "
            f"for a {'29' if extended else '11'}-bit ID"
        )
    code_char = line[head - 1 : head]
    is_fd = letter in "dDbB"
    if is_fd:
        code = _hex_int(code_char, "DLC code", line)
        length = FD_DLC_TO_LEN[code]
    else:
        if not code_char.isdigit() or int(code_char) > 8:
            raise SlcanError(
                f"data length {_printable(code_char)!r} in {_printable(line)!r} is not 0..8"
            )
        length = int(code_char)
    remote = letter in "rR"
    n_data_digits = 0 if remote else 2 * length
    n_ts_digits = 4 if timestamp else 0
    expected = head + n_data_digits + n_ts_digits
    if len(line) != expected:
        what = (
            "no data (remote frame)"
            if remote
            else f"{length} data bytes ({n_data_digits} hex digits)"
        )
        raise SlcanError(
            f"frame line {_printable(line)!r} has {len(line)} characters, expected {expected}: "
            f"{letter!r} + {id_digits}-digit ID + length + {what}"
            + (" + 4-digit timestamp" if timestamp else "")
        )
    data = b"" if remote else _hex_bytes(line[head : head + n_data_digits], "data", line)
    ts_ms: int | None = None
    if timestamp:
        ts_ms = _hex_int(line[head + n_data_digits :], "timestamp", line)
    frame = SlcanFrame(
        arbitration_id=arbitration_id,
        is_extended_id=extended,
        data=data,
        is_remote=remote,
        remote_length=length if remote else 0,
        is_fd=is_fd,
        bitrate_switch=letter in "bB",
    )
    return frame, ts_ms


def parse_frame(line: bytes, *, timestamp: bool = False) -> tuple[SlcanFrame, int | None]:
    """Parse a frame line as the adapter sends it to the host.

    Parameters
    ----------
    line : bytes
        One line without the ``\\r`` terminator, e.g. ``b"t1232AABB"``.
    timestamp : bool
        The adapter has timestamps on (``Z1``): four hex digits of milliseconds follow.

    Returns
    -------
    (SlcanFrame, int | None)
        The frame and the timestamp in ms (None without ``timestamp``).

    Raises
    ------
    SlcanError
        If the line is not a well-formed frame; the message says which field is wrong.
    """
    if not line or line[0] not in _FRAME_LETTERS:
        raise SlcanError(
            f"frame line {_printable(line)!r} does not start with one of t T r R d D b B"
        )
    return _parse_frame(line, timestamp=timestamp)


def _expect_length(line: bytes, n: int, shape: str) -> None:
    if len(line) != n:
        raise SlcanError(f"command {_printable(line)!r} is malformed: expected {shape!r}")


def parse_command(line: bytes) -> SlcanCommand:
    """Parse one command line from the host (without the ``\\r`` terminator).

    Leading line feeds (from hosts that end lines with ``\\r\\n``) are ignored.

    Raises
    ------
    SlcanError
        For an empty, unknown or malformed command; the adapter answers it with BEL.
    """
    line = line.lstrip(b"\n")
    if not line:
        raise SlcanError("empty command line")
    letter = line[:1]
    if line[0] in _FRAME_LETTERS:
        frame, _ = _parse_frame(line, timestamp=False)
        return SlcanCommand(CommandKind.TRANSMIT, frame=frame)
    if letter == b"S":
        _expect_length(line, 2, "Sn with n = 0..8")
        code = line[1] - 0x30
        if code not in BITRATE_CODES_BPS:
            raise SlcanError(
                f"bit-rate code {_printable(line[1:])!r} in {_printable(line)!r} is not 0..8"
            )
        return SlcanCommand(CommandKind.SET_BITRATE, value=BITRATE_CODES_BPS[code])
    if letter == b"Y":
        _expect_length(line, 2, "Yn with n in 1, 2, 4, 5, 8")
        code = line[1] - 0x30
        if code not in DATA_BITRATE_CODES_BPS:
            raise SlcanError(
                f"data bit-rate code {_printable(line[1:])!r} is not one of "
                f"{', '.join(map(str, DATA_BITRATE_CODES_BPS))}"
            )
        return SlcanCommand(CommandKind.SET_DATA_BITRATE, value=DATA_BITRATE_CODES_BPS[code])
    if letter == b"s":
        _expect_length(line, 5, "sxxyy (BTR0 BTR1 in hex)")
        return SlcanCommand(CommandKind.SET_BTR, value=_hex_int(line[1:], "BTR0/BTR1", line))
    if letter == b"Z":
        if line not in (b"Z0", b"Z1"):
            raise SlcanError(f"command {_printable(line)!r} is malformed: expected 'Z0' or 'Z1'")
        return SlcanCommand(CommandKind.TIMESTAMPS, value=line[1] - 0x30)
    simple = {
        b"O": CommandKind.OPEN,
        b"L": CommandKind.LISTEN,
        b"C": CommandKind.CLOSE,
        b"V": CommandKind.VERSION,
        b"v": CommandKind.DETAILED_VERSION,
        b"N": CommandKind.SERIAL_NUMBER,
        b"F": CommandKind.STATUS,
    }
    kind = simple.get(letter)
    if kind is None:
        raise SlcanError(
            f"unknown command {_printable(letter)!r} in line {_printable(line)!r} "
            "(supported: S s Y O L C V v N F Z t T r R d D b B)"
        )
    _expect_length(line, 1, letter.decode())
    return SlcanCommand(kind)


def encode_frame(frame: SlcanFrame, timestamp_ms: int | None = None) -> bytes:
    """Encode ``frame`` as the adapter sends it to the host, terminator included.

    ``timestamp_ms`` (taken modulo 60000) is appended as 4 hex digits when given.
    Classic frames use ``t T r R``; FD frames ``d D`` or, with BRS, ``b B``.
    """
    ext = frame.is_extended_id
    ident = b"%08X" % frame.arbitration_id if ext else b"%03X" % frame.arbitration_id
    if frame.is_remote:
        head = (b"R" if ext else b"r") + ident + b"%d" % frame.remote_length
    elif frame.is_fd:
        letter = (b"B" if ext else b"b") if frame.bitrate_switch else (b"D" if ext else b"d")
        head = letter + ident + b"%X" % _FD_LEN_TO_DLC[len(frame.data)]
    else:
        head = (b"T" if ext else b"t") + ident + b"%d" % len(frame.data)
    body = head + binascii.b2a_hex(frame.data).upper()
    if timestamp_ms is not None:
        body += b"%04X" % (timestamp_ms % TIMESTAMP_MODULO_MS)
    return body + CR


def transmit_ack(frame: SlcanFrame) -> bytes:
    """Reply to a successful transmit command: ``z\\r`` (standard ID) or ``Z\\r`` (extended)."""
    return b"Z\r" if frame.is_extended_id else b"z\r"


def version_reply(hardware: int, software: int) -> bytes:
    """``V`` reply: ``VHHSS\\r`` with two decimal digits each."""
    return b"V%02d%02d\r" % (hardware % 100, software % 100)


def detailed_version_reply(major: int, minor: int) -> bytes:
    """``v`` reply: ``vMMmm\\r``."""
    return b"v%02d%02d\r" % (major % 100, minor % 100)


def serial_number_reply(serial: str) -> bytes:
    """``N`` reply: ``N`` + four alphanumeric characters + ``\\r``."""
    if len(serial) != 4 or not serial.isascii() or not serial.isalnum():
        raise SlcanError(f"serial number {serial!r} must be 4 ASCII letters or digits")
    return b"N" + serial.encode() + CR


def status_reply(flags: StatusFlag) -> bytes:
    """``F`` reply: ``FXX\\r``, XX the status bits in hex."""
    return b"F%02X\r" % (int(flags) & 0xFF)
