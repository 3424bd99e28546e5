"""The run-recording format: metadata names, attachment names, note channel and levels."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bridge.runtime.logstore import StoredLogs
from protocols.errors import HilbridgeError

RUN_FORMAT = "hilbridge.run.v2"
#: Formats this software reads: v1 held each node's logs as one attachment and the frames each
#: node sent inside run.json's statistics; v2 holds both as column blocks (below).
RUN_FORMATS_READ = ("hilbridge.run.v1", RUN_FORMAT)
#: What a run recording's log_time counts from (RunRecorder time_origin, hilbridge run --time-origin):
#: the wall clock when the recording started, or zero (log_time = virtual time, the epoch in a viewer).
TIME_ORIGINS = ("wall", "zero")
SIGNAL_BLOCK_SCHEMA_PREFIX = "hilbridge.signal_block."
NOTE_TOPIC = "/notes"
NOTE_SCHEMA_NAME = "foxglove.Log"  # Foxglove's Log panel shows these
NOTE_SCHEMA: dict[str, Any] = {
    "title": NOTE_SCHEMA_NAME,
    "description": "A note of a node runtime (program step, mode change, fault, input ended), in virtual time",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time: the log time (time origin + virtual time)", "properties": {
            "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "level": {"type": "integer", "description": "2 INFO, 3 WARNING (saturation, timeouts), 4 ERROR (faults)"},
        "message": {"type": "string"},
        "name": {"type": "string", "description": "node"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
        "t_s": {"type": "number", "description": "virtual time of the note, s"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
#: Words that make a note a warning or an error in the Log panel (display only).
_WARN_WORDS = ("saturat", "timeout", "timed out", "watchdog", "lost", "overrun")
_ERROR_WORDS = ("fault", "abort", "error")


def note_level(text: str) -> int:
    """foxglove.Log level of a runtime note: 4 ERROR, 3 WARNING, 2 INFO (by its words)."""
    low = text.lower()
    if any(w in low for w in _ERROR_WORDS):
        return 4
    if any(w in low for w in _WARN_WORDS):
        return 3
    return 2


LOGS_PREFIX = "logs/"
#: v1: ``logs/<node>.npz.zst``, the node's logs as one zstd-compressed ``.npz``.
LOGS_SUFFIX = ".npz.zst"
#: v2: ``<prefix><node>/index.json`` (each column's dtype, shape and rows per block) and
#: ``<prefix><node>/<column>/<k>.npy.zst`` (block k of the column, a zstd-compressed ``.npy``),
#: prefix :data:`LOGS_PREFIX` for the device's logs and :data:`TRAFFIC_PREFIX` for the frames the
#: node sent (bridge.runtime.traffic).
TRAFFIC_PREFIX = "traffic/"
BLOCK_INDEX = "index.json"
BLOCK_SUFFIX = ".npy.zst"
LOG_BLOCKS_FORMAT = "hilbridge.log_blocks.v1"


def log_source(logs: Mapping[str, Any]) -> str | dict[str, Any]:
    """What the recording writer is sent for a node's logs: the directory of logs on disk
    (a :class:`~bridge.runtime.logstore.StoredLogs`, read there block by block), else the arrays."""
    return str(logs.directory) if isinstance(logs, StoredLogs) else dict(logs)


class RecordingError(HilbridgeError, ValueError):
    """A recording that cannot be used for what was asked (names the file and what is missing)."""


class LogFormatError(HilbridgeError, ValueError):
    """A CAN log file (candump, BLF, ASC, MCAP, …) that cannot be read: the message names the
    file, its format, where it breaks and what to do."""
