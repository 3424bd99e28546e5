"""A minimal Foxglove WebSocket client (the SDK's protocol, ``foxglove.sdk.v1``) for the live-view tests.

It connects on loopback, subscribes to every channel the server advertises (also ones
advertised later), and keeps every message: (topic, log time ns, payload bytes).
"""

from __future__ import annotations

import contextlib
import json
import struct
import threading
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01  # binary opcode: u32 subscription id, u64 log time, payload


@dataclass
class Channel:
    id: int
    topic: str
    schema_name: str
    schema: dict[str, object]


@dataclass
class FoxgloveClient:
    url: str
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)
    server_info: dict[str, object] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.first_subscribed = threading.Event()
        self._subs: dict[int, str] = {}
        self._stack = contextlib.ExitStack()
        self._ws: ClientConnection = self._stack.enter_context(
            connect(self.url, subprotocols=[SUBPROTOCOL], open_timeout=30))  # type: ignore[list-item]
        self._thread = threading.Thread(target=self._run, name="foxglove client", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for raw in self._ws:
                if isinstance(raw, bytes):
                    if raw[0] == _MESSAGE_DATA:
                        sub, t = struct.unpack_from("<IQ", raw, 1)
                        self.messages.append((self._subs[sub], t, bytes(raw[13:])))
                    continue
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    new = []
                    for c in msg["channels"]:
                        ch = Channel(c["id"], c["topic"], c["schemaName"], json.loads(c["schema"]))
                        self.channels[ch.id] = ch
                        self._subs[ch.id] = ch.topic  # subscription id = channel id
                        new.append({"id": ch.id, "channelId": ch.id})
                    self._ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    self.first_subscribed.set()
        except ConnectionClosed:
            pass
        except Exception as exc:  # reported by the test
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def close(self, timeout_s: float = 30.0) -> None:
        """Wait for the server to close the connection (it does when the run ends), then close."""
        self._thread.join(timeout_s)
        self._stack.close()

    def by_topic(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, p) for tp, t, p in self.messages if tp == topic]
