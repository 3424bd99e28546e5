"""CAN log files (MCAP, BLF, ASC, candump, ...) read as frames and decoded into signal rows."""

from __future__ import annotations

import contextlib
import csv
import json
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can
import can.cli

from bridge.recording.blf import BlfReader
from bridge.recording.candump import MAX_LINE_CHARS, CandumpReader, looks_like_candump
from bridge.recording.format import LogFormatError
from protocols.decode import (
    DecodedFrame,
    FrameDecoder,
    FrameKind,
    StreamIndexTracker,
    harness_items,
    signals_of,
)
from protocols.errors import FrameError, HilbridgeError
from protocols.wires import Harness, StreamWire

# --- decode ---------------------------------------------------------------------------------

_META_COLUMNS = ("time_s", "bus", "frame", "sample_index", "sample_time_s")
#: Suffixes python-can's :func:`can.LogReader` reads (``.gz``: compressed ones of these).
_PYTHON_CAN_SUFFIXES = {".blf": "BLF", ".asc": "ASC", ".csv": "python-can CSV", ".trc": "PCAN TRC",
                        ".db": "python-can SQLite", ".mf4": "MF4", ".gz": "compressed log"}


def open_log(path: Path, input_format: str = "auto") -> Iterable[can.Message]:
    """Frames of a recording: MCAP by our reader, candump text (all three layouts) by
    :class:`~bridge.recording.candump.CandumpReader`, BLF by :class:`~bridge.recording.blf.BlfReader`
    (strict: python-can's can loop for ever on a damaged file), everything else by
    :func:`can.LogReader` (asc, csv, trc, db, mf4).

    Whatever is wrong with the file (empty, cut short, damaged, another format) ends in
    one :class:`LogFormatError` naming the file, its format and how many frames came before
    the damage, at opening or while iterating; never in the reader's own exception.
    """
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise LogFormatError(f"{path} is not a file: give a recording (.mcap, .blf, .asc, .log, ...)")
    suffix = path.suffix.lower()
    fmt = input_format
    if fmt == "auto":
        if suffix == ".mcap":
            fmt = "mcap"
        elif suffix == ".log":
            fmt = "candump"
        elif suffix in _PYTHON_CAN_SUFFIXES:
            fmt = "python-can"
        else:
            with path.open("rb") as fh:
                head = fh.read(64 * 1024).decode("utf-8", errors="replace")
            first = next((ln for ln in head.splitlines() if ln.strip()), "")
            if not looks_like_candump(first[:MAX_LINE_CHARS]):
                raise LogFormatError(
                    f"{path}: unknown log format (suffix {suffix or 'none'!r} and the first line is not "
                    f"candump text like '(1.000000) vcan0 123#DEADBEEF' or '  vcan0  123   [4]  DE AD BE EF'); "
                    "use .mcap/.blf/.asc/.log or --input-format"
                )
            fmt = "candump"
    if fmt == "mcap":
        from bridge.recording.mcap_io import McapReader

        return _Checked(lambda: McapReader(path), path, "MCAP")
    if fmt == "candump":
        return _Checked(lambda: CandumpReader(path), path, "candump")
    if suffix == ".blf":
        return _Checked(lambda: BlfReader(path), path, "BLF")
    return _Checked(lambda: can.LogReader(path), path, _PYTHON_CAN_SUFFIXES.get(suffix, f"{suffix or 'log'}"))


class _Checked:
    """Iterates a reader; any exception of the reader's own becomes one :class:`LogFormatError`.

    Third-party readers (python-can's BLF and ASC readers, zlib, struct) fail on damaged
    files with whatever their parsing hits (zlib.error, struct.error, BLFParseError,
    ValueError, IndexError, ...): all of them mean the same thing here, so all are caught.
    Our own errors (HilbridgeError: already one clear line) pass unchanged.
    """

    def __init__(self, make: Callable[[], Iterable[can.Message]], path: Path, fmt: str) -> None:
        self.path = path
        self.fmt = fmt
        self.frames = 0
        self._reader = self._guard(make)

    def _guard(self, make: Callable[[], Iterable[can.Message]]) -> Iterable[can.Message]:
        try:
            return make()
        except HilbridgeError:
            raise
        except Exception as exc:  # see the class docstring: any failure of a foreign reader
            raise self._damaged(exc) from exc

    def _damaged(self, exc: BaseException) -> LogFormatError:
        cls = type(exc)
        name = cls.__qualname__ if cls.__module__ == "builtins" else f"{cls.__module__.split('.')[0]}.{cls.__qualname__}"
        why = f"{name}: {exc}" if str(exc) else name
        why = why if len(why) <= 160 else why[:157] + "..."
        size = self.path.stat().st_size if self.path.exists() else 0
        if size == 0:
            return LogFormatError(f"{self.path}: the file is empty (a {self.fmt} log needs at least its header)")
        where = f"after {self.frames} frames" if self.frames else "before the first frame"
        return LogFormatError(f"{self.path}: not a readable {self.fmt} file: damaged {where} ({why}); "
                              f"{'the frames before it were decoded; ' if self.frames else ''}"
                              "is the file complete and of this format (--input-format)?")

    def __iter__(self) -> Iterator[can.Message]:
        self.frames = 0
        it = iter(self._reader)
        try:
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    return
                except HilbridgeError:
                    raise
                except Exception as exc:  # see the class docstring
                    raise self._damaged(exc) from exc
                self.frames += 1
                yield msg
        finally:
            stop = getattr(self._reader, "stop", None)
            if stop is not None:
                with contextlib.suppress(Exception):  # closing a damaged file must not hide why it failed
                    stop()


