"""MCAP recordings: a python-can writer/reader pair and the run recorder's API.

File layout
-----------
* Raw frames: one channel per CAN channel, topic ``/can/<channel>`` (``/can`` for frames
  without a channel), message encoding ``json``, schema ``hilbridge.CanFrame``
  (``jsonschema`` encoding, :data:`CAN_FRAME_SCHEMA`, stored in the file). One MCAP message
  per frame; ``log_time`` = ``publish_time`` = the frame's timestamp in integer ns
  (clamped at 0), ``sequence`` = frame number on that channel. The JSON object holds
  every :class:`can.Message` field, so reading back is lossless::

      {"timestamp": 12.000125, "arbitration_id": 512, "is_extended_id": false,
       "is_remote_frame": false, "is_error_frame": false, "is_fd": true,
       "bitrate_switch": true, "error_state_indicator": false, "dlc": 64,
       "data": "<base64>", "channel": "sensor", "is_rx": true}

  ``timestamp`` is the float itself (JSON's shortest round-trip repr), ``data`` base64 as
  Foxglove expects for bytes in JSON (``"contentEncoding": "base64"``).
* Decoded signals (:meth:`McapRecorder.write_decoded`): ``/signals/<wire>``, one message per
  sample, fields ``t_s`` (producer time of the sample, from its index), ``index`` and one
  number per channel in engineering units; ``/events/<frame>`` one message per event frame.
  Their JSON schemas carry the units. Any other channel can be added with
  :meth:`McapRecorder.add_channel`.
* Metadata records (``hilbridge``: software version, frame schema; plus whatever the caller
  passes: rig config, seed, …) and, when a harness is given, the DBC as an attachment.

Durability
----------
The writer cuts a chunk (zstd-compressed) and flushes the file every ``chunk_bytes`` of
frames or every ``chunk_span_s`` of recorded time, whichever comes first, so a process
that dies loses at most the chunk in progress. The reader reads such a file up to the last
complete chunk and warns (:class:`McapTruncatedWarning`) how many messages it recovered
and how many bytes it discarded. A file that is not MCAP at all raises
:class:`McapFormatError` naming the file and what it looks like instead.

Signals: ``stop()`` is idempotent and the classes are context managers; wrap a recording
in :func:`terminate_as_interrupt` so SIGTERM unwinds the ``with`` block like Ctrl-C and the
file gets its summary and footer.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import os
import signal
import struct
import threading
import warnings
import zlib
from collections.abc import Generator, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

import can
from can.io.generic import MessageReader, SizedMessageWriter
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from bridge.provenance import __version__
from protocols.decode import DecodedFrame, FrameKind
from protocols.errors import HilbridgeError
from protocols.wires import Harness

try:  # zstd-compressed chunks fail with zstandard's own error type
    from zstandard import ZstdError as _ZstdError

    _ZSTD_ERRORS: tuple[type[BaseException], ...] = (_ZstdError,)
except ImportError:  # pragma: no cover - zstandard is a dependency
    _ZSTD_ERRORS = ()

MCAP_MAGIC = b"\x89MCAP0\r\n"
FRAME_SCHEMA_NAME = "hilbridge.CanFrame"
RAW_TOPIC_PREFIX = "/can"
SIGNAL_TOPIC_PREFIX = "/signals/"
EVENT_TOPIC_PREFIX = "/events/"
PROFILE = ""  # no MCAP profile: plain JSON channels
LIBRARY = f"hilbridge {__version__}"

#: JSON schema of a raw frame message (stored in every file).
CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": FRAME_SCHEMA_NAME,
    "description": "One CAN / CAN FD frame, every python-can Message field",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "receive time in s (python-can Message.timestamp)"},
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended_id": {"type": "boolean"},
        "is_remote_frame": {"type": "boolean"},
        "is_error_frame": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "description": "python-can dlc (data length in bytes)"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "channel": {"type": ["string", "integer", "null"]},
        "is_rx": {"type": "boolean"},
    },
    "required": ["timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                 "is_fd", "bitrate_switch", "error_state_indicator", "dlc", "data", "channel", "is_rx"],
}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_DUMPS = json.JSONEncoder(separators=(",", ":")).encode


class McapFormatError(HilbridgeError, ValueError):
    """A file that is not a readable MCAP recording (names the file and the problem)."""


class McapTruncatedWarning(UserWarning):
    """A recording that ends early (cut off mid-write) or is corrupt after some point."""


# --- frame <-> JSON -------------------------------------------------------------------------

def frame_to_json(msg: can.Message) -> bytes:
    """The JSON message of one frame (see the module docstring)."""
    return _DUMPS({
        "timestamp": msg.timestamp, "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id, "is_remote_frame": msg.is_remote_frame,
        "is_error_frame": msg.is_error_frame, "is_fd": msg.is_fd, "bitrate_switch": msg.bitrate_switch,
        "error_state_indicator": msg.error_state_indicator, "dlc": msg.dlc,
        "data": base64.b64encode(bytes(msg.data)).decode("ascii"), "channel": msg.channel, "is_rx": msg.is_rx,
    }).encode("utf-8")


def frame_from_json(payload: bytes | str) -> can.Message:
    """Inverse of :func:`frame_to_json`."""
    d = json.loads(payload)
    return can.Message(
        timestamp=d["timestamp"], arbitration_id=d["arbitration_id"], is_extended_id=d["is_extended_id"],
        is_remote_frame=d["is_remote_frame"], is_error_frame=d["is_error_frame"], channel=d["channel"],
        dlc=d["dlc"], data=base64.b64decode(d["data"]), is_fd=d["is_fd"], is_rx=d["is_rx"],
        bitrate_switch=d["bitrate_switch"], error_state_indicator=d["error_state_indicator"],
    )


def topic_for_channel(channel: object) -> str:
    return RAW_TOPIC_PREFIX if channel is None else f"{RAW_TOPIC_PREFIX}/{channel}"


def _time_ns(t_s: float) -> int:
    try:
        return max(0, round(t_s * 1e9))
    except (ValueError, OverflowError):  # NaN / inf timestamps: keep them in the JSON only
        return 0


# --- signal handling ------------------------------------------------------------------------

@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises KeyboardInterrupt, as SIGINT does.

    So ``with terminate_as_interrupt(), McapRecorder(path) as rec: …`` finishes the file
    (summary, footer) when the process is asked to stop either way. Only the main thread
    can install signal handlers; elsewhere this is a no-op. The previous handler is
    restored on exit. (SIGKILL cannot be caught: then the reader recovers the complete
    chunks.)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if _WRITE_GUARD["depth"]:
            # inside a record write: finish it first, then stop (see _atomic)
            _WRITE_GUARD["pending"] = signum
            return
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


#: Writes in progress and a stop signal that arrived during one (main thread only).
_WRITE_GUARD: dict[str, int] = {"depth": 0, "pending": 0}


def _atomic(fn: Any) -> Any:
    """A record is written whole: a stop signal arriving meanwhile takes effect after it."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        _WRITE_GUARD["depth"] += 1
        try:
            return fn(*args, **kwargs)
        finally:
            _WRITE_GUARD["depth"] -= 1
            if not _WRITE_GUARD["depth"] and _WRITE_GUARD["pending"]:
                signum, _WRITE_GUARD["pending"] = _WRITE_GUARD["pending"], 0
                raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    return wrapper


