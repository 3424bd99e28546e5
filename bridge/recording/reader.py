"""Reading a run recording back: its attachments, logs, statistics and summary."""

from __future__ import annotations

import io
import json
import os
import tomllib
import warnings
import zipfile
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zstandard

from bridge.recording.format import (
    BLOCK_INDEX,
    BLOCK_SUFFIX,
    LOG_BLOCKS_FORMAT,
    LOGS_PREFIX,
    LOGS_SUFFIX,
    RUN_FORMATS_READ,
    TRAFFIC_PREFIX,
    RecordingError,
)
from bridge.recording.mcap_io import (
    MCAP_MAGIC,
    McapFormatError,
    McapTruncatedWarning,
    scan_mcap,
)
from bridge.rig.config import Rig, flatten, make_rig
from bridge.rig.specs import RigSpec
from bridge.runtime.logstore import ColumnLogs, row_blocks
from bridge.runtime.results import RunOutput
from bridge.runtime.traffic import TRAFFIC_COLUMNS
from bridge.transports.busmap import Transport

# --- reading --------------------------------------------------------------------------------

@dataclass
class Recording:
    """What :func:`load_recording` found in a run recording.

    ``run`` is None if the file holds no node logs (an interrupted run); ``missing`` lists
    what is absent; ``problem`` says why the file is incomplete ("" if it is complete).
    """

    path: Path
    experiment: str
    rig: Rig
    run: RunOutput | None
    summary: dict[str, Any] | None
    metadata: dict[str, dict[str, str]]
    attachments: list[str]
    complete: bool
    problem: str = ""
    missing: list[str] = field(default_factory=list)

    def require_run(self) -> RunOutput:
        """The run's output, or RecordingError naming the file and what is missing."""
        if self.run is None:
            raise RecordingError(f"{self.path}: the recording has no {', '.join(self.missing)} "
                                 f"(status: {self.status}); node logs are written when the run ends")
        return self.run

    @property
    def status(self) -> str:
        return self.metadata.get("result", {}).get("status", "no result record (the recording did not end)")


@dataclass(frozen=True)
class AttachmentRef:
    """Where an attachment's record is in its file: read when needed (:meth:`read`)."""

    path: Path
    start: int
    end: int

    def read(self) -> bytes:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Attachment

        with self.path.open("rb") as f:
            f.seek(self.start + 9)  # opcode (1 byte) and record length (8 bytes)
            body = f.read(self.end - self.start - 9)
        return bytes(Attachment.read(ReadDataStream(io.BytesIO(body))).data)


def _lazy(name: str) -> bool:
    """Log blocks are read when used, not when the file is opened."""
    return name.startswith((LOGS_PREFIX, TRAFFIC_PREFIX)) and name.endswith(BLOCK_SUFFIX)


def read_attachments(path: str | os.PathLike[str]) -> tuple[dict[str, bytes | AttachmentRef],
                                                           dict[str, dict[str, str]], bool, str]:
    """(attachments by name, metadata by name, complete?, problem) of an MCAP file.

    Reads record by record, checking every chunk's CRC, up to the end or the first
    unreadable record (a cut-off file keeps every attachment written before the cut).
    ``problem`` says what is wrong ("" for a complete, intact file). Log blocks come as an
    :class:`AttachmentRef` (read when used: memory does not grow with the recording),
    every other attachment as its bytes.
    """
    from mcap.records import Attachment, Chunk, Footer, Metadata
    from mcap.stream_reader import StreamReader

    name = os.fspath(path)
    p = Path(path)
    if not p.is_file():
        raise McapFormatError(f"{name}: no such file")
    size = p.stat().st_size
    atts: dict[str, bytes | AttachmentRef] = {}
    meta: dict[str, dict[str, str]] = {}
    problems: list[str] = []
    complete = False
    with p.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC:  # let scan_mcap say what the file is
            for _ in scan_mcap(p):
                pass
            raise McapFormatError(f"{name}: not an MCAP file")
        f.seek(0)
        offset = 0
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True, record_size_limit=max(size, 1 << 16)).records:
                if isinstance(rec, Attachment):
                    atts[rec.name] = AttachmentRef(p, offset, f.tell()) if _lazy(rec.name) else rec.data
                elif isinstance(rec, Metadata):
                    meta[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Chunk):
                    bad = _chunk_problem(rec)
                    if bad:
                        problems.append(f"the chunk before byte {f.tell()} is corrupt ({bad}): its frames and "
                                        "signals are lost")
                elif isinstance(rec, Footer):
                    complete = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
                    break
                offset = f.tell()
        except Exception as exc:  # the damaged or missing tail: keep what came before
            problems.append(f"the file is cut off or damaged after byte {offset} of {size} ({type(exc).__name__})")
    if not complete and not problems:
        problems.append("the file has no footer (it did not finish)")
    return atts, meta, complete and not problems, "; ".join(problems)


