"""Stock third-party tools on our files: python-can's CLI tools, cantools decode, the hub + can.logger."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import can
import pytest
from _traffic import thesis_frames

from bridge.recording.mcap_io import McapTruncatedWarning
from protocols.decode import FrameDecoder
from protocols.wires import thesis_harness

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def run(*args: str, stdin: str | None = None, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    p = subprocess.run([sys.executable, "-m", *args], input=stdin, capture_output=True, text=True,
                       timeout=timeout, env=ENV, check=False)
    assert p.returncode == 0, f"{args} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    return p


def _write(path: Path, msgs: list[can.Message]) -> None:
    with can.Logger(path) as lg:
        for m in msgs:
            lg(m)


def _same_frames(a: list[can.Message], b: list[can.Message], *, t_atol: float) -> None:
    assert len(a) == len(b)
    t0a, t0b = a[0].timestamp, b[0].timestamp
    for x, y in zip(a, b, strict=True):
        assert (x.arbitration_id, x.is_extended_id, x.is_fd, x.bitrate_switch, bytes(x.data)) == (
            y.arbitration_id, y.is_extended_id, y.is_fd, y.bitrate_switch, bytes(y.data))
        assert (x.timestamp - t0a) == pytest.approx(y.timestamp - t0b, abs=t_atol)


@pytest.mark.parametrize(("suffix", "t_atol"), [(".blf", 1e-6), (".asc", 1e-6), (".log", 1e-6)])
def test_can_logconvert_to_other_formats_and_back(tmp_path: Path, suffix: str, t_atol: float) -> None:
    # BLF/ASC/candump keep µs (or better) resolution and relative time; the frames must survive both ways.
    msgs = thesis_frames(0.005)
    src, other, back = tmp_path / "a.mcap", tmp_path / f"a{suffix}", tmp_path / "b.mcap"
    _write(src, msgs)
    run("can.logconvert", str(src), str(other))
    run("can.logconvert", str(other), str(back))
    _same_frames(msgs, list(can.LogReader(back)), t_atol=t_atol)


def test_can_logconvert_mcap_to_mcap_is_exact(tmp_path: Path) -> None:
    msgs = thesis_frames(0.005)
    _write(tmp_path / "a.mcap", msgs)
    run("can.logconvert", str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap"))
    back = list(can.LogReader(tmp_path / "b.mcap"))
    assert [(m.timestamp, m.channel, bytes(m.data)) for m in back] == [(m.timestamp, m.channel, bytes(m.data))
                                                                        for m in msgs]


def test_can_player_replays_an_mcap_file(tmp_path: Path) -> None:
    msgs = thesis_frames(0.003)
    _write(tmp_path / "a.mcap", msgs)
    p = run("can.player", "-i", "virtual", "-c", "replay", "--fd", "--ignore-timestamps", "-v",
            str(tmp_path / "a.mcap"))
    assert p.stdout.count("ID:") == len(msgs)  # -v prints every frame it sends


def test_cantools_decodes_candump_of_our_traffic_with_our_dbc(tmp_path: Path) -> None:
    h = thesis_harness()
    msgs = thesis_frames(0.003)
    log = tmp_path / "candump.log"
    _write(log, msgs)  # candump -L format
    p = run("cantools", "decode", "--single-line", "--no-decode-choices", str(REPO / "protocols" / "hilbridge.dbc"),
            stdin=log.read_text())
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    assert len(lines) == len(msgs)
    dec = FrameDecoder(h)
    for ln, m in zip(lines, msgs, strict=True):
        name, body = re.search(r":: (\w+)\((.*)\)$", ln).groups()  # type: ignore[union-attr]
        ours = dec.decode(m.channel, m.arbitration_id, m.data)
        assert name == ours.name
        theirs = {k: float(v) for k, v in re.findall(r"(\w+): (-?[\d.e+-]+)", body)}
        assert set(theirs) == set(ours.values)
        for k, v in ours.values.items():
            assert theirs[k] == pytest.approx(v, rel=1e-12, abs=0), (name, k)


def test_can_logger_records_from_the_hub(tmp_path: Path) -> None:
    hub_mod = pytest.importorskip("bridge.transports.hub")
    pytest.importorskip("bridge.transports.hub_client")
    out = tmp_path / "trace.mcap"
    msgs = [m for m in thesis_frames(0.004) if m.channel == "sensor"]
    with hub_mod.HubServer(port=0) as hub:
        # --chunk-bytes=1: python-can hands extra --key=value options to the writer, so every
        # frame is flushed and this test can see when the logger has them all.
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "hilbridge", "-c", "sensor", "--fd", "--bus-kwargs",
             f"port={hub.port}", "-f", str(out), "--chunk-bytes=1"],
            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            hub.wait_until(lambda s: s.raw_clients("sensor") >= 1 or logger.poll() is not None, timeout_s=30)
            assert hub.raw_clients("sensor") >= 1, f"logger did not connect: {logger.communicate()}"
            with can.Bus(interface="hilbridge", channel="sensor", port=hub.port, fd=True) as tx:
                for m in msgs:
                    tx.send(m)
                deadline = time.monotonic() + 30
                while _frames_on_disk(out) < len(msgs):  # poll the file with a deadline, no fixed sleep
                    assert time.monotonic() < deadline, "logger did not write every frame"
                    time.sleep(0.02)
            logger.send_signal(signal.SIGINT)
            _, err = logger.communicate(timeout=30)
        finally:
            if logger.poll() is None:
                logger.kill()
                logger.communicate()
    assert logger.returncode == 0, err
    with warnings.catch_warnings():
        warnings.simplefilter("error", McapTruncatedWarning)  # Ctrl-C closes the file validly
        back = list(can.LogReader(out))
    assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in back] == [
        (m.arbitration_id, bytes(m.data), m.is_fd) for m in msgs]


def _frames_on_disk(path: Path) -> int:
    if not path.exists():
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapTruncatedWarning)
        try:
            return sum(1 for _ in can.LogReader(path))
        except ValueError:
            return 0
