"""Host link: I-variables and jog targets range-checked like the controller's own limits; a lone
PMAC serves its terminal without peers."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_sim.pmac import Axis, Pmac
from firmware_sim.pmac_terminal import PmacTerminal
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.pmac_ascii import ACK
from protocols.wires import thesis_harness

pytestmark = pytest.mark.timeout(300)
H = thesis_harness()
HUGE = "1" + "0" * 20  # 1e20 written out: the host language has no exponents
ERR003 = b"\x07ERR003\r"


@pytest.fixture
def term() -> tuple[PmacTerminal, CollectOutputs, ArrayInputs]:
    pm = Pmac(Pmac.default_params({"pmac.autostart": False, "pmac.hold_after_end": True}), H)
    inputs = ArrayInputs(H, {"force": np.zeros((20_000, 3)), "daq_out": np.zeros((20_000, 1)),
                             "encoder": np.zeros((5_000, 3))})
    return PmacTerminal(pm), CollectOutputs(), inputs


def _cmd(term: tuple[PmacTerminal, CollectOutputs, ArrayInputs], line: str) -> bytes:
    t, out, _ = term
    return t.execute_line(t.new_session(), line, 0, out)


@pytest.mark.parametrize("line", [f"I322={HUGE}", "I122=100001", f"I328={HUGE}", "I128=2147483648"])
def test_i_variables_beyond_the_controllers_limits_are_refused(term: tuple, line: str) -> None:  # type: ignore[type-arg]
    before = _cmd(term, line.split("=")[0])
    assert _cmd(term, line) == ERR003
    assert "must be <=" in term[0].last_error
    assert _cmd(term, line.split("=")[0]) == before  # nothing changed


def test_the_fastest_jog_is_the_fastest_programmed_feed(term: tuple) -> None:  # type: ignore[type-arg]
    # pmac.feed_mm_per_min <= 6000 mm/min = 0.1 m/s = 100,000 counts/ms at 1 nm per count
    assert _cmd(term, "I322=100000") == ACK
    assert _cmd(term, "I322") == b"100000\r" + ACK


@pytest.mark.parametrize("line", [f"#3J={HUGE}", f"#3J=-{HUGE}", "#1J=2147483648", f"#2J^{HUGE}", "#2J^-2147483648"])
def test_jog_targets_beyond_the_encoder_range_are_refused(term: tuple, line: str) -> None:  # type: ignore[type-arg]
    t, out, inputs = term
    pm = t.pmac
    reply = _cmd(term, line)
    assert reply.endswith(ERR003), reply
    assert "beyond the encoder's range" in t.last_error
    pm.advance(round(0.5e9), inputs, out)  # nothing moves (used to end in a fatal following error)
    assert not any(pm.following_error_flags(a)[1] for a in Axis)
    assert not any(pm.jog_active(a) for a in Axis)


def test_a_jog_inside_the_range_still_runs(term: tuple) -> None:  # type: ignore[type-arg]
    assert _cmd(term, "#3J=2147483647") == ACK
    assert term[0].pmac.jog_active(Axis.Z)


def _read_reply(sock: socket.socket) -> bytes:
    """One reply: data lines and <ACK>, or <BELL>ERRnnn<CR>."""
    data = b""
    while not (data.endswith(ACK) or (data.startswith(b"\x07") and data.endswith(b"\r"))):
        chunk = sock.recv(4096)
        if not chunk:
            break
        data += chunk
    return data


def test_a_lone_pmac_serves_its_terminal_without_peers() -> None:
    """``hilbridge node pmac --host-link tcp`` alone: it serves, well past its boot timeout, until Ctrl-C."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "node", "pmac", "-i", "virtual", "-c", f"lone-{os.getpid()}",
         "--host-link", "tcp", "--set", "run.boot_timeout_s=1", "--set", "run.input_timeout_s=0.5"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("tcp: "), line + (proc.stderr.read() if proc.poll() is not None else "")  # type: ignore[union-attr]
        host, port = line.split()[1].rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=30) as sock:
            sock.sendall(b"I322\r")
            assert _read_reply(sock) == b"1000\r" + ACK
            time.sleep(3.0)  # wall time on purpose: three times the boot timeout passes
            assert proc.poll() is None, proc.stderr.read()  # type: ignore[union-attr]
            sock.sendall(b"I322=2000 I322\r")
            assert _read_reply(sock) == b"2000\r" + ACK
            sock.sendall(f"#3J={HUGE}\r".encode())
            assert _read_reply(sock) == ERR003
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "InputTimeout" not in err
    assert "interrupted" in err
