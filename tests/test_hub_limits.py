"""The hub's bounds and gates: what a hostile or broken client cannot do to it.

One test per way the hub used to give way: replies that bypassed the queue bound, a long
command in one read, a numeric field too long for ``int``, idle sockets that locked everyone
out, accept errors logged as tracebacks, wildcard binds without a warning, and no way to keep
other hosts or local users off a run's bus.
"""

from __future__ import annotations

import logging
import os
import resource
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import can
import pytest

import bridge.transports.hub as hub_mod
from bridge.cli.hub import read_token
from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport
from bridge.transports.hub import HubServer
from protocols.socketcand import TOKEN_ENV, BadCommand, encode_fdsend, encode_send, encode_sendrtr
from tests._hub_clients import CHANNEL, Bench, RawClient, make_bench

TOKEN = "s3cret-token-for-the-tests-0123456789"


@pytest.fixture
def bench() -> Iterator[Bench]:
    yield from make_bench()


def _ids(bus: can.BusABC, count: int) -> list[int]:
    got: list[int] = []
    for _ in range(count):
        msg = bus.recv(timeout=5)
        assert msg is not None, f"{bus.channel_info}: only {got} arrived"
        got.append(msg.arbitration_id)
    assert bus.recv(timeout=0) is None
    return got


# -- one bound for everything queued for a client -------------------------------------------


def _dropped(peer: str, hub: HubServer) -> bool:
    return any(d.peer == peer for d in hub.disconnects)



def test_a_client_that_sends_echo_and_never_reads_is_dropped_and_logged_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    for bench in make_bench(queue_bytes=64 * 1024):
        raw = RawClient(bench.port, rcvbuf_bytes=4096)
        address = raw.address
        chunk = b"< echo >" * 8192  # 64 KiB of commands, 64 KiB of replies it never reads
        sent = 0
        raw.sock.settimeout(30)
        with caplog.at_level(logging.INFO, logger="bridge.transports.hub"):
            while not any(d.peer == address for d in bench.hub.disconnects):
                assert sent < 256 << 20, "256 MiB of replies queued and the client still not dropped"
                try:
                    raw.sock.sendall(chunk)
                except OSError:  # the hub cut the connection
                    break
                sent += len(chunk)
            assert bench.hub.wait_until(partial(_dropped, address))
        (d,) = [d for d in bench.hub.disconnects if d.peer == address]
        assert "it stopped reading" in d.reason and "more than --queue-bytes 65536" in d.reason
        assert [r.levelname for r in caplog.records if address in r.getMessage()] == ["WARNING"]
        bench.bus_still_works()
        raw.close()


# -- the command limit, however the command arrives -------------------------------------------


def test_a_long_command_in_one_read_is_refused_and_its_neighbours_are_delivered(
    bench: Bench,
) -> None:
    raw = RawClient(bench.port)
    raw.send(b"< open %b >" % CHANNEL.encode())
    assert raw.reply() == b"< ok >"
    padded = b"< send 7A1 2 11" + b" " * 4000 + b"22 >"  # valid but for its 4,019 bytes
    raw.send(b"< send 7A2 1 02 >" + padded + b"< send 7A3 1 03 >")  # one write, one read
    assert b"hub: command of 4019 bytes is longer than 512; discarded" in raw.reply()
    for r in bench.receivers:
        assert _ids(r, 2) == [0x7A2, 0x7A3]
    bench.bus_still_works()
    raw.close()


# -- numeric fields of any length -----------------------------------------------------------


def test_a_numeric_field_of_5000_digits_gets_an_error_and_the_rest_of_the_read_is_handled(
    bench: Bench,
) -> None:
    raw = RawClient(bench.port)
    raw.send(b"< open %b >" % CHANNEL.encode())
    assert raw.reply() == b"< ok >"
    raw.send(
        b"< send 7A2 1 02 >< fdsend 123 0 " + b"9" * 5000 + b" 00 >< send 7A3 1 03 >< echo >"
    )
    assert raw.reply().startswith(b"< error 000 ")
    assert raw.reply() == b"< echo >"
    for r in bench.receivers:
        assert _ids(r, 2) == [0x7A2, 0x7A3]
    bench.bus_still_works()
    raw.close()


