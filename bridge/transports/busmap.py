"""Which python-can bus each harness bus maps to, for each way of running a rig.

A node process is told its buses python-can style (``--interface``, ``--channel``,
``--bus-kwargs``) plus optional ``--bus NAME=CHANNEL`` overrides; logical buses that
map to the same channel share one python-can bus object (their IDs are disjoint).
"""

from __future__ import annotations

import enum
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from protocols.socketcand import TOKEN_ENV
from protocols.wires import Harness


class Transport(enum.Enum):
    AUTO = "auto"
    VIRTUAL = "virtual"
    HUB = "hub"
    SOCKETCAN = "socketcan"
    DIRECT = "direct"  # bus-free in-process baseline (no python-can): benchmarks and tests


def vcan_reason(channel: str = "vcan0") -> str | None:
    """None if ``channel`` can be opened as a raw CAN socket, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no CAN support ({exc})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return f"{channel} is not up ({exc})"
    finally:
        s.close()
    return None


@dataclass(frozen=True)
class BusMap:
    """python-can settings shared by all buses, and the channel of each harness bus.

    ``token`` is a hub's shared secret: passed to the buses this process opens and to node
    processes in their environment (:meth:`node_env`), never in :meth:`cli_args`, which
    every local user can read in ``ps``.
    """

    interface: str
    channels: Mapping[str, str]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    token: str | None = field(default=None, repr=False)

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus`` besides interface, channel and fd."""
        kwargs = dict(self.kwargs)
        if self.token is not None:
            kwargs["token"] = self.token
        return kwargs

    def node_env(self) -> dict[str, str]:
        """Environment variables a node process needs for these buses (the token)."""
        return {} if self.token is None else {TOKEN_ENV: self.token}

    def open(self, harness: Harness, names: list[str] | None = None) -> dict[str, can.BusABC]:
        """Open one python-can bus per distinct channel; return logical name -> bus."""
        wanted = names if names is not None else [b.name for b in harness.buses]
        by_channel: dict[str, can.BusABC] = {}
        out: dict[str, can.BusABC] = {}
        for name in wanted:
            ch = self.channels.get(name)
            if ch is None:
                raise ValueError(f"no channel given for harness bus {name!r} (use --bus {name}=CHANNEL)")
            if ch not in by_channel:
                fd = any(harness.bus(n).fd for n in wanted if self.channels.get(n) == ch)
                by_channel[ch] = can.Bus(interface=self.interface, channel=ch, fd=fd, **self.bus_kwargs())
            out[name] = by_channel[ch]
        return out

    def cli_args(self) -> list[str]:
        """The same settings as ``hilbridge node`` arguments."""
        args = ["--interface", self.interface]
        first = next(iter(self.channels.values()))
        args += ["--channel", first]
        for name, ch in self.channels.items():
            args += ["--bus", f"{name}={ch}"]
        if self.kwargs:
            args += ["--bus-kwargs", *(f"{k}={v}" for k, v in self.kwargs.items())]
        return args


def hub_map(harness: Harness, host: str, port: int, token: str | None = None) -> BusMap:
    """One hub channel per harness bus, named after it; ``token`` if the hub requires one."""
    return BusMap("hilbridge", {b.name: b.name for b in harness.buses}, {"host": host, "port": port},
                  token=token)


def socketcan_map(harness: Harness, channel: str = "vcan0") -> BusMap:
    """Every harness bus on one vcan (no bitrate there: the bus budget is modelled)."""
    return BusMap("socketcan", {b.name: channel for b in harness.buses})


def map_from_args(harness: Harness, interface: str, channel: str | None, overrides: list[str],
                  kwargs: Mapping[str, Any]) -> BusMap:
    """Build a :class:`BusMap` from ``--interface/--channel/--bus NAME=CH`` arguments."""
    channels: dict[str, str] = {}
    for b in harness.buses:
        if channel is not None:
            channels[b.name] = channel.replace("{bus}", b.name)
    for item in overrides:
        name, sep, ch = item.partition("=")
        if not sep:
            raise ValueError(f"--bus expects NAME=CHANNEL, got {item!r}")
        if name not in {b.name for b in harness.buses}:
            raise ValueError(f"--bus {item}: the harness has no bus {name!r} "
                             f"(buses: {', '.join(b.name for b in harness.buses)})")
        channels[name] = ch
    return BusMap(interface, channels, dict(kwargs))
