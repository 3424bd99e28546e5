"""``hilbridge decode``."""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TextIO

import can
from tqdm import tqdm

from bridge.cli.common import config_arg, fail, harness_or_fail
from bridge.recording.logfiles import (
    Column,
    DecodeStats,
    decode_columns,
    decode_rows,
    open_log,
    write_csv,
    write_jsonl,
    write_parquet,
)
from protocols.errors import FrameError
from protocols.wires import Harness


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("decode", help="decode a recording (MCAP, BLF, ASC, candump) to engineering units")
    config_arg(c)
    c.add_argument("file", type=Path, help="recording: .mcap, .blf, .asc, .log / candump -L text, .csv, .trc")
    c.add_argument("--format", choices=["csv", "json", "parquet"], default="csv",
                   help="csv (one row per sample), json (JSON Lines) or parquet (needs pyarrow)")
    c.add_argument("--signals", nargs="+", metavar="NAME",
                   help="only these: a frame (force), a signal (fz) or frame.signal (force.fz)")
    c.add_argument("-o", "--output", type=Path, help="write here (default: standard output; parquet needs -o)")
    c.add_argument("--input-format", choices=["auto", "mcap", "candump", "python-can"], default="auto",
                   help="auto: by suffix, sniffing candump -L text in files with other suffixes")
    c.add_argument("--bus-map", action="append", default=[], metavar="CHANNEL=BUS",
                   help="frames logged on CHANNEL belong to harness bus BUS (default: a channel named like "
                        "a bus is that bus; others are looked up by ID)")
    c.add_argument("--strict", action="store_true", help="stop at the first frame that does not decode")
    c.add_argument("--list-signals", action="store_true", help="list the column names and units, then exit")
    c.add_argument("--quiet", action="store_true", help="no progress (shown on a terminal's stderr otherwise)")
    c.set_defaults(func=cmd_decode)


def cmd_decode(args: argparse.Namespace) -> int:
    try:
        return _decode(args)
    except BrokenPipeError:  # `hilbridge decode x.mcap | head`: the reader went away, not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _decode(args: argparse.Namespace) -> int:
    from bridge.recording.mcap_io import McapTruncatedWarning

    harness = harness_or_fail(args)
    if isinstance(harness, int):
        return harness
    try:
        columns = decode_columns(harness, args.signals)
        bus_map = dict(_split_pair(x, "--bus-map") for x in args.bus_map)
        for b in bus_map.values():
            harness.bus(b)
    except ValueError as exc:
        return fail(str(exc))
    if args.list_signals:
        for c in columns:
            print(f"{c.name}\t{c.unit}")
        return 0
    if args.format == "parquet" and args.output is None:
        return fail("--format parquet needs -o FILE")
    stats = DecodeStats()
    reader_log = _ReaderLog()
    can_log = logging.getLogger("can")
    can_log.addHandler(reader_log)
    propagate, can_log.propagate = can_log.propagate, False  # python-can's readers log damaged lines
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", McapTruncatedWarning)
            code = _decode_to_output(args, harness, columns, bus_map, stats)
    finally:
        can_log.removeHandler(reader_log)
        can_log.propagate = propagate
    for w in caught:
        print(f"hilbridge decode: warning: {w.message}", file=sys.stderr)
    if reader_log.count and code == 0:  # on a refusal its one line says enough
        print(f"hilbridge decode: warning: the {args.file.suffix or 'log'} reader reported {reader_log.count} "
              f"problems in the file (first: {reader_log.first}); the frames it could read were decoded",
              file=sys.stderr)
    return code


class _ReaderLog(logging.Handler):
    """Counts what python-can's log readers log (a damaged ASC line each), keeping the first text."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0
        self.first = ""

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        if not self.first:
            self.first = record.getMessage()[:200]


def _decode_to_output(args: argparse.Namespace, harness: Harness, columns: list[Column],
                      bus_map: dict[str, str], stats: DecodeStats) -> int:
    from bridge.recording.mcap_io import McapFormatError

    try:
        log = iter(_counted(open_log(args.file, args.input_format), args.file.name, args.quiet))
        first = next(log, None)  # a file that cannot be read at all fails here, before any output
        messages = log if first is None else itertools.chain((first,), log)
        rows = decode_rows(messages, harness, columns, bus_map=bus_map, strict=args.strict, stats=stats)
        if args.format == "parquet":
            write_parquet(rows, columns, args.output)
        else:
            out: TextIO = sys.stdout if args.output is None else args.output.open("w", encoding="utf-8", newline="")
            try:
                if args.format == "csv":
                    write_csv(rows, columns, out)
                else:
                    write_jsonl(rows, out)
            finally:
                if out is not sys.stdout:
                    out.close()
    except (McapFormatError, FrameError, FileNotFoundError, RuntimeError, ValueError) as exc:
        return fail(str(exc))
    if stats.skipped:
        detail = "; ".join(f"{n} x {why}" for why, n in stats.skipped.most_common(5))
        print(f"hilbridge decode: skipped {sum(stats.skipped.values())} frames: {detail}", file=sys.stderr)
    print(f"hilbridge decode: {stats.frames} frames -> {stats.rows} rows", file=sys.stderr)
    return 0


#: Frames between two updates of the progress count (keeps its cost out of the decode loop).
_PROGRESS_EVERY = 4096


def _counted(messages: Iterable[can.Message], name: str, quiet: bool) -> Iterator[can.Message]:
    """``messages``, counting them on stderr as they are decoded (only on a terminal, not with ``--quiet``)."""
    bar = tqdm(desc=f"decode {name}", unit=" frames", unit_scale=True, file=sys.stderr, mininterval=0.5,
               disable=True if quiet else None)  # None: only when stderr is a terminal
    n = 0
    try:
        for msg in messages:
            yield msg
            n += 1
            if n % _PROGRESS_EVERY == 0:
                bar.update(_PROGRESS_EVERY)
        bar.update(n % _PROGRESS_EVERY)
    finally:
        bar.close()


def _split_pair(item: str, flag: str) -> tuple[str, str]:
    key, sep, value = item.partition("=")
    if not sep or not key or not value:
        raise ValueError(f"{flag} expects NAME=VALUE, got {item!r}")
    return key, value
