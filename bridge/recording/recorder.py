"""Run recordings: ``hilbridge run … --record run.mcap`` (reading them back: reader.py).

A run recording is an MCAP file (written with :class:`bridge.recording.mcap_io.McapRecorder`) that
holds everything needed to look at a run again without rerunning it:

=============================  ======================================================
``/can/<bus>``                 every frame of every bus, raw (schema ``hilbridge.CanFrame``;
                               ``timestamp`` = virtual time the frame left its producer)
``/signals/<wire>``            decoded stream samples in engineering units, batched: one
                               message per wire per ``block_s`` (10 ms) of sample time
                               (schema ``hilbridge.signal_block.<wire>``, below)
``/events/<frame>``            decoded event frames (control, conditions, heartbeats,
                               faults) with enum labels, at their ``time_us`` stamp
``/notes``                     the node runtimes' notes (program steps, mode changes,
                               faults received, inputs ended), schema ``foxglove.Log``
                               (Foxglove's Log panel), at their virtual time
metadata ``run``               experiment, seed, software version, format, time origin
metadata ``rig``               every rig parameter (``key: value`` as text)
metadata ``result``            written at the end: status, frames recorded / sent, unknown
                               and undecodable frames, late messages, summary
attachment ``rig.toml``        :meth:`bridge.rig.config.Rig.to_toml` (typed, exact)
attachments ``logs/<node>/…``  the node's logged arrays, column by column in blocks of
                               ≤ 1 MiB (``<column>/<k>.npy.zst``: an ``.npy`` compressed with
                               zstd; ``index.json``: dtype, shape, rows per block); read back
                               bit-identical, block by block (bridge/recording/format.py)
attachments ``traffic/<node>/…``  the frames the node sent per bus and 10 ms window, the same way
attachment ``run.json``        per-node runtime statistics, transport, wall/sim time
attachment ``summary.json``    the run's summary (what ``hilbridge run`` printed)
attachment ``hilbridge.dbc``   the harness as a DBC (McapRecorder)
=============================  ======================================================

Virtual time stamps (integer ns): a stream frame whose first sample has full index ``n``
and ``k`` samples left its producer with its last sample, at ``(n + k − 1)·T`` (T the
wire's sample period); an event frame at its ``time_us`` field · 1000. The 16-bit index
field is unwrapped per wire against the index expected next (streams start at index 0).
An MCAP ``log_time`` is that virtual time plus the time origin (``time_origin``: the wall
clock when the recording started, by default, or 0); metadata ``run`` has ``time_origin``
and ``time_origin_ns``. Messages are written in log-time order (:class:`_RunMcap` holds them
for ``reorder_s`` of virtual time), the nodes' notes last, in order on their channel.
``live_port``: the same messages go to Foxglove clients as they are written
(:mod:`bridge.recording.live`), with or without a file.

Signal blocks: the frames whose first sample's time falls in ``[j·block, (j+1)·block)`` go
in one message
``{"index": n0, "period_s": T, "t_s": [...], "<channel>": [...], ...}`` (``t_s`` = sample
index · T), ``log_time`` = the first sample's time. Foxglove plots them with a *message
path* x-axis ``/signals/force.t_s[:]`` against ``/signals/force.fz[:]``.

Cost: the hot path (:meth:`RunRecorder.on_frame`) appends the frame's fields to a list;
batches of frames go through a pipe to a recording process (``python -m bridge.recording.recorder``;
a thread on a one-CPU machine) that decodes (numpy, per block) and writes, on another core.
A full pipe blocks the caller (back-pressure, never a silent drop). Only the writer touches
the MCAP file: Ctrl-C in the run cannot interrupt a record half-written, and if the run's
process dies the writer process still closes the file (status ``interrupted``).
"""

from __future__ import annotations

import binascii
import contextlib
import heapq
import io
import json
import os
import pickle
import queue
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
import numpy as np
import orjson
import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.records import Message, MessageIndex

from bridge.provenance import __version__
from bridge.recording.format import (
    BLOCK_INDEX,
    BLOCK_SUFFIX,
    LOG_BLOCKS_FORMAT,
    LOGS_PREFIX,
    NOTE_SCHEMA,
    NOTE_SCHEMA_NAME,
    NOTE_TOPIC,
    RUN_FORMAT,
    SIGNAL_BLOCK_SCHEMA_PREFIX,
    TIME_ORIGINS,
    TRAFFIC_PREFIX,
    RecordingError,
    log_source,
    note_level,
)
from bridge.recording.live import (
    BUS_LOAD_WINDOW_NS,
    DEFLECTION_WIRE,
    FORCE_WIRE,
    PLOT_BUS_LOAD,
    PLOT_DEFLECTION,
    PLOT_FORCE,
    LiveError,
    LiveServer,
    plot_schemas,
)
from bridge.recording.mcap_io import (
    CAN_FRAME_SCHEMA,
    EVENT_TOPIC_PREFIX,
    FRAME_SCHEMA_NAME,
    McapRecorder,
)
from bridge.rig.config import Rig
from bridge.runtime.logstore import StoredLogs, column
from bridge.runtime.results import RunOutput, json_text
from protocols.busload import frame_time_s
from protocols.decode import FrameDecoder
from protocols.errors import FrameError
from protocols.frames import StreamCodec
from protocols.wires import EventFrame, Harness, StreamWire

_B = {True: "true", False: "false"}
#: Longest wall time a frame waits in RunRecorder before it goes to a live view's writer.
LIVE_FLUSH_S = 0.1
#: The live view's plot topic of each wire it plots.
_PLOT_OF = {FORCE_WIRE: PLOT_FORCE, DEFLECTION_WIRE: PLOT_DEFLECTION}


# --- writing --------------------------------------------------------------------------------

