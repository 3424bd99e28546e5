"""Frames another sender puts on a rig's buses during a run, and what the run must report.

Shared by the hub test on the host (tests/test_foreign_frames.py) and the can-utils test in
the vcan VM (tests/test_can_utils.py), which sends the same frames with ``cansend``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import can

from protocols.frames import EventCodec, StreamCodec
from protocols.wires import Harness, StreamWire


@dataclass(frozen=True)
class ForeignFrame:
    """A frame in ``cansend`` syntax (``ID#DATA``: 3 hex digits a standard ID, 8 an extended
    one) on harness bus ``bus``, and why it is not one of the run's."""

    what: str
    cansend: str
    bus: str

    def message(self) -> can.Message:
        m = re.fullmatch(r"([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#([0-9A-Fa-f]*)", self.cansend)
        assert m and len(m.group(2)) % 2 == 0, self.cansend
        return can.Message(arbitration_id=int(m.group(1), 16), is_extended_id=len(m.group(1)) == 8,
                           data=bytes.fromhex(m.group(2)))


FOREIGN_FRAMES = (
    ForeignFrame("a standard ID the harness does not have", "555#DEADBEEF", "sensor"),
    ForeignFrame("an extended ID (a J1939/UDS-style request)", "18DAF110#0210010000000000", "control"),
    ForeignFrame("the force wire's ID with 2 bytes instead of a 64-byte FD frame", "200#0102", "sensor"),
)


def expected_frame_errors(harness: Harness, nodes: tuple[str, ...], frames: tuple[ForeignFrame, ...],
                          one_channel: bool) -> dict[str, int]:
    """How many of ``frames`` each node must count as frame errors.

    A node hears a frame if it is on the frame's bus (on vcan every bus is the one channel:
    ``one_channel``). An ID the harness does not have is an error for every node that hears
    it; a stream ID with the wrong length for the wire's consumers (others do not decode it);
    an event ID with the wrong length for every hearer but its producer.
    """
    out = dict.fromkeys(nodes, 0)
    for f in frames:
        msg = f.message()
        hearers = [n for n in nodes if one_channel or f.bus in harness.buses_of(n)]
        item = None if msg.is_extended_id else next(
            (x for x in harness.items() if x.can_id == msg.arbitration_id and (one_channel or x.bus == f.bus)), None)
        if item is None:
            decoders = hearers
        elif isinstance(item, StreamWire):
            assert len(msg.data) != StreamCodec(item).dlc, f  # else it would be taken as the wire's data
            decoders = [n for n in hearers if n in item.consumers]
        else:
            assert len(msg.data) != EventCodec(item).dlc, f
            decoders = [n for n in hearers if n != item.producer]
        for n in decoders:
            out[n] += 1
    return out
