"""Reading a run recording back: its attachments, logs, statistics and summary."""

from __future__ import annotations

import io
import json
import os
import tomllib
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zstandard

from bridge.recording.format import LOGS_PREFIX, LOGS_SUFFIX, RUN_FORMAT, RecordingError
from bridge.recording.mcap_io import (
    MCAP_MAGIC,
    McapFormatError,
    McapTruncatedWarning,
    scan_mcap,
)
from bridge.rig.config import Rig, flatten, make_rig
from bridge.rig.specs import RigSpec
from bridge.runtime.results import RunOutput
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


def read_attachments(path: str | os.PathLike[str]) -> tuple[dict[str, bytes], dict[str, dict[str, str]], bool, str]:
    """(attachments by name, metadata by name, complete?, problem) of an MCAP file.

    Reads record by record, checking every chunk's CRC, up to the end or the first
    unreadable record (a cut-off file keeps every attachment written before the cut).
    ``problem`` says what is wrong ("" for a complete, intact file).
    """
    from mcap.records import Attachment, Chunk, Footer, Metadata
    from mcap.stream_reader import StreamReader

    name = os.fspath(path)
    p = Path(path)
    if not p.is_file():
        raise McapFormatError(f"{name}: no such file")
    size = p.stat().st_size
    atts: dict[str, bytes] = {}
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
                    atts[rec.name] = rec.data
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
    if run_meta.get("format") != RUN_FORMAT:
        what = "an MCAP file without run metadata (e.g. a can_logger trace)"
        if "run" in meta:
            what = f"a recording of format {run_meta.get('format')!r}, this software reads {RUN_FORMAT!r}"
        raise RecordingError(f"{p}: not a hilbridge run recording: {what}. For its frames use `hilbridge decode {p}`")
    experiment = run_meta.get("experiment", "")
    if experiment not in specs:
        raise RecordingError(f"{p}: recorded experiment {experiment!r} is not known to this software "
                             f"(known: {', '.join(sorted(specs))})")
    if "rig.toml" not in atts:
        raise RecordingError(f"{p}: the rig configuration (attachment rig.toml) is missing: "
                             f"{problem or 'the file is damaged'}")
    try:
        values = flatten(tomllib.loads(atts["rig.toml"].decode()))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: the attachment rig.toml is not valid TOML ({exc})") from exc
    rig = make_rig(specs[experiment], values=values, experiment=experiment)
    summary = json.loads(atts["summary.json"]) if "summary.json" in atts else None
    # a device played by real hardware (the summary's "external") has no logs to miss
    external = set(summary.get("external", ())) if isinstance(summary, dict) else set()
    nodes = [n for n in rig.spec.devices if n not in external]
    missing: list[str] = []
    logs: dict[str, dict[str, npt.NDArray[Any]]] = {}
    for node in nodes:
        blob = atts.get(f"{LOGS_PREFIX}{node}{LOGS_SUFFIX}")
        if blob is None:
            missing.append(f"logs of {node}")
            continue
        logs[node] = _load_npz(p, node, blob)
    info = None
    if "run.json" in atts:
        info = json.loads(atts["run.json"])
    else:
        missing.append("run statistics (run.json)")
    if summary is None:
        missing.append("summary (summary.json)")
    run = None
    if len(logs) == len(nodes) and info is not None:
        run = RunOutput(Transport(info["transport"]), logs, info["stats"], float(info["wall_time_s"]),
                        float(info["sim_time_s"]), frames={k: int(v) for k, v in info["frames"].items()})
    return Recording(p, experiment, rig, run, summary, meta, sorted(atts), complete, problem, missing)


def _load_npz(path: Path, node: str, blob: bytes) -> dict[str, npt.NDArray[Any]]:
    try:
        raw = zstandard.ZstdDecompressor().decompress(blob)
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zstandard.ZstdError, ValueError, OSError, zipfile.BadZipFile) as exc:
        raise RecordingError(f"{path}: the logs of {node} ({LOGS_PREFIX}{node}{LOGS_SUFFIX}) are damaged ({exc})") from exc
