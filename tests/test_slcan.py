"""SLCAN: golden tests of the line format and the emulated adapter on a real pty.

References: the Lawicel CAN232 command set (examples from its manual) and python-can's own
``slcan`` interface, driven over a pyserial ``loop://`` port so that its encoder and parser
check ours independently.
"""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
import termios
import time
from collections.abc import Iterator

import can
import pytest

from bridge.transports.slcan_adapter import SlcanAdapter, SlcanSession
from protocols.slcan import (
    BEL,
    CommandKind,
    SlcanError,
    SlcanFrame,
    StatusFlag,
    encode_frame,
    parse_command,
    parse_frame,
)

GOLDEN = [
    # (frame, timestamp_ms, line) -- hand-encoded from the Lawicel/CANable format
    (
        SlcanFrame(0x002, data=bytes([0x11, 0x99, 0xFF])),
        None,
        b"t00231199FF\r",
    ),  # CAN232 manual example
    (SlcanFrame(0x7FF), None, b"t7FF0\r"),
    (SlcanFrame(0x12345678, is_extended_id=True, data=b"\xaa\xbb"), None, b"T123456782AABB\r"),
    (SlcanFrame(0x123, is_remote=True, remote_length=8), None, b"r1238\r"),
    (
        SlcanFrame(0x1FFFFFFF, is_extended_id=True, is_remote=True, remote_length=0),
        None,
        b"R1FFFFFFF0\r",
    ),
    (
        SlcanFrame(0x100, is_fd=True, data=bytes(range(12))),
        None,
        b"d1009" + bytes(range(12)).hex().upper().encode() + b"\r",
    ),
    (
        SlcanFrame(0x100, is_fd=True, bitrate_switch=True, data=bytes(64)),
        None,
        b"b100F" + b"00" * 64 + b"\r",
    ),
    (
        SlcanFrame(0x0, is_extended_id=True, is_fd=True, data=bytes(8)),
        None,
        b"D000000008" + b"00" * 8 + b"\r",
    ),
    (
        SlcanFrame(
            0xABCDEF, is_extended_id=True, is_fd=True, bitrate_switch=True, data=b"\x01" * 20
        ),
        None,
        b"B00ABCDEFB" + b"01" * 20 + b"\r",
    ),
    (SlcanFrame(0x123, data=b"\x01"), 1234, b"t123101" + b"04D2\r"),
    (SlcanFrame(0x123, data=b"\x01"), 61234, b"t123101" + b"04D2\r"),  # 61234 ms mod 60000
]


@pytest.mark.parametrize(("frame", "ts", "line"), GOLDEN)
def test_encode_frame_golden(frame: SlcanFrame, ts: int | None, line: bytes) -> None:
    assert encode_frame(frame, ts) == line


@pytest.mark.parametrize(("frame", "ts", "line"), GOLDEN)
def test_parse_frame_inverts_encode(frame: SlcanFrame, ts: int | None, line: bytes) -> None:
    got, got_ts = parse_frame(line[:-1], timestamp=ts is not None)
    assert got == frame
    assert got_ts == (None if ts is None else ts % 60_000)


def python_can_loop_bus() -> can.BusABC:
    return can.Bus(interface="slcan", channel="loop://", sleep_after_open=0)


MESSAGES = [
    can.Message(arbitration_id=0x002, is_extended_id=False, data=bytes([0x11, 0x99, 0xFF])),
    can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=bytes(range(8))),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=5),
    can.Message(
        arbitration_id=0x10,
        is_extended_id=False,
        is_fd=True,
        bitrate_switch=True,
        data=bytes(range(64)),
    ),
    can.Message(arbitration_id=0x10, is_extended_id=True, is_fd=True, data=bytes(range(48))),
]


