"""The PMAC-style ASCII host language of the emulated controller: commands in, replies out.

Pure: bytes and text in, a command data model and reply bytes out. No I/O, no
controller state — :mod:`firmware_sim.pmac_terminal` executes the commands and
:mod:`bridge.runtime.host_link` carries the bytes (pseudo-terminal, TCP). The subset, its
units and the error numbers are documented in docs/pmac-host-link.md.

Layers
------
:class:`LineAssembler`
    Byte stream -> events: a :class:`Line` at each <CR> (or a lone <LF>), a
    :class:`ControlChar` for an immediate control-character command (acted on at once,
    even in the middle of a line, as on a PMAC), a :class:`BadLine` for a line holding
    a byte the language does not allow (>127 or an unassigned control character:
    ERR004) or longer than :data:`MAX_LINE_CHARS` (ERR003). <BS>/<DEL> erase the last
    character, <CTRL-X> discards the partial line.
:func:`parse_line`
    One line -> a tuple of commands. Several commands may share a line, with or without
    spaces (``#1J+ #2J-``, ``&1B1R``). The whole line is parsed before anything runs:
    a malformed line raises :class:`CommandError` and changes nothing.
:func:`format_reply`
    Data lines and an optional error -> the bytes a PMAC sends, per I3 (handshake) and
    I6 (error reporting). With the defaults I3 = 2, I6 = 1: ``DATA<CR>…<ACK>`` for a
    valid line, ``<BELL>ERRnnn<CR>`` for an invalid one.
Program statements
    Inside ``OPEN PROG n … CLOSE`` a line holds program statements (:class:`Statement`):
    a G-code-like syntax for the rig's motion-program steps (``LINEAR X20 F100``,
    ``GROOVE L20 F100 DEPTH80 PROFILE RAMP``, ...). Numbers are kept as exact
    :class:`~decimal.Decimal` so that ``LIST PROG`` text re-parses to the same program.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from decimal import Decimal

from protocols.errors import HilbridgeError

__all__ = [
    "ACK",
    "BELL",
    "CR",
    "LF",
    "MAX_LINE_CHARS",
    "STATEMENTS",
    "Abort",
    "BadLine",
    "Begin",
    "ClearBuffer",
    "CloseBuffer",
    "Command",
    "CommandError",
    "ControlChar",
    "ControlKey",
    "DeleteProg",
    "ErrorCode",
    "Jog",
    "JogKind",
    "Kill",
    "Line",
    "LineAssembler",
    "ListProg",
    "OpenProg",
    "Quit",
    "ReadVar",
    "Report",
    "ReportKind",
    "Run",
    "SelectCoord",
    "SelectMotor",
    "Statement",
    "StatementSpec",
    "VarKind",
    "WriteVar",
    "decimal_text",
    "format_reply",
    "format_statement",
    "format_status",
    "format_tenths",
    "format_value",
    "parse_line",
]

ACK = b"\x06"
BELL = b"\x07"
CR = b"\r"
LF = b"\n"
_BS = 0x08
_DEL = 0x7F
_TAB = 0x09
_CAN = 0x18  # <CTRL-X>: cancel the partial line
#: Longest command line accepted (characters before the <CR>); a PMAC's line buffer is 256.
MAX_LINE_CHARS = 255


class ErrorCode(enum.IntEnum):
    """PMAC error numbers (PMAC/Turbo PMAC Software Reference, I6) used by the emulator."""

    NOT_ALLOWED_WHILE_RUNNING = 1  # ERR001 command not allowed during program execution
    DATA_ERROR = 3  # ERR003 data error or unrecognized command
    ILLEGAL_CHARACTER = 4  # ERR004 illegal character: bad value (>127 ASCII)
    BUFFER_NOT_OPEN = 5  # ERR005 command not allowed unless buffer is open
    BUFFER_IN_USE = 7  # ERR007 buffer already in use
    MOTOR_OPEN_LOOP = 12  # ERR012 a motor in the coordinate system is open-loop (killed)
    NOT_VALID_PROGRAM = 15  # ERR015 not pointing to a valid program buffer

    @property
    def text(self) -> str:
        """``ERR003`` etc."""
        return f"ERR{int(self):03d}"


class CommandError(HilbridgeError, ValueError):
    """A command the controller refuses: ``code`` goes on the wire, the message says why."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.text}: {message}")
        self.code = code
        self.message = message


