"""A live view of a rig's traffic in Foxglove: the recording's channels over Foxglove's WebSocket.

``hilbridge run … --live [PORT]`` and ``hilbridge monitor --live [PORT]`` start a
:class:`LiveServer` (the ``foxglove-sdk`` package, extra ``live``) in the recording writer:
every message the writer puts in a run recording (``/can/<bus>``, ``/signals/<wire>``,
``/events/<frame>``, ``/notes``, same schemas, same log times) is also sent to the connected
Foxglove clients, plus topics a Plot panel takes without array paths (:data:`PLOT_TOPICS`).
Foxglove: *Open connection* → *Foxglove WebSocket* → ``ws://127.0.0.1:PORT``; the layout
``docs/foxglove-layout.json`` has the thesis's plots. Loopback only by default.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import orjson

from protocols.wires import Harness, StreamWire

#: Foxglove's own default port (the app suggests ws://localhost:8765).
DEFAULT_PORT = 8765
PLOT_FORCE = "/plot/force"
PLOT_DEFLECTION = "/plot/deflection"
PLOT_BUS_LOAD = "/plot/bus_load"
#: Live-only topics, one scalar message per point, for a Plot panel against the timeline.
PLOT_TOPICS = (PLOT_FORCE, PLOT_DEFLECTION, PLOT_BUS_LOAD)
#: The wires the plot topics come from: the load cell force, the DAQ's output (the predicted
#: deflection, or depth in depth mode).
FORCE_WIRE = "force"
DEFLECTION_WIRE = "daq_out"
#: Virtual time over which /plot/bus_load averages each bus's load.
BUS_LOAD_WINDOW_NS = 10_000_000


def frame_buses(harness: Harness, bus: str | None = None) -> dict[tuple[int, bool], str]:
    """(ID, extended) -> harness bus of every frame of ``harness`` (of ``bus`` only, if given):
    which bus a frame heard on one channel belongs to."""
    out: dict[tuple[int, bool], str] = {}
    for item in harness.items():
        if bus is None or item.bus == bus:
            out.setdefault((item.can_id, isinstance(item, StreamWire) and item.extended), item.bus)
    return out


class LiveError(RuntimeError):
    """The live view cannot start (package missing, port taken)."""


def plot_schemas(harness: Harness) -> dict[str, dict[str, Any]]:
    """JSON schemas of the plot topics ``harness`` has: force and deflection if it has the
    thesis's force and DAQ-output wires, bus load always."""
    def obj(title: str, fields: Mapping[str, str]) -> dict[str, Any]:
        props: dict[str, Any] = {"t_s": {"type": "number", "description": "virtual time of the sample, s"}}
        props.update({k: {"type": "number", "description": d} for k, d in fields.items()})
        return {"title": title, "type": "object", "properties": props, "required": list(props)}

    names = {w.name for w in harness.wires}
    out: dict[str, dict[str, Any]] = {}
    for topic, wire_name in ((PLOT_FORCE, FORCE_WIRE), (PLOT_DEFLECTION, DEFLECTION_WIRE)):
        if wire_name in names:
            w = harness.wire(wire_name)
            out[topic] = obj(f"hilbridge.plot.{topic.rsplit('/', 1)[1]}",
                             {c: f"{w.unit}, the last sample of each {w.name} frame" for c in w.channels})
    out[PLOT_BUS_LOAD] = obj("hilbridge.plot.bus_load", {
        b.name: f"fraction of the {b.name} bus's time its frames take, per 10 ms of virtual time (worst-case "
                "stuffing at the harness bitrates, as hilbridge budget)" for b in harness.buses})
    return out


class LiveServer:
    """A Foxglove WebSocket server with JSON channels registered by topic.

    ``port`` 0 picks a free one (:attr:`port` says which). Messages are sent to the clients
    subscribed at the time; nothing is kept for clients that connect later (but the SDK's
    per-client backlog, ``backlog`` messages: a slow client loses the oldest).
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", *, backlog: int = 4096) -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveError("the live view needs the foxglove-sdk package: pip install 'hilbridge[live]'") from None
        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name="hilbridge", host=host, port=port, context=self._context,
                                                 message_backlog_size=backlog)
        except Exception as exc:  # the SDK raises its own error types for a bind failure
            raise LiveError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.host = host
        self._channels: dict[str, Any] = {}

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any],
                    metadata: Mapping[str, str] | None = None) -> None:
        """Register a JSON channel (idempotent per topic)."""
        if topic in self._channels:
            return
        fg = self._foxglove
        schema = fg.Schema(name=schema_name, encoding="jsonschema", data=orjson.dumps(dict(json_schema)))
        self._channels[topic] = fg.Channel(topic, schema=schema, message_encoding="json", context=self._context,
                                           metadata={str(k): str(v) for k, v in (metadata or {}).items()})

    def publish(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """Send one JSON message (already encoded) on ``topic`` to the subscribed clients."""
        self._channels[topic].log(payload, log_time=log_time_ns)

    def stop(self) -> None:
        self._server.stop()