@pytest.mark.parametrize(
    "msg",
    MESSAGES,
    ids=lambda m: f"{m.arbitration_id:x}-fd{int(m.is_fd)}-r{int(m.is_remote_frame)}",
)
def test_our_codec_agrees_with_python_can_slcan(msg: can.Message) -> None:
    bus = python_can_loop_bus()
    try:
        port = bus.serialPortOrig  # type: ignore[attr-defined]
        port.reset_input_buffer()  # drop the 'O\r' the bus wrote at open
        bus.send(msg)
        written = port.read(port.in_waiting)
        cmd = parse_command(written[:-1])  # python-can's encoding parses as our transmit command
        assert cmd.kind is CommandKind.TRANSMIT and cmd.frame is not None
        from bridge.transports.slcan_adapter import frame_from_message

        ours = frame_from_message(msg)
        assert cmd.frame == ours
        assert encode_frame(ours) == written  # and we encode byte-identically
        port.write(encode_frame(ours))  # python-can parses our encoding back
        back = bus.recv(timeout=1)
        assert back is not None
        assert (back.arbitration_id, back.is_extended_id, back.is_remote_frame, back.is_fd) == (
            msg.arbitration_id,
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_fd,
        )
        assert back.bitrate_switch == msg.bitrate_switch and back.dlc == msg.dlc
        assert bytes(back.data) == (b"" if msg.is_remote_frame else bytes(msg.data))
    finally:
        bus.shutdown()


@pytest.mark.parametrize(
    ("line", "kind", "value"),
    [
        (b"S0", CommandKind.SET_BITRATE, 10_000),
        (b"S6", CommandKind.SET_BITRATE, 500_000),
        (b"S8", CommandKind.SET_BITRATE, 1_000_000),
        (b"Y2", CommandKind.SET_DATA_BITRATE, 2_000_000),
        (b"Y5", CommandKind.SET_DATA_BITRATE, 5_000_000),
        (b"s031C", CommandKind.SET_BTR, 0x031C),
        (b"O", CommandKind.OPEN, None),
        (b"L", CommandKind.LISTEN, None),
        (b"C", CommandKind.CLOSE, None),
        (b"V", CommandKind.VERSION, None),
        (b"v", CommandKind.DETAILED_VERSION, None),
        (b"N", CommandKind.SERIAL_NUMBER, None),
        (b"F", CommandKind.STATUS, None),
        (b"Z1", CommandKind.TIMESTAMPS, 1),
        (b"\nZ0", CommandKind.TIMESTAMPS, 0),  # LF of a CRLF host is ignored
    ],
)
def test_parse_command(line: bytes, kind: CommandKind, value: int | None) -> None:
    cmd = parse_command(line)
    assert (cmd.kind, cmd.value) == (kind, value)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (b"", "empty command"),
        (b"X", "unknown command 'X'"),
        (b"S9", "bit-rate code '9'"),
        (b"S", "expected 'Sn with n = 0..8'"),
        (b"Y3", "data bit-rate code '3'"),
        (b"Z2", "expected 'Z0' or 'Z1'"),
        (b"OO", "expected 'O'"),
        (b"s03G1", "is not hexadecimal"),
        (b"t12", "too short"),
        (b"t1239" + b"00" * 9, "data length '9'"),
        (b"t1232001122", "has 11 characters, expected 9"),
        (b"t12G100", "CAN ID '12G' is not hexadecimal"),
        (b"t8001" + b"00", "exceeds 0x7ff"),
        (b"T200000001" + b"00", "exceeds 0x1fffffff"),
        (b"t1231ZZ", "data 'ZZ' is not hexadecimal"),
        (b"r12381122", "no data (remote frame)"),
        (b"d1239" + b"00" * 9, "12 data bytes"),
        (b"t12 100", "is not hexadecimal"),
    ],
)
def test_malformed_commands_raise_a_clear_error(line: bytes, message: str) -> None:
    with pytest.raises(SlcanError, match=re.escape(message)):
        parse_command(line)


def test_frame_validation() -> None:
    with pytest.raises(SlcanError, match="out of range"):
        SlcanFrame(0x800)
    with pytest.raises(SlcanError, match="not one of"):
        SlcanFrame(0x1, is_fd=True, data=bytes(13))
    with pytest.raises(SlcanError, match="only possible on a CAN FD frame"):
        SlcanFrame(0x1, bitrate_switch=True)


