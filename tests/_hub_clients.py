"""Hand-driven hub clients for the hub tests: a raw TCP client and a bench of good clients.

``RawClient`` speaks the protocol byte by byte (and can refuse to read); ``make_bench`` starts a
hub with one ``hilbridge`` sender and two receivers (``hilbridge`` and python-can's stock
``socketcand``) whose traffic must survive whatever the raw clients do.
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass

import can

from bridge.transports.hub import HubServer

CHANNEL = "bad"


class RawClient:
    """A hand-driven TCP client of the hub."""

    def __init__(self, port: int, rcvbuf_bytes: int | None = None, *, host: str = "127.0.0.1",
                 source: str | None = None, greeted: bool = True) -> None:
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET,
                                  socket.SOCK_STREAM)
        if rcvbuf_bytes is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        if source is not None:  # another loopback address as the peer (127.0.0.2, ...)
            self.sock.bind((source, 0))
        self.sock.connect((host, port))
        self.buf = b""
        if greeted:
            assert self.reply() == b"< hi >"

    @property
    def address(self) -> str:
        host, port = self.sock.getsockname()[:2]
        return f"{host}:{port}"

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def reply(self, timeout_s: float = 5.0) -> bytes:
        """The next ``< … >`` from the hub."""
        deadline = time.monotonic() + timeout_s
        while b">" not in self.buf:
            left = deadline - time.monotonic()
            readable, _, _ = select.select([self.sock], [], [], max(0.0, left))
            if not readable:
                raise AssertionError(
                    f"no reply from the hub within {timeout_s} s (have {self.buf!r})"
                )
            chunk = self.sock.recv(4096)
            if not chunk:
                raise AssertionError(f"hub closed the connection (have {self.buf!r})")
            self.buf += chunk
        end = self.buf.index(b">") + 1
        line, self.buf = self.buf[:end].strip(), self.buf[end:]
        return line

    def open_raw(self, channel: str = CHANNEL) -> None:
        self.send(b"< open %b >" % channel.encode())
        assert self.reply() == b"< ok >"
        self.send(b"< rawmode >")
        assert self.reply() == b"< ok >"

    def is_closed_by_hub(self, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            readable, _, _ = select.select([self.sock], [], [], 0.1)
            if readable:
                try:
                    if not self.sock.recv(65536):
                        return True
                except ConnectionResetError:
                    return True
        return False

    def close(self) -> None:
        self.sock.close()


@dataclass
class Bench:
    hub: HubServer
    port: int
    sender: can.BusABC
    receivers: list[can.BusABC]
    counter: int = 0

    def bus_still_works(self) -> None:
        """One frame from the good sender reaches every good receiver, and nothing else does."""
        self.counter += 1
        msg = can.Message(
            arbitration_id=0x7A0, is_extended_id=False, data=self.counter.to_bytes(4, "little")
        )
        self.sender.send(msg)
        for r in self.receivers:
            got = r.recv(timeout=5)
            assert got is not None, f"{r.channel_info} received nothing"
            assert (got.arbitration_id, bytes(got.data), got.is_error_frame) == (
                0x7A0,
                bytes(msg.data),
                False,
            )
            assert r.recv(timeout=0) is None


def make_bench(**hub_kwargs: object) -> Iterator[Bench]:
    """A hub with good clients; with ``token=`` the stock socketcand receiver cannot join."""
    hub = HubServer(port=0, **hub_kwargs)  # type: ignore[arg-type]
    port = hub.start()
    token = hub_kwargs.get("token")
    sender = can.Bus(interface="hilbridge", channel=CHANNEL, port=port, fd=True, token=token)
    receivers = [can.Bus(interface="hilbridge", channel=CHANNEL, port=port, fd=True, token=token)]
    if token is None:
        receivers.append(
            can.Bus(interface="socketcand", channel=CHANNEL, host="127.0.0.1", port=port)
        )
    bench = Bench(hub, port, sender, receivers)
    try:
        bench.bus_still_works()
        yield bench
    finally:
        for b in [sender, *receivers]:
            b.shutdown()
        hub.stop()