# --- writing --------------------------------------------------------------------------------

class McapRecorder:
    """Writes an MCAP recording: raw frames, extra JSON channels, metadata, attachments.

    Parameters
    ----------
    path : file name, or a binary file object opened for writing (not closed by stop())
    metadata : MCAP metadata records to write first, ``{name: {key: value}}`` (all strings)
    harness : if given, the DBC is attached and :meth:`write_decoded` knows the units
    chunk_bytes : cut a chunk (and flush the file) after this many bytes of messages
    chunk_span_s : … or once a chunk spans this much recorded time (s), whichever is first
    compression : "zstd" (default), "lz4" or "none"

    Use as a context manager, or call :meth:`stop` (idempotent) to finish the file.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | IO[bytes],
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        harness: Harness | None = None,
        chunk_bytes: int = 256 * 1024,
        chunk_span_s: float = 1.0,
        compression: str = "zstd",
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSION)}, got {compression!r}")
        if chunk_bytes <= 0 or not chunk_span_s > 0:
            raise ValueError(f"chunk_bytes and chunk_span_s must be > 0, got {chunk_bytes}, {chunk_span_s}")
        if isinstance(path, (str, os.PathLike)):
            self.name = os.fspath(path)
            self._file: IO[bytes] = Path(path).open("wb")  # noqa: SIM115 - closed in stop()
            self._owns_file = True
        else:
            self.name = str(getattr(path, "name", "<stream>"))
            self._file = path
            self._owns_file = False
        self._writer = Writer(self._file, chunk_size=2**62, compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._chunk_bytes = chunk_bytes
        self._chunk_span_ns = round(chunk_span_s * 1e9)
        self._pending_bytes = 0
        self._chunk_start_ns: int | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._stopped = False
        self.harness = harness
        self.frames_written = 0
        self.frames_flushed = 0  # frames in chunks already on disk (what a crash cannot lose)
        self.messages_written = 0
        self.chunks_flushed = 0
        self._frame_schema = self._schema(FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA)
        info = {"software": LIBRARY, "frame_schema": FRAME_SCHEMA_NAME, "frame_encoding": "json"}
        self._writer.add_metadata("hilbridge", info)
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)
        if harness is not None:
            from protocols.dbc import generate_dbc

            self.add_attachment("hilbridge.dbc", generate_dbc(harness).encode("ascii"), "text/plain")

    # -- channels --------------------------------------------------------------------------
    def _schema(self, name: str, schema: Mapping[str, Any]) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, "jsonschema", _DUMPS(schema).encode())
        return self._schemas[name]

    @_atomic
    def add_channel(
        self, topic: str, schema_name: str, json_schema: Mapping[str, Any], *,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a JSON channel (idempotent per topic); returns its channel id."""
        self._check_open()
        if topic in self._channels:
            return self._channels[topic]
        sid = self._schema(schema_name, json_schema)
        cid = self._writer.register_channel(topic, "json", sid, dict(metadata or {}))
        self._channels[topic] = cid
        return cid

    def _check_open(self) -> None:
        if self._stopped:
            raise ValueError(f"{self.name}: the recording is already stopped")

    # -- messages --------------------------------------------------------------------------
    def _add(self, cid: int, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        seq = self._sequence.get(cid, 0)
        self._sequence[cid] = seq + 1
        self._writer.add_message(cid, log_time_ns, payload, publish_time_ns, seq)
        self.messages_written += 1
        self._pending_bytes += len(payload) + 31  # + MCAP message record overhead
        if self._chunk_start_ns is None:
            self._chunk_start_ns = log_time_ns
        if (self._pending_bytes >= self._chunk_bytes
                or abs(log_time_ns - self._chunk_start_ns) >= self._chunk_span_ns):
            self.flush()

    @_atomic
    def write_frame(self, msg: can.Message) -> None:
        """Record one raw frame on ``/can/<msg.channel>``."""
        self._check_open()
        topic = topic_for_channel(msg.channel)
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", self._frame_schema, {"channel": str(msg.channel)})
            self._channels[topic] = cid
        t = _time_ns(msg.timestamp)
        self._add(cid, frame_to_json(msg), t, t)
        self.frames_written += 1

    @_atomic
    def write(self, topic: str, payload: Mapping[str, Any], log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Record ``payload`` as JSON on a channel registered with :meth:`add_channel`."""
        self._check_open()
        cid = self._channels.get(topic)
        if cid is None:
            raise KeyError(f"{self.name}: no channel {topic!r}; register it with add_channel() first")
        if log_time_ns < 0:
            raise ValueError(f"{self.name}: log_time_ns must be >= 0, got {log_time_ns}")
        self._add(cid, _DUMPS(payload).encode(), log_time_ns,
                  log_time_ns if publish_time_ns is None else publish_time_ns)

    @_atomic
    def write_decoded(self, frame: DecodedFrame, log_time_ns: int) -> None:
        """Record a decoded frame: per-sample messages on ``/signals/<wire>``, or one on ``/events/<frame>``.

        Sample ``k`` of a stream frame is logged at ``log_time_ns − (n − 1 − k)·period``
        (the frame leaves after its last sample), with ``t_s`` = the sample's producer
        time when the frame's full index is known.
        """
        if frame.kind is FrameKind.STREAM and frame.samples is not None:
            topic = SIGNAL_TOPIC_PREFIX + frame.name
            unit = next((u for k, u in frame.units.items() if k != "index"), "")
            props: dict[str, Any] = {
                "t_s": {"type": ["number", "null"], "description": "producer time of the sample, s"},
                "index": {"type": ["integer", "null"], "description": "full sample index"},
            }
            props.update({c: {"type": "number", "description": unit} for c in frame.channels})
            self.add_channel(topic, f"hilbridge.signals.{frame.name}",
                             {"title": frame.name, "type": "object", "properties": props},
                             metadata={"unit": unit, "bus": frame.bus})
            n = frame.samples.shape[0]
            period_ns = (self.harness.wire(frame.name).period_ns if self.harness is not None else 0)
            cid = self._channels[topic]
            keys = [json.dumps(c) for c in frame.channels]
            times, first = frame.sample_times_ns, frame.first_index
            # JSON by hand (one message per sample is the hot path): repr() of a finite float is valid JSON
            for k, row in enumerate(frame.samples.tolist()):
                t_s = "null" if times is None else repr(times[k] / 1e9)
                index = "null" if first is None else str(first + k)
                values = ",".join(f"{key}:{v!r}" for key, v in zip(keys, row, strict=True))
                t_ns = max(0, log_time_ns - (n - 1 - k) * period_ns)
                self._add(cid, f'{{"t_s":{t_s},"index":{index},{values}}}'.encode(), t_ns, t_ns)
            return
        topic = EVENT_TOPIC_PREFIX + frame.name
        props = {k: {"type": "number", "description": u} for k, u in frame.units.items()}
        props.update({f"{k}_label": {"type": "string"} for k in frame.labels})
        self.add_channel(topic, f"hilbridge.events.{frame.name}",
                         {"title": frame.name, "type": "object", "properties": props}, metadata={"bus": frame.bus})
        row = dict(frame.values)
        row.update({f"{k}_label": v for k, v in frame.labels.items()})
        self.write(topic, row, log_time_ns)

    @_atomic
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """An MCAP metadata record (string keys and values; other values are str()-ed)."""
        self._check_open()
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    @_atomic
    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0) -> None:
        """An MCAP attachment (e.g. the rig TOML, the DBC)."""
        self._check_open()
        self._writer.add_attachment(0, log_time_ns, name, media_type, data)

    # -- lifecycle -------------------------------------------------------------------------
    def flush(self) -> None:
        """Cut the chunk in progress and flush it to the file (not fsync)."""
        if self._stopped:
            return
        if self._pending_bytes:
            self.chunks_flushed += 1
        self._writer.flush()
        self.frames_flushed = self.frames_written
        self._pending_bytes = 0
        self._chunk_start_ns = None

    def file_size(self) -> int:
        """Bytes written to the file so far (not counting the chunk in progress)."""
        return self._file.tell()

    def stop(self) -> None:
        """Finish the file (last chunk, summary, footer) and close it. Safe to call twice."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self._writer.finish()
            self._file.flush()
        finally:
            if self._owns_file:
                self._file.close()

    close = stop

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class McapWriter(SizedMessageWriter):
    """python-can writer for ``.mcap`` (``can.Logger("x.mcap")``, ``can_logger -f x.mcap``).

    Registered under the ``can.io.message_writer`` entry point. Extra keyword arguments
    python-can's tools pass on (bus options) are ignored; ``append=True`` is refused, an
    MCAP file cannot be appended to.
    """

    def __init__(self, file: str | os.PathLike[str] | IO[bytes], append: bool = False, **kwargs: Any) -> None:
        if append:
            raise ValueError(f"{file}: an MCAP file cannot be appended to; write a new file")
        opts = {k: kwargs[k] for k in ("metadata", "harness", "chunk_bytes", "chunk_span_s", "compression")
                if k in kwargs}
        self.recorder = McapRecorder(file, **opts)

    def on_message_received(self, msg: can.Message) -> None:
        self.recorder.write_frame(msg)

    def file_size(self) -> int:
        return self.recorder.file_size()

    def stop(self) -> None:
        self.recorder.stop()


# --- reading --------------------------------------------------------------------------------

@dataclass(frozen=True)
class McapItem:
    """One message of any channel: its topic, schema name, times and decoded JSON payload."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: Any


@dataclass
class ScanReport:
    """What a read found: complete or not, and how much was recovered."""

    complete: bool = False  # footer and closing magic read
    data_complete: bool = False  # the data section ended properly (DataEnd read)
    messages: int = 0
    frames: int = 0
    bytes_total: int = 0
    bytes_good: int = 0
    problem: str = ""
    topics: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def bytes_discarded(self) -> int:
        return self.bytes_total - self.bytes_good


_FOREIGN = (
    (b"\x89PNG", "a PNG image"), (b"LOGG", "a Vector BLF log (read it with can.LogReader as .blf)"),
    (b"\x1f\x8b", "a gzip file"), (b"PK\x03\x04", "a zip archive"), (b"\x7fELF", "an executable"),
    (b"#!", "a script"), (b"date ", "a Vector ASC log (.asc)"), (b"(", "a candump -L log (.log)"),
    (b"SQLite format", "an SQLite database"),
)


def _describe_foreign(head: bytes) -> str:
    for magic, what in _FOREIGN:
        if head.startswith(magic):
            return f"it looks like {what}"
    if head and all(32 <= b < 127 or b in b"\r\n\t" for b in head):
        return "it is a text file"
    return f"it starts with {head[:8]!r}"


def scan_mcap(path: str | os.PathLike[str] | IO[bytes], report: ScanReport | None = None
              ) -> Generator[McapItem, None, ScanReport]:
    """Every message of an MCAP file in file order, recovering what a truncated file holds.

    Raises McapFormatError for a file that is not MCAP (empty, foreign, corrupt header).
    For a file that ends early or is corrupt after some point, yields every message up to
    the last complete chunk, then warns (McapTruncatedWarning) with the counts; the
    generator's return value (and ``report``, if given) says what was found.
    """
    rep = report if report is not None else ScanReport()
    if isinstance(path, (str, os.PathLike)):
        name = os.fspath(path)
        try:
            f: IO[bytes] = Path(path).open("rb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise McapFormatError(f"{name}: cannot open: {exc.strerror}") from exc
        owns = True
    else:
        name, f, owns = str(getattr(path, "name", "<stream>")), path, False
    try:
        start = f.tell()
        f.seek(0, os.SEEK_END)
        rep.bytes_total = f.tell() - start
        f.seek(start)
        head = f.read(len(MCAP_MAGIC))
        if not head:
            raise McapFormatError(f"{name}: the file is empty (0 bytes), not an MCAP recording")
        if head != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(head):
                rep.problem = f"cut off inside the MCAP magic ({len(head)} bytes)"
                _warn_truncated(name, rep)
                return rep
            raise McapFormatError(
                f"{name}: not an MCAP file ({_describe_foreign(head)}; an MCAP file starts with {MCAP_MAGIC!r})"
            )
        rep.bytes_good = len(MCAP_MAGIC)
        yield from _scan_records(f, name, rep, start)
    finally:
        if owns:
            f.close()
    if not rep.complete:
        _warn_truncated(name, rep)
    return rep


def _scan_records(f: IO[bytes], name: str, rep: ScanReport, start: int) -> Iterator[McapItem]:
    reader = StreamReader(f, skip_magic=True, emit_chunks=True, record_size_limit=max(rep.bytes_total, 1 << 16))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    seen_header = False
    records = reader.records
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except (McapError, struct.error, UnicodeDecodeError, ValueError, EOFError, MemoryError) as exc:
            rep.problem = _problem(exc, f.tell() - start, rep.bytes_total)
            break
        if not seen_header:
            if not isinstance(record, Header):
                raise McapFormatError(f"{name}: corrupt MCAP file: the first record is not a Header")
            seen_header = True
        inner: list[Any]
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except (CRCValidationError, McapError, struct.error, zlib.error, ValueError, *_ZSTD_ERRORS) as exc:  # type: ignore[misc]
                rep.problem = f"chunk at byte {rep.bytes_good} is corrupt ({exc})"
                break
        else:
            inner = [record]
        for r in inner:
            if isinstance(r, Schema):
                schemas.setdefault(r.id, r)
            elif isinstance(r, Channel):
                channels.setdefault(r.id, r)
                sch = schemas.get(r.schema_id)
                rep.topics.setdefault(r.topic, sch.name if sch else "")
            elif isinstance(r, Metadata):
                rep.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, Message):
                ch = channels.get(r.channel_id)
                if ch is None:
                    raise McapFormatError(f"{name}: corrupt MCAP file: message on unknown channel {r.channel_id}")
                sch = schemas.get(ch.schema_id)
                payload: Any = r.data
                if ch.message_encoding == "json":
                    try:
                        payload = json.loads(r.data)
                    except ValueError as exc:
                        raise McapFormatError(
                            f"{name}: message {r.sequence} on {ch.topic!r} is not valid JSON ({exc})"
                        ) from exc
                rep.messages += 1
                if sch is not None and sch.name == FRAME_SCHEMA_NAME:
                    rep.frames += 1
                yield McapItem(ch.topic, sch.name if sch else "", r.log_time, r.publish_time, r.sequence, payload)
        rep.bytes_good = f.tell() - start
        if isinstance(record, DataEnd):
            rep.data_complete = True  # all data present; a cut after this loses only indexes
        if isinstance(record, Footer):
            tail = f.read(len(MCAP_MAGIC))
            if tail == MCAP_MAGIC:
                rep.bytes_good += len(tail)
                rep.complete = True
            else:
                rep.problem = "the closing MCAP magic after the footer is missing or damaged"
            break
    if not rep.complete and rep.data_complete:
        rep.problem = f"{rep.problem or 'no footer'}; the summary/index section is incomplete, but all data was read"


def _problem(exc: BaseException, offset: int, total: int) -> str:
    if offset >= total:
        return "the file ends in the middle of a record (cut off while writing)"
    return f"unreadable record near byte {offset} ({type(exc).__name__}: {exc})"


def _warn_truncated(name: str, rep: ScanReport) -> None:
    warnings.warn(
        McapTruncatedWarning(
            f"{name}: incomplete MCAP recording: {rep.problem or 'no footer'}; recovered {rep.messages} messages "
            f"({rep.frames} CAN frames) up to the last complete chunk, discarded {rep.bytes_discarded} of "
            f"{rep.bytes_total} bytes"
        ),
        stacklevel=3,
    )


class McapReader(MessageReader):
    """python-can reader for ``.mcap`` (``can.LogReader("x.mcap")``, ``can_player x.mcap``).

    Yields the raw frames (channels with the ``hilbridge.CanFrame`` schema) in file order.
    Registered under the ``can.io.message_reader`` entry point. ``report`` holds what the
    last full iteration found (complete?, counts, topics, metadata).
    """

    def __init__(self, file: str | os.PathLike[str] | IO[bytes], **kwargs: Any) -> None:
        self.file = file
        self.name = os.fspath(file) if isinstance(file, (str, os.PathLike)) else str(getattr(file, "name", "<stream>"))
        self.report = ScanReport()
        if isinstance(file, (str, os.PathLike)) and not Path(file).is_file():
            raise McapFormatError(f"{self.name}: no such file")

    def __iter__(self) -> Generator[can.Message, None, None]:
        self.report = ScanReport()
        for item in scan_mcap(self.file, self.report):
            if item.schema_name == FRAME_SCHEMA_NAME:
                yield _to_message(self.name, item)
        if self.report.topics and FRAME_SCHEMA_NAME not in self.report.topics.values():
            listed = ", ".join(f"{t} ({s or 'no schema'})" for t, s in self.report.topics.items())
            raise McapFormatError(
                f"{self.name}: an MCAP file without CAN frames (no channel with schema {FRAME_SCHEMA_NAME}); "
                f"its channels: {listed}"
            )

    def items(self) -> Generator[McapItem, None, ScanReport]:
        """Every message of every channel (raw frames, signals, events, …)."""
        self.report = ScanReport()
        return (yield from scan_mcap(self.file, self.report))

    def stop(self) -> None:
        pass


def _to_message(name: str, item: McapItem) -> can.Message:
    d = item.payload
    try:
        return can.Message(
            timestamp=d["timestamp"], arbitration_id=d["arbitration_id"], is_extended_id=d["is_extended_id"],
            is_remote_frame=d["is_remote_frame"], is_error_frame=d["is_error_frame"], channel=d["channel"],
            dlc=d["dlc"], data=base64.b64decode(d["data"], validate=True), is_fd=d["is_fd"], is_rx=d["is_rx"],
            bitrate_switch=d["bitrate_switch"], error_state_indicator=d["error_state_indicator"],
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise McapFormatError(
            f"{name}: frame {item.sequence} on {item.topic!r} does not match the {FRAME_SCHEMA_NAME} schema ({exc!r})"
        ) from exc


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """Metadata records of a recording (scans the file; works on truncated files too)."""
    rep = ScanReport()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapTruncatedWarning)
        for _ in scan_mcap(path, rep):
            pass
    return rep.metadata