def test_session_state_machine_replies_like_lawicel() -> None:
    sent: list[SlcanFrame] = []
    s = SlcanSession(sent.append, clock_ms=lambda: 0)
    script = [
        (b"t1230", BEL),  # transmit while closed
        (b"F", BEL),  # status only while open
        (b"S6", b"\r"),
        (b"Y2", b"\r"),
        (b"O", b"\r"),
        (b"O", BEL),  # already open
        (b"S4", BEL),  # bit rate only while closed
        (b"t1230", b"z\r"),
        (b"T000001230", b"Z\r"),
        (b"F", b"F00\r"),
        (b"C", b"\r"),
        (b"C", BEL),  # already closed
        (b"L", b"\r"),
        (b"t1230", BEL),  # listen-only cannot transmit
        (b"V", b"V1001\r"),
        (b"N", b"NHB01\r"),
    ]
    for line, reply in script:
        assert s.handle_line(line)[0] == reply, line
    assert [f.arbitration_id for f in sent] == [0x123, 0x123]
    assert s.settings.bitrate_bps == 500_000 and s.settings.data_bitrate_bps == 2_000_000
    s.note_overrun()
    assert s.handle_line(b"F")[0] == b"F09\r"  # RX FIFO full | data overrun, cleared by reading
    assert s.handle_line(b"F")[0] == b"F00\r"


# -- the adapter on a real pty ------------------------------------------------------------


class RawPty:
    """The host side of the adapter's pty, driven byte by byte."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        termios.tcflush(self.fd, termios.TCIFLUSH)
        self.buf = b""

    def line(self, timeout_s: float = 5.0) -> bytes:
        """The next reply or frame, terminator (CR or BEL) included."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, c in enumerate(self.buf):
                if c in b"\r\a":
                    out, self.buf = self.buf[: i + 1], self.buf[i + 1 :]
                    return out
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"nothing from the adapter within {timeout_s} s (have {self.buf!r})"
                )
            readable, _, _ = select.select([self.fd], [], [], left)
            if readable:
                self.buf += os.read(self.fd, 4096)

    def cmd(self, line: bytes) -> bytes:
        os.write(self.fd, line + b"\r")
        return self.line()

    def quiet(self) -> bool:
        readable, _, _ = select.select([self.fd], [], [], 0.05)
        return not readable and not self.buf

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def rig() -> Iterator[tuple[SlcanAdapter, can.BusABC]]:
    """An adapter on a virtual bus, and a peer on the same bus."""
    channel = f"slcan-test-{time.monotonic_ns()}"
    vbus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    adapter = SlcanAdapter(vbus, tcp_port=0, clock_ms=lambda: 61_234)
    adapter.start()
    yield adapter, peer
    adapter.stop()
    vbus.shutdown()
    peer.shutdown()


def test_malformed_lines_get_bel_and_nothing_else_happens(
    rig: tuple[SlcanAdapter, can.BusABC],
) -> None:
    adapter, peer = rig
    assert adapter.pty_path is not None and adapter.pty_path.startswith("/dev/pts/")
    # a well-behaved host on the adapter's TCP port, through pyserial's socket:// URL
    good = can.Bus(
        interface="slcan", channel=f"socket://127.0.0.1:{adapter.tcp_port}", sleep_after_open=0
    )
    raw = RawPty(adapter.pty_path)
    try:
        assert good.get_version(timeout=5) == (10, 1)  # type: ignore[attr-defined]
        assert raw.cmd(b"O") == b"\r"
        for bad in (
            b"X",
            b"t12",
            b"t1239000000000000000000",
            b"S9",
            b"Z1",
            b"O",
            b"tZZZ0",
            b"",
            b"Q" * 300,
        ):
            assert raw.cmd(bad) == BEL, bad
        assert raw.quiet()  # one BEL each, nothing more
        assert peer.recv(timeout=0.05) is None  # and nothing went to the bus
        assert adapter.frames_to_bus == 0
        # the adapter still works for the bad host, the good host and the bus
        assert raw.cmd(b"t1232AABB") == b"z\r"
        for bus in (peer, good):
            got = bus.recv(timeout=5)
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x123, b"\xaa\xbb")
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01\x02"))
        assert raw.line() == b"t32120102\r"  # timestamps stayed off: the Z1 above got BEL
        got = good.recv(timeout=5)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x321, b"\x01\x02")
    finally:
        raw.close()
        good.shutdown()


