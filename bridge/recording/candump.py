"""candump text logs, in all three of candump's output formats, read as python-can messages.

``candump`` (can-utils) prints frames in one of three layouts::

    default   ``candump vcan0``       "  vcan0  123   [4]  DE AD BE EF"
    -t a|d|z|A                        "(1436509052.249713)  vcan0  123   [4]  DE AD BE EF"
    -L        ``candump -L vcan0``    "(1436509052.249713) vcan0 123#DEADBEEF"

The default layout carries no time (``timestamp`` is 0 for every frame); ``-t d`` and
``-t z`` times (delta, from zero) are taken as they are printed; ``-t A`` (a local date and
time) becomes a POSIX time. CAN FD frames: a two-digit length ``[12]`` (default layouts),
``123##<flags><data>`` (-L, flags: 1 = BRS, 2 = ESI). Remote frames: "remote request"
(default layouts), ``123#R`` or ``123#R5`` (-L). An ID of 8 hex digits is extended unless
it has the error flag (0x20000000: an error frame, whose decoded lines candump -e prints
indented below it and which are skipped). ``-x`` adds "TX B E" columns before the ID,
``-a`` an ASCII column after the data; both are understood.

A line that is none of these raises :class:`LogFormatError` naming the file, the line
number and what was expected: a damaged file gives one clear line, never a traceback.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import TextIO

import can

from bridge.recording.format import LogFormatError

#: Most characters of one line taken in (a CAN FD frame in -L is about 170): beyond is not candump.
MAX_LINE_CHARS = 4096
_ERR_FLAG = 0x20000000
_EFF_MASK = 0x1FFFFFFF
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

_TIME = r"\((?P<time>[^)]{1,40})\)"
_LOG_LINE = re.compile(
    rf"^{_TIME}\s+(?P<channel>\S+)\s+(?P<id>[0-9A-Fa-f]{{3}}|[0-9A-Fa-f]{{8}})#(?P<frame>\S*)(?:\s+(?P<dir>[TRtr]))?$"
)
_TEXT_LINE = re.compile(
    rf"^(?:{_TIME}\s+)?(?P<channel>\S+)\s+(?:(?P<dir>TX|RX)\s+(?P<brs>[B-])\s+(?P<esi>[E-])\s+)?"
    r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})\s+\[(?P<len>\d{1,2})\]\s*(?P<rest>.*)$"
)
_HEX_BYTE = re.compile(r"^[0-9A-Fa-f]{2}$")


def looks_like_candump(line: str) -> bool:
    """True if ``line`` is a frame line of any candump layout (for sniffing a file's format)."""
    text = line.strip()
    return bool(_LOG_LINE.match(text) or _TEXT_LINE.match(text))


class CandumpReader:
    """Iterate the frames of a candump text file (any of the three layouts, mixed or not).

    A python-can style reader: iterate it for :class:`can.Message`; ``stop()`` is a no-op
    (the file is opened per iteration).
    """

    def __init__(self, file: str | os.PathLike[str]) -> None:
        self.path = Path(file)
        if not self.path.is_file():
            raise LogFormatError(f"{self.path}: no such file")

    def __iter__(self) -> Iterator[can.Message]:
        with self.path.open("r", encoding="utf-8", errors="replace", newline=None) as fh:
            in_error_frame = False
            for number, raw in enumerate(_lines(fh, self.path), start=1):
                line = raw.strip()
                if not line:
                    continue
                if in_error_frame and raw[:1] in ("\t", " ") and not looks_like_candump(line):
                    continue  # candump -e: the decoded error classes, indented under the frame
                msg = self._parse(line, number)
                in_error_frame = msg.is_error_frame
                yield msg

    def stop(self) -> None:
        """Nothing to close between iterations."""

    def _parse(self, line: str, number: int) -> can.Message:
        m = _LOG_LINE.match(line)
        if m is not None:
            return self._log_frame(m, number)
        m = _TEXT_LINE.match(line)
        if m is not None:
            return self._text_frame(m, number)
        shown = line if len(line) <= 60 else line[:57] + "..."
        raise self._error(number, f"{shown!r} is not a candump line (e.g. '(1.000000) vcan0 123#DEADBEEF' "
                                  "or '  vcan0  123   [4]  DE AD BE EF')")

    def _error(self, number: int, what: str) -> LogFormatError:
        return LogFormatError(f"{self.path}:{number}: {what}")

    def _time(self, text: str | None, number: int) -> float:
        if text is None:
            return 0.0  # the default layout has no time
        try:
            t = float(text)
        except ValueError:
            try:
                t = datetime.strptime(text.strip(), "%Y-%m-%d %H:%M:%S.%f").timestamp()  # -t A
            except ValueError:
                raise self._error(number, f"({text}) is not a candump time (seconds, or -t A's date and time)") from None
        if not t == t or t in (float("inf"), float("-inf")):
            raise self._error(number, f"({text}) is not a finite time")
        return t

    def _ident(self, text: str, number: int) -> tuple[int, bool, bool]:
        """(arbitration ID, extended, error frame) of an ID field."""
        value = int(text, 16)
        if len(text) == 8 and value & _ERR_FLAG:
            return value & _EFF_MASK, False, True
        if len(text) == 8 and value > _EFF_MASK:
            raise self._error(number, f"ID {text} is beyond 29 bits (and not an error frame)")
        return value, len(text) == 8, False

    def _log_frame(self, m: re.Match[str], number: int) -> can.Message:
        can_id, extended, error = self._ident(m["id"], number)
        frame = m["frame"]
        fd = brs = esi = remote = False
        dlc: int | None = None
        if frame.startswith("#"):  # CAN FD: one flags nibble, then the data
            fd = True
            if len(frame) < 2 or frame[1] not in "0123456789ABCDEFabcdef":
                raise self._error(number, f"CAN FD frame {m['id']}##… needs a flags digit after '##'")
            flags = int(frame[1], 16)
            brs, esi = bool(flags & 1), bool(flags & 2)
            frame = frame[2:]
        if frame[:1] in ("R", "r") and not fd:
            remote = True
            rest = frame[1:]
            if rest and not (rest.isdigit() and int(rest) <= 8):
                raise self._error(number, f"remote frame {m['id']}#{frame}: the length after R is 0..8")
            dlc = int(rest) if rest else 0
            data = b""
        else:
            frame = frame.split("_", 1)[0]  # "_E": a classic frame's DLC above 8 (len8_dlc)
            frame = frame.replace(".", "")  # candump -L never writes dots; cansend text may have them
            if len(frame) % 2 or not all(c in "0123456789ABCDEFabcdef" for c in frame):
                raise self._error(number, f"data {frame[:40]!r} of {m['id']} is not whole hex bytes")
            data = bytes.fromhex(frame)
        return self._message(m, number, can_id, extended, error, data, fd, brs, esi, remote, dlc,
                             is_rx=(m["dir"] or "R").upper() == "R")

    def _text_frame(self, m: re.Match[str], number: int) -> can.Message:
        can_id, extended, error = self._ident(m["id"], number)
        length = int(m["len"])
        two_digits = len(m["len"]) == 2  # candump prints a CAN FD length with two digits
        rest = m["rest"].strip()
        remote = rest.lower().startswith("remote request")
        if remote:
            data = b""
        else:
            fields = rest.split()
            if len(fields) < length or not all(_HEX_BYTE.match(f) for f in fields[:length]):
                raise self._error(number, f"[{m['len']}] announces {length} data bytes, the line has "
                                          f"{sum(1 for f in fields if _HEX_BYTE.match(f))}")
            data = bytes(int(f, 16) for f in fields[:length])
        fd = two_digits or length > 8
        if fd and length not in _FD_LENGTHS:
            raise self._error(number, f"[{m['len']}] is not a CAN FD length (0..8, 12, 16, 20, 24, 32, 48, 64)")
        if not fd and length > 8:
            raise self._error(number, f"[{length}] is more than a classic frame's 8 bytes")
        return self._message(m, number, can_id, extended, error, data, fd, m["brs"] == "B", m["esi"] == "E",
                             remote, length if remote else None, is_rx=(m["dir"] or "RX") == "RX")

    def _message(self, m: re.Match[str], number: int, can_id: int, extended: bool, error: bool, data: bytes,
                 fd: bool, brs: bool, esi: bool, remote: bool, dlc: int | None, *, is_rx: bool) -> can.Message:
        if fd and len(data) not in _FD_LENGTHS:
            raise self._error(number, f"{len(data)} bytes is not a CAN FD length (0..8, 12, 16, 20, 24, 32, 48, 64)")
        if not fd and len(data) > 8:
            raise self._error(number, f"{len(data)} data bytes in a classic frame (at most 8; CAN FD is '##')")
        channel: str | int = int(m["channel"]) if m["channel"].isdigit() else m["channel"]
        return can.Message(timestamp=self._time(m["time"], number), arbitration_id=can_id, is_extended_id=extended,
                           is_error_frame=error, is_remote_frame=remote, channel=channel,
                           dlc=len(data) if dlc is None else dlc, data=data, is_fd=fd, bitrate_switch=brs,
                           error_state_indicator=esi, is_rx=is_rx)


def _lines(fh: TextIO, path: Path) -> Iterator[str]:
    """The file's lines, refusing one longer than MAX_LINE_CHARS (a binary file, not candump text)."""
    number = 0
    while True:
        line = fh.readline(MAX_LINE_CHARS + 1)
        if not line:
            return
        number += 1
        if len(line) > MAX_LINE_CHARS and not line.endswith("\n"):
            raise LogFormatError(f"{path}:{number}: a line of more than {MAX_LINE_CHARS} characters: "
                                 "this is not candump text")
        yield line