@pytest.mark.parametrize("digits", [1, 2, 3, 4301, 100_000])
def test_the_codec_never_calls_int_on_an_unbounded_field(digits: int) -> None:
    long = b"9" * digits
    for encode, toks in (
        (encode_fdsend, [b"fdsend", b"123", b"0", long]),
        (encode_send, [b"send", b"123", long]),
        (encode_sendrtr, [b"sendrtr", b"123", long]),
    ):
        with pytest.raises(BadCommand):
            encode(toks, b"1.000000")


# -- connection cap, idle timeout, accept errors ----------------------------------------------


def test_idle_connections_make_room_for_a_client_when_the_hub_is_full() -> None:
    with HubServer(port=0, max_clients=8) as hub:
        idle = [RawClient(hub.port) for _ in range(8)]
        bus = can.Bus(interface="hilbridge", channel="x", port=hub.port)  # gets in
        assert idle[0].is_closed_by_hub()
        assert any("made room for a new connection" in d.reason for d in hub.disconnects)
        bus.shutdown()
        for c in idle:
            c.close()


def test_when_every_connection_has_a_channel_a_new_one_is_refused_with_the_reason() -> None:
    with HubServer(port=0, max_clients=3) as hub:
        buses = [can.Bus(interface="hilbridge", channel="x", port=hub.port) for _ in range(3)]
        with pytest.raises(can.CanInitializationError, match=r"the hub is full \(--max-clients 3\)"):
            can.Bus(interface="hilbridge", channel="x", port=hub.port)
        assert hub.connections() == 3
        for b in buses:
            b.shutdown()


def test_a_connection_that_opens_no_channel_is_closed_after_the_idle_timeout() -> None:
    with HubServer(port=0, idle_timeout_s=0.3) as hub:
        idle = RawClient(hub.port)
        opened = RawClient(hub.port)
        opened.send(b"< open x >")
        assert opened.reply() == b"< ok >"
        assert b"opened no channel within 0.3 s (--idle-timeout); closing" in idle.reply(10)
        assert idle.is_closed_by_hub()
        opened.send(b"< echo >")
        assert opened.reply() == b"< echo >"  # its timer was cancelled by the open
        opened.close()


def _limit_files(n: int) -> None:
    resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))


def _hub_process(*args: str, files: int = 64) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "hub", "--port", "0", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: _limit_files(files),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line.startswith("hub: 127.0.0.1:"), line + proc.stderr.read()  # type: ignore[union-attr]
    return proc, int(line.rsplit(":", 1)[1])


def test_under_a_low_file_limit_idle_sockets_do_not_lock_out_new_clients() -> None:
    proc, port = _hub_process(files=256)  # --max-clients fitted to ulimit -n
    idle = []
    try:
        for _ in range(250):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            idle.append(s)
        bus = can.Bus(interface="hilbridge", channel="x", port=port, connect_timeout_s=10)
        bus.shutdown()
    finally:
        for s in idle:
            s.close()
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert "Traceback" not in err and "cannot accept" not in err, err[-2000:]


def test_accept_errors_are_logged_at_most_once_a_second_without_tracebacks() -> None:
    proc, port = _hub_process("--max-clients", "1000", files=64)  # more than the fds allow
    socks = []
    try:
        for _ in range(100):
            socks.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:  # observe the log for 3 s of refused accepts
            select.select([], [], [], 0.2)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
        elapsed = time.monotonic() - t0
        for s in socks:
            s.close()
    assert "--max-clients 1000 is more than `ulimit -n` 64 allows" in err
    accept_lines = [line for line in err.splitlines() if "cannot accept a connection" in line]
    assert 1 <= len(accept_lines) <= elapsed + 2, err[-3000:]
    assert "Too many open files" in accept_lines[0]
    assert "Traceback" not in err


