"""The host link end to end: pyserial on the pty and on TCP, against a PMAC running in a node.

The PMAC runs in a :class:`NodeRuntime` on python-can virtual buses against stand-ins
for the machine (velocity-mode slides) and the DAQ, or against the real rig. One
thread runs the nodes cooperatively up to a virtual-time gate the test moves
(:meth:`RigLoop.run_to`), so what the host reads is deterministic: the loop is idle at
the gate while the host asks (no sleeps, no wall-time windows).
"""

from __future__ import annotations

import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future

import numpy as np
import pytest
import serial

from bridge.experiments.registry import experiment_rig
from bridge.runtime.host_link import HostLink, Pacer
from bridge.runtime.node import NodeRuntime
from bridge.transports.virtual import open_virtual_buses, shutdown_all
from firmware_sim.base import Device, DeviceState, Inputs, Outputs, Params
from firmware_sim.daq import Daq
from firmware_sim.machine import Machine
from firmware_sim.pmac import Pmac
from protocols.wires import Harness, thesis_harness

H = thesis_harness()
P_NS = H.wire("servo").period_ns
ACK, BELL, CR = b"\x06", b"\x07", b"\r"
_ERR = re.compile(rb"\x07\r?\n?ERR\d{3}\r$")  # the error form with I6 = 1 or 3
#: Stand-in slide: velocity-mode amplifier, dx/dt = G·u. With Table 2's gains at 752 Hz the
#: loop is stable for G up to a few 1e-3 (m/s)/V; 1e-3 gives ~10 % overshoot.
G_M_PER_S_PER_V = 1e-3


