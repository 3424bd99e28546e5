"""can-utils against a live rig on vcan0 (CI VM): candump records it, cansend disturbs it.

One short run of the thesis rig over vcan0 (three node processes, `hilbridge run --transport
socketcan --record`) while Debian's ``candump -L vcan0`` writes a capture, and ``cansend`` puts
frames on the bus that are not the rig's (tests/_foreign_frames.py). Then:

* ``hilbridge decode`` reads the capture to exactly the signals of the run's own recording;
* cantools decodes every frame of the capture with protocols/hilbridge.dbc to the values our
  decoder gives, and refuses the frames our decoder refuses;
* the run reports the injected frames (summary ``frame_errors`` per node, a warning line) and
  its recording still holds every frame the nodes sent.

Short on purpose: the VM runs Python ~11x slower than the host (docs/ci.md); one run serves
every test. Waits are for conditions with generous deadlines, never fixed sleeps.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from mcap.reader import make_reader

from bridge.cli import main
from bridge.cli.decode import open_log
from bridge.experiments.registry import experiment_rig, load_recording
from bridge.recording.mcap_io import McapReader
from bridge.rig.specs import THESIS_DEVICES
from protocols.decode import FrameDecoder, StreamIndexTracker
from protocols.errors import FrameError
from tests._foreign_frames import FOREIGN_FRAMES, expected_frame_errors

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
REPO = Path(__file__).resolve().parents[1]
DURATION_S = 0.3  # simulated: past the start of the groove (0.1 s), ~2,000 frames
#: Deadline for a condition (candump listening, the rig past its boot) and the nodes' input
#: timeout in the VM, where the three node processes take 20-60 s to import before they send
#: anything, and several minutes when the host is busy (measured: over 120 s at load 10 on
#: 2 cores).
WAIT_S = 600.0
#: A frame candump must show before the run starts: proof that it is listening. Not a harness ID.
MARKER = "7FE#C0FFEE"
HARNESS = experiment_rig("linear-groove").harness
#: What the run must at least carry (90 % of its length at the harness rates: the run ends a
#: little past DURATION_S): stream samples, and decoded values (with the index signals).
MIN_SAMPLES = 0.9 * DURATION_S * sum(w.rate_hz for w in HARNESS.wires)
MIN_VALUES = 0.9 * DURATION_S * sum(w.frames_per_s * (1 + len(w.signal_names())) for w in HARNESS.wires)


def _can_utils(tool: str) -> str:
    path = shutil.which(tool)
    assert path, f"{tool} not found: install Debian's can-utils (bash tools/vcan_vm.sh --install-deps)"
    return path


def _cansend(frame: str) -> None:
    subprocess.run([_can_utils("cansend"), CHANNEL, frame], check=True, timeout=60, capture_output=True)


def _wait_until_listening(path: Path, proc: subprocess.Popen[bytes]) -> None:
    """cansend the MARKER every 0.5 s until candump has written it: then it is listening (a
    frame sent before it bound its socket is not in the capture)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"candump exited ({proc.returncode}): {proc.stderr.read() if proc.stderr else ''!r}"
        _cansend(MARKER)
        if MARKER in path.read_text(errors="replace"):
            return
        time.sleep(0.5)  # the pace of the markers; the wait is for the file's content
    pytest.fail(f"candump did not write {MARKER!r} to {path} within {WAIT_S} s")


def _inject_when_running(done: threading.Event, errors: list[str]) -> None:
    """On the first force frame (the nodes are past their boot barrier) cansend every foreign frame.
    No deadline of its own: the run's end (``done``) bounds the wait, however slow the VM is."""
    force_id = HARNESS.wire("force").can_id
    try:
        with can.Bus(interface="socketcan", channel=CHANNEL, fd=True) as bus:
            while not done.is_set():
                msg = bus.recv(0.5)
                if msg is not None and msg.arbitration_id == force_id:
                    break
            else:
                errors.append("no force frame on vcan0 before the run ended")
                return
        for f in FOREIGN_FRAMES:
            _cansend(f.cansend)
    except Exception as exc:  # reported by the fixture, not lost in the thread
        errors.append(f"{type(exc).__name__}: {exc}")


@pytest.fixture(scope="module")
def vcan_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("can-utils")
    capture, record, summary = tmp / "capture.log", tmp / "run.mcap", tmp / "summary.json"
    # stdbuf: a line per frame reaches the file at once (candump's stdout is a file here)
    with capture.open("wb") as out:
        candump = subprocess.Popen(["stdbuf", "-oL", _can_utils("candump"), "-L", CHANNEL], stdout=out,
                                   stderr=subprocess.PIPE)
    try:
        _wait_until_listening(capture, candump)
        done, errors = threading.Event(), []
        injector = threading.Thread(target=_inject_when_running, args=(done, errors), daemon=True)
        injector.start()
        stderr = io.StringIO()
        try:
            with contextlib.redirect_stderr(stderr):
                rc = main(["run", "linear-groove", "--compensation", "deflection", "--transport", "socketcan",
                           "--duration", str(DURATION_S), "--seed", "3", "--record", str(record),
                           "--summary", str(summary), "--quiet", "--set", f"run.input_timeout_s={WAIT_S:g}"])
        finally:
            done.set()
            injector.join(WAIT_S)
        assert rc == 0, stderr.getvalue()
        assert not errors, errors
    finally:
        candump.send_signal(signal.SIGINT)
        try:
            candump.wait(60)
        except subprocess.TimeoutExpired:
            candump.kill()
            candump.wait(10)
    yield {"capture": capture, "record": record, "summary": json.loads(summary.read_text()),
           "stderr": stderr.getvalue(), "tmp": tmp}