# --- the byte stream ---------------------------------------------------------------------------


class ControlKey(enum.IntEnum):
    """Control characters acted on immediately (their ASCII codes)."""

    ABORT_ALL = 0x01  # <CTRL-A> abort the program and every jog
    MOTOR_STATUS_ALL = 0x02  # <CTRL-B> status words of every motor
    CS_STATUS_ALL = 0x03  # <CTRL-C> status words of every coordinate system
    FOLLOWING_ERROR_ALL = 0x06  # <CTRL-F> following error of every motor
    KILL_ALL = 0x0B  # <CTRL-K> kill every motor
    POSITION_ALL = 0x10  # <CTRL-P> position of every motor
    VELOCITY_ALL = 0x16  # <CTRL-V> velocity of every motor


_CONTROL_KEYS = {int(k) for k in ControlKey}


@dataclass(frozen=True)
class Line:
    """A complete command line (without its terminator)."""

    text: str


@dataclass(frozen=True)
class ControlChar:
    key: ControlKey


@dataclass(frozen=True)
class BadLine:
    """A line that cannot be a command: answered with ``code``, nothing executed."""

    code: ErrorCode
    message: str


Event = Line | ControlChar | BadLine


class LineAssembler:
    """Splits a host's byte stream into :class:`Line`, :class:`ControlChar`, :class:`BadLine`.

    Parameters
    ----------
    max_chars : longest line kept; a longer one is discarded up to its <CR> and answered
        with ERR003 (the stored part never grows beyond ``max_chars``).
    """

    def __init__(self, max_chars: int = MAX_LINE_CHARS) -> None:
        if max_chars < 1:
            raise ValueError(f"LineAssembler: max_chars must be >= 1, got {max_chars}")
        self.max_chars = max_chars
        self.reset()

    def reset(self) -> None:
        """Drop the partial line (a client went away, or <CTRL-X>)."""
        self._buf: list[str] = []
        self._bad: BadLine | None = None
        self._column = 0
        self._after_cr = False

    @property
    def pending_chars(self) -> int:
        """Characters held of the unfinished line."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Event]:
        """Consume ``data``; return the events it completes, in order."""
        out: list[Event] = []
        for b in data:
            after_cr, self._after_cr = self._after_cr, False
            if b == 0x0D or (b == 0x0A and not after_cr):
                out.append(self._bad or Line("".join(self._buf)))
                self._after_cr = b == 0x0D
                self._buf, self._bad, self._column = [], None, 0
            elif b == 0x0A:  # the <LF> of a <CR><LF>
                continue
            elif b in _CONTROL_KEYS:
                out.append(ControlChar(ControlKey(b)))
            elif b == _CAN:
                self.reset()
            elif b in (_BS, _DEL):
                if self._buf and self._bad is None:
                    self._buf.pop()
                    self._column -= 1
            elif b == _TAB or 0x20 <= b < 0x7F:
                self._column += 1
                if self._bad is not None:
                    continue
                if len(self._buf) >= self.max_chars:
                    self._bad = BadLine(ErrorCode.DATA_ERROR,
                                        f"command line longer than {self.max_chars} characters: discarded")
                    self._buf = []
                    continue
                self._buf.append(" " if b == _TAB else chr(b))
            else:
                self._column += 1
                if self._bad is None:
                    self._bad = BadLine(ErrorCode.ILLEGAL_CHARACTER,
                                        f"illegal byte 0x{b:02X} at column {self._column}: only printable ASCII "
                                        "and the documented control characters are allowed")
                    self._buf = []
        return out


# --- the command model -------------------------------------------------------------------------


class VarKind(enum.Enum):
    I = "I"  # noqa: E741 - the PMAC's own letter
    P = "P"
    M = "M"


class JogKind(enum.Enum):
    PLUS = "J+"  # jog positive at Ix22 until J/ (or 1 m of travel)
    MINUS = "J-"
    STOP = "J/"  # stop a jog; close the loop of a killed motor
    TO_PREJOG = "J="  # back to the position before the last jog
    TO = "J={counts}"  # to a position, counts
    BY = "J^{counts}"  # by an increment, counts


class ReportKind(enum.Enum):
    POSITION = "P"
    VELOCITY = "V"
    FOLLOWING_ERROR = "F"
    MOTOR_STATUS = "?"
    CS_STATUS = "??"


@dataclass(frozen=True)
class SelectMotor:
    motor: int


@dataclass(frozen=True)
class SelectCoord:
    cs: int


@dataclass(frozen=True)
class ReadVar:
    kind: VarKind
    first: int
    last: int


@dataclass(frozen=True)
class WriteVar:
    kind: VarKind
    first: int
    last: int
    value: float


@dataclass(frozen=True)
class Jog:
    kind: JogKind
    counts: float | None = None


@dataclass(frozen=True)
class Kill:
    pass


@dataclass(frozen=True)
class Begin:
    program: int | None


@dataclass(frozen=True)
class Run:
    pass


@dataclass(frozen=True)
class Abort:
    pass


@dataclass(frozen=True)
class Quit:
    pass


@dataclass(frozen=True)
class Report:
    kind: ReportKind


@dataclass(frozen=True)
class OpenProg:
    number: int


@dataclass(frozen=True)
class CloseBuffer:
    pass


@dataclass(frozen=True)
class ClearBuffer:
    pass


@dataclass(frozen=True)
class ListProg:
    number: int


@dataclass(frozen=True)
class DeleteProg:
    number: int


StatementValue = Decimal | str | bool


@dataclass(frozen=True)
class Statement:
    """One motion-program statement: ``keyword [value] {ARG value}``.

    ``value`` is the positional operand (``DWELL 100``: Decimal 100; ``MODE DEFLECTION``:
    "DEFLECTION"); ``args`` the named ones in the canonical order of
    :data:`STATEMENTS` (numbers as Decimal, words as str, flags as True).
    """

    keyword: str
    value: Decimal | str | None = None
    args: tuple[tuple[str, StatementValue], ...] = ()

    def arg(self, name: str, default: StatementValue | None = None) -> StatementValue | None:
        return next((v for k, v in self.args if k == name), default)


Command = (SelectMotor | SelectCoord | ReadVar | WriteVar | Jog | Kill | Begin | Run | Abort | Quit | Report
           | OpenProg | CloseBuffer | ClearBuffer | ListProg | DeleteProg | Statement)


@dataclass(frozen=True)
class StatementSpec:
    """Grammar of one statement keyword.

    positional : "number", "word" or None (no positional operand)
    numbers : named numeric operands (``X20``, ``DEPTH80``), canonical order
    words : named word operands and their allowed words (``PROFILE RAMP``)
    flags : bare flags (``INC``)
    required : operands that must be given
    """

    positional: str | None = None
    numbers: tuple[str, ...] = ()
    words: dict[str, tuple[str, ...]] = field(default_factory=dict)
    flags: tuple[str, ...] = ()
    required: tuple[str, ...] = ()
    positional_words: tuple[str, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return (*self.numbers, *self.words, *self.flags)


#: The program-statement grammar (units in docs/pmac-host-link.md).
STATEMENTS: dict[str, StatementSpec] = {
    "SPINDLE": StatementSpec(positional="number"),  # rpm
    "DWELL": StatementSpec(positional="number"),  # ms
    "LINEAR": StatementSpec(numbers=("X", "Y", "Z", "F"), flags=("INC",), required=("F",)),  # mm, mm/min
    "GROOVE": StatementSpec(numbers=("L", "F", "DEPTH", "START", "PERIODS"),
                            words={"PROFILE": ("RAMP", "SINE")}, required=("L", "F", "DEPTH")),
    "SINEGROOVE": StatementSpec(numbers=("L", "F", "DEPTH", "START", "PERIODS"), required=("L", "F", "DEPTH")),
    "TOUCHOFF": StatementSpec(numbers=("STEP", "FORCE", "WAIT", "TRAVEL")),  # um, N, ms, um
    # §5.7 cross-section sweep: path radius, ball radius, centre y/z (mm), from/to angle (deg), feed
    "ARCSWEEP": StatementSpec(numbers=("R", "BALL", "CY", "CZ", "FROM", "TO", "F"),
                              required=("R", "BALL", "FROM", "TO", "F")),
    "MODE": StatementSpec(positional="word", positional_words=("NONE", "DEPTH", "DEFLECTION", "PMAC-ONLY")),
}

# --- parsing -----------------------------------------------------------------------------------

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)"
_WORD = re.compile(r"[A-Z][A-Z_-]*")
_STATEMENT = re.compile(r"(SINEGROOVE|GROOVE|LINEAR|DWELL|TOUCHOFF|SPINDLE|MODE|ARCSWEEP)(?![A-Z])")
_OPEN = re.compile(r"OPEN\s*PROG(?:RAM)?(?![A-Z])\s*(\d+)")
_LIST = re.compile(r"LIST\s*PROG(?:RAM)?(?![A-Z])\s*(\d+)")
_DELETE = re.compile(r"DELETE\s*PROG(?:RAM)?(?![A-Z])\s*(\d+)")
_CLOSE = re.compile(r"CLOSE(?![A-Z])")
_CLEAR = re.compile(r"CLEAR(?![A-Z])")
_MOTOR = re.compile(r"#\s*(\d+)")
_COORD = re.compile(r"&\s*(\d+)")
_VAR = re.compile(r"([IPM])(\d+)(?:\.\.(\d+))?")
_ASSIGN = re.compile(r"\s*=\s*(" + _NUM + r"|\$[0-9A-F]+)(?![0-9A-Z.])")
_ASSIGN_START = re.compile(r"\s*=")
_JOG = re.compile(r"J([-+/=^])")
_JOG_VALUE = re.compile(r"\s*(" + _NUM + r")(?![0-9.])")
_BEGIN = re.compile(r"B(\d*)")
_NUMBER = re.compile(r"\s*(" + _NUM + r")(?![0-9.])")
_KEYWORDS = {"OPEN", "CLOSE", "CLEAR", "LIST", "DELETE", "PROG", "PROGRAM"}


_SINGLE: dict[str, Command] = {
    "K": Kill(), "R": Run(), "A": Abort(), "Q": Quit(), "P": Report(ReportKind.POSITION),
    "V": Report(ReportKind.VELOCITY), "F": Report(ReportKind.FOLLOWING_ERROR),
}


def _skip(s: str, pos: int) -> int:
    while pos < len(s) and s[pos] in " \t":
        pos += 1
    return pos


Fail = Callable[[ErrorCode, str, int], CommandError]


def _value(text: str) -> float:
    if text.startswith("$"):
        return float(int(text[1:], 16))
    return float(text)


def parse_line(text: str, *, buffer_open: bool = False) -> tuple[Command, ...]:
    """Parse one command line (case-insensitive) into commands, in order.

    ``buffer_open`` says whether a program buffer is open for this session before the
    line (``OPEN PROG`` and ``CLOSE`` on the line change it for the rest of the line).
    Program statements are only allowed while a buffer is open (ERR005 otherwise).

    Raises :class:`CommandError` (ERR003, ERR005) naming the column of the first
    problem; nothing of the line is executed then.
    """
    s = text.upper()
    n = len(s)
    pos = 0
    out: list[Command] = []
    is_open = buffer_open

    def fail(code: ErrorCode, what: str, at: int) -> CommandError:
        snippet = text[at:at + 12]
        return CommandError(code, f"{what} at column {at + 1} ({snippet!r} in {text!r})")

    while True:
        pos = _skip(s, pos)
        if pos >= n:
            break
        start = pos
        if m := _STATEMENT.match(s, pos):
            if not is_open:
                raise fail(ErrorCode.BUFFER_NOT_OPEN,
                           f"program statement {m.group(1)} outside an open buffer: send OPEN PROG n first", start)
            st, pos = _parse_statement(s, m.group(1), m.end(), fail)
            out.append(st)
        elif m := _OPEN.match(s, pos):
            out.append(OpenProg(int(m.group(1))))
            is_open = True
            pos = m.end()
        elif m := _LIST.match(s, pos):
            out.append(ListProg(int(m.group(1))))
            pos = m.end()
        elif m := _DELETE.match(s, pos):
            out.append(DeleteProg(int(m.group(1))))
            pos = m.end()
        elif m := _CLOSE.match(s, pos):
            out.append(CloseBuffer())
            is_open = False
            pos = m.end()
        elif m := _CLEAR.match(s, pos):
            if not is_open:
                raise fail(ErrorCode.BUFFER_NOT_OPEN, "CLEAR outside an open buffer: send OPEN PROG n first", start)
            out.append(ClearBuffer())
            pos = m.end()
        elif (m := _WORD.match(s, pos)) and m.group(0) in _KEYWORDS:
            raise fail(ErrorCode.DATA_ERROR, f"incomplete {m.group(0)} command (use OPEN PROG n, CLOSE, CLEAR, "
                                             "LIST PROG n, DELETE PROG n)", start)
        elif m := _MOTOR.match(s, pos):
            out.append(SelectMotor(int(m.group(1))))
            pos = m.end()
        elif m := _COORD.match(s, pos):
            out.append(SelectCoord(int(m.group(1))))
            pos = m.end()
        elif s.startswith("???", pos):
            raise fail(ErrorCode.DATA_ERROR, "??? (global status) is not emulated", start)
        elif s.startswith("??", pos):
            out.append(Report(ReportKind.CS_STATUS))
            pos += 2
        elif s.startswith("?", pos):
            out.append(Report(ReportKind.MOTOR_STATUS))
            pos += 1
        elif m := _VAR.match(s, pos):
            kind = VarKind(m.group(1))
            first = int(m.group(2))
            last = int(m.group(3)) if m.group(3) is not None else first
            if last < first:
                raise fail(ErrorCode.DATA_ERROR, f"range {kind.value}{first}..{last} runs backwards", start)
            pos = m.end()
            if a := _ASSIGN.match(s, pos):
                out.append(WriteVar(kind, first, last, _value(a.group(1))))
                pos = a.end()
            elif _ASSIGN_START.match(s, pos):
                raise fail(ErrorCode.DATA_ERROR,
                           f"{kind.value}{first}= needs a constant (decimal like 48000 or -1.5, or hex like $1F)",
                           start)
            else:
                out.append(ReadVar(kind, first, last))
        elif m := _JOG.match(s, pos):
            c = m.group(1)
            pos = m.end()
            if c in "+-/":
                out.append(Jog({"+": JogKind.PLUS, "-": JogKind.MINUS, "/": JogKind.STOP}[c]))
            elif (v := _JOG_VALUE.match(s, pos)) is not None:
                out.append(Jog(JogKind.TO if c == "=" else JogKind.BY, float(v.group(1))))
                pos = v.end()
            elif c == "=":
                out.append(Jog(JogKind.TO_PREJOG))
            else:
                raise fail(ErrorCode.DATA_ERROR, "J^ needs an increment in counts (e.g. J^1000)", start)
        elif m := _BEGIN.match(s, pos):
            out.append(Begin(int(m.group(1)) if m.group(1) else None))
            pos = m.end()
        elif s[pos] in "KRAQPVF":
            out.append(_SINGLE[s[pos]])
            pos += 1
        else:
            raise fail(ErrorCode.DATA_ERROR, "unrecognized command", start)
    return tuple(out)


def _parse_statement(s: str, keyword: str, pos: int, fail: Fail) -> tuple[Statement, int]:
    spec = STATEMENTS[keyword]
    value: Decimal | str | None = None
    start = pos
    if spec.positional == "number":
        m = _NUMBER.match(s, pos)
        if m is None:
            raise fail(ErrorCode.DATA_ERROR, f"{keyword} needs a number", start)
        value = Decimal(m.group(1))
        pos = m.end()
    elif spec.positional == "word":
        pos = _skip(s, pos)
        m = _WORD.match(s, pos)
        word = m.group(0).replace("_", "-") if m else ""
        if word not in spec.positional_words:
            raise fail(ErrorCode.DATA_ERROR, f"{keyword} needs one of {', '.join(spec.positional_words)}", pos)
        value = word
        pos += len(m.group(0)) if m else 0
    got: dict[str, StatementValue] = {}
    names = spec.names
    while True:
        p = _skip(s, pos)
        m = _WORD.match(s, p)
        # a named operand is its name followed by a non-letter (X20, DEPTH 80, PROFILE RAMP)
        name = m.group(0).rstrip("-_") if m else None
        if name is None or name not in names:
            break
        if name in got:
            raise fail(ErrorCode.DATA_ERROR, f"{keyword}: {name} given twice", p)
        q = p + len(name)
        if name in spec.numbers:
            v = _NUMBER.match(s, q)
            if v is None:
                raise fail(ErrorCode.DATA_ERROR, f"{keyword}: {name} needs a number", p)
            got[name] = Decimal(v.group(1))
            pos = v.end()
        elif name in spec.words:
            q = _skip(s, q)
            w = _WORD.match(s, q)
            if w is None or w.group(0) not in spec.words[name]:
                raise fail(ErrorCode.DATA_ERROR, f"{keyword}: {name} needs one of {', '.join(spec.words[name])}", p)
            got[name] = w.group(0)
            pos = w.end()
        else:
            got[name] = True
            pos = q
    missing = [r for r in spec.required if r not in got]
    if missing:
        raise fail(ErrorCode.DATA_ERROR, f"{keyword} needs {', '.join(missing)}", start - len(keyword))
    return Statement(keyword, value, tuple((k, got[k]) for k in names if k in got)), pos


# --- formatting --------------------------------------------------------------------------------


def decimal_text(d: Decimal) -> str:
    """Plain decimal text without exponent or trailing zeros (``Decimal('2E+1')`` -> ``20``)."""
    t = format(d, "f")
    if "." in t:
        t = t.rstrip("0").rstrip(".")
    return "0" if t in ("-0", "") else t


def format_value(v: float) -> str:
    """Shortest decimal text that reads back as exactly ``v`` (no exponent): 48000, 0.99, 1e-7 -> 0.0000001."""
    return decimal_text(Decimal(repr(float(v))))


def format_tenths(v: float) -> str:
    """A count rounded to the nearest tenth, as a PMAC reports P, V and F (``1234.5``, ``-3``)."""
    return format_value(round(float(v), 1))


def format_status(words: Sequence[int]) -> str:
    """24-bit status words as a PMAC's ``?`` reply: 6 upper-case hex digits per word."""
    return "".join(f"{w & 0xFFFFFF:06X}" for w in words)


