"""Every failure of the command line is one line, ``hilbridge: error: …``, and a non-zero exit.

Each case here used to end in a traceback (or, for ``--duration 1e-12``, in a silent full
run). ``--debug`` adds the traceback back.
"""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.cli import main
from bridge.rig import orchestrate

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(autouse=True)
def _no_debug(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--debug`` sets HILBRIDGE_DEBUG for the process: undo it after every test."""
    monkeypatch.setenv("HILBRIDGE_DEBUG", "0")  # bridge.cli.common.DEBUG_ENV


def one_error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run ``hilbridge ARGV`` in process; assert it failed with exactly one error line; return it."""
    code = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code != 0, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert lines[0].startswith("hilbridge: error: "), err
    return lines[0]


RUN = ["run", "linear-groove", "--transport", "virtual", "--quiet"]


@pytest.mark.parametrize("value", ["1e308", "1e999", "inf", "nan", "9" * 5000, "1" + "0" * 400, "2.5", "0x10"])
def test_set_values_numpy_never_sees(capsys: pytest.CaptureFixture[str], value: str) -> None:
    line = one_error_line(capsys, [*RUN, "--set", f"daq.butter_order={value}"])
    assert "daq.butter_order" in line and "range 1 .. 10" in line
    assert len(line) < 300


def test_huge_integers_in_toml(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f"seed = 1{'0' * 40}\n[daq]\nbutter_order = 1{'0' * 400}\n")
    line = one_error_line(capsys, [*RUN, "--config", str(cfg)])
    assert ("run.seed" in line or "daq.butter_order" in line) and "out of range" in line


def test_seed_beyond_any_integer_type(capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, [*RUN, "--seed", str(2**70)])
    assert "run.seed" in line and "out of range" in line


@pytest.mark.parametrize("text", [
    "x = " + "[" * 5000 + "]" * 5000,             # the TOML parser's own recursion
    "x = " + "{a = " * 5000 + "1" + "}" * 5000,
    ".".join(["a"] * 5000) + " = 1",              # parses, but 5,000 tables deep
    "[" + ".".join(["t"] * 50) + "]\nk = 1",
])
def test_deep_toml(capsys: pytest.CaptureFixture[str], tmp_path: Path, text: str) -> None:
    cfg = tmp_path / "deep.toml"
    cfg.write_text(text + "\n")
    line = one_error_line(capsys, [*RUN, "--config", str(cfg)])
    assert str(cfg) in line and "deep" in line


def test_config_is_a_directory(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    line = one_error_line(capsys, [*RUN, "--config", str(tmp_path)])
    assert "is a directory" in line


def test_config_not_text(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_bytes(bytes(range(256)))
    line = one_error_line(capsys, [*RUN, "--config", str(cfg)])
    assert "UTF-8" in line or "not valid TOML" in line


def test_socketcan_without_vcan(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(orchestrate, "vcan_reason", lambda channel="vcan0": f"there is no interface {channel}")
    line = one_error_line(capsys, ["run", "linear-groove", "--transport", "socketcan", "--quiet"])
    assert "modprobe vcan" in line and "--transport hub" in line


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_hub_on_a_closed_port(capsys: pytest.CaptureFixture[str]) -> None:
    port = _closed_port()
    line = one_error_line(capsys, ["run", "linear-groove", "--transport", "hub", "--hub", f"127.0.0.1:{port}",
                                   "--quiet"])
    assert f"127.0.0.1:{port}" in line and "hilbridge hub" in line


@pytest.mark.parametrize("hub", ["127.0.0.1", "127.0.0.1:x", "127.0.0.1:99999"])
def test_hub_address_malformed(capsys: pytest.CaptureFixture[str], hub: str) -> None:
    assert "--hub expects HOST:PORT" in one_error_line(capsys, [*RUN, "--hub", hub])


def test_duration_shorter_than_a_servo_period(capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, [*RUN, "--duration", "1e-12"])
    assert "--duration" in line and "servo period" in line
    line = one_error_line(capsys, [*RUN, "--set", "pmac.stop_after_s=1e-4"])
    assert "pmac.stop_after_s" in line


def test_feed_drive_duration_uses_its_own_servo_period(capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, ["run", "feed-drive-step", "--transport", "virtual", "--quiet",
                                   "--duration", "1e-4"])
    assert "0.25 ms" in line  # pmac.servo_hz = 4 kHz


def test_monitor_on_a_bus_that_cannot_open(capsys: pytest.CaptureFixture[str]) -> None:
    line = one_error_line(capsys, ["monitor", "-i", "socketcan", "-c", "nosuchcan7", "--once"])
    assert "cannot open the bus socketcan:nosuchcan7" in line
    line = one_error_line(capsys, ["monitor", "-i", "hilbridge", "-c", "sensor", "--bus-kwargs",
                                   f"port={_closed_port()}", "--once"])
    assert "hilbridge hub" in line


@pytest.mark.parametrize("arg", [["--duration", "nan"], ["--duration", "inf"], ["--refresh", "-1"]])
def test_monitor_times_are_checked(capsys: pytest.CaptureFixture[str], arg: list[str]) -> None:
    """``monitor --once --duration nan`` used to wait for ever."""
    line = one_error_line(capsys, ["monitor", "-i", "virtual", "-c", "cli-errors", "--once", *arg])
    assert f"{arg[0]} must be a time > 0 s" in line


def test_host_link_port_out_of_range(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:  # argparse's own one-line usage error
        main(["node", "pmac", "-i", "virtual", "-c", "x", "--host-link", "tcp", "--host-link-port", "99999"])
    assert info.value.code == 2 and "port must be 0..65535" in capsys.readouterr().err


def test_sweep_of_a_billion_runs_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """It used to build the run list and never return."""
    code = main(["sweep", "linear-groove", "--grid", "daq.butter_order=2,3", "--seeds", "1000000000",
                 "--out", str(tmp_path / "s"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "2,000,000,000 runs" in err and len(err.strip().splitlines()) == 1, err


def test_debug_shows_the_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--debug", *RUN, "--set", "daq.butter_order=1e308"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith("hilbridge: error: daq.butter_order")
    assert main([*RUN, "--set", "daq.butter_order=1e308", "--debug"]) == 2  # after the command, too
    assert "Traceback" in capsys.readouterr().err


def test_unexpected_errors_are_one_line(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.cli import params

    def broken(*_a: object, **_k: object) -> None:
        raise TypeError("something inside")

    monkeypatch.setattr(params, "experiment_rig", broken)
    line = one_error_line(capsys, ["params"])
    assert "unexpected TypeError: something inside" in line and "--debug" in line


def _cli(*args: str, **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **kw)  # type: ignore[call-overload]


def test_params_into_a_closed_pipe() -> None:
    """``hilbridge params | head -1``: the reader goes away; no BrokenPipeError, exit 0.

    The pipe is shrunk to one page so that the ~18 kB listing cannot fit in it: the
    writer is still writing when the reader closes.
    """
    read_fd, write_fd = os.pipe()
    fcntl.fcntl(write_fd, fcntl.F_SETPIPE_SZ, 4096)
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "params"], stdout=write_fd,
                            stderr=subprocess.PIPE, text=True)
    os.close(write_fd)
    with os.fdopen(read_fd, "rb") as reader:
        assert reader.read(100)  # the first line has come
    _, err = proc.communicate(timeout=120)  # the reader has gone
    assert proc.returncode == 0, err
    assert err == "", err


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc to find the node processes")
def test_node_killed_during_a_run() -> None:
    """A node process killed mid-run: the run says which and how, in one line, exit 1."""
    proc = _cli("run", "linear-groove", "--transport", "hub", "--quiet", env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 120
        machine = None
        while machine is None and time.monotonic() < deadline and proc.poll() is None:
            machine = next((c for c in _children(proc.pid) if " node machine " in _cmdline(c)), None)
            time.sleep(0.05)  # polling for a process to appear, not synchronising devices
        assert machine is not None, "the machine node never started"
        os.kill(machine, signal.SIGKILL)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 1, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("hilbridge: error: node 'machine' was killed by SIGKILL"), err