class SlideStandIn(Device):
    """Three velocity-mode slides (dx/dt = G·u), integrated at the encoder rate; force 0."""

    name = "machine"
    PINS = Machine.PINS

    def reset(self) -> None:
        self.x = np.zeros(3)
        self.k_enc = self.k_force = 0
        self.enc_ns = self.harness.wire("encoder").period_ns
        self.force_ns = self.harness.wire("force").period_ns
        self.m_per_count = self.harness.wire("encoder").units_per_count * 1e-6

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        k1 = -(-t_end_ns // self.enc_ns)
        if k1 > self.k_enc:
            u = inputs.sample("servo", np.arange(self.k_enc, k1, dtype=np.int64) * self.enc_ns)
            rows = np.empty((len(u), 3))
            for i in range(len(u)):
                rows[i] = np.round(self.x / self.m_per_count)
                self.x = self.x + G_M_PER_S_PER_V * u[i] * self.enc_ns * 1e-9
            outputs.emit("encoder", rows)
            self.k_enc = k1
        f1 = -(-t_end_ns // self.force_ns)
        if f1 > self.k_force:
            outputs.emit("force", np.zeros((f1 - self.k_force, 3)))
            self.k_force = f1


class DaqStandIn(Device):
    """Analog out 0 V at the DAQ's rate (no prediction)."""

    name = "daq"
    PINS = Daq.PINS

    def reset(self) -> None:
        self.k = 0
        self.p_ns = self.harness.wire("daq_out").period_ns

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        k1 = -(-t_end_ns // self.p_ns)
        if k1 > self.k:
            outputs.emit("daq_out", np.zeros((k1 - self.k, 1)))
            self.k = k1


_RIG = itertools.count()


class RigLoop:
    """Runs the nodes round robin in one thread; the machine never goes past ``gate_ns``."""

    def __init__(self, devices: list[Device], harness: Harness) -> None:
        prefix = f"hilbridge-hostlink-{os.getpid()}-{next(_RIG)}-"
        self.rts: dict[str, NodeRuntime] = {}
        self.buses = []
        for d in devices:
            buses = {k: v for k, v in open_virtual_buses(harness, prefix)().items() if k in harness.buses_of(d.name)}
            self.buses += list(buses.values())
            self.rts[d.name] = NodeRuntime(d, harness, buses, input_timeout_s=60)
            d.state = DeviceState.RUNNING  # as NodeRuntime.run does
        self.pmac_rt, self.machine_rt = self.rts["pmac"], self.rts["machine"]
        self.gate_ns = 0
        self.idle = False
        self.quit = False
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._loop, name="rig-loop", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.quit:
            moved = False
            for rt in self.rts.values():
                if rt is self.machine_rt and rt.t_done_ns >= self.gate_ns:
                    continue
                if not rt.finished:
                    moved |= rt.poll()
                elif rt is self.pmac_rt:
                    rt.poll()  # host commands still run
            if not moved:
                with self.cond:
                    self.idle = True
                    self.cond.notify_all()
                    self.cond.wait(0.002)

    def run_to(self, t_s: float) -> None:
        """Let virtual time reach ``t_s`` and wait until every node is idle there."""
        with self.cond:
            self.gate_ns = round(t_s * 1e9)
            self.idle = False
            self.cond.notify_all()
            ok = self.cond.wait_for(lambda: self.idle and (self.machine_rt.t_done_ns >= self.gate_ns
                                                           or self.machine_rt.finished), 120)
        assert ok, f"the rig did not reach {t_s} s"

    def in_loop(self, fn):  # type: ignore[no-untyped-def]
        """Evaluate ``fn()`` in the node loop (where the host link's commands run)."""
        fut: Future[object] = Future()
        self.pmac_rt.call_soon(lambda: fut.set_result(fn()))
        return fut.result(30)

    def close(self) -> None:
        self.quit = True
        self.thread.join(10)
        shutdown_all(self.buses)


def ask(port: serial.SerialBase, line: bytes | str) -> bytes:
    """Send one command line and read its whole reply (up to <ACK> or the error)."""
    port.write((line.encode() if isinstance(line, str) else line) + CR)
    return read_reply(port)


def read_reply(port: serial.SerialBase) -> bytes:
    buf = b""
    while True:
        c = port.read(1)
        assert c, f"no complete reply (got {buf!r})"
        buf += c
        if c == ACK or (BELL in buf and _ERR.search(buf)):
            return buf


def values(reply: bytes) -> list[float]:
    assert reply.endswith(ACK), reply
    return [float(v) for v in reply[:-1].split(CR)[:-1]]


@pytest.fixture
def rig() -> Iterator[tuple[RigLoop, HostLink]]:
    pm = Pmac(Pmac.default_params({"pmac.autostart": False, "pmac.hold_after_end": True}), H)
    loop = RigLoop([pm, SlideStandIn(Params(()), H), DaqStandIn(Params(()), H)], H)
    link = HostLink.for_node(loop.pmac_rt)
    link.open_pty()
    link.open_tcp(0)
    try:
        yield loop, link
    finally:
        link.close()
        loop.close()


def _z_gain(pm: Pmac, t_from_ns: int) -> np.ndarray:
    lg = pm.logs()
    sel = (np.rint(lg["loop_t_s"] * 1e9) >= t_from_ns) & (np.abs(lg["z_error_m"]) > 1e-12)
    return lg["z_p_v"][sel] / lg["z_error_m"][sel]


def test_a_host_script_on_the_pty_sets_gains_runs_the_groove_reads_and_kills(rig: tuple[RigLoop, HostLink]) -> None:
    loop, link = rig
    pm = loop.pmac_rt.device
    assert isinstance(pm, Pmac)
    loop.run_to(0.05)
    assert link.pty_path is not None and re.fullmatch(r"/dev/pts/\d+", link.pty_path)
    with serial.Serial(link.pty_path, timeout=10) as port:
        assert ask(port, "I130=41000") == ACK
        assert ask(port, "I130") == b"41000\r\x06"
        assert ask(port, "&1B1R") == ACK
        loop.run_to(0.5)  # the groove began at ~0.15 s
        px, fx, pz, fz = values(ask(port, "#1P #1F #3P #3F"))
        ref = loop.in_loop(lambda: [pm.position_m("x") / 1e-9, pm.following_error_m("x") / 1e-9,
                                    pm.position_m("z") / 1e-9, pm.following_error_m("z") / 1e-9])
        np.testing.assert_allclose([px, fx, pz, fz], ref, atol=0.05 + 1e-9)  # counts, to the tenth
        assert 400_000 < px < 700_000  # 0.35 s of a 100 mm/min groove: ~580 um
        assert pz < 0 and abs(fz) < 5_000  # cutting deeper, following within 5 um
        # a gain change mid-run: effective at the next loop tick, noted with that time
        t_now = loop.in_loop(lambda: loop.pmac_rt.t_done_ns)
        assert ask(port, "I330=60000") == ACK
        t_eff = -(-t_now // P_NS) * P_NS
        assert [t for t, text in loop.pmac_rt.notes if "I330=60000" in text] == [t_eff]
        loop.run_to(0.6)
        np.testing.assert_allclose(_z_gain(pm, t_eff), 60_000, rtol=1e-9)
        assert np.all(np.abs(_z_gain(pm, 0)[:10] - 48_000) < 1e-6)
        assert ask(port, "#1K") == b"\x07ERR001\r"  # a motor of a running program cannot be killed
        port.write(b"\x0b")  # <CTRL-K>: kill every motor (and the program)
        assert read_reply(port) == ACK
        loop.run_to(0.65)
        w1 = int(ask(port, "#1?")[:6], 16)
        assert w1 & (1 << 18) and not w1 & (1 << 19)  # open loop, amplifier disabled
        assert not int(ask(port, "??")[:6], 16) & 1  # no program running
        # re-enable and trip a fatal following error: the error status says so
        assert ask(port, "#1J/ #2J/ #3J/ I122=0 #1J^900000") == ACK  # a 0.9 mm step > the 500 um limit
        loop.run_to(0.7)
        assert int(ask(port, "#1?")[6:12], 16) & (1 << 2)  # fatal following error
        assert int(ask(port, "??")[6:12], 16) & (1 << 19)
    assert pm.state is DeviceState.FAULT and not loop.pmac_rt.finished  # the controller stays up
    loop.run_to(0.75)
    assert loop.pmac_rt.t_done_ns >= 0.74e9


def test_tcp_and_pty_clients_share_the_controller_but_not_their_addressing(rig: tuple[RigLoop, HostLink]) -> None:
    loop, link = rig
    loop.run_to(0.02)
    assert link.tcp_address is not None
    host, port_n = link.tcp_address
    assert host == "127.0.0.1"
    with serial.serial_for_url(f"socket://{host}:{port_n}", timeout=10) as tcp, \
            serial.Serial(link.pty_path, timeout=10) as pty:
        assert ask(tcp, "#2 I230=40000 I122=0 #1J^2000") == ACK
        assert ask(pty, "I230") == b"40000\r\x06"
        loop.run_to(0.3)
        pm = loop.pmac_rt.device
        assert isinstance(pm, Pmac)
        x = loop.in_loop(lambda: pm.position_m("x") / 1e-9)
        assert values(ask(pty, "P")) == [pytest.approx(x, abs=0.05)]  # motor 1: the pty's own addressing
        assert x == pytest.approx(2000, rel=0.1)  # the 2 um step, still settling (K_i/K_p = 4.9 /s)
        assert values(ask(tcp, "M161")) == [pytest.approx(2000)]  # tcp: #1 after its own #1J^


def test_garbage_long_lines_and_vanishing_clients_leave_the_controller_running(rig: tuple[RigLoop, HostLink]) -> None:
    loop, link = rig
    loop.run_to(0.02)
    assert link.pty_path is not None and link.tcp_address is not None
    with serial.Serial(link.pty_path, timeout=10) as port:
        assert ask(port, b"I130=1" * 100) == b"\x07ERR003\r"  # 600 characters
        assert ask(port, bytes(range(0x80, 0x100))) == b"\x07ERR004\r"
        assert ask(port, b"\x00\x1b[A") == b"\x07ERR004\r"
        assert ask(port, "I130=12345 ???") == b"\x07ERR003\r"
        assert ask(port, "I130") == b"39000\r\x06"  # none of that changed anything
        port.write(b"I130=1")  # ... and the client vanishes mid-command
    assert link.wait_pty_hangup(1)
    with serial.Serial(link.pty_path, timeout=10) as port:
        assert ask(port, "I130") == b"39000\r\x06"  # the half line was dropped, not prefixed
    # binary garbage without a line end, a half command: each client vanishes without a word
    garbage = np.random.default_rng(7).integers(0x80, 0x100, 100_000).astype(np.uint8).tobytes()
    for junk in (b"#1J", garbage, b"I130=2"):
        with socket.create_connection(link.tcp_address, timeout=10) as s:
            s.sendall(junk)
    with serial.serial_for_url(f"socket://{link.tcp_address[0]}:{link.tcp_address[1]}", timeout=10) as tcp:
        tcp.write(b"\xff\xfe\r" * 100)  # 100 garbage lines: 100 refusals, in order
        assert b"".join(read_reply(tcp) for _ in range(100)) == b"\x07ERR004\r" * 100
        assert ask(tcp, "I130 #1?") == b"39000\r882000008001\r\x06"
        # a control character is a command even inside garbage, as on a PMAC: <CTRL-K> kills
        tcp.write(b"\xff\x0b\xfe\r")
        assert read_reply(tcp) == ACK and read_reply(tcp) == b"\x07ERR004\r"
        assert int(ask(tcp, "#1?")[:6], 16) & (1 << 18)
        assert ask(tcp, "#1J/ #2J/ #3J/") == ACK
    loop.run_to(0.2)
    assert loop.pmac_rt.t_done_ns >= 0.19e9 and not loop.pmac_rt.finished
    with serial.Serial(link.pty_path, timeout=10) as port:
        assert ask(port, "B1R") == ACK


def test_on_the_real_rig_a_gain_change_mid_groove_acts_on_the_machine() -> None:
    rig_ = experiment_rig("linear-groove", values={"pmac.autostart": False, "pmac.hold_after_end": True})
    loop = RigLoop([rig_.make_device(n) for n in ("pmac", "daq", "machine")], rig_.harness)
    link = HostLink.for_node(loop.pmac_rt)
    host, port_n = link.open_tcp(0)
    pm = loop.pmac_rt.device
    assert isinstance(pm, Pmac)
    try:
        with serial.serial_for_url(f"socket://{host}:{port_n}", timeout=30) as tcp:
            assert ask(tcp, "B1R") == ACK
            loop.run_to(0.25)
            x, fz = values(ask(tcp, "#1P #3F"))
            assert x > 100_000 and abs(fz) < 20_000  # moving along x, z following within 20 um
            t_now = loop.in_loop(lambda: loop.pmac_rt.t_done_ns)
            assert ask(tcp, "I330=52000") == ACK
            loop.run_to(0.35)
            np.testing.assert_allclose(_z_gain(pm, -(-t_now // P_NS) * P_NS), 52_000, rtol=1e-9)
            assert ask(tcp, "A") == ACK  # STOP: the real machine and DAQ end their run ...
            loop.run_to(0.5)
            assert loop.machine_rt.finished and loop.pmac_rt.finished  # ... and so the PMAC's inputs end
            # (this test loop still serves a finished node's commands; `hilbridge node` exits here)
            assert ask(tcp, "#1?")[:6] == b"882000"
    finally:
        link.close()
        loop.close()
    assert any("host link: I330=52000" in text for _, text in loop.pmac_rt.notes)


def test_pacer_holds_virtual_time_to_the_wall_clock() -> None:
    jobs: list[Callable[[], None]] = []
    wall = [100.0]
    sim_ns = [0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        wall[0] += s

    pacer = Pacer(jobs.append, lambda: sim_ns[0], 2.0, clock=lambda: wall[0], sleep=sleep, max_sleep_s=0.05)
    pacer.start()
    for _ in range(200):
        job = jobs.pop(0)
        sim_ns[0] += 10_000_000  # the node advanced 10 ms of virtual time since the last poll
        job()
    assert len(jobs) == 1  # it keeps itself scheduled
    # 2 s of virtual time at 2 sim-s per wall-s: 1 s of wall time (within one poll's 10 ms)
    assert wall[0] - 100.0 == pytest.approx(1.0, abs=0.0051)
    assert max(slept) <= 0.05
    wall[0] += 30.0  # the node could not advance for 30 s (booting, starved) ...
    for _ in range(100):
        sim_ns[0] += 10_000_000
        jobs.pop(0)()
    assert wall[0] - 131.0 == pytest.approx(0.5 - 0.1, abs=0.011)  # ... only 0.1 s is made up (two polls)
    pacer.stop()
    jobs.pop(0)()
    assert not jobs


def test_cli_prints_the_pty_then_the_tcp_port_and_serves_them() -> None:
    channel = f"hilbridge-cli-hostlink-{os.getpid()}"
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "node", "pmac", "--host-link", "both",
                             "-i", "virtual", "-c", channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first, second = proc.stdout.readline(), proc.stdout.readline()
        assert re.fullmatch(r"pty: /dev/pts/\d+\n", first), first
        m = re.fullmatch(r"tcp: 127\.0\.0\.1:(\d+)\n", second)
        assert m, second
        with serial.Serial(first.split()[1], timeout=10) as port:
            assert ask(port, "I330=50000") == ACK
        with serial.serial_for_url(f"socket://127.0.0.1:{m.group(1)}", timeout=10) as tcp:
            assert ask(tcp, "I330") == b"50000\r\x06"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "interrupted" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_refuses_a_host_link_on_another_device() -> None:
    r = subprocess.run([sys.executable, "-m", "bridge.cli", "node", "daq", "--host-link", "pty", "-i", "virtual",
                        "-c", "x"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "hilbridge node pmac" in r.stderr
