"""Corrupted log files of every format ``hilbridge decode`` reads, and what decoding them gives.

Used by tests/test_fuzz.py (a few hundred files per format in CI) and
benchmarks/fuzz_decoders.py (thousands). A valid file per format is written from the
synthetic thesis traffic (tests/_traffic.py), then damaged by tests/_fuzz.py; decoding a
damaged file must either read frames or refuse with a HilbridgeError (one clear line on
the command line): anything else is a traceback, counted and kept for the report.
"""

from __future__ import annotations

import random
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
from _fuzz import mutate
from _traffic import thesis_frames

from bridge.recording.logfiles import decode_columns, decode_rows, open_log
from protocols.errors import HilbridgeError
from protocols.wires import thesis_harness

HARNESS = thesis_harness()
COLUMNS = decode_columns(HARNESS)


def _candump_text(msgs: list[can.Message], times: bool) -> str:
    """candump's default layout (``candump vcan0``) or with ``-ta`` times."""
    lines = []
    for m in msgs:
        ident = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
        size = f"[{len(m.data):02d}]" if m.is_fd else f" [{len(m.data)}]"
        stamp = f"({m.timestamp:.6f})  " if times else ""
        lines.append(f"{stamp}  {m.channel}  {ident}  {size}  " + " ".join(f"{b:02X}" for b in m.data))
    return "\n".join(lines) + "\n"


def _write_log(path: Path, msgs: list[can.Message], **kw: object) -> Path:
    with can.Logger(path, **kw) as log:  # type: ignore[arg-type]
        for m in msgs:
            log(m)
    return path


#: format name -> (file suffix, is text, writer(path, frames)).
FORMATS: dict[str, tuple[str, bool, Callable[[Path, list[can.Message]], Path]]] = {
    "mcap": (".mcap", False, _write_log),
    "blf": (".blf", False, _write_log),
    "blf-uncompressed": (".blf", False, lambda p, m: _write_log(p, m, compression_level=0)),
    "asc": (".asc", True, _write_log),
    "candump-L": (".log", True, _write_log),
    "candump": (".log", True, lambda p, m: (p.write_text(_candump_text(m, times=False)), p)[1]),
    "candump-ta": (".log", True, lambda p, m: (p.write_text(_candump_text(m, times=True)), p)[1]),
}


def valid_file(fmt: str, directory: Path, duration_s: float = 0.004) -> Path:
    """A valid log of ``fmt`` holding the thesis traffic of ``duration_s``."""
    suffix, _, write = FORMATS[fmt]
    return write(directory / f"valid-{fmt}{suffix}", thesis_frames(duration_s))


def decode_file(path: Path) -> int:
    """Decode ``path`` completely (every column); the number of rows."""
    return sum(1 for _ in decode_rows(open_log(path), HARNESS, COLUMNS))


@dataclass
class FuzzCounts:
    """What decoding the damaged files of one format gave."""

    files: int = 0
    decoded: int = 0  # read to the end (the damage hit only values, or nothing that matters)
    warned: int = 0  # of those, read with a warning (an MCAP cut short: the frames before the damage)
    refused: int = 0  # one clear HilbridgeError
    tracebacks: int = 0  # anything else: a bug
    slowest_s: float = 0.0
    failures: list[str] = field(default_factory=list)  # the first few tracebacks
    messages: dict[str, int] = field(default_factory=dict)  # refusal texts (file names cut), counted


def fuzz_format(fmt: str, n: int, directory: Path, seed: int = 0, keep: int = 5) -> FuzzCounts:
    """Decode ``n`` damaged copies of a valid ``fmt`` file; count the outcomes."""
    suffix, text, _ = FORMATS[fmt]
    good = valid_file(fmt, directory).read_bytes()
    rng = random.Random(f"{fmt}-{seed}")
    counts = FuzzCounts()
    path = directory / f"fuzz-{fmt}{suffix}"
    for i in range(n):
        path.write_bytes(mutate(good, rng, text=text))
        counts.files += 1
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                decode_file(path)
            counts.decoded += 1
            counts.warned += bool(caught)
        except HilbridgeError as exc:
            counts.refused += 1
            key = str(exc).replace(str(path), "FILE").split(":")[1][:60] if ":" in str(exc) else str(exc)[:60]
            counts.messages[key] = counts.messages.get(key, 0) + 1
        except Exception:  # the fuzz target: anything but a clear refusal is a bug to report
            counts.tracebacks += 1
            if len(counts.failures) < keep:
                kept = directory / f"failure-{fmt}-{i}{suffix}"
                kept.write_bytes(path.read_bytes())
                counts.failures.append(f"{kept}:\n{traceback.format_exc(limit=6)}")
        counts.slowest_s = max(counts.slowest_s, time.perf_counter() - t0)
    return counts
