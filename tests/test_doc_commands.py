"""The python-can command lines of docs/recording.md, run exactly as written.

Every ``can_logger``, ``can_player`` and ``can_logconvert`` line of the doc's shell blocks is
found here and run with the same argv (only the program is the venv's script), in a folder
that holds the input files the line names. Lines on vcan0 are marked ``vcan`` and run in the
CI VM; the hub line gets a hub on the port it names. A line added to the doc is picked up
without editing this file; a line whose tool or input this file does not know fails.
"""

from __future__ import annotations

import logging
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import can
import pytest
from _traffic import thesis_frames

from bridge.recording.mcap_io import McapTruncatedWarning
from bridge.transports.hub import HubServer

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "recording.md"
TOOLS = ("can_logger", "can_player", "can_logconvert")
BIN = Path(sys.executable).parent
#: Generous: in the VM each of these tools takes 10-30 s just to import python-can and our plugin.
TOOL_TIMEOUT_S = 300.0


def doc_commands() -> list[list[str]]:
    """argv of every python-can tool line in the ``sh`` blocks of docs/recording.md."""
    out: list[list[str]] = []
    block = False
    for line in DOC.read_text().splitlines():
        if line.startswith("```"):
            block = not block and line.strip() in ("```sh", "```bash")
            continue
        if block:
            argv = shlex.split(line, comments=True)
            if argv and argv[0] in TOOLS:
                out.append(argv)
    return out


def _params() -> list[object]:
    params: list[object] = []
    for argv in doc_commands():
        marks = [pytest.mark.vcan] if "vcan0" in argv else []
        params.append(pytest.param(argv, id=shlex.join(argv), marks=marks))
    return params


def _input(cwd: Path, name: str) -> list[can.Message]:
    """Write the file ``name`` a doc line reads (thesis-harness test traffic; for run.mcap too:
    python-can's tools read only a run recording's frames, and a run in the VM would cost a
    minute of imports); return the frames it holds."""
    frames = thesis_frames(0.005)
    with can.Logger(cwd / name) as log:  # by suffix: .mcap (ours), .log (candump -L text), …
        for m in frames:
            log(m)
    return frames


def _wire(msgs: list[can.Message]) -> list[tuple[int, bool, bool, bytes]]:
    return [(m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) for m in msgs]


def _read(path: Path) -> list[can.Message]:
    with warnings.catch_warnings():
        warnings.simplefilter("error", McapTruncatedWarning)  # a file closed validly
        return list(can.LogReader(path))