def _chunk_problem(chunk: Any) -> str:
    """"" if the chunk decompresses to its size and CRC, else what is wrong."""
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            return f"unknown compression {chunk.compression!r}"
    except Exception as exc:  # any decompressor error means the same: the chunk is damaged
        return f"does not decompress: {type(exc).__name__}"
    if len(data) != chunk.uncompressed_size:
        return f"{len(data)} bytes instead of {chunk.uncompressed_size}"
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        return "CRC mismatch"
    return ""


def _truncation_message(path: Path) -> str:
    """McapReader's account of a truncated file (messages recovered, bytes discarded)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", McapTruncatedWarning)
        try:
            for _ in scan_mcap(path):
                pass
        except Exception:  # a damage the scanner does not classify: read_attachments' account stands
            return ""
    texts = [str(w.message) for w in caught if issubclass(w.category, McapTruncatedWarning)]
    return texts[0] if texts else ""


def load_recording(path: str | os.PathLike[str], specs: Mapping[str, RigSpec]) -> Recording:
    """Read a run recording back: rig, node logs (bit-identical), statistics, summary.

    ``specs`` maps each experiment name this software knows to its rig
    (``bridge.experiments.registry.load_recording`` passes the registry's).

    Raises McapFormatError for a file that is not MCAP, RecordingError for an MCAP file
    that is not a run recording or has no rig configuration. A file cut off mid-write
    gives a Recording with ``complete`` False, ``problem`` saying how much was lost and
    ``missing`` what is absent (``run`` is None without logs).
    """
    p = Path(path)
    atts, meta, complete, problem = read_attachments(p)
    if complete and "result" not in meta:
        complete = False
        problem = "the file was closed without a result record"
    if not complete:
        detail = _truncation_message(p)
        problem = detail or problem
    run_meta = meta.get("run", {})
    if run_meta.get("format") not in RUN_FORMATS_READ:
        what = "an MCAP file without run metadata (e.g. a can_logger trace)"
        if "run" in meta:
            what = (f"a recording of format {run_meta.get('format')!r}, this software reads "
                    f"{', '.join(map(repr, RUN_FORMATS_READ))}")
        raise RecordingError(f"{p}: not a hilbridge run recording: {what}. For its frames use `hilbridge decode {p}`")
    experiment = run_meta.get("experiment", "")
    if experiment not in specs:
        raise RecordingError(f"{p}: recorded experiment {experiment!r} is not known to this software "
                             f"(known: {', '.join(sorted(specs))})")
    if "rig.toml" not in atts:
        raise RecordingError(f"{p}: the rig configuration (attachment rig.toml) is missing: "
                             f"{problem or 'the file is damaged'}")
    try:
        values = flatten(tomllib.loads(_bytes(atts["rig.toml"]).decode()))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: the attachment rig.toml is not valid TOML ({exc})") from exc
    rig = make_rig(specs[experiment], values=values, experiment=experiment)
    summary = json.loads(_bytes(atts["summary.json"])) if "summary.json" in atts else None
    # a device played by real hardware (the summary's "external") has no logs to miss
    external = set(summary.get("external", ())) if isinstance(summary, dict) else set()
    nodes = [n for n in rig.spec.devices if n not in external]
    missing: list[str] = []
    logs: dict[str, Mapping[str, Any]] = {}
    traffic: dict[str, Mapping[str, Any]] = {}
    for node in nodes:
        found = _node_logs(p, atts, LOGS_PREFIX, node)
        if found is None:
            missing.append(f"logs of {node}")
            continue
        logs[node] = found
        frames = _node_logs(p, atts, TRAFFIC_PREFIX, node)
        if frames is not None:
            traffic[node] = frames
    info = None
    if "run.json" in atts:
        info = json.loads(_bytes(atts["run.json"]))
    else:
        missing.append("run statistics (run.json)")
    if summary is None:
        missing.append("summary (summary.json)")
    run = None
    if len(logs) == len(nodes) and info is not None:
        for node, stats in info["stats"].items():  # v1: the frames each node sent were in its statistics
            if node not in traffic and "traffic" in stats:
                traffic[node] = _v1_traffic(rig, stats.pop("traffic"))
        run = RunOutput(Transport(info["transport"]), logs, info["stats"], float(info["wall_time_s"]),
                        float(info["sim_time_s"]), frames={k: int(v) for k, v in info["frames"].items()},
                        traffic=traffic)
    return Recording(p, experiment, rig, run, summary, meta, sorted(atts), complete, problem, missing)


def _bytes(att: bytes | AttachmentRef) -> bytes:
    return att.read() if isinstance(att, AttachmentRef) else att


def _node_logs(path: Path, atts: Mapping[str, bytes | AttachmentRef], prefix: str,
               node: str) -> Mapping[str, Any] | None:
    """A node's logs (v2: column blocks read when used; v1: one .npz), or None if absent."""
    index = atts.get(f"{prefix}{node}/{BLOCK_INDEX}")
    if index is not None:
        return RecordedLogs(path, atts, f"{prefix}{node}/", json.loads(_bytes(index)))
    blob = atts.get(f"{prefix}{node}{LOGS_SUFFIX}") if prefix == LOGS_PREFIX else None
    if blob is None:
        return None
    name = f"{prefix}{node}{LOGS_SUFFIX}"
    try:
        raw = zstandard.ZstdDecompressor().decompress(_bytes(blob))
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zstandard.ZstdError, ValueError, OSError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"{path}: the logs of {node} ({name}) are damaged ({exc})") from exc


