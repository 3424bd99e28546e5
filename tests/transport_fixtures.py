"""Back-to-back transport environments for the transport tests.

Each environment opens python-can clients that all sit on one bus, so a test written once
runs over python-can ``virtual``, the hub with the stock ``socketcand`` client, the hub with
the ``hilbridge`` client, SLCAN through real ptys with the stock ``slcan`` client, and
``socketcan`` on vcan0. Nothing here sleeps: after opening a client the environment waits
for a condition (the hub handshake, an SLCAN ``V`` round trip) that proves it is on the bus.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import can

from bridge.transports.hub import HubServer
from bridge.transports.slcan_adapter import SlcanAdapter

_counter = itertools.count()


@dataclass
class Client:
    """An open python-can client and what an environment needs to reopen it."""

    bus: can.BusABC
    slot: object = None


@dataclass
class TransportEnv:
    """Open clients on one shared bus; closes everything at the end."""

    name: str
    supports_fd: bool
    supports_remote: bool
    ordering_frames: int
    _open: Callable[[object], Client]
    _close: Callable[[Client], None]
    clients: list[Client] = field(default_factory=list)
    cleanups: list[Callable[[], None]] = field(default_factory=list)
    hub_port: int | None = None
    hub_channel: str | None = None
    #: frames each of three clients sends in the fan-out test (the stock slcan client reads
    #: its pty one byte per call, ~150 us a frame; vcan runs in a slow CI VM)
    fanout_frames: int = 1000

    def open(self, slot: object = None) -> can.BusABC:
        """Open a client; ``slot`` from :meth:`close` reopens the same endpoint (pty)."""
        client = self._open(slot)
        self.clients.append(client)
        return client.bus

    def close(self, bus: can.BusABC) -> object:
        """Close ``bus``, wait until the transport noticed; returns its slot for :meth:`open`."""
        client = next(c for c in self.clients if c.bus is bus)
        self.clients.remove(client)
        self._close(client)
        return client.slot

    def reconnect(self, bus: can.BusABC) -> can.BusABC:
        """Close ``bus`` and open a new client in its place (same pty for SLCAN)."""
        return self.open(self.close(bus))

    def close_all(self) -> None:
        for client in self.clients:
            self._close(client)
        self.clients.clear()
        for cleanup in reversed(self.cleanups):
            cleanup()
        self.cleanups.clear()


def wait_for(
    predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "condition"
) -> None:
    """Poll ``predicate`` until true; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)  # polling interval of a condition wait, not a synchronisation sleep


def _virtual_env() -> TransportEnv:
    channel = f"t-virtual-{next(_counter)}"

    def open_(slot: object) -> Client:
        return Client(can.Bus(interface="virtual", channel=channel, receive_own_messages=False))

    return TransportEnv("virtual", True, True, 10_000, open_, lambda c: c.bus.shutdown())


def _hub_env(interface: str) -> TransportEnv:
    hub = HubServer(port=0)
    port = hub.start()
    channel = f"t{next(_counter)}"

    def open_(slot: object) -> Client:
        if interface == "socketcand":
            bus = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port)
        else:
            bus = can.Bus(
                interface="hilbridge", channel=channel, host="127.0.0.1", port=port, fd=True
            )
        return Client(bus)

    def close(client: Client) -> None:
        before = hub.connections()
        client.bus.shutdown()
        # The hub notices the closed socket asynchronously; wait so the next step starts clean.
        hub.wait_until(lambda h: h.connections() < before, 5.0)

    fd = interface == "hilbridge"
    env = TransportEnv(
        f"hub+{interface}", fd, fd, 10_000, open_, close, hub_port=port, hub_channel=channel
    )
    env.cleanups.append(hub.stop)
    return env


def _slcan_env() -> TransportEnv:
    channel = f"t-slcan-{next(_counter)}"
    adapters: list[tuple[SlcanAdapter, can.BusABC]] = []

    def open_host(adapter: SlcanAdapter) -> can.BusABC:
        assert adapter.pty_path is not None
        bus = can.Bus(
            interface="slcan", channel=adapter.pty_path, sleep_after_open=0, bitrate=500_000
        )
        # The stock client does not wait for the adapter to process its 'O'; a V round trip
        # proves the adapter has (commands are processed in order).
        if bus.get_version(timeout=5) == (None, None):  # type: ignore[attr-defined]
            raise AssertionError(f"SLCAN adapter on {adapter.pty_path} did not answer V")
        return bus

    def open_(slot: object) -> Client:
        if slot is None:
            vbus = can.Bus(interface="virtual", channel=channel)
            adapter = SlcanAdapter(vbus)
            adapter.start()
            adapters.append((adapter, vbus))
            slot = adapter
        assert isinstance(slot, SlcanAdapter)
        return Client(open_host(slot), slot)

    def close(client: Client) -> None:
        client.bus.shutdown()  # sends C
        adapter = client.slot
        assert isinstance(adapter, SlcanAdapter)
        wait_for(lambda: adapter.sessions_open() == 0, 5.0, "the adapter to process C")

    def cleanup() -> None:
        for adapter, vbus in adapters:
            adapter.stop()
            vbus.shutdown()

    env = TransportEnv("slcan", True, True, 10_000, open_, close, fanout_frames=300)
    env.cleanups.append(cleanup)
    return env


def _vcan_env() -> TransportEnv:
    def open_(slot: object) -> Client:
        return Client(can.Bus(interface="socketcan", channel="vcan0", fd=True))

    return TransportEnv(
        "socketcan-vcan0", True, True, 300, open_, lambda c: c.bus.shutdown(), fanout_frames=100
    )


FACTORIES: dict[str, Callable[[], TransportEnv]] = {
    "virtual": _virtual_env,
    "hub+socketcand": lambda: _hub_env("socketcand"),
    "hub+hilbridge": lambda: _hub_env("hilbridge"),
    "slcan": _slcan_env,
    "socketcan-vcan0": _vcan_env,
}


@contextmanager
def transport_env(name: str) -> Iterator[TransportEnv]:
    env = FACTORIES[name]()
    try:
        yield env
    finally:
        env.close_all()


def drain(bus: can.BusABC, into: list[can.Message]) -> int:
    """Receive everything ``bus`` has ready now (non-blocking); returns how many."""
    n = 0
    while (msg := bus.recv(timeout=0)) is not None:
        into.append(msg)
        n += 1
    return n


def collect(bus: can.BusABC, into: list[can.Message], count: int, timeout_s: float = 10.0) -> None:
    """Receive until ``into`` holds ``count`` messages; fail after ``timeout_s`` of silence."""
    deadline = time.monotonic() + timeout_s
    while len(into) < count:
        msg = bus.recv(timeout=0.2)
        if msg is not None:
            into.append(msg)
            deadline = time.monotonic() + timeout_s
        elif time.monotonic() > deadline:
            raise AssertionError(
                f"received {len(into)} of {count} frames, then {timeout_s} s of silence"
            )
