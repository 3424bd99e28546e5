"""``hilbridge decode``: MCAP/BLF/ASC/candump logs -> engineering units, one row per sample."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import can
import numpy as np
import pytest
from _traffic import thesis_frames

from bridge.cli.main import main
from bridge.recording.logfiles import decode_columns, decode_rows
from protocols.frames import StreamCodec
from protocols.wires import thesis_harness

H = thesis_harness()


def _log(path: Path, msgs: list[can.Message]) -> Path:
    with can.Logger(path) as lg:
        for m in msgs:
            lg(m)
    return path


def test_rows_expand_stream_frames_to_samples_with_engineering_values() -> None:
    msgs = thesis_frames(0.003)
    cols = decode_columns(H, ["force"])
    rows = list(decode_rows(msgs, H, cols))
    force = [m for m in msgs if m.arbitration_id == 0x200]
    w = H.wire("force")
    assert len(rows) == len(force) * w.samples_per_frame
    # independent reference: counts from the codec, x 10 V / 32768 x 2 N/V
    _, counts = StreamCodec(w).decode(force[1].data)
    r = rows[w.samples_per_frame + 4]
    assert r["frame"] == "force" and r["time_s"] == force[1].timestamp
    assert r["sample_index"] == w.samples_per_frame + 4
    assert r["sample_time_s"] == pytest.approx((w.samples_per_frame + 4) * 1e-4, rel=1e-15)
    assert r["force.fz"] == pytest.approx(counts[4, 2] * 10 / 32768 * 2, rel=1e-15)


def test_signal_selection() -> None:
    assert [c.name for c in decode_columns(H, ["fz"])] == ["force.fz"]
    assert [c.name for c in decode_columns(H, ["encoder.x", "prediction"])] == ["encoder.x", "daq_out.prediction"]
    assert len(decode_columns(H, ["x"])) == 2  # servo.x and encoder.x
    with pytest.raises(ValueError, match="'nope' matches no frame or signal"):
        decode_columns(H, ["nope"])


@pytest.mark.parametrize("suffix", [".mcap", ".blf", ".asc", ".log"])
def test_cli_csv_from_every_log_format(tmp_path: Path, suffix: str, capsys: pytest.CaptureFixture[str]) -> None:
    msgs = thesis_frames(0.003)
    path = _log(tmp_path / f"t{suffix}", msgs)
    assert main(["decode", str(path), "--signals", "force.fz", "heartbeat_pmac.counter"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    n_force = sum(m.arbitration_id == 0x200 for m in msgs)
    n_hb = sum(m.arbitration_id == 0x701 for m in msgs)
    assert len(rows) == n_force * 10 + n_hb
    fz = [float(r["force.fz"]) for r in rows if r["frame"] == "force"]
    want = np.concatenate([StreamCodec(H.wire("force")).scale(StreamCodec(H.wire("force")).decode(m.data)[1])[:, 2]
                           for m in msgs if m.arbitration_id == 0x200])
    np.testing.assert_array_equal(fz, want)  # repr() floats in the CSV: exact


def test_cli_json_lines_from_candump_text_with_any_suffix(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _log(tmp_path / "t.log", thesis_frames(0.002))
    dump = tmp_path / "capture.txt"
    dump.write_text(log.read_text())
    assert main(["decode", str(dump), "--format", "json", "--signals", "control"]) == 0
    lines = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()]
    assert lines[0]["frame"] == "control" and lines[0]["control.command"] == 1.0
    assert "sample_index" not in lines[0]


def test_cli_parquet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    path = _log(tmp_path / "t.mcap", thesis_frames(0.003))
    out = tmp_path / "t.parquet"
    assert main(["decode", str(path), "--format", "parquet", "-o", str(out), "--signals", "encoder"]) == 0
    table = pq.read_table(out)
    assert table.column_names[-3:] == ["encoder.x", "encoder.y", "encoder.z"]
    assert table.schema.field("encoder.x").metadata == {b"unit": b"um"}
    assert main(["decode", str(path), "--format", "parquet"]) == 2
    assert "needs -o" in capsys.readouterr().err


def test_cli_reports_skipped_frames_and_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    msgs = [*thesis_frames(0.002), can.Message(timestamp=200.0, arbitration_id=0x555, is_extended_id=False,
                                               data=b"\x00", channel="sensor")]
    path = _log(tmp_path / "t.mcap", msgs)
    assert main(["decode", str(path), "--signals", "fz", "-o", str(tmp_path / "o.csv")]) == 0
    assert "skipped 1 frames: 1 x unknown frame ID 0x555 on bus 'sensor'" in capsys.readouterr().err
    assert main(["decode", str(path), "--strict", "-o", str(tmp_path / "o.csv")]) == 2
    assert "t = 200.0 s" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    assert main(["decode", str(junk)]) == 2
    assert "junk.mcap: not an MCAP file (it looks like a PNG image" in capsys.readouterr().err
    assert main(["decode", str(tmp_path / "missing.blf")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_decodes_a_truncated_recording_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.recording.mcap_io import McapRecorder

    path = tmp_path / "cut.mcap"
    with McapRecorder(path, chunk_bytes=2048) as rec:
        for m in thesis_frames(0.01):
            rec.write_frame(m)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    assert main(["decode", str(path), "--signals", "fz", "-o", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "warning: " in err and "cut.mcap: incomplete MCAP recording" in err and "recovered" in err
    rows = (tmp_path / "o.csv").read_text().splitlines()
    assert len(rows) > 1  # the complete chunks were decoded