def _v1_traffic(rig: Rig, rows: list[list[Any]]) -> dict[str, npt.NDArray[Any]]:
    """A v1 recording's per-node traffic list (bus, window, dlc, fd, ext, count) as the traffic table."""
    bus_index = {b.name: i for i, b in enumerate(rig.harness.buses)}
    table = np.array([[bus_index[r[0]], *r[1:]] for r in rows], dtype=np.float64).reshape(-1, len(TRAFFIC_COLUMNS))
    return {k: table[:, i].copy() for i, k in enumerate(TRAFFIC_COLUMNS)}


class RecordedColumn:
    """One logged column of a recording: its blocks read (and decompressed) when its rows are.

    The interface of :class:`bridge.runtime.logstore.StoredColumn`; the last block read is kept.
    """

    def __init__(self, path: Path, refs: list[bytes | AttachmentRef], dtype: str, shape: list[int],
                 rows: list[int], name: str) -> None:
        self.path = path
        self.name = name
        self._refs = refs
        self.dtype: np.dtype[Any] = np.dtype(dtype)
        self.shape: tuple[int, ...] = tuple(shape)
        self._starts = np.concatenate(([0], np.cumsum(rows, dtype=np.int64)))
        self._cached: tuple[int, npt.NDArray[Any]] | None = None

    def __len__(self) -> int:
        return self.shape[0] if self.shape else 1

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def _block(self, k: int) -> npt.NDArray[Any]:
        if self._cached is not None and self._cached[0] == k:
            return self._cached[1]
        try:
            raw = zstandard.ZstdDecompressor().decompress(_bytes(self._refs[k]))
            a = np.load(io.BytesIO(raw), allow_pickle=False)
        except (zstandard.ZstdError, ValueError, OSError) as exc:
            raise RecordingError(f"{self.path}: block {k} of the log {self.name} is damaged ({exc})") from exc
        self._cached = (k, a)
        return a

    def read(self, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
        if not self.shape:
            return self._block(0)
        start, stop, _ = slice(start, stop).indices(self.shape[0])
        if stop <= start:
            return np.zeros((0, *self.shape[1:]), dtype=self.dtype)
        k0 = int(np.searchsorted(self._starts, start, side="right")) - 1
        k1 = int(np.searchsorted(self._starts, stop, side="left"))
        parts = [self._block(k)[max(start - int(self._starts[k]), 0):stop - int(self._starts[k])] for k in range(k0, k1)]
        return parts[0].copy() if len(parts) == 1 else np.concatenate(parts)

    def blocks(self, rows: int | None = None) -> Iterator[tuple[int, npt.NDArray[Any]]]:
        if not self.shape:
            yield 0, self.read()
            return
        if rows is None:  # the recorded blocks themselves
            for k in range(len(self._refs)):
                yield int(self._starts[k]), self._block(k)
            return
        for a, b in row_blocks(self, 0, None, rows):
            yield a, self.read(a, b)

    def __array__(self, dtype: npt.DTypeLike | None = None, copy: bool | None = None) -> npt.NDArray[Any]:
        a = self.read()
        return a if dtype is None else a.astype(dtype, copy=False)


class RecordedLogs(ColumnLogs):
    """A node's logs in a v2 recording, as :class:`bridge.runtime.logstore.StoredLogs` reads a
    directory: ``logs[key]`` reads the whole column, ``logs.column(key)`` reads by range."""

    def __init__(self, path: Path, atts: Mapping[str, bytes | AttachmentRef], prefix: str,
                 index: Mapping[str, Any]) -> None:
        if index.get("format") != LOG_BLOCKS_FORMAT:
            raise RecordingError(f"{path}: {prefix}{BLOCK_INDEX} has format {index.get('format')!r}, this "
                                 f"software reads {LOG_BLOCKS_FORMAT!r}")
        self._columns: dict[str, RecordedColumn] = {}
        for key, c in index["columns"].items():
            names = [f"{prefix}{key}/{k}{BLOCK_SUFFIX}" for k in range(len(c["blocks"]) or (0 if c["shape"] else 1))]
            lost = [n for n in names if n not in atts]
            if lost:
                raise RecordingError(f"{path}: the log blocks {', '.join(lost[:3])} are missing (the file is damaged)")
            self._columns[key] = RecordedColumn(path, [atts[n] for n in names], c["dtype"], c["shape"], c["blocks"],
                                                f"{prefix}{key}")

    def column(self, key: str) -> RecordedColumn:
        return self._columns[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def __len__(self) -> int:
        return len(self._columns)