@dataclass(frozen=True)
class Column:
    """One output column: ``frame.signal`` with its unit."""

    frame: str
    signal: str
    unit: str

    @property
    def name(self) -> str:
        return f"{self.frame}.{self.signal}"


def decode_columns(harness: Harness, selection: Sequence[str] | None = None) -> list[Column]:
    """Signal columns of the decode table (per-sample channel names for stream wires).

    ``selection`` items: a frame name, a signal name (every frame that has it) or
    ``frame.signal``. ValueError naming the item if it matches nothing.
    """
    cols: list[Column] = []
    for x in harness_items(harness):
        if isinstance(x, StreamWire):
            cols += [Column(x.name, ch, x.unit) for ch in x.channels]
        else:
            cols += [Column(x.name, s.name, s.unit) for s in signals_of(x)]
    if not selection:
        return cols
    chosen: set[Column] = set()
    for item in selection:
        hit = [c for c in cols if item in (c.frame, c.signal, c.name)]
        if not hit:
            names = sorted({c.frame for c in cols}) + sorted({c.signal for c in cols})
            raise ValueError(f"--signals {item!r} matches no frame or signal (known: {', '.join(names)})")
        chosen.update(hit)
    return [c for c in cols if c in chosen]


@dataclass
class DecodeStats:
    """Frames decoded, rows written, and frames skipped by reason."""

    frames: int = 0
    rows: int = 0
    skipped: Counter[str] = field(default_factory=Counter)


def decode_rows(
    messages: Iterable[can.Message], harness: Harness, columns: Sequence[Column], *,
    bus_map: dict[str, str] | None = None, strict: bool = False, stats: DecodeStats | None = None,
) -> Iterator[dict[str, Any]]:
    """Rows of engineering values: one per sample for stream frames, one per event frame.

    Row keys: time_s (frame timestamp), bus, frame, sample_index (full, unwrapped from the
    16-bit field; stream frames), sample_time_s (producer time of the sample = index x
    period), and ``frame.signal`` for each selected column of that frame.
    """
    st = stats if stats is not None else DecodeStats()
    decoder = FrameDecoder(harness)
    tracker = StreamIndexTracker()
    bus_names = {b.name for b in harness.buses}
    bus_map = dict(bus_map or {})
    by_frame: dict[str, list[Column]] = {}
    for c in columns:
        by_frame.setdefault(c.frame, []).append(c)
    for msg in messages:
        if msg.is_error_frame or msg.is_remote_frame:
            st.skipped["error frame" if msg.is_error_frame else "remote frame"] += 1
            continue
        ch = None if msg.channel is None else str(msg.channel)
        bus = bus_map.get(ch, ch if ch in bus_names else None) if ch is not None else None
        try:
            f = tracker.decode(decoder, bus, msg.arbitration_id, msg.data)
        except FrameError as exc:
            if strict:
                raise FrameError(f"frame at t = {msg.timestamp} s on channel {ch}: {exc}") from exc
            st.skipped[str(exc).split(";")[0]] += 1
            continue
        st.frames += 1
        cols = by_frame.get(f.name)
        if not cols:
            continue
        for row in _frame_rows(f, float(msg.timestamp), cols):
            st.rows += 1
            yield row


def _frame_rows(f: DecodedFrame, t: float, cols: list[Column]) -> Iterator[dict[str, Any]]:
    base: dict[str, Any] = {"time_s": t, "bus": f.bus, "frame": f.name}
    if f.kind is FrameKind.STREAM and f.samples is not None:
        idx = {ch: j for j, ch in enumerate(f.channels)}
        for k in range(f.samples.shape[0]):
            row = dict(base)
            row["sample_index"] = None if f.first_index is None else f.first_index + k
            row["sample_time_s"] = None if f.sample_times_ns is None else f.sample_times_ns[k] / 1e9
            for c in cols:
                row[c.name] = float(f.samples[k, idx[c.signal]])
            yield row
        return
    row = dict(base, sample_index=None, sample_time_s=None)
    for c in cols:
        row[c.name] = f.values[c.signal]
    yield row


def write_csv(rows: Iterable[dict[str, Any]], columns: Sequence[Column], out: TextIO) -> None:
    names = [*_META_COLUMNS, *(c.name for c in columns)]
    w = csv.DictWriter(out, fieldnames=names, restval="", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def write_jsonl(rows: Iterable[dict[str, Any]], out: TextIO) -> None:
    for r in rows:
        out.write(json.dumps({k: v for k, v in r.items() if v is not None}, separators=(",", ":")) + "\n")


def write_parquet(rows: Iterable[dict[str, Any]], columns: Sequence[Column], path: Path,
                   batch_rows: int = 65536) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise RuntimeError(
            "--format parquet needs pyarrow, which is not installed: pip install pyarrow "
            "(or pip install 'hilbridge[sweep]'), or use --format csv/json"
        ) from None
    fields = [pa.field("time_s", pa.float64()), pa.field("bus", pa.string()), pa.field("frame", pa.string()),
              pa.field("sample_index", pa.int64()), pa.field("sample_time_s", pa.float64())]
    fields += [pa.field(c.name, pa.float64(), metadata={"unit": c.unit}) for c in columns]
    schema = pa.schema(fields)
    with pq.ParquetWriter(path, schema) as writer:
        batch: list[dict[str, Any]] = []
        for r in rows:
            batch.append(r)
            if len(batch) >= batch_rows:
                writer.write_table(pa.Table.from_pylist(batch, schema=schema))
                batch = []
        if batch:
            writer.write_table(pa.Table.from_pylist(batch, schema=schema))