def _decode_csv(path: Path, out: Path) -> list[dict[str, str]]:
    """``hilbridge decode PATH -o OUT`` (the command line, in this process); rows without time_s."""
    with contextlib.redirect_stderr(io.StringIO()):
        assert main(["decode", str(path), "-o", str(out)]) == 0
    with out.open(newline="") as fh:
        return [{k: v for k, v in row.items() if k != "time_s"} for row in csv.DictReader(fh)]


def _key(row: dict[str, str]) -> tuple[str, ...]:
    return tuple(row.values())


def test_hilbridge_decode_reads_the_capture_as_the_recording(vcan_run: dict[str, Any]) -> None:
    """The candump capture and the run's MCAP decode to the same rows (time stamps aside:
    the capture's are the kernel's wall clock, the recording's virtual time)."""
    from_capture = _decode_csv(vcan_run["capture"], vcan_run["tmp"] / "capture.csv")
    from_record = _decode_csv(vcan_run["record"], vcan_run["tmp"] / "record.csv")
    assert len(from_capture) > MIN_SAMPLES
    assert sorted(map(_key, from_capture)) == sorted(map(_key, from_record))


def test_the_capture_holds_the_recordings_signals(vcan_run: dict[str, Any]) -> None:
    """Every sample the recording's /signals blocks hold, decoded from the capture: same index,
    same value, bit for bit."""
    decoder, tracker = FrameDecoder(HARNESS), StreamIndexTracker()
    captured: dict[tuple[str, int], tuple[float, ...]] = {}
    for msg in open_log(vcan_run["capture"]):
        try:
            f = tracker.decode(decoder, None, msg.arbitration_id, msg.data)
        except FrameError:
            continue
        if f.samples is not None and f.first_index is not None:
            for k, row in enumerate(f.samples.tolist()):
                captured[(f.name, f.first_index + k)] = tuple(row)
    recorded: dict[tuple[str, int], tuple[float, ...]] = {}
    with vcan_run["record"].open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if not channel.topic.startswith("/signals/"):
                continue
            wire = HARNESS.wire(channel.topic.removeprefix("/signals/"))
            block = json.loads(message.data)
            for k in range(len(block["t_s"])):
                recorded[(wire.name, block["index"] + k)] = tuple(block[ch][k] for ch in wire.channels)
    assert len(recorded) > MIN_SAMPLES
    assert recorded == captured


def test_cantools_decodes_the_capture_with_our_dbc(vcan_run: dict[str, Any]) -> None:
    db = cantools.database.load_file(str(REPO / "protocols" / "hilbridge.dbc"), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    ours = FrameDecoder(HARNESS)
    values = mismatches = refused = 0
    for msg in open_log(vcan_run["capture"]):
        try:
            dec = ours.decode(None, msg.arbitration_id, msg.data)
        except FrameError:
            refused += 1
            with pytest.raises((KeyError, cantools.database.DecodeError)):  # cantools refuses it too
                db.decode_message(msg.arbitration_id, bytes(msg.data))
            continue
        got = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert isinstance(got, dict)
        for name, value in dec.values.items():
            values += 1
            mismatches += got[name] != pytest.approx(value, rel=1e-12, abs=0)
    assert values > MIN_VALUES and mismatches == 0
    markers = vcan_run["capture"].read_text().count(f" {CHANNEL} {MARKER}")
    assert markers >= 1 and refused == markers + len(FOREIGN_FRAMES)  # the markers and the injected frames


def test_the_run_reports_the_injected_frames(vcan_run: dict[str, Any]) -> None:
    want = expected_frame_errors(HARNESS, THESIS_DEVICES, FOREIGN_FRAMES, one_channel=True)
    assert vcan_run["summary"]["frame_errors"] == want
    assert f"{sum(want.values())} received frames could not be used" in vcan_run["stderr"]
    capture = vcan_run["capture"].read_text()
    for f in FOREIGN_FRAMES:
        assert f" {CHANNEL} {f.cansend}" in capture, f.cansend  # candump saw what cansend sent
    result = load_recording(vcan_run["record"]).metadata["result"]
    assert result["frames_missing"] == "0" and result["transport"] == "socketcan"
    assert int(result["frames_recorded"]) == int(result["frames_sent"]) + len(FOREIGN_FRAMES)
    assert sum(1 for _ in McapReader(vcan_run["record"])) == int(result["frames_recorded"])


def test_canbusload_sees_classic_frames_only() -> None:
    """What docs/recording.md says of canbusload (can-utils 2020.11): its socket is not opened
    for CAN FD, so FD frames never reach it and it reports classic frames only."""
    classic, fd = "123#1122334455667788", "124##1" + "AB" * 64
    proc = subprocess.Popen(["stdbuf", "-oL", _can_utils("canbusload"), f"{CHANNEL}@1000000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    counts: list[int] = []  # frames of each 1 s report, as canbusload prints them

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            m = re.match(rf"\s*{CHANNEL}@1000000\s+(\d+)\s", line)
            if m:
                counts.append(int(m.group(1)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while not counts:  # its first report: it is listening
            assert time.monotonic() < deadline and proc.poll() is None, "canbusload printed no report"
            time.sleep(0.05)  # polling its output
        for _ in range(5):
            _cansend(classic)
            _cansend(fd)
        seen = len(counts)
        while len(counts) < seen + 3:  # three more reports: every frame sent has been counted
            assert time.monotonic() < deadline and proc.poll() is None, "canbusload stopped reporting"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    assert sum(counts) == 5, counts  # the 5 classic frames; none of the 5 FD frames