# -- where it listens --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("host", "expected"),
    [("", {"0.0.0.0", "::"}), ("0", {"0.0.0.0"}), ("0.0.0.0", {"0.0.0.0"}), ("::", {"::"})],
)
def test_every_non_loopback_bind_warns_and_all_addresses_share_one_port(
    host: str, expected: set[str], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"), HubServer(
        host=host, port=0, token=TOKEN  # a token: nobody can join while it is exposed
    ) as hub:
        addresses = hub.addresses
    assert {a for a, _ in addresses} == expected
    assert len({p for _, p in addresses}) == 1 and addresses[0][1] == hub.port
    warned = [r.getMessage() for r in caplog.records if "not a loopback address" in r.getMessage()]
    assert len(warned) == len(expected)
    assert all("every interface" in w and "a token required" in w for w in warned)


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_binds_do_not_warn(host: str, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"), HubServer(
        host=host, port=0
    ) as hub:
        assert hub.addresses
    assert not [r for r in caplog.records if "not a loopback address" in r.getMessage()]


def test_a_host_name_is_resolved_and_warned_about_when_it_is_not_loopback(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = socket.getaddrinfo

    def resolve(host: object, *args: object, **kwargs: object) -> object:
        # a lab host name; resolved to the wildcard so that nothing leaves this machine
        return real("0.0.0.0" if host == "hub.lab.example" else host, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(socket, "getaddrinfo", resolve)
    with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"), HubServer(
        host="hub.lab.example", port=0, token=TOKEN
    ) as hub:
        assert [a for a, _ in hub.addresses] == ["0.0.0.0"]
    assert any("0.0.0.0" in r.getMessage() and "not a loopback address" in r.getMessage()
               for r in caplog.records)


def test_the_cli_prints_every_listening_address(tmp_path: Path) -> None:
    token_file = tmp_path / "hub.token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "hub", "--host", "", "--port", "0",
         "--token-file", str(token_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline().strip() for _ in range(2)]
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    ports = {line.rsplit(":", 1)[1] for line in lines}
    assert lines[0].startswith("hub: 0.0.0.0:") and lines[1].startswith("hub: [::]:"), lines
    assert len(ports) == 1
    assert err.count("not a loopback address") == 2 and "token required" in err


# -- who may join -------------------------------------------------------------------------------


def test_with_a_token_only_clients_that_present_it_get_in(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    for bench in make_bench(token=TOKEN):  # the bench's clients pass token=TOKEN
        with pytest.raises(can.CanInitializationError, match=rf"needs a token first.*\${TOKEN_ENV}"):
            can.Bus(interface="hilbridge", channel=CHANNEL, port=bench.port)
        with pytest.raises(can.CanInitializationError, match="wrong token"):
            can.Bus(interface="hilbridge", channel=CHANNEL, port=bench.port, token="x" * 32)
        with pytest.raises(can.CanError):  # python-can's stock client has no way to present it
            can.Bus(interface="socketcand", channel=CHANNEL, host="127.0.0.1", port=bench.port)
        monkeypatch.setenv(TOKEN_ENV, TOKEN)  # the hilbridge interface reads the environment
        extra = can.Bus(interface="hilbridge", channel=CHANNEL, port=bench.port, fd=True)
        bench.receivers.append(extra)
        bench.bus_still_works()
        reasons = [d.reason for d in bench.hub.disconnects]
        assert "presented a wrong token" in reasons
        assert sum("without the token" in r for r in reasons) == 2
        assert TOKEN not in caplog.text


def test_the_token_is_checked_in_constant_form_and_never_echoed() -> None:
    with HubServer(port=0, token=TOKEN) as hub:
        raw = RawClient(hub.port)
        raw.send(b"< hilbridge-auth " + TOKEN.encode()[:-1] + b"X >")
        reply = raw.reply()
        assert b"wrong token" in reply and TOKEN.encode()[:8] not in reply
        assert raw.is_closed_by_hub()
        good = RawClient(hub.port)
        good.send(b"< hilbridge-auth %b >< open x >< echo >" % TOKEN.encode())
        assert [good.reply() for _ in range(3)] == [b"< ok >", b"< ok >", b"< echo >"]
        good.close()


def test_only_addresses_in_allow_are_admitted(caplog: pytest.LogCaptureFixture) -> None:
    with HubServer(port=0, allow=["127.0.0.2/32"]) as hub:
        inside = RawClient(hub.port, source="127.0.0.2")
        inside.send(b"< echo >")
        assert inside.reply() == b"< echo >"
        outside = RawClient(hub.port, greeted=False)  # from 127.0.0.1
        assert b"hub: its address is not in --allow; closing" in outside.reply()
        assert outside.is_closed_by_hub()
        assert hub.connections() == 1
        inside.close()
    assert "refused 127.0.0.1:" in caplog.text and "not in --allow (127.0.0.2/32)" in caplog.text


def test_allow_rejects_what_is_not_a_network() -> None:
    with pytest.raises(ValueError, match="'lab' is not a network"):
        HubServer(port=0, allow=["lab"])


def _parent_pid(stat: Path) -> int | None:
    try:
        return int(stat.read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):  # the process ended meanwhile
        return None


@pytest.mark.slow
def test_a_runs_own_hub_needs_its_token_which_is_on_no_command_line(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    hubs: list[HubServer] = []
    seen: dict[str, object] = {}

    class Recorded(HubServer):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]
            hubs.append(self)
            seen["token"] = kwargs.get("token")

    monkeypatch.setattr(hub_mod, "HubServer", Recorded)

    def during_the_run(_t: float) -> None:
        if "probed" in seen:
            return
        seen["probed"] = True
        hub = hubs[0]
        seen["required"] = hub.token_required
        stranger = RawClient(hub.port)
        stranger.send(b"< open sensor >")
        seen["stranger"] = stranger.reply()
        stranger.close()
        token = str(seen["token"]).encode()
        children = [p.parent for p in Path("/proc").glob("[0-9]*/stat")  # the run's node processes
                    if _parent_pid(p) == os.getpid() and b"bridge.cli" in (p.parent / "cmdline").read_bytes()]
        seen["argv"] = [(c / "cmdline").read_bytes() for c in children]
        seen["in_env"] = [token in (c / "environ").read_bytes() for c in children]

    rig = experiment_rig("linear-groove", compensation="deflection", duration_s=0.2,
                         values={"run.input_timeout_s": 120.0})
    run_rig(rig, Transport.HUB, progress=during_the_run)
    assert seen.get("required") is True
    assert b"needs a token first" in seen["stranger"]  # type: ignore[operator]
    argv = seen["argv"]
    assert isinstance(argv, list) and len(argv) == 3
    assert all(str(seen["token"]).encode() not in a for a in argv)
    assert seen["in_env"] == [True, True, True]


def test_the_token_file_must_exist_and_should_be_private(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    with pytest.raises(ValueError, match="create one with: python3 -c"):
        read_token(tmp_path / "missing.token")
    empty = tmp_path / "empty.token"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="is empty"):
        read_token(empty)
    shared = tmp_path / "shared.token"
    shared.write_text(TOKEN + "\n")
    shared.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"):
        assert read_token(shared) == TOKEN
    assert "can be read by other users (mode 644): chmod 600 it" in caplog.text
    assert read_token(None) is None
    monkeypatch.setenv(TOKEN_ENV, TOKEN)
    assert read_token(None) == TOKEN
    with pytest.raises(ValueError, match="16-256 printable ASCII"):
        HubServer(port=0, token="short")


def test_the_hub_thread_reports_its_cpu_time() -> None:
    """HubServer.thread_cpu_s: 0 before the loop runs, growing while it serves, 0 once it has ended."""
    hub = HubServer(port=0)
    assert hub.thread_cpu_s() == 0.0
    port = hub.start()
    try:
        before = hub.thread_cpu_s()
        with can.Bus(interface="hilbridge", channel="cpu", port=port) as a, \
                can.Bus(interface="hilbridge", channel="cpu", port=port) as b:
            for i in range(2000):
                a.send(can.Message(arbitration_id=0x100, data=i.to_bytes(2, "little"), is_extended_id=False))
            got = 0
            while got < 2000 and b.recv(5.0) is not None:
                got += 1
        assert got == 2000
        assert hub.thread_cpu_s() > before
    finally:
        hub.stop()
    assert hub.thread_cpu_s() == 0.0