class _FastChunkBuilder(ChunkBuilder):
    """mcap's ChunkBuilder with the Message record packed in one struct call.

    Byte for byte what :meth:`mcap.records.Message.write` writes (opcode, u64 length,
    u16 channel, u32 sequence, u64 log time, u64 publish time, data; MCAP spec), with the
    same message index; it only skips ~10 Python calls per message, which is most of the
    cost of recording a frame. ``tests/test_recording.py`` checks the bytes against mcap's.
    """

    _HEAD = struct.Struct("<BQHIQQ")

    def add_message(self, message: Message) -> None:
        if self.num_messages == 0 or message.log_time < self.message_start_time:
            self.message_start_time = message.log_time
        if message.log_time > self.message_end_time:
            self.message_end_time = message.log_time
        index = self.message_indices.get(message.channel_id)
        if index is None:
            index = self.message_indices[message.channel_id] = MessageIndex(channel_id=message.channel_id, records=[])
        index.records.append((message.log_time, self.record_writer.count))
        self.num_messages += 1
        data = message.data
        self.record_writer.write(self._HEAD.pack(0x05, 22 + len(data), message.channel_id, message.sequence,
                                                 message.log_time, message.publish_time))
        self.record_writer.write(data)


def _use_fast_chunks(writer: Any) -> bool:
    """Swap the mcap Writer's chunk builder for :class:`_FastChunkBuilder` if its layout is the known one."""
    current = getattr(writer, "_Writer__chunk_builder", None)
    if type(current) is not ChunkBuilder:
        return False  # another mcap version, or chunking off: keep the library's own
    fast = _FastChunkBuilder()
    fast.__dict__.update(vars(current))  # what is buffered so far (schemas, channels, messages) goes on
    writer._Writer__chunk_builder = fast
    return True


