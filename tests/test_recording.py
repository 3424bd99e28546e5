"""Run recordings (bridge.recording.recorder): what is in the file, read back exactly, robustness."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import can
import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.records import Channel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from bridge.analysis.groove import profile_hash, run_data, summarize
from bridge.analysis.hashing import logs_hash
from bridge.experiments.registry import EXPERIMENTS, experiment_rig, load_recording
from bridge.recording.format import RecordingError
from bridge.recording.mcap_io import McapFormatError, McapReader, McapRecorder, McapTruncatedWarning
from bridge.recording.recorder import RunRecorder
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import BusMap, Transport
from bridge.transports.listener import FrameListener
from protocols.decode import FrameDecoder, StreamIndexTracker
from tests._recording_wait import wait_for_frames

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One 0.5 s recorded run, done as run_experiment does it, keeping the RunOutput."""
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=0.5, seed=3)
    rec = RunRecorder(path, rig, experiment="linear-groove", writer="thread")  # the process writer: below
    out = run_rig(rig, Transport.VIRTUAL, on_frame=rec.on_frame)
    summary = summarize(EXPERIMENTS["linear-groove"], rig, out)
    rec.finish(out, summary)
    return {"path": path, "rig": rig, "out": out, "summary": summary}


def _origin_ns(path: Path) -> int:
    """What the file's log times count from (metadata run.time_origin_ns)."""
    return int(load_recording(path).metadata["run"]["time_origin_ns"])