def test_frames_from_the_bus_reach_the_pty_with_timestamps(
    rig: tuple[SlcanAdapter, can.BusABC],
) -> None:
    adapter, peer = rig
    assert adapter.pty_path is not None
    raw = RawPty(adapter.pty_path)
    try:
        assert raw.cmd(b"Z1") == b"\r"
        assert raw.cmd(b"O") == b"\r"
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01\x02"))
        assert raw.line() == b"t3212010204D2\r"  # 61234 ms mod 60000 = 0x04D2
        peer.send(
            can.Message(
                arbitration_id=0x1234,
                is_extended_id=True,
                is_fd=True,
                bitrate_switch=True,
                data=bytes(12),
            )
        )
        assert raw.line() == b"B000012349" + b"00" * 12 + b"04D2\r"
        peer.send(can.Message(arbitration_id=0x7, is_extended_id=False, is_error_frame=True))
        peer.send(can.Message(arbitration_id=0x8, is_extended_id=False, data=b""))
        assert raw.line() == b"t008004D2\r"  # so the adapter has handled the error frame before it
        assert raw.cmd(b"F") == b"F80\r"  # error frames cannot be forwarded: bus-error flag
        assert raw.cmd(b"C") == b"\r"
        peer.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01"))
        assert raw.cmd(b"V") == b"V1001\r"  # closed: the frame was not forwarded
    finally:
        raw.close()


def test_host_that_does_not_read_overruns_without_blocking_the_bus() -> None:
    vbus = can.Bus(interface="virtual", channel="slcan-overrun")
    peer = can.Bus(interface="virtual", channel="slcan-overrun")
    adapter = SlcanAdapter(vbus, max_queue_bytes=4096)
    path = adapter.start()
    raw = RawPty(path)
    try:
        assert raw.cmd(b"O") == b"\r"
        n = 5000  # ~80 kB of lines: more than the pty buffer and the 4 kB queue hold
        for i in range(n):
            peer.send(
                can.Message(
                    arbitration_id=0x100, is_extended_id=False, data=i.to_bytes(4, "little")
                )
            )
        deadline = time.monotonic() + 10
        while adapter.frames_from_bus < n and time.monotonic() < deadline:
            time.sleep(0.001)  # poll the adapter's counter (condition wait)
        assert adapter.frames_from_bus == n
        assert adapter.frames_dropped > 0
        lines: list[bytes] = []
        while True:
            line = raw.line()
            if line.startswith(b"F"):
                break
            if not lines:
                os.write(
                    raw.fd, b"F\r"
                )  # ask once we are reading; the reply queues behind the frames
            lines.append(line)
        assert int(line[1:3], 16) & int(StatusFlag.DATA_OVERRUN)
        seqs = [int.from_bytes(bytes.fromhex(x[5:13].decode()), "little") for x in lines]
        assert seqs == sorted(seqs) and len(seqs) + adapter.frames_dropped == n
    finally:
        raw.close()
        adapter.stop()
        vbus.shutdown()
        peer.shutdown()


def test_slcan_adapter_cli_prints_the_pty_first() -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bridge.cli",
            "slcan-adapter",
            "-i",
            "virtual",
            "-c",
            "cli",
            "--log-level",
            "warning",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().strip()
        assert first.startswith("pty: /dev/pts/"), first
        host = can.Bus(interface="slcan", channel=first[5:], sleep_after_open=0)
        try:
            assert host.get_version(timeout=5) == (10, 1)  # type: ignore[attr-defined]
        finally:
            host.shutdown()
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0