def _popen(argv: list[str], cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([str(BIN / argv[0]), *argv[1:]], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_connected(proc: subprocess.Popen[str]) -> None:
    """can_logger prints 'Connected to <bus>' once its bus is open: frames sent after it are logged."""
    assert proc.stdout is not None
    deadline = time.monotonic() + TOOL_TIMEOUT_S
    for line in proc.stdout:  # ends when the tool exits
        if line.startswith("Connected to"):
            return
        assert time.monotonic() < deadline, "can_logger did not connect in time"
    pytest.fail(f"can_logger exited before connecting: {proc.communicate()}")


def _stop(proc: subprocess.Popen[str]) -> str:
    proc.send_signal(signal.SIGINT)  # how the doc says to stop it
    try:
        _, err = proc.communicate(timeout=TOOL_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return err


#: A frame not in the test traffic, sent while waiting for the logger (see _send_until_on_disk).
TICK = can.Message(arbitration_id=0x7FD, is_extended_id=False, data=b"\x01")


def _send_until_on_disk(bus: can.BusABC, msgs: list[can.Message], path: Path) -> None:
    """Send ``msgs``, then a TICK every 0.3 s until they are on disk. The doc's lines use the
    writer's default chunking, which writes a chunk out once it spans 1 s of frame time: the
    ticks move the time on (they are left out of the comparison)."""
    for m in msgs:
        bus.send(m)
    deadline = time.monotonic() + TOOL_TIMEOUT_S
    while _frames_on_disk(path) < len(msgs):
        assert time.monotonic() < deadline, f"{path}: the logger did not write the frames"
        bus.send(TICK)
        time.sleep(0.3)  # the pace of the ticks; the wait itself is for the file's content


def _frames_on_disk(path: Path) -> int:
    if not path.exists():
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapTruncatedWarning)
        try:
            return sum(1 for m in can.LogReader(path) if m.arbitration_id != TICK.arbitration_id)
        except ValueError:  # not even the header yet
            return 0


def _logger(argv: list[str], cwd: Path) -> None:
    out = cwd / argv[argv.index("-f") + 1]
    iface, channel = argv[argv.index("-i") + 1], argv[argv.index("-c") + 1]
    msgs = [m for m in thesis_frames(0.003) if m.channel == "sensor"]
    if iface == "hilbridge":
        port = int(dict(kv.split("=", 1) for kv in argv[argv.index("--bus-kwargs") + 1:] if "=" in kv)["port"])
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                pytest.skip(f"port {port} (named in the doc line) is taken on this machine")
        with HubServer(host="127.0.0.1", port=port):
            proc = _popen(argv, cwd)
            _wait_connected(proc)
            with can.Bus(interface="hilbridge", channel=channel, port=port, fd=True) as tx:
                _send_until_on_disk(tx, msgs, out)
                err = _stop(proc)
    else:
        proc = _popen(argv, cwd)
        _wait_connected(proc)
        with can.Bus(interface=iface, channel=channel, fd=True) as tx:
            _send_until_on_disk(tx, msgs, out)
            err = _stop(proc)
    got = [m for m in _read(out) if m.arbitration_id != TICK.arbitration_id]
    assert _wire(got) == _wire(msgs), err


def _player(argv: list[str], cwd: Path) -> None:
    iface, channel = argv[argv.index("-i") + 1], argv[argv.index("-c") + 1]
    want = _input(cwd, argv[-1])
    got: list[can.Message] = []
    with can.Bus(interface=iface, channel=channel, fd=True) as rx:
        proc = _popen(argv, cwd)
        deadline = time.monotonic() + TOOL_TIMEOUT_S
        while len(got) < len(want) and time.monotonic() < deadline:
            msg = rx.recv(1.0)
            if msg is not None:
                got.append(msg)
        _, err = proc.communicate(timeout=TOOL_TIMEOUT_S)
    assert proc.returncode == 0, err
    assert _wire(got) == _wire(want)


def _logconvert(argv: list[str], cwd: Path) -> None:
    src, dst = argv[1], argv[2]
    want = _input(cwd, src)
    p = subprocess.run([str(BIN / argv[0]), *argv[1:]], cwd=cwd, capture_output=True, text=True,
                       timeout=TOOL_TIMEOUT_S, check=False)
    assert p.returncode == 0, p.stderr
    assert _wire(_read(cwd / dst)) == _wire(want)


@pytest.mark.parametrize("argv", _params())
def test_doc_command_runs_as_written(argv: list[str], tmp_path: Path) -> None:
    tool = argv[0]
    if tool == "can_logger":
        _logger(argv, tmp_path)
    elif tool == "can_player":
        _player(argv, tmp_path)
    else:
        _logconvert(argv, tmp_path)


def test_the_doc_has_lines_of_every_tool() -> None:
    found = {argv[0] for argv in doc_commands()}
    assert found == set(TOOLS)


def test_trc_drops_can_fd_frames_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """What docs/recording.md says of .trc: python-can's TRC writer keeps classic frames only and
    warns for every CAN FD frame it drops (so the FD sensor bus does not go into a .trc)."""
    frames = thesis_frames(0.005)
    with caplog.at_level(logging.WARNING, logger="can.io.trc"), can.Logger(tmp_path / "t.trc") as log:
        for m in frames:
            log(m)
    fd = sum(m.is_fd for m in frames)
    assert fd > 0 and len(re.findall("Logging CAN FD is not implemented", caplog.text)) == fd
    assert _wire(list(can.LogReader(tmp_path / "t.trc"))) == _wire([m for m in frames if not m.is_fd])