def _messages(path: Path, prefix: str) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, virtual time = log time − time origin, payload) in file order."""
    origin = _origin_ns(path)
    with path.open("rb") as f:
        return [(ch.topic, m.log_time - origin, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages(
            log_time_order=False) if ch.topic.startswith(prefix)]


def test_logs_read_back_bit_identical(recorded: dict[str, Any]) -> None:
    r = load_recording(recorded["path"])
    out = recorded["out"]
    assert r.complete and r.missing == [] and r.status == "complete"
    assert set(r.require_run().logs) == set(out.logs)
    for node, logs in out.logs.items():
        assert set(r.require_run().logs[node]) == set(logs), node
        for key, arr in logs.items():
            got = r.require_run().logs[node][key]
            assert got.dtype == arr.dtype and got.shape == arr.shape, (node, key)
            assert np.array_equal(got, arr, equal_nan=True), (node, key)
    # the summary's hashes recomputed from the file alone
    assert profile_hash(run_data(r.rig, r.require_run())) == recorded["summary"]["profile_sha256"]
    assert logs_hash(r.require_run().logs) == recorded["summary"]["logs_sha256"]
    assert r.rig.to_toml() == recorded["rig"].to_toml()
    assert r.require_run().stats == json.loads(json.dumps(out.stats, default=str))


def test_metadata_rig_seed_version(recorded: dict[str, Any]) -> None:
    from bridge import __version__

    r = load_recording(recorded["path"])
    run_meta = r.metadata["run"]
    assert run_meta["seed"] == "3" and run_meta["experiment"] == "linear-groove"
    assert run_meta["software"] == f"hilbridge {__version__}"
    rig_meta = r.metadata["rig"]
    assert set(rig_meta) == set(recorded["rig"].params.as_dict())  # every parameter
    assert rig_meta["pmac.compensation"] == "deflection"
    assert r.metadata["result"]["frames_missing"] == "0"


def test_raw_frames_complete_and_in_virtual_time(recorded: dict[str, Any]) -> None:
    path, rig, out = recorded["path"], recorded["rig"], recorded["out"]
    frames = list(can.LogReader(str(path)))
    assert len(frames) == sum(out.frames.values())
    by_bus: dict[str, int] = {}
    for s in out.stats.values():
        for bus, n in s["frames_by_bus"].items():
            by_bus[bus] = by_bus.get(bus, 0) + n
    assert {b: sum(1 for f in frames if f.channel == b) for b in by_bus} == by_bus
    # a stream frame is stamped with its last sample's producer time: (n + k - 1)·T
    dec, tracker = FrameDecoder(rig.harness), StreamIndexTracker()
    checked = 0
    for f in frames:
        d = tracker.decode(dec, str(f.channel), f.arbitration_id, f.data)
        if d.sample_times_ns is not None:
            assert round(f.timestamp * 1e9) == d.sample_times_ns[-1]
            checked += 1
        else:
            assert d.event is not None
            assert round(f.timestamp * 1e9) == d.event.time_us * 1000
    assert checked > 1000


def test_signal_blocks_equal_per_frame_decoding(recorded: dict[str, Any]) -> None:
    """The batched /signals values are exactly what protocols.decode gives frame by frame."""
    path, rig = recorded["path"], recorded["rig"]
    dec, tracker = FrameDecoder(rig.harness), StreamIndexTracker()
    want: dict[str, dict[int, np.ndarray]] = {}
    for f in can.LogReader(str(path)):
        d = tracker.decode(dec, str(f.channel), f.arbitration_id, f.data)
        if d.samples is not None and d.sample_indices is not None:
            for k, idx in enumerate(d.sample_indices):
                want.setdefault(d.name, {})[idx] = d.samples[k]
    got: dict[str, dict[int, np.ndarray]] = {}
    for topic, log_time, m in _messages(path, "/signals/"):
        wire = rig.harness.wire(topic.removeprefix("/signals/"))
        n = len(m["t_s"])
        index = np.arange(m["index"], m["index"] + n)
        assert m["t_s"] == (index * wire.period_ns / 1e9).tolist()
        assert log_time == m["index"] * wire.period_ns
        assert index[-1] * wire.period_ns - log_time < 10_000_000  # one 10 ms block
        for j, idx in enumerate(index):
            got.setdefault(wire.name, {})[int(idx)] = np.array([m[c][j] for c in wire.channels])
    assert set(got) == set(want) == {w.name for w in rig.harness.wires}
    for name in want:
        assert sorted(got[name]) == sorted(want[name]), name
        for idx, row in want[name].items():
            assert np.array_equal(got[name][idx], row), (name, idx)


def test_events_and_notes(recorded: dict[str, Any]) -> None:
    path, out = recorded["path"], recorded["out"]
    control = [m for t, _, m in _messages(path, "/events/control")]
    assert control[0]["command_label"] == "START" and control[0]["mode_label"] == "DEFLECTION"
    assert control[-1]["command_label"] == "STOP"
    # every event message is the frame decoded by protocols.decode, with its enum labels
    dec = FrameDecoder(recorded["rig"].harness)
    want: dict[str, list[dict[str, Any]]] = {}
    for f in can.LogReader(str(path)):
        d = dec.decode(str(f.channel), f.arbitration_id, f.data)
        if d.event is not None:
            want.setdefault(f"/events/{d.name}", []).append(
                {**d.values, **{f"{k}_label": v for k, v in d.labels.items()}})
    got: dict[str, list[dict[str, Any]]] = {}
    for topic, _, m in _messages(path, "/events/"):
        got.setdefault(topic, []).append(m)
    assert got == want
    notes = _messages(path, "/notes")
    for node, stats in out.stats.items():
        mine = [(m["t_s"], m["message"]) for _, _, m in notes if m["name"] == node]
        assert mine == sorted([(float(t), str(x)) for t, x in stats["notes"]], key=lambda n: n[0])
    origin = _origin_ns(path)
    for _, log_time, m in notes:  # foxglove.Log's timestamp is the log time, t_s the virtual time
        assert log_time == round(m["t_s"] * 1e9) == m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] - origin
        assert m["level"] in (2, 3, 4)


def test_a_streaming_reader_sees_log_time_go_forward(recorded: dict[str, Any]) -> None:
    """Read as a stream (mcap's StreamReader: records in file order, no index), every channel's log
    time never steps back, nor the file's outside /notes (the nodes' notes are only known when the
    run ends, so they come last, in order among themselves); python-can's reader sees every bus's
    timestamps go forward."""
    topics: dict[int, str] = {}
    last: dict[str, int] = {}
    newest = messages = 0
    with recorded["path"].open("rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, McapMessage):
                topic = topics[record.channel_id]
                assert record.log_time >= last.get(topic, 0), topic
                last[topic] = record.log_time
                if topic != "/notes":
                    assert record.log_time >= newest, topic
                    newest = record.log_time
                messages += 1
    assert messages > 2000 and {"/can/sensor", "/can/control", "/signals/force", "/notes"} <= set(last)
    stamps: dict[str, float] = {}
    for msg in can.LogReader(str(recorded["path"])):
        assert msg.timestamp >= stamps.get(str(msg.channel), 0.0)
        stamps[str(msg.channel)] = msg.timestamp
    result = load_recording(recorded["path"]).metadata["result"]
    assert result["late_messages"] == "0" and float(result["max_lateness_s"]) < 0.2  # the default horizon


def test_time_origin_wall_or_zero(tmp_path: Path) -> None:
    """One run into two files: log times from the wall clock at the start (the default) or from zero;
    the same messages at the same virtual times, payloads in virtual time either way."""
    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=0.05, seed=3)
    before = time.time_ns()
    wall = RunRecorder(tmp_path / "wall.mcap", rig, experiment="linear-groove", writer="thread")
    after = time.time_ns()
    zero = RunRecorder(tmp_path / "zero.mcap", rig, experiment="linear-groove", writer="thread", time_origin="zero")

    def both(bus: str, msg: can.Message, sent: bool) -> None:
        wall.on_frame(bus, msg, sent)
        zero.on_frame(bus, msg, sent)

    out = run_rig(rig, Transport.VIRTUAL, on_frame=both)
    wall.finish(out, None)
    zero.finish(out, None)
    meta = {name: load_recording(tmp_path / f"{name}.mcap").metadata["run"] for name in ("wall", "zero")}
    assert meta["zero"]["time_origin"] == "zero" and meta["zero"]["time_origin_ns"] == "0"
    assert meta["wall"]["time_origin"] == "wall" and before <= int(meta["wall"]["time_origin_ns"]) <= after
    w, z = _messages(tmp_path / "wall.mcap", "/"), _messages(tmp_path / "zero.mcap", "/")
    with (tmp_path / "zero.mcap").open("rb") as f:  # zero: the log time is the virtual time itself
        assert [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)] == [t for _, t, _ in z]
    strip = [(t, v, {**m, "timestamp": None} if t == "/notes" else m) for t, v, m in w]
    assert strip == [(t, v, {**m, "timestamp": None} if t == "/notes" else m) for t, v, m in z]
    frames = [m for t, _, m in z if t.startswith("/can/")]
    assert frames and all(m["timestamp"] < 1.0 for m in frames)  # virtual seconds in the payload


def test_a_bad_time_origin_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="time_origin must be one of wall, zero"):
        RunRecorder(tmp_path / "x.mcap", experiment_rig("linear-groove"), experiment="linear-groove",
                    time_origin="epoch")


def test_mcap_library_reads_it(recorded: dict[str, Any]) -> None:
    with recorded["path"].open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic for c in summary.channels.values()}
    assert {"/can/sensor", "/can/control", "/signals/force", "/signals/encoder", "/events/control",
            "/notes"} <= topics
    names = {a.name for a in make_reader(recorded["path"].open("rb")).iter_attachments()}
    assert {"rig.toml", "run.json", "summary.json", "hilbridge.dbc", "logs/pmac/index.json",
            "logs/pmac/loop_t_s/0.npy.zst", "traffic/pmac/index.json"} <= names


# --- bad input --------------------------------------------------------------------------------

def test_foreign_and_non_run_files_are_refused(tmp_path: Path) -> None:
    png = tmp_path / "x.mcap"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(McapFormatError, match=r"x\.mcap.*PNG"):
        load_recording(png)
    trace = tmp_path / "trace.mcap"
    with McapRecorder(trace) as rec:
        rec.write_frame(can.Message(arbitration_id=0x10, data=b"\x01", channel="control"))
    with pytest.raises(RecordingError, match=r"trace\.mcap: not a hilbridge run recording.*hilbridge decode"):
        load_recording(trace)
    with pytest.raises(McapFormatError, match="no such file"):
        load_recording(tmp_path / "missing.mcap")


def test_truncated_recording_says_what_is_lost(recorded: dict[str, Any], tmp_path: Path) -> None:
    data = recorded["path"].read_bytes()
    with recorded["path"].open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    indexes = summary.attachment_indexes
    first_log = min(a.offset for a in indexes if a.name.startswith("logs/"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: first_log - 100])  # in the last chunk of frames, before any node's logs
    r = load_recording(cut)
    assert not r.complete and r.run is None
    assert "recovered" in r.problem and "discarded" in r.problem
    assert "logs of pmac" in r.missing
    tail = tmp_path / "tail.mcap"
    tail.write_bytes(data[:-40])  # only the footer lost: everything else is there
    r2 = load_recording(tail)
    assert not r2.complete and r2.run is not None and r2.missing == []
    assert logs_hash(r2.require_run().logs) == recorded["summary"]["logs_sha256"]


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_full_queue_blocks_instead_of_dropping(tmp_path: Path, writer: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stalled writer makes on_frame wait (back-pressure); nothing is lost."""
    import bridge.recording.recorder as recording

    gate = threading.Event()
    if writer == "thread":  # stall the writer thread at its next batch
        real = recording._Writer._write_frames

        def stalled(self: Any, batch: Any) -> None:
            gate.wait()
            real(self, batch)

        monkeypatch.setattr(recording._Writer, "_write_frames", stalled)
    rig = experiment_rig("linear-groove", duration_s=0.1)
    rec = RunRecorder(tmp_path / "q.mcap", rig, experiment="linear-groove", batch_frames=64, writer=writer)
    hb = rig.harness.event("heartbeat_pmac")
    n = 64 * 200  # ~1 MB of batches: more than a pipe or the queue holds
    if writer == "process":
        os.kill(rec._link.pid, signal.SIGSTOP)  # type: ignore[union-attr]
    try:
        def feed() -> None:
            for _ in range(n):
                rec.on_frame("control", can.Message(arbitration_id=hb.can_id, data=bytes(8), is_extended_id=False))

        t = threading.Thread(target=feed)
        t.start()
        t.join(0.5)
        assert t.is_alive()  # blocked, not dropping
    finally:
        gate.set()
        if writer == "process":
            os.kill(rec._link.pid, signal.SIGCONT)  # type: ignore[union-attr]
    t.join(60)
    rec.abort("test")
    assert rec.frames == n and rec.result["frames_recorded"] == n and rec.wait_s > 0
    assert sum(1 for _ in can.LogReader(str(tmp_path / "q.mcap"))) == n


