"""bridge.recording.mcap_io: lossless round trip, recorder channels, truncated and foreign files, signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from bridge.recording.mcap_io import (
    FRAME_SCHEMA_NAME,
    McapFormatError,
    McapReader,
    McapRecorder,
    McapTruncatedWarning,
    McapWriter,
    read_metadata,
)
from protocols.decode import FrameDecoder, StreamIndexTracker
from protocols.wires import thesis_harness

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
          "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def odd_messages() -> list[can.Message]:
    """Every Message field exercised: FD flags, remote/error frames, channel types, awkward timestamps."""
    return [
        can.Message(timestamp=0.0, arbitration_id=0x7FF, is_extended_id=False, data=b"", channel="control"),
        can.Message(timestamp=1700000000.123456789, arbitration_id=0x1FFFFFFF, is_extended_id=True,
                    data=bytes(range(8)), channel=0, is_rx=False),
        can.Message(timestamp=1e-9, arbitration_id=0x200, is_extended_id=False, is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, data=bytes(range(64)), channel="sensor"),
        can.Message(timestamp=2.5, arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4,
                    channel=None),
        can.Message(timestamp=3.0000000000000004, is_error_frame=True, arbitration_id=0, dlc=8,
                    data=b"\x00\x01\x02\x03\x04\x05\x06\x07", channel="sensor"),
        can.Message(timestamp=4.1, arbitration_id=0x10, is_extended_id=False, is_fd=True, data=b"\xff" * 12,
                    channel="sensor", bitrate_switch=False),
    ]


def assert_same(a: can.Message, b: can.Message) -> None:
    for f in FIELDS:
        va, vb = getattr(a, f), getattr(b, f)
        assert type(va) is type(vb) or f == "data", (f, va, vb)
        assert va == vb, (f, va, vb)


def test_round_trip_is_lossless_through_can_logger_and_logreader(tmp_path: Path) -> None:
    path = tmp_path / "odd.mcap"
    msgs = odd_messages()
    with can.Logger(path) as lg:
        assert isinstance(lg, McapWriter)
        for m in msgs:
            lg(m)
    back = list(can.LogReader(path))
    assert len(back) == len(msgs)
    for a, b in zip(msgs, back, strict=True):
        assert_same(a, b)


def test_channels_and_schemas_as_the_mcap_library_sees_them(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with can.Logger(path) as lg:
        for m in odd_messages():
            lg(m)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"/can/control", "/can/0", "/can/sensor", "/can"}
    for c in topics.values():
        schema = summary.schemas[c.schema_id]
        assert (c.message_encoding, schema.name, schema.encoding) == ("json", FRAME_SCHEMA_NAME, "jsonschema")
        assert json.loads(schema.data)["properties"]["data"]["contentEncoding"] == "base64"
    assert summary.statistics is not None and summary.statistics.message_count == 6


def test_recorder_metadata_attachment_signals_and_events(tmp_path: Path) -> None:
    from _traffic import thesis_frames

    h = thesis_harness()
    dec, tr = FrameDecoder(h), StreamIndexTracker()
    path = tmp_path / "run.mcap"
    frames = thesis_frames(0.01, seed=3)
    with McapRecorder(path, harness=h, metadata={"run": {"seed": "3", "experiment": "linear-groove"}}) as rec:
        for m in frames:
            rec.write_frame(m)
            rec.write_decoded(tr.decode(dec, m.channel, m.arbitration_id, m.data), round(m.timestamp * 1e9))
        rec.stop()  # idempotent with the context exit
    meta = read_metadata(path)
    assert meta["run"] == {"seed": "3", "experiment": "linear-groove"}
    assert meta["hilbridge"]["frame_schema"] == FRAME_SCHEMA_NAME
    with path.open("rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a for a in reader.iter_attachments()}
        force_msgs = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=["/signals/force"])]
    assert attachments["hilbridge.dbc"].data.startswith(b'VERSION ""')
    w = h.wire("force")
    n_force = sum(1 for m in frames if m.arbitration_id == w.can_id)
    assert len(force_msgs) == n_force * w.samples_per_frame
    # one message per sample: consecutive indices, producer time index x period, log times one period apart
    assert [p["index"] for _, p in force_msgs] == list(range(len(force_msgs)))
    assert force_msgs[3][1]["t_s"] == pytest.approx(3 * w.period_ns / 1e9, rel=1e-15)
    assert force_msgs[1][0] - force_msgs[0][0] == w.period_ns
    items = list(McapReader(path).items())
    topics = {i.topic for i in items}
    assert {"/can/sensor", "/can/control", "/signals/encoder", "/events/control", "/events/fault_machine"} <= topics
    ev = next(i.payload for i in items if i.topic == "/events/control")
    assert ev["command_label"] == "START" and ev["command"] == 1.0
    assert len(list(can.LogReader(path))) == len(frames)  # raw frames only


def test_writer_refuses_append_and_writes_after_stop(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot be appended"):
        McapWriter(tmp_path / "a.mcap", append=True)
    rec = McapRecorder(tmp_path / "b.mcap")
    rec.stop()
    rec.stop()
    with pytest.raises(ValueError, match="already stopped"):
        rec.write_frame(can.Message())


def _many_chunks(path: Path, n: int = 3000) -> list[can.Message]:
    msgs = [can.Message(timestamp=10.0 + i * 1e-4, arbitration_id=0x200, is_extended_id=False, is_fd=True,
                        data=bytes((i + k) % 256 for k in range(64)), channel="sensor") for i in range(n)]
    with McapRecorder(path, chunk_bytes=8 * 1024) as rec:
        for m in msgs:
            rec.write_frame(m)
        assert rec.chunks_flushed > 10
    return msgs


@pytest.mark.parametrize("fraction", [0.1, 0.37, 0.5, 0.83, 0.999])
def test_truncated_file_reads_up_to_the_last_complete_chunk(tmp_path: Path, fraction: float) -> None:
    full = tmp_path / "full.mcap"
    msgs = _many_chunks(full)
    data = full.read_bytes()
    with full.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    cut = int(len(data) * fraction)
    complete = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
    end_ns = max((c.message_end_time for c in complete), default=-1)
    expected = [m for m in msgs if round(m.timestamp * 1e9) <= end_ns]
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:cut])
    with pytest.warns(McapTruncatedWarning) as rec:
        back = list(can.LogReader(cut_path))
    assert len(back) == len(expected)
    for a, b in zip(expected, back, strict=True):
        assert_same(a, b)
    # the truncation warning, not another one that came up meanwhile (a ResourceWarning of a collected object)
    text = next(str(w.message) for w in rec if issubclass(w.category, McapTruncatedWarning))
    assert "cut.mcap" in text and f"recovered {len(expected)} messages" in text and "discarded" in text


def test_corrupt_chunk_keeps_the_chunks_before_it(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    msgs = _many_chunks(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.warns(McapTruncatedWarning, match="recovered"):
        back = list(can.LogReader(path))
    assert 0 < len(back) < len(msgs)
    for a, b in zip(msgs, back, strict=False):
        assert_same(a, b)


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        (b"", "is empty"),
        (b"\x89PNG\r\n\x1a\n" + bytes(100), "PNG image"),
        (b"LOGG" + bytes(140), "BLF"),
        (b"hello world, not a recording\n", "text file"),
        (np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes(), "not an MCAP file"),
    ],
)
def test_foreign_files_get_a_clear_error(tmp_path: Path, content: bytes, expect: str) -> None:
    path = tmp_path / "foreign.mcap"
    path.write_bytes(content)
    with pytest.raises(McapFormatError) as err:
        list(can.LogReader(path))
    assert "foreign.mcap" in str(err.value) and expect in str(err.value)


def test_mcap_without_can_channels_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("pose", "jsonschema", b"{}")
        cid = w.register_channel("/pose", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(McapFormatError, match=r"without CAN frames.*/pose \(pose\)"):
        list(McapReader(path))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(McapFormatError, match="no such file"):
        McapReader(tmp_path / "nope.mcap")


CHILD = r"""
import sys, can
from bridge.recording.mcap_io import McapRecorder, terminate_as_interrupt
path = sys.argv[1]
with terminate_as_interrupt(), McapRecorder(path, chunk_bytes=4096) as rec:
    i = 0
    while True:
        rec.write_frame(can.Message(timestamp=i * 1e-3, arbitration_id=0x100, is_extended_id=False,
                                    data=i.to_bytes(8, "little"), channel="control"))
        i += 1
        if rec.chunks_flushed >= 3 and i % 50 == 0:
            print(rec.frames_flushed, flush=True)
"""


def _child(path: Path) -> tuple[subprocess.Popen[str], int]:
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert p.stdout is not None
    flushed = int(p.stdout.readline())  # frames the child has on disk (>= 3 chunks)
    return p, flushed


def test_sigterm_closes_the_file_validly(tmp_path: Path) -> None:
    path = tmp_path / "term.mcap"
    p, flushed = _child(path)
    p.send_signal(signal.SIGTERM)
    p.communicate(timeout=30)
    with warnings.catch_warnings():
        warnings.simplefilter("error", McapTruncatedWarning)  # a complete file: no warning
        back = list(can.LogReader(path))
    assert len(back) >= flushed
    assert [int.from_bytes(m.data, "little") for m in back] == list(range(len(back)))


def test_sigkill_loses_only_the_chunk_in_progress(tmp_path: Path) -> None:
    path = tmp_path / "kill.mcap"
    p, flushed = _child(path)
    p.kill()
    p.communicate(timeout=30)
    with pytest.warns(McapTruncatedWarning, match="recovered"):
        back = list(can.LogReader(path))
    # every frame flushed before the child reported is there, in order, nothing invented
    assert len(back) >= flushed
    assert [int.from_bytes(m.data, "little") for m in back] == list(range(len(back)))