def format_statement(st: Statement) -> str:
    """Canonical text of a statement (what ``LIST PROG`` prints; :func:`parse_line` reads it back)."""
    spec = STATEMENTS.get(st.keyword)
    if spec is None or (spec.positional is None) != (st.value is None):
        raise ValueError(f"format_statement: malformed statement {st!r}")
    parts = [st.keyword]
    if st.value is not None:
        parts.append(decimal_text(st.value) if isinstance(st.value, Decimal) else st.value)
    for name, v in st.args:
        if isinstance(v, bool):
            parts.append(name)
        elif isinstance(v, Decimal):
            parts.append(f"{name}{decimal_text(v)}")
        else:
            parts.append(f"{name} {v}")
    return " ".join(parts)


def format_reply(lines: Sequence[str], error: ErrorCode | None = None, *, i3: int = 2, i6: int = 1) -> bytes:
    """Bytes answering one host command line.

    ``lines`` are the data responses of the commands that ran; ``error`` the refusal that
    stopped the line, if any. I3 (0..3) sets the handshake, I6 (0..3) the error format::

        data line     I3 = 0, 2: DATA<CR>          I3 = 1, 3: <LF>DATA<CR>
        line valid    I3 = 0: nothing   1: <LF>    2, 3: <ACK>
        line invalid  <BELL>, then with I6 = 1: [<LF>]ERRnnn<CR>; I6 = 3: <CR>[<LF>]ERRnnn<CR>;
                      I6 = 0, 2: nothing more      ([<LF>] when I3 = 1 or 3)
    """
    lf = LF if i3 in (1, 3) else b""
    out = b"".join(lf + line.encode("ascii") + CR for line in lines)
    if error is None:
        return out + (LF if i3 == 1 else ACK if i3 in (2, 3) else b"")
    out += BELL
    if i6 in (1, 3):
        out += (CR if i6 == 3 else b"") + lf + error.text.encode("ascii") + CR
    return out