def test_process_writer_writes_what_the_thread_writer_writes(recorded: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "p.mcap"
    rig = recorded["rig"]
    rec = RunRecorder(path, rig, experiment="linear-groove", writer="process")
    out = run_rig(rig, Transport.VIRTUAL, on_frame=rec.on_frame)
    rec.finish(out, recorded["summary"])

    def everything(p: Path) -> list[tuple[str, int, bytes]]:
        # the notes' foxglove timestamps hold the wall-clock origin, which differs between the two files
        return [(t, v, orjson.dumps({**m, "timestamp": None}) if t == "/notes" else orjson.dumps(m))
                for t, v, m in _messages(p, "/")]

    assert everything(path) == everything(recorded["path"])
    assert logs_hash(load_recording(path).require_run().logs) == recorded["summary"]["logs_sha256"]


def test_writer_closes_the_file_when_the_run_process_dies(tmp_path: Path) -> None:
    """The recording process sees its pipe close and finishes the file (status interrupted)."""
    path = tmp_path / "orphan.mcap"
    code = (
        "import can, os\n"
        "from bridge.experiments.registry import experiment_rig\n"
        "from bridge.recording.recorder import RunRecorder\n"
        "rig = experiment_rig('linear-groove')\n"
        f"rec = RunRecorder({str(path)!r}, rig, experiment='linear-groove', batch_frames=10, writer='process')\n"
        "hb = rig.harness.event('heartbeat_pmac')\n"
        "for _ in range(100):\n"
        "    rec.on_frame('control', can.Message(arbitration_id=hb.can_id, data=bytes(8)))\n"
        "print(rec._link.pid, flush=True)\n"
        "os._exit(9)  # dies without finish() or abort()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    writer_pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # poll until the orphaned writer has exited
        try:
            os.kill(writer_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    r = load_recording(path)
    assert r.complete and r.status == "interrupted" and "ended without closing" in r.metadata["result"]["reason"]
    assert sum(1 for _ in can.LogReader(str(path))) == 100


def test_listener_hears_every_frame_of_other_processes_buses() -> None:
    """FrameListener on any BusMap (here python-can virtual channels) gets every frame, by logical bus."""
    rig = experiment_rig("linear-groove")
    tag = f"listen-{os.getpid()}-"
    busmap = BusMap("virtual", {"sensor": tag + "s", "control": tag + "c"})
    got: list[tuple[str, int]] = []
    lst = FrameListener(busmap, rig.harness, lambda bus, msg, sent: got.append((bus, msg.arbitration_id)),
                        idle_timeout_s=5.0)
    lst.start()
    senders = {n: can.Bus(interface="virtual", channel=ch) for n, ch in busmap.channels.items()}
    try:
        force, control = rig.harness.wire("force"), rig.harness.event("control")
        # frames not of the harness (an extended ID, a wrong length), sent first so they are read
        # before the last frame of the run: passed on, but counted apart
        senders["sensor"].send(can.Message(arbitration_id=force.can_id, is_extended_id=True, data=bytes(64),
                                           is_fd=True))
        senders["sensor"].send(can.Message(arbitration_id=force.can_id, is_extended_id=False, data=bytes(2)))
        for _ in range(50):
            senders["sensor"].send(can.Message(arbitration_id=force.can_id, is_extended_id=False, data=bytes(64),
                                                 is_fd=True))
            senders["control"].send(can.Message(arbitration_id=control.can_id, is_extended_id=False, data=bytes(8)))
        assert lst.finish(100) == 0
        assert lst.foreign == 2
    finally:
        for b in senders.values():
            b.shutdown()
    assert sorted(set(got)) == sorted({("sensor", force.can_id), ("control", control.can_id)})
    assert len(got) == 102


# --- interrupting `hilbridge run --record` ---------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_run_closes_its_file(tmp_path: Path, sig: signal.Signals) -> None:
    path = tmp_path / "int.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "linear-groove", "--transport", "virtual",
                             "--record", str(path), "--quiet"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        wait_for_frames(path, proc)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err.decode()
    with warnings.catch_warnings():
        warnings.simplefilter("error", McapTruncatedWarning)  # a complete file: no truncation warning
        frames = list(McapReader(path))
    assert len(frames) > 0
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count >= len(frames)
    r = load_recording(path)
    assert r.complete and r.run is None and r.status == "interrupted"
    assert "KeyboardInterrupt" in r.metadata["result"]["reason"]
    assert int(r.metadata["result"]["frames_recorded"]) == len(frames)


def test_corrupt_chunk_and_corrupt_logs_are_named(recorded: dict[str, Any], tmp_path: Path) -> None:
    data = recorded["path"].read_bytes()
    with recorded["path"].open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[1]
    bad = bytearray(data)
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    bad[mid:mid + 16] = bytes(b ^ 0xFF for b in bad[mid:mid + 16])
    path = tmp_path / "chunk.mcap"
    path.write_bytes(bytes(bad))
    r = load_recording(path)  # the logs are intact: usable, but not complete
    # the scan stops at the damaged chunk and says how much it kept and discarded
    assert not r.complete and "chunk at byte" in r.problem and "discarded" in r.problem
    assert logs_hash(r.require_run().logs) == recorded["summary"]["logs_sha256"]
    log = next(a for a in summary.attachment_indexes if a.name == "logs/machine/force_true_n/0.npy.zst")
    bad = bytearray(data)
    mid = log.offset + log.length // 2
    bad[mid:mid + 16] = bytes(b ^ 0xFF for b in bad[mid:mid + 16])
    path2 = tmp_path / "logs.mcap"
    path2.write_bytes(bytes(bad))
    run = load_recording(path2).require_run()  # log blocks are read when used: the damage shows then
    with pytest.raises(RecordingError, match=r"logs\.mcap: block 0 of the log logs/machine/force_true_n is damaged"):
        logs_hash(run.logs)


def test_fast_chunk_builder_writes_mcaps_own_bytes() -> None:
    import io

    from mcap.writer import Writer

    from bridge.recording.recorder import _use_fast_chunks

    def write(fast: bool) -> bytes:
        buf = io.BytesIO()
        w = Writer(buf, chunk_size=4096)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cids = [w.register_channel(f"/t{i}", "json", sid) for i in range(3)]
        w.add_message(cids[0], 5, b"{}", 5, 0)
        if fast:  # swapped mid-chunk, as McapRecorder's subclass does after registering its channels
            assert _use_fast_chunks(w)
        for k in range(2000):  # several chunks, out-of-order log times across channels
            w.add_message(cids[k % 3], (k * 7919) % 5000, b'{"k":%d}' % k, k, k)
        w.finish()
        return buf.getvalue()

    assert write(True) == write(False)


def test_a_v1_recording_is_still_read(tmp_path: Path) -> None:
    """Format v1 held each node's logs as one .npz and the traffic in run.json's statistics."""
    import io

    import zstandard

    from bridge.analysis.groove import bus_load_series

    rig = experiment_rig("linear-groove")
    logs = {n: {"a_t_s": np.arange(5) * 0.1, "b": np.ones((5, 3)) * i} for i, n in enumerate(rig.spec.devices)}
    stats = {n: {"node": n, "notes": [], "traffic": [["sensor", 0, 8, False, False, 7], ["sensor", 1, 8, False, False, 3],
                                                     ["control", 1, 8, False, False, 1]]} for n in rig.spec.devices}
    path = tmp_path / "v1.mcap"
    rec = McapRecorder(path, metadata={"run": {"format": "hilbridge.run.v1", "experiment": "linear-groove"}})
    rec.add_attachment("rig.toml", rig.to_toml().encode())
    for node, arrays in logs.items():
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        rec.add_attachment(f"logs/{node}.npz.zst", zstandard.ZstdCompressor().compress(buf.getvalue()))
    info = {"transport": "virtual", "wall_time_s": 1.0, "sim_time_s": 0.5, "frames": {n: 11 for n in logs},
            "stats": stats}
    rec.add_attachment("run.json", json.dumps(info).encode())
    rec.add_attachment("summary.json", json.dumps({"experiment": "linear-groove"}).encode())
    rec.add_metadata("result", {"status": "complete"})
    rec.stop()
    run = load_recording(path).require_run()
    for node, arrays in logs.items():
        assert all(np.array_equal(run.logs[node][k], v) for k, v in arrays.items())
    load = bus_load_series(rig, run)  # from the statistics' traffic, as a table
    assert set(load) == {"sensor", "control"} and list(load["sensor"][0]) == [0.005, 0.015]
    assert load["sensor"][1][0] / load["sensor"][1][1] == pytest.approx(7 / 3)  # 7 frames, then 3, per node
