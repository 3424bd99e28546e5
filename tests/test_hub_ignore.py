"""The hub's ``< ignore … >`` extension: a client is not sent the IDs it said it never reads."""

from __future__ import annotations

import can

from bridge.transports.hub import HubServer
from tests.transport_fixtures import collect


def _bus(port: int) -> can.BusABC:
    return can.Bus(interface="hilbridge", channel="ign", host="127.0.0.1", port=port)


def test_ignored_ids_are_not_delivered_and_the_rest_keep_their_order() -> None:
    with HubServer(host="127.0.0.1", port=0) as hub:
        port = hub.port
        tx, picky, plain = _bus(port), _bus(port), _bus(port)
        try:
            picky.ignore_ids([0x180, 0x210])  # type: ignore[attr-defined]
            # the hub applies commands in order, so wait for picky's < ok > by a round trip
            picky.send(can.Message(arbitration_id=0x7F0, data=b"", is_extended_id=False))
            got_tx: list[can.Message] = []
            collect(tx, got_tx, 1)
            ids = [0x100, 0x180, 0x210, 0x181, 0x180, 0x7FF]
            for i, cid in enumerate(ids):
                tx.send(can.Message(arbitration_id=cid, data=bytes([i]), is_extended_id=False))
            seen_picky: list[can.Message] = []
            seen_plain: list[can.Message] = []
            collect(picky, seen_picky, 3)
            collect(plain, seen_plain, 7)
            assert [(m.arbitration_id, m.data[0]) for m in seen_picky] == [(0x100, 0), (0x181, 3), (0x7FF, 5)]
            assert [m.arbitration_id for m in seen_plain][1:] == ids  # plain also saw picky's 0x7F0
            picky.ignore_ids([])  # type: ignore[attr-defined]
            tx.send(can.Message(arbitration_id=0x7F1, data=b"", is_extended_id=False))
            collect(plain, seen_plain, 8)
            picky.send(can.Message(arbitration_id=0x7F2, data=b"", is_extended_id=False))
            collect(tx, got_tx, 2)
            tx.send(can.Message(arbitration_id=0x180, data=b"\x09", is_extended_id=False))
            collect(picky, seen_picky, 5)
            assert [m.arbitration_id for m in seen_picky[3:]] == [0x7F1, 0x180]
        finally:
            for b in (tx, picky, plain):
                b.shutdown()


def test_ignore_needs_the_extension() -> None:
    import socket

    with HubServer(host="127.0.0.1", port=0) as hub:
        s = socket.create_connection(("127.0.0.1", hub.port))
        try:
            s.settimeout(5)
            buf = b""
            for cmd in (b"< open ign >", b"< rawmode >", b"< ignore 180 >"):
                s.sendall(cmd)
            while buf.count(b">") < 4:
                buf += s.recv(4096)
            assert b"ignore: an extension command" in buf
        finally:
            s.close()
