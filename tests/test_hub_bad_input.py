"""Bad input for the hub and for the hilbridge client's decoder.

Raw TCP clients send garbage, oversize lines, wrong lengths, unknown commands, half lines;
each gets a clear ``< error … >`` (or a logged disconnect) and the well-behaved clients on
the same channel (one ``hilbridge``, one stock ``socketcand``) keep receiving exactly what
was sent, in order.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
from collections.abc import Iterator

import can
import pytest

from tests._hub_clients import CHANNEL, Bench, RawClient, make_bench
from tests.transport_fixtures import collect, drain


@pytest.fixture
def bench() -> Iterator[Bench]:
    yield from make_bench()


def test_garbage_gets_an_error_naming_it_and_the_connection_stays_usable(bench: Bench) -> None:
    raw = RawClient(bench.port)
    raw.send(b"hello world>")
    reply = raw.reply()
    assert (
        reply.startswith(b"< error 000 ")
        and b"hub: 'hello world' is not a command: a command is a verb and its arguments in angle brackets"
        in reply
    )
    raw.send(b"< echo >")
    assert raw.reply() == b"< echo >"
    bench.bus_still_works()
    raw.close()


def test_commands_before_open_are_refused(bench: Bench) -> None:
    raw = RawClient(bench.port)
    for line in (b"< send 123 1 11 >", b"< rawmode >"):
        raw.send(line)
        assert b"open a channel first with 'open CHANNEL'" in raw.reply()
    bench.bus_still_works()
    raw.close()


def test_bad_channel_name_gets_an_error_and_a_disconnect(bench: Bench) -> None:
    raw = RawClient(bench.port)
    raw.send(b"< open bad/name >")
    assert b"CHANNEL 1-64 of A-Z a-z 0-9 _ . : -" in raw.reply()
    assert raw.is_closed_by_hub()
    assert any(d.reason == "bad open command" for d in bench.hub.disconnects)
    bench.bus_still_works()


BAD_LINES = [
    (b"< send 123 9 1 2 3 4 5 6 7 8 9 >", b"LEN 0..8"),
    (b"< send 123 2 11 >", b"length says 2 bytes but 1 data fields follow"),
    (b"< send 123 0 11 >", b"length says 0 bytes but 1 data fields follow"),
    (b"< send 123 1 1G >", b"data '1G' is not hexadecimal"),
    (b"< send 800 1 11 >", b"standard CAN ID 800 exceeds 7FF"),
    (b"< send 12345 1 11 >", b"must have 1-3 hex digits (11-bit) or 8 (29-bit)"),
    (b"< send 20000000 0 >", b"extended CAN ID 20000000 exceeds 1FFFFFFF"),
    (b"< send 0x1 0 >", b"is not hexadecimal"),
    (b"< send 123 1 123 >", b"send: a data byte has more than 2 hex digits"),
    (b"< send 123 2 123 4 >", b"a data byte has more than 2 hex digits"),
    (b"< fdsend 123 0 13 " + b"00" * 13 + b" >", b"LEN '13' is not a CAN FD length"),
    (
        b"< fdsend 123 10 8 0011223344556677 >",
        b"FLAGS 10 has bits other than BRS 01, ESI 02, FDF 04",
    ),
    (b"< sendrtr 123 9 >", b"DLC 0..8"),
    (b"< frobnicate >", b"unknown command 'frobnicate'"),
    (b"< subscribe 0 0 123 >", b"this hub implements raw mode only"),
    (b"< recvown 2 >", b"recvown: expected 'recvown 0' or 'recvown 1'"),
    (b"< >", b"empty command: nothing between the angle brackets"),
    (b"< hilbridge 2 >", b"extension version 1"),
    (b"< open other >", b"channel bad is already open"),
]


@pytest.mark.parametrize(
    ("line", "expected"), BAD_LINES, ids=[x[0][:24].decode() for x in BAD_LINES]
)
def test_malformed_command_gets_a_clear_error_and_sends_nothing(
    bench: Bench, line: bytes, expected: bytes
) -> None:
    raw = RawClient(bench.port)
    raw.open_raw()
    raw.send(line)
    reply = raw.reply()
    assert reply.startswith(b"< error 000 ") and b" hub: " in reply
    assert expected in reply, reply
    assert b"<" not in reply[1:] and b">" not in reply[:-1]  # quotes are sanitised
    bench.bus_still_works()  # and the bad line put nothing on the bus
    raw.send(b"< send 7A1 1 55 >")  # the connection is still good for valid frames
    for r in bench.receivers:
        got = r.recv(timeout=5)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x7A1, b"\x55")
    raw.close()


def test_oversize_line_is_rejected_and_the_stream_resynchronises(bench: Bench) -> None:
    raw = RawClient(bench.port)
    raw.send(b"< " + b"A" * 2000)
    assert b"command longer than 512 bytes without a closing angle bracket" in raw.reply()
    raw.send(b"B" * 100 + b"> < echo >")  # the rest of the long line is dropped up to '>'
    assert raw.reply() == b"< echo >"
    bench.bus_still_works()
    raw.close()


def test_repeated_garbage_gets_the_client_disconnected(
    bench: Bench, caplog: pytest.LogCaptureFixture
) -> None:
    raw = RawClient(bench.port)
    raw.open_raw()
    address = raw.address
    with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"):
        raw.send(b"junk>" * 40)
        replies = [raw.reply() for _ in range(17)]
        assert all(b"is not a command" in r for r in replies[:16])
        assert b"too many bad commands, closing" in replies[16]
        assert raw.is_closed_by_hub()
    assert bench.hub.wait_until(lambda h: any(d.peer == address for d in h.disconnects))
    (d,) = [d for d in bench.hub.disconnects if d.peer == address]
    assert (d.channel, d.reason) == (CHANNEL, "sent 16 bad commands")
    assert any(address in r.getMessage() and CHANNEL in r.getMessage() for r in caplog.records)
    bench.bus_still_works()


def test_half_line_then_disconnect(bench: Bench) -> None:
    raw = RawClient(bench.port)
    raw.open_raw()
    before = bench.hub.connections()
    raw.send(b"< send 123 2 11")
    raw.close()
    assert bench.hub.wait_until(lambda h: h.connections() == before - 1)
    bench.bus_still_works()  # the half frame went nowhere


def test_client_that_stops_reading_is_disconnected_and_the_others_keep_going(
    caplog: pytest.LogCaptureFixture,
) -> None:
    for bench in make_bench(queue_bytes=65536):
        slow = RawClient(bench.port, rcvbuf_bytes=4096)
        slow.open_raw()
        slow.send(b"< hilbridge 1 >")  # no handshake hold; it now never reads again
        address = slow.address
        # a receiver that joins after the slow one: dropping the slow one must not skip it
        late = can.Bus(interface="hilbridge", channel=CHANNEL, port=bench.port)
        bench.receivers.append(late)
        got: list[list[can.Message]] = [[], [], []]
        sent = 0
        with caplog.at_level(logging.WARNING, logger="bridge.transports.hub"):
            while not any(d.peer == address for d in bench.hub.disconnects):
                assert sent < 200_000, "the hub never dropped the client that stopped reading"
                for _ in range(100):
                    bench.sender.send(
                        can.Message(
                            arbitration_id=0x100,
                            is_extended_id=False,
                            data=sent.to_bytes(4, "little"),
                        )
                    )
                    sent += 1
                for r, into in zip(bench.receivers, got, strict=True):
                    drain(r, into)
        (d,) = [d for d in bench.hub.disconnects if d.peer == address]
        assert d.channel == CHANNEL
        assert "it stopped reading" in d.reason and "more than --queue-bytes 65536" in d.reason
        assert any(
            address in r.getMessage() and repr(CHANNEL) in r.getMessage() for r in caplog.records
        )
        for r, into in zip(bench.receivers, got, strict=True):
            collect(r, into, sent)
            assert [int.from_bytes(m.data, "little") for m in into] == list(range(sent))
        bench.bus_still_works()
        slow.close()


# -- the hilbridge client's decoder against a scripted fake hub ---------------------------


def fake_hub(script: list[bytes]) -> tuple[int, threading.Thread]:
    """A one-connection server: greets, answers the 4 handshake commands, then sends ``script``.

    ``script[0]`` replaces the first handshake answer when it starts with ``!``.
    """
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]

    def serve() -> None:
        conn, _ = listener.accept()
        listener.close()
        with conn:
            conn.sendall(b"< hi >")
            buf = b""
            answers = 0
            while answers < 4:
                chunk = conn.recv(4096)
                if not chunk:
                    return
                buf += chunk
                while b">" in buf and answers < 4:
                    buf = buf[buf.index(b">") + 1 :]
                    if script and script[0].startswith(b"!"):
                        conn.sendall(script.pop(0)[1:])
                        return
                    conn.sendall(b"< ok >")
                    answers += 1
            for part in script:
                conn.sendall(part)
            conn.recv(1)  # wait for the client to close

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return port, t


def test_decoder_names_a_malformed_line() -> None:
    port, t = fake_hub([b"< frame 123 1.000000 0A >< frame 12Z 1.000000 00 >"])
    bus = can.Bus(interface="hilbridge", channel="x", port=port)
    try:
        good = bus.recv(timeout=5)
        assert good is not None and bytes(good.data) == b"\x0a"
        with pytest.raises(
            can.CanOperationError, match=r"cannot parse '< frame 12Z 1.000000 00'> from the hub"
        ):
            bus.recv(timeout=5)
    finally:
        bus.shutdown()
    t.join(5)


def test_decoder_raises_the_hub_rejection_text() -> None:
    port, t = fake_hub([b"< error 000 1.000000 hub: send: LEN must be 0..8 >"])
    bus = can.Bus(interface="hilbridge", channel="x", port=port)
    try:
        with pytest.raises(
            can.CanOperationError,
            match=re.escape("the hub rejected a command from this bus: send: LEN must be 0..8"),
        ):
            bus.recv(timeout=5)
    finally:
        bus.shutdown()
    t.join(5)


def test_handshake_error_is_reported_with_the_hub_answer() -> None:
    port, t = fake_hub([b"!< error 000 1.000000 hub: open: expected '< open CHANNEL >' >"])
    with pytest.raises(can.CanInitializationError, match=r"the hub answered .*hub: open: expected"):
        can.Bus(interface="hilbridge", channel="x", port=port)
    t.join(5)


def test_no_hub_listening_says_how_to_start_one() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: connect is refused
        with pytest.raises(can.CanInitializationError, match="start one with `hilbridge hub`"):
            can.Bus(interface="hilbridge", channel="x", port=port, connect_timeout_s=2)