class _RunMcap(McapRecorder):
    """McapRecorder plus pre-encoded JSON payloads (the raw-frame hot path), in log-time order.

    Messages come as frames arrive, stamped in virtual time, which is not log-time order: wires
    of different rates interleave (a 10-sample force frame is stamped with its last sample), and
    a signal block is written when its ``block_s`` is complete, stamped with its first sample.
    So every message is held in a heap and written once ``horizon_ns`` of newer virtual time
    has arrived: each channel and the whole file then go forward in log time, which streaming
    readers (``mcap cat``, ``can.LogReader``, Foxglove over a stream) need. A message older than
    the last one written (it came later than the horizon allows) is written at that last time
    and counted in :attr:`late`; its payload keeps its own time. Memory: the messages of one
    horizon. ``log_time`` = ``origin_ns`` + virtual time (0: the epoch; the wall clock at the
    start: a viewer shows the run when it happened).
    """

    def __init__(self, *args: Any, origin_ns: int, horizon_ns: int, live: LiveServer | None = None,
                 **kwargs: Any) -> None:
        self.live = live  # every message written goes to its clients too (before super(): add_channel)
        self._topic_of: dict[int, str] = {}
        super().__init__(*args, **kwargs)
        self.fast_chunks = _use_fast_chunks(self._writer)
        self.origin_ns = origin_ns
        self.horizon_ns = horizon_ns
        self.late = 0  # messages written at a later time than their own (see the class doc)
        self.max_lateness_ns = 0  # the most a message arrived behind the newest one
        # heap of (virtual ns, arrival, MCAP channel id or a live-only topic, payload)
        self._held: list[tuple[int, int, int | str, bytes]] = []
        self._arrivals = 0
        self._newest_ns = 0
        self._written_ns = 0

    def write_payload(self, cid: int, payload: bytes, log_time_ns: int) -> None:
        self._add(cid, payload, log_time_ns, log_time_ns)

    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any], *,
                    metadata: Mapping[str, str] | None = None) -> int:
        cid = super().add_channel(topic, schema_name, json_schema, metadata=metadata)
        self._topic_of[cid] = topic
        if self.live is not None:
            self.live.add_channel(topic, schema_name, json_schema, metadata)
        return cid

    def publish_live(self, topic: str, payload: bytes, t_ns: int) -> None:
        """A live-only message (a plot topic), in log-time order with the others."""
        self._hold(t_ns, topic, payload)

    def _add(self, cid: int, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Hold a message stamped ``log_time_ns`` (virtual); write what is now ``horizon_ns`` old."""
        self._hold(log_time_ns, cid, payload)

    def _hold(self, log_time_ns: int, key: int | str, payload: bytes) -> None:
        if log_time_ns > self._newest_ns:
            self._newest_ns = log_time_ns
        elif self._newest_ns - log_time_ns > self.max_lateness_ns:
            self.max_lateness_ns = self._newest_ns - log_time_ns
        heapq.heappush(self._held, (log_time_ns, self._arrivals, key, payload))
        self._arrivals += 1
        due = self._newest_ns - self.horizon_ns
        held = self._held
        while held and held[0][0] <= due:
            self._write_held(*heapq.heappop(held))

    def _write_held(self, t_ns: int, _arrival: int, key: int | str, payload: bytes) -> None:
        if t_ns < self._written_ns:
            self.late += 1
            t_ns = self._written_ns
        self._written_ns = t_ns
        t = self.origin_ns + t_ns
        if isinstance(key, str):  # live only
            assert self.live is not None  # internal: publish_live is called only with a live view
            self.live.publish(key, payload, t)
            return
        super()._add(key, payload, t, t)
        if self.live is not None:
            self.live.publish(self._topic_of[key], payload, t)

    def drain(self) -> None:
        """Write every message still held, in order (at the end of the run)."""
        while self._held:
            self._write_held(*heapq.heappop(self._held))

    def write_known_at_end(self, topic: str, payload: Mapping[str, Any], t_ns: int) -> None:
        """A message only known when the run has ended (the nodes' notes), at its own virtual time:
        its channel stays in order, but it lies before the file's last messages."""
        cid = self.channel_id(topic)
        assert cid is not None  # internal: registered by the caller
        t = self.origin_ns + t_ns
        data = orjson.dumps(payload)
        super()._add(cid, data, t, t)
        if self.live is not None:
            self.live.publish(topic, data, t)

    def stop(self) -> None:
        if not self._stopped:
            self.drain()
        try:
            super().stop()
        finally:
            if self.live is not None:
                self.live.stop()

    def channel_id(self, topic: str) -> int | None:
        return self._channels.get(topic)


@dataclass
class _Stream:
    """Decoding state of one stream wire in the recorder."""

    wire: StreamWire
    codec: StreamCodec
    block_ns: int
    expected: int = 0  # full index of the sample expected next
    block: int = -1  # block number of the pending frames
    cid: int = -1  # its /signals channel
    firsts: list[int] = field(default_factory=list)
    datas: list[bytes] = field(default_factory=list)

    def __post_init__(self) -> None:
        w = self.wire
        self.spf = w.samples_per_frame
        self.period_ns = w.period_ns
        self.period_s = w.period_ns / 1e9
        self.dlc = self.codec.dlc
        self.keys = list(w.channels)
        # a frame: 2-byte index, spf x channels counts, padding to the DLC
        self.frame_dtype = np.dtype({"names": ["c"], "formats": [(np.dtype(w.dtype), (self.spf, len(w.channels)))],
                                     "offsets": [2], "itemsize": self.dlc})


def _write_log_blocks(mcap: McapRecorder, prefix: str, logs: Mapping[str, Any], where: str) -> None:
    """A node's logs as column blocks (format.py: ``<prefix><column>/<k>.npy.zst`` and
    ``<prefix>index.json``), each column read in blocks of about
    :data:`bridge.runtime.logstore.BLOCK_BYTES`: bounded memory for a run of any length."""
    cctx = zstandard.ZstdCompressor(level=3, write_checksum=True)  # a damaged block is an error, not garbage
    columns: dict[str, Any] = {}
    for key in logs:
        col = column(logs, key)
        if col.dtype.hasobject:
            raise RecordingError(f"{where}: log {key!r} has dtype object, which cannot be recorded exactly")
        rows = []
        for k, (_, block) in enumerate(col.blocks()):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(block), allow_pickle=False)
            mcap.add_attachment(f"{prefix}{key}/{k}{BLOCK_SUFFIX}", cctx.compress(buf.getvalue()), "application/zstd")
            rows.append(len(block) if block.ndim else 0)
        columns[key] = {"dtype": col.dtype.str, "shape": list(col.shape), "blocks": rows}
    index = {"format": LOG_BLOCKS_FORMAT, "columns": columns}
    mcap.add_attachment(f"{prefix}{BLOCK_INDEX}", json.dumps(index).encode(), "application/json")


class RunRecorder:
    """Records one run of ``rig`` to an MCAP file (module docstring: the layout).

    Parameters
    ----------
    path : output file (``.mcap``), or None for a live view alone (``live_port``)
    rig : the run's rig (parameters, harness); or give ``harness`` alone (``hilbridge monitor``:
        no rig metadata, no rig.toml)
    experiment : experiment name (``hilbridge run`` argument)
    block_s : decoded-signal block length in s of sample time (one message per wire per block)
    batch_frames : frames sent to the writer process at a time
    chunk_bytes, chunk_span_s, compression : passed to :class:`McapRecorder`
    timeout_s : longest wait for the writer to finish the file
    time_origin : what ``log_time`` counts from: "wall" (default: the wall clock when the
        recording starts, so a viewer shows the run when it happened) or "zero" (virtual time
        itself: the epoch, 1970-01-01). Either way every payload keeps the virtual time and
        metadata ``run`` has ``time_origin`` and ``time_origin_ns``.
    reorder_s : virtual time a message is held so the file goes forward in log time
        (:class:`_RunMcap`); more than the most any message arrives behind a newer one
    live_port, live_host : also serve every message to Foxglove over its WebSocket protocol
        (:mod:`bridge.recording.live`; port 0: any free one, :attr:`live_url` says which)

    Use: :meth:`on_frame` for every frame (one caller at a time), then :meth:`finish`
    with the run's output, or :meth:`abort` if the run failed.

    writer : "auto" (default: "process" on a machine with more than one CPU, else
        "thread"), "process" or "thread": where the file is written (below)

    The decoding and MCAP encoding run beside the run, fed batches of frames. With
    ``writer="process"`` a child process (``python -m bridge.recording.recorder``, in its own
    session, so a terminal's Ctrl-C reaches only the run) is fed through a pipe: the run
    pays ~1 µs a frame and the writer's ~15 µs a frame go to another core; if this process
    is killed, the writer sees the pipe close and still finishes the file (status
    ``interrupted``). It costs ~0.5 s of CPU to start (beside the run) and the pickling.
    With ``writer="thread"`` a thread of this process writes: nothing to start, but it
    shares the interpreter lock with the run. Either way only the writer touches the
    file, a full pipe or queue blocks :meth:`on_frame` (back-pressure, never a drop;
    ``wait_s`` adds it up), and Ctrl-C never leaves a message half-sent.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None,
        rig: Rig | None = None,
        *,
        experiment: str,
        harness: Harness | None = None,
        block_s: float = 0.01,
        batch_frames: int = 2048,
        chunk_bytes: int = 256 * 1024,
        chunk_span_s: float = 1.0,
        compression: str = "zstd",
        timeout_s: float = 600.0,
        writer: str = "auto",
        time_origin: str = "wall",
        reorder_s: float = 0.2,
        live_port: int | None = None,
        live_host: str = "127.0.0.1",
    ) -> None:
        if rig is None and harness is None:
            raise ValueError("RunRecorder needs the rig (or, for a live view of a bus, its harness)")
        if path is None and live_port is None:
            raise ValueError("RunRecorder needs a path, a live_port, or both")
        if time_origin not in TIME_ORIGINS:
            raise ValueError(f"time_origin must be one of {', '.join(TIME_ORIGINS)}, got {time_origin!r}")
        if not reorder_s >= 0:
            raise ValueError(f"reorder_s must be >= 0 s, got {reorder_s}")
        if not block_s > 0:
            raise ValueError(f"block_s must be > 0 s, got {block_s}")
        if batch_frames < 1:
            raise ValueError(f"batch_frames must be >= 1, got {batch_frames}")
        if writer not in ("auto", "process", "thread"):
            raise ValueError(f"writer must be 'auto', 'process' or 'thread', got {writer!r}")
        if writer == "auto":  # use another core when there is one
            writer = "process" if (os.cpu_count() or 1) > 1 else "thread"
        self.writer = writer
        self.path = Path(path).resolve() if path is not None else None
        self.rig = rig
        self.live_url: str | None = None  # ws://host:port once the live view serves
        self.experiment = experiment
        self.timeout_s = timeout_s
        self.frames = 0  # frames handed to on_frame
        self.result: dict[str, Any] = {}  # the writer's counts, after finish()/abort()
        # A live view gets frames within LIVE_FLUSH_S of wall time (and batches of at most 64),
        # a file alone in big batches (cheaper per frame).
        self._batch_frames = min(batch_frames, 64) if live_port is not None else batch_frames
        self._flush_at: float | None = time.monotonic() + LIVE_FLUSH_S if live_port is not None else None
        self._buf: list[tuple[Any, ...]] = []  # (bus, id, flags…, dlc, is_rx, data) of each frame
        self._seq = 0  # number of the batch being filled
        self._closed = False
        try:
            if self.path is not None:
                self.path.open("wb").close()  # fail here, clearly, if the file cannot be made
        except OSError as exc:
            raise RecordingError(f"{path}: cannot create the recording: {exc.strerror or exc}") from exc
        self._link: _ProcessLink | _ThreadLink = _ProcessLink() if writer == "process" else _ThreadLink()
        origin_ns = time.time_ns() if time_origin == "wall" else 0
        opts = {"block_s": block_s, "chunk_bytes": chunk_bytes, "chunk_span_s": chunk_span_s,
                "compression": compression, "time_origin": time_origin, "origin_ns": origin_ns,
                "reorder_ns": round(reorder_s * 1e9), "live_port": live_port, "live_host": live_host}
        where = None if self.path is None else str(self.path)
        self._send(("open", where, rig, rig.harness if rig is not None else harness, experiment, opts))
        if live_port is not None:  # the writer answers with the port it serves on, or an error
            reply, _ = self._link.reply(self.timeout_s)
            if reply is None or reply[0] != "live":
                self._link.close(5.0)
                self._closed = True
                raise RecordingError(f"live view: {reply[1] if reply else 'the recording writer did not start'}")
            self.live_url = str(reply[1])

    @property
    def wait_s(self) -> float:
        """Time :meth:`on_frame` spent blocked on a full pipe or queue (s)."""
        return self._link.wait_s

    # -- the hot path -----------------------------------------------------------------------
    def on_frame(self, bus: str, msg: can.Message, sent: bool = True) -> None:
        """Record one frame of harness bus ``bus`` (``sent`` is accepted for the runtime's callback)."""
        # a tuple of atomic values: cheap to pickle, untracked by the GC, the frame object can go
        self._buf.append((bus, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                          msg.is_fd, msg.bitrate_switch, msg.error_state_indicator, msg.dlc, msg.is_rx,
                          bytes(msg.data)))
        self.frames += 1
        if len(self._buf) >= self._batch_frames or (self._flush_at is not None and time.monotonic() >= self._flush_at):
            if self._flush_at is not None:
                self._flush_at = time.monotonic() + LIVE_FLUSH_S
            # Batches carry a number: if Ctrl-C lands after the send and before the reset
            # below, abort() sends the same batch again and the writer skips it.
            self._send(("frames", self._seq, self._buf))
            self._seq += 1
            self._buf = []

    def _send(self, message: tuple[Any, ...]) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: the recording is already finished")
        error = self._link.error()
        if error is None:
            error = self._link.send(message)
        if error is not None:
            raise RecordingError(f"{self.path}: recording failed: {error}")

    # -- ending -----------------------------------------------------------------------------
    def finish(self, run: RunOutput, summary: Mapping[str, Any] | None) -> None:
        """Write the rest: notes, every node's logs, statistics, summary; close the file.

        ``run`` is the :class:`bridge.runtime.results.RunOutput`. Warns (RuntimeWarning) if fewer frames
        were recorded than the nodes sent (a multi-process listener that missed some).
        """
        info = {"transport": run.transport.value, "wall_time_s": run.wall_time_s, "sim_time_s": run.sim_time_s,
                "frames": dict(run.frames), "stats": run.stats,
                "logs": {n: log_source(lg) for n, lg in run.logs.items()},
                "traffic": {n: log_source(tr) for n, tr in run.traffic.items()}}
        self._end(("finish", self._seq, self._buf, info, dict(summary) if summary is not None else None))
        sent = sum(int(v) for v in run.frames.values())
        recorded = int(self.result.get("run_frames", 0))
        if recorded < sent:
            warnings.warn(f"{self.path}: recorded {recorded} of the {sent} frames the nodes sent "
                          f"({sent - recorded} missing)", RuntimeWarning, stacklevel=2)

    def abort(self, reason: str) -> None:
        """Close the file validly after a failed or interrupted run (frames so far, status)."""
        if self._closed:
            return
        with contextlib.suppress(RecordingError):  # a failed writer was reported; the run's own error goes on
            self._end(("abort", self._seq, self._buf, reason))

    def _end(self, message: tuple[Any, ...]) -> None:
        self._send(message)
        self._closed = True
        self._buf = []
        reply, interrupted = self._link.reply(self.timeout_s)
        self._link.close(self.timeout_s)
        if reply is None:
            raise RecordingError(f"{self.path}: the recording {self._link.kind} did not finish the file within "
                                 f"{self.timeout_s:g} s ({self._link.describe_end()})")
        if reply[0] == "error":
            raise RecordingError(f"{self.path}: recording failed: {reply[1]}")
        self.result = dict(reply[1])
        if interrupted:  # Ctrl-C while the file was being finished: it is complete; now stop
            raise KeyboardInterrupt("interrupted while the recording was being finished (the file is complete)")

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if not self._closed:
            self.abort(repr(exc) if exc is not None else "closed without finish()")


class _ProcessLink:
    """The pipe to a recording process: length-prefixed pickles both ways."""

    kind = "process"

    def __init__(self) -> None:
        self.wait_s = 0.0
        # the child imports this package from where this process has it, installed or not
        root = str(Path(__file__).resolve().parents[1])
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.recording.recorder"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            start_new_session=True, env={**os.environ, "PYTHONPATH": path},
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None  # internal: PIPEs
        self._stdin, self._stdout = self._proc.stdin, self._proc.stdout

    @property
    def pid(self) -> int:
        return self._proc.pid

    def send(self, message: tuple[Any, ...]) -> str | None:
        """Send one message (blocks while the pipe is full); an error text if the writer is gone."""
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        t0 = time.perf_counter()
        try:
            with _signals_held():
                self._stdin.write(len(data).to_bytes(8, "little"))
                self._stdin.write(data)
                self._stdin.flush()
        except OSError as exc:
            return self.error(wait_s=5.0) or f"the recording process is gone ({exc}; {self.describe_end()})"
        self.wait_s += time.perf_counter() - t0
        return None

    def error(self, wait_s: float = 0.0) -> str | None:
        """The writer's error message if it sent one (it writes only then, or at the end)."""
        if not select.select([self._stdout], [], [], wait_s)[0]:
            return None
        reply, _ = self.reply(5.0)
        if reply is not None and reply[0] == "error":
            return str(reply[1])
        return f"the recording process ended ({self.describe_end()})"

    def reply(self, timeout_s: float) -> tuple[tuple[Any, ...] | None, bool]:
        """(the writer's next reply or None on timeout/EOF, whether Ctrl-C came meanwhile)."""
        deadline = time.monotonic() + timeout_s
        interrupted = False
        while True:
            try:
                if not select.select([self._stdout], [], [], 0.5)[0]:
                    if time.monotonic() > deadline:
                        return None, interrupted
                    continue
                with _signals_held():
                    head = self._stdout.read(8)
                    body = self._stdout.read(int.from_bytes(head, "little")) if len(head) == 8 else b""
                if not body:
                    return None, interrupted
                reply: tuple[Any, ...] = pickle.loads(body)
                return reply, interrupted
            except KeyboardInterrupt:  # the writer is finishing the file: let it, then honour Ctrl-C
                interrupted = True

    def close(self, timeout_s: float) -> None:
        with contextlib.suppress(OSError):
            self._stdin.close()
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def describe_end(self) -> str:
        code = self._proc.poll()
        return f"exit code {code}" if code is not None else "still running"


class _ThreadLink:
    """A bounded queue to a writer thread in this process."""

    kind = "thread"

    def __init__(self, queue_messages: int = 8) -> None:
        self.wait_s = 0.0
        self._in: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=queue_messages)
        self._out: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._thread = threading.Thread(target=self._main, name="recording writer", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            opening = self._in.get()
            assert opening is not None and opening[0] == "open"  # internal: RunRecorder sends it first
            _, path, rig, harness, experiment, opts = opening
            _Writer(path, rig, harness, experiment, **opts).serve(self._in.get, self._out.put)
        except BaseException as exc:  # reported to RunRecorder through the reply queue
            self._out.put(("error", _error_text(exc)))

    def send(self, message: tuple[Any, ...]) -> str | None:
        if not self._thread.is_alive():
            return self.error() or "the recording thread ended"
        try:
            self._in.put_nowait(message)
        except queue.Full:
            t0 = time.perf_counter()
            self._in.put(message)  # back-pressure: wait for the writer, never drop
            self.wait_s += time.perf_counter() - t0
        return None

    def error(self, wait_s: float = 0.0) -> str | None:
        if self._out.empty():
            return None
        reply = self._out.get()
        return str(reply[1]) if reply[0] == "error" else None

    def reply(self, timeout_s: float) -> tuple[tuple[Any, ...] | None, bool]:
        deadline = time.monotonic() + timeout_s
        interrupted = False
        while True:
            try:
                return self._out.get(timeout=max(0.0, deadline - time.monotonic())), interrupted
            except queue.Empty:
                return None, interrupted
            except KeyboardInterrupt:
                interrupted = True

    def close(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)

    def describe_end(self) -> str:
        return "thread alive" if self._thread.is_alive() else "thread ended"


def _error_text(exc: BaseException) -> str:
    """What the writer reports of its error: the message alone for the ones a user can act on
    (the live view's port, say), with the type for the unexpected."""
    return str(exc) if isinstance(exc, LiveError) else f"{type(exc).__name__}: {exc}"


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM (delivered when the block ends) so a pipe message is written whole."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _Writer:
    """The recording process: decodes the frames it is sent and writes the MCAP file."""

    def __init__(self, path: str | None, rig: Rig | None, harness: Harness, experiment: str, *, block_s: float,
                 chunk_bytes: int, chunk_span_s: float, compression: str, time_origin: str, origin_ns: int,
                 reorder_ns: int, live_port: int | None, live_host: str) -> None:
        self.path = path if path is not None else "the live view"
        self.harness = harness
        self.frames = 0
        self.frames_by_bus: dict[str, int] = {}
        self.unknown_frames = 0  # IDs the harness does not have
        self.bad_frames = 0  # harness IDs whose data does not decode (wrong length, …)
        self.decode_errors: list[str] = []  # the first 1000 of those, named
        self._written_seq = -1  # last batch written
        run_meta = {"format": RUN_FORMAT, "experiment": experiment, "software": f"hilbridge {__version__}",
                    "block_s": repr(block_s), "time_origin": time_origin, "time_origin_ns": str(origin_ns)}
        meta: dict[str, dict[str, str]] = {"run": run_meta}
        if rig is not None:
            p = rig.params
            run_meta.update({"seed": str(p["run.seed"]), "rig": rig.spec.name,
                             "compensation": str(p.get("pmac.compensation", ""))})
            meta["rig"] = {k: repr(v) if isinstance(v, float) else str(v) for k, v in sorted(p.as_dict().items())}
        # a live view alone: the same writer, its MCAP records go nowhere (uncompressed, to save the work)
        target: str | IO[bytes] = path if path is not None else open(os.devnull, "wb")  # noqa: SIM115
        live = LiveServer(live_port, live_host) if live_port is not None else None
        self.live = live
        self._mcap = _RunMcap(target, metadata=meta, harness=self.harness, chunk_bytes=chunk_bytes,
                              chunk_span_s=chunk_span_s, compression=compression if path is not None else "none",
                              origin_ns=origin_ns, horizon_ns=reorder_ns, live=live)
        if rig is not None:
            self._mcap.add_attachment("rig.toml", rig.to_toml().encode(), "application/toml")
        self._plots = plot_schemas(self.harness) if live is not None else {}
        for topic, schema in self._plots.items():
            assert live is not None  # internal: plots only with a live view
            live.add_channel(topic, schema["title"], schema)
        # /plot/bus_load: seconds of bus time of the frames of each window, per window and bus
        self._load: dict[int, dict[str, float]] = {}
        self._frame_s: dict[tuple[Any, ...], float] = {}  # bus time of a frame, by its fields
        self._load_window_ns = BUS_LOAD_WINDOW_NS
        self._bus_specs = {b.name: b for b in self.harness.buses}
        self._decoder = FrameDecoder(self.harness)
        block_ns = round(block_s * 1e9)
        self._streams: dict[tuple[str, int], _Stream] = {}
        self._events: dict[tuple[str, int], EventFrame] = {}
        for item in self.harness.items():
            if isinstance(item, StreamWire):
                self._streams[(item.bus, item.can_id)] = _Stream(item, StreamCodec(item), block_ns)
            else:
                self._events[(item.bus, item.can_id)] = item
        self._raw_cid = {b.name: self._mcap.add_channel(f"/can/{b.name}", FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA,
                                                        metadata={"channel": b.name})
                         for b in self.harness.buses}
        self._raw_keys: dict[tuple[Any, ...], tuple[int, bytes, bytes]] = {}
        self._event_cid: dict[str, int] = {}
        for st in self._streams.values():
            w = st.wire
            st.cid = self._mcap.add_channel(
                f"/signals/{w.name}", SIGNAL_BLOCK_SCHEMA_PREFIX + w.name, _block_schema(w),
                metadata={"unit": w.unit, "bus": w.bus, "producer": w.producer, "period_s": repr(w.period_ns / 1e9)})
        self._last_t_ns: dict[str, int] = {}

    def counts(self) -> dict[str, Any]:
        return {"frames_recorded": self.frames, "run_frames": self.run_frames, "unknown_frames": self.unknown_frames,
                "late_messages": self._mcap.late,
                "bad_frames": self.bad_frames, "decode_errors": list(self.decode_errors[:20]),
                "frames_by_bus": dict(self.frames_by_bus)}

    @property
    def run_frames(self) -> int:
        """Frames recorded that a node of the run can have sent: every frame that decodes.
        (Frames from elsewhere on the bus are recorded too, but do not make up for lost ones.)"""
        return self.frames - self.unknown_frames - self.bad_frames

    def stop(self) -> None:
        self._mcap.stop()

    def _write_batch(self, seq: int, batch: Sequence[tuple[Any, ...]]) -> None:
        if seq > self._written_seq:
            self._written_seq = seq
            self._write_frames(batch)

    def _write_frames(self, batch: Sequence[tuple[Any, ...]]) -> None:
        mcap = self._mcap
        streams, events, raw_keys = self._streams, self._events, self._raw_keys
        counts = self.frames_by_bus
        last = self._last_t_ns
        write = mcap.write_payload
        b64 = binascii.b2a_base64
        for fr in batch:
            bus, can_id, data = fr[0], fr[1], fr[10]
            key = (bus, can_id)
            st = streams.get(key)
            t_ns = last.get(bus, 0)
            if fr[4] or fr[3]:  # error or remote frame: raw only
                pass
            elif st is not None:
                if len(data) != st.dlc:
                    self._decode_error(bus, can_id, data)
                else:  # the 16-bit index unwrapped against the one expected next (protocols.counters.unwrap)
                    delta = ((data[0] | (data[1] << 8)) - st.expected) & 0xFFFF
                    first = st.expected + (delta - 0x10000 if delta >= 0x8000 else delta)
                    if first + st.spf > st.expected:
                        st.expected = first + st.spf
                    t_ns = (first + st.spf - 1) * st.period_ns
                    blk = first * st.period_ns // st.block_ns
                    if blk != st.block:
                        if st.firsts:
                            self._emit_block(st)
                        st.block = blk
                    st.firsts.append(first)
                    st.datas.append(data)
            elif key in events:
                t_ns = self._write_event(bus, can_id, data, t_ns)
            else:
                self.unknown_frames += 1
            last[bus] = t_ns
            if self.live is not None:
                self._count_load(bus, fr, t_ns)
            rk = fr[:10]
            raw = raw_keys.get(rk)
            if raw is None:
                raw = raw_keys[rk] = self._raw_template(rk)
                counts.setdefault(bus, 0)
            counts[bus] += 1
            write(raw[0], b"".join((b'{"timestamp":', repr(t_ns / 1e9).encode(), raw[1],
                                    b64(data, newline=False), raw[2])), t_ns)
        self.frames += len(batch)

    def _raw_template(self, rk: tuple[Any, ...]) -> tuple[int, bytes, bytes]:
        """(channel id, JSON between timestamp and data, JSON after data) of frames with these fields."""
        bus, can_id, ext, rtr, err, fd, brs, esi, dlc, is_rx = rk
        cid = self._raw_cid.get(bus)
        if cid is None:
            cid = self._raw_cid[bus] = self._mcap.add_channel(f"/can/{bus}", FRAME_SCHEMA_NAME, CAN_FRAME_SCHEMA,
                                                              metadata={"channel": bus})
        b = _B
        mid = (f',"arbitration_id":{int(can_id)},"is_extended_id":{b[bool(ext)]},"is_remote_frame":{b[bool(rtr)]},'
               f'"is_error_frame":{b[bool(err)]},"is_fd":{b[bool(fd)]},"bitrate_switch":{b[bool(brs)]},'
               f'"error_state_indicator":{b[bool(esi)]},"dlc":{int(dlc)},"data":"')
        tail = f'","channel":{json.dumps(bus)},"is_rx":{b[bool(is_rx)]}}}'
        return cid, mid.encode(), tail.encode()

    def _write_event(self, bus: str, can_id: int, data: bytes, t_ns: int) -> int:
        """Decode and write one event frame; return its virtual time (its time_us stamp)."""
        try:
            dec = self._decoder.decode(bus, can_id, data)
        except FrameError as exc:
            self.bad_frames += 1
            if len(self.decode_errors) < 1000:
                self.decode_errors.append(f"{bus} 0x{can_id:03X}: {exc}")
            return t_ns
        assert dec.event is not None  # internal: event frames decode to an event
        t_ns = int(dec.event.time_us) * 1000
        cid = self._event_cid.get(dec.name)
        if cid is None:  # the first: McapRecorder registers /events/<frame> with its schema
            self._mcap.write_decoded(dec, t_ns)
            registered = self._mcap.channel_id(EVENT_TOPIC_PREFIX + dec.name)
            assert registered is not None  # internal: write_decoded registered it
            self._event_cid[dec.name] = registered
            return t_ns
        row: dict[str, float | str] = dict(dec.values)  # as McapRecorder.write_decoded writes it, faster
        for k, v in dec.labels.items():
            row[f"{k}_label"] = v
        self._mcap.write_payload(cid, orjson.dumps(row), t_ns)
        return t_ns

    def _decode_error(self, bus: str, can_id: int, data: bytes) -> None:
        try:
            self._decoder.decode(bus, can_id, data)
            text = "unexpected length"
        except FrameError as exc:
            text = str(exc)
        self.bad_frames += 1
        if len(self.decode_errors) < 1000:
            self.decode_errors.append(f"{bus} 0x{can_id:03X}: {text}")

    def _emit_block(self, st: _Stream) -> None:
        """One /signals message for the pending frames of ``st`` (decoded as protocols.decode does)."""
        n = len(st.datas)
        counts = np.frombuffer(b"".join(st.datas), dtype=st.frame_dtype)["c"].reshape(n * st.spf, -1)
        values = np.ascontiguousarray(st.codec.scale(counts).T)  # one row per channel
        first = st.firsts[0]
        if st.firsts[-1] - first == (n - 1) * st.spf:  # contiguous (always, unless frames were lost)
            index = np.arange(first, first + n * st.spf, dtype=np.int64)
        else:
            index = (np.asarray(st.firsts, dtype=np.int64)[:, None] + np.arange(st.spf)).reshape(-1)
        msg: dict[str, Any] = {"index": first, "period_s": st.period_s, "t_s": index * st.period_ns / 1e9}
        for j, key in enumerate(st.keys):
            msg[key] = values[j]
        # orjson: the shortest round-trip repr of every float (as json/repr), ~50x faster on arrays
        self._mcap.write_payload(st.cid, orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY), first * st.period_ns)
        topic = _PLOT_OF.get(st.wire.name)
        if topic in self._plots:  # the last sample of each frame, one message each
            last = slice(st.spf - 1, None, st.spf)
            for j, i in enumerate(index[last].tolist()):
                t_ns = i * st.period_ns
                point = {"t_s": t_ns / 1e9, **{key: float(values[c][last][j]) for c, key in enumerate(st.keys)}}
                self._mcap.publish_live(topic, orjson.dumps(point), t_ns)
        st.firsts = []
        st.datas = []

    def _count_load(self, bus: str, fr: tuple[Any, ...], t_ns: int) -> None:
        """Add a frame's time on its bus to its window of /plot/bus_load; publish the windows that
        no frame can reach any more (half a reorder horizon behind)."""
        spec = self._bus_specs.get(bus)
        if spec is None:  # a frame of a channel the harness does not name
            return
        key = (bus, fr[2], fr[5], fr[6], len(fr[10]))  # bus, extended, FD, BRS, bytes
        seconds = self._frame_s.get(key)
        if seconds is None:
            seconds = self._frame_s[key] = frame_time_s(len(fr[10]), fd=fr[5], extended=fr[2], brs=fr[6],
                                                        bitrate=spec.bitrate, data_bitrate=spec.data_bitrate)
        w = t_ns // self._load_window_ns
        window = self._load.setdefault(w, dict.fromkeys(self._bus_specs, 0.0))
        window[bus] += seconds
        done = (t_ns - self._mcap.horizon_ns // 2) // self._load_window_ns
        for old in [k for k in self._load if k < done]:
            self._publish_load(old)

    def _publish_load(self, w: int) -> None:
        window_s = self._load_window_ns / 1e9
        t_ns = w * self._load_window_ns
        point = {"t_s": t_ns / 1e9, **{b: s / window_s for b, s in self._load.pop(w).items()}}
        self._mcap.publish_live(PLOT_BUS_LOAD, orjson.dumps(point), t_ns)

    def _flush_live(self) -> None:
        for w in sorted(self._load):
            self._publish_load(w)

    def _flush_blocks(self) -> None:
        for st in self._streams.values():
            if st.firsts:
                self._emit_block(st)
        self._flush_live()

    def _write_end(self, run: Mapping[str, Any], summary: Mapping[str, Any] | None) -> None:
        """Notes, logs, statistics, summary, result; ``run`` as RunRecorder.finish sends it."""
        mcap = self._mcap
        mcap.drain()
        mcap.add_channel(NOTE_TOPIC, NOTE_SCHEMA_NAME, NOTE_SCHEMA)
        notes = [(max(0, round(float(t_s) * 1e9)), node, str(text))
                 for node, stats in run["stats"].items() for t_s, text in stats.get("notes", [])]
        for t_ns, node, text in sorted(notes, key=lambda n: n[0]):
            stamp = mcap.origin_ns + t_ns  # foxglove.Log's own time: the log time
            mcap.write_known_at_end(NOTE_TOPIC, {"timestamp": {"sec": stamp // 10**9, "nsec": stamp % 10**9},
                                                 "level": note_level(text), "message": text, "name": node,
                                                 "file": "", "line": 0, "t_s": t_ns / 1e9}, t_ns)
        mcap.flush()
        for prefix, key in ((LOGS_PREFIX, "logs"), (TRAFFIC_PREFIX, "traffic")):
            for node, source in run.get(key, {}).items():
                logs = StoredLogs(source) if isinstance(source, str) else source
                _write_log_blocks(mcap, f"{prefix}{node}/", logs, f"{self.path}: node {node}")
        info = {k: run[k] for k in ("transport", "wall_time_s", "sim_time_s", "frames", "stats")}
        mcap.add_attachment("run.json", json.dumps(info, default=str).encode(), "application/json")
        if summary is not None:
            mcap.add_attachment("summary.json", json_text(summary).encode(),
                                "application/json")
        self._write_result("complete", "", run, summary)

    def _write_result(self, status: str, reason: str, run: Mapping[str, Any] | None,
                      summary: Mapping[str, Any] | None = None) -> None:
        self._mcap.drain()
        result = {"status": status, "frames_recorded": str(self.frames),
                  "late_messages": str(self._mcap.late),
                  "max_lateness_s": repr(self._mcap.max_lateness_ns / 1e9),
                  "unknown_frames": str(self.unknown_frames), "decode_errors": str(self.bad_frames),
                  "frames_by_bus": json.dumps(self.frames_by_bus, sort_keys=True)}
        if reason:
            result["reason"] = reason
        if run is not None:
            sent = sum(int(v) for v in run["frames"].values())
            result["frames_sent"] = str(sent)
            result["frames_missing"] = str(max(0, sent - self.run_frames))
            result["transport"] = str(run["transport"])
        for k, v in (summary or {}).items():
            if not isinstance(v, dict | list):
                result[f"summary.{k}"] = repr(v) if isinstance(v, float) else str(v)
        self._mcap.add_metadata("result", result)

    def serve(self, read: Callable[[], tuple[Any, ...] | None], reply: Callable[[tuple[Any, ...]], None]) -> None:
        """Write what ``read()`` yields until finish/abort, or until the pipe closes (then: interrupted)."""
        if self.live is not None:  # RunRecorder waits for this before the run starts
            reply(("live", self.live.url))
        try:
            while True:
                message = read()
                if message is None:
                    self._flush_blocks()
                    self._write_result("interrupted", "the recording's run process ended without closing the "
                                       "recording (killed?)", None)
                    return
                kind = message[0]
                self._write_batch(message[1], message[2])
                if kind == "finish":
                    self._flush_blocks()
                    self._write_end(message[3], message[4])
                    break
                if kind == "abort":
                    self._flush_blocks()
                    self._write_result("interrupted", str(message[3]), None)
                    break
        finally:
            self.stop()
        reply(("done", self.counts()))


def _block_schema(w: StreamWire) -> dict[str, Any]:
    props: dict[str, Any] = {
        "index": {"type": "integer", "description": "full sample index of the first sample"},
        "period_s": {"type": "number", "description": "sample period T, s"},
        "t_s": {"type": "array", "items": {"type": "number"}, "description": "sample times = index · T, s"},
    }
    for ch in w.channels:
        props[ch] = {"type": "array", "items": {"type": "number"}, "description": w.unit}
    return {"title": f"{w.name} samples", "type": "object", "properties": props,
            "required": ["index", "period_s", "t_s", *w.channels]}


def _writer_main() -> int:
    """``python -m bridge.recording.recorder``: the recording process RunRecorder starts (pipe protocol:
    8-byte little-endian length + pickle, on stdin; replies the same way on stdout)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run's process decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    inp = sys.stdin.buffer
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # stray prints go to stderr, not into the reply pipe

    def read() -> tuple[Any, ...] | None:
        head = inp.read(8)
        if len(head) < 8:
            return None
        body = inp.read(int.from_bytes(head, "little"))
        if len(body) < int.from_bytes(head, "little"):
            return None
        message: tuple[Any, ...] = pickle.loads(body)
        return message

    def reply(message: tuple[Any, ...]) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        out.write(len(data).to_bytes(8, "little") + data)
        out.flush()

    try:
        opening = read()
        if opening is None or opening[0] != "open":
            return 2
        _, path, rig, harness, experiment, opts = opening
        writer = _Writer(path, rig, harness, experiment, **opts)
        writer.serve(read, reply)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            reply(("error", _error_text(exc)))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_writer_main())
