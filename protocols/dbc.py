"""A DBC file generated from the harness definitions.

``generate_dbc(harness)`` writes one ``BO_`` per stream wire and event frame, with the
signals :mod:`protocols.decode` decodes (same names, same scaling), so cantools, SavvyCAN,
Wireshark or a vendor tool decode our frames exactly as we do:

* stream frames: ``index`` (16-bit unsigned, bit 0) then one signal per sample per
  channel in frame order, ``<channel>`` or ``<channel>_<k>``, little-endian (Intel,
  ``@1``), signed for analog (int16) and encoder (int32) counts (``-``), unsigned for
  discrete lines (``+``); ``factor`` = engineering units per count
  (:meth:`protocols.frames.StreamCodec.factor`), offset 0, ``[min|max]`` the physical
  range of the raw type;
* event frames: the fields of :data:`protocols.frames.EVENT_FIELDS` at the offsets of
  their ``struct`` layout, with ``VAL_`` tables for the enums (Command, Mode, NodeState,
  FaultCode);
* ``BO_`` DLC = the frame's byte length (up to 64); every frame carries ``BA_
  "VFrameFormat"`` (``StandardCAN``, ``ExtendedCAN``, ``StandardCAN_FD``,
  ``ExtendedCAN_FD``: how cantools and Vector tools tell classic from FD frames), FD frames
  also ``CANFD_BRS`` (1 if the bus switches to a data bitrate);
* ``GenMsgCycleTime`` = the frame period in ms (:func:`cycle_time_ms`) for every frame sent
  at a fixed rate; sporadic event frames have none. It is a FLOAT attribute, not the
  customary INT, because the 752 Hz and 2500 Hz frames have periods (1.3298 ms, 0.4 ms)
  that whole milliseconds cannot state;
* ``BU_`` = every node, ``CM_`` = the wire descriptions and a comment on every signal
  (channel, unit, which sample of the frame; event fields from
  :data:`protocols.frames.EVENT_FIELDS`), ``HilbridgeBus`` = the bus a frame travels on;
  units are the harness's (``um``, ``N``, ``V``, ``us``, ``rpm``, ``mm/min``, ASCII as in
  ``docs/protocol.md`` and ``hilbridge decode``);
* network attributes ``BusType`` (``CAN FD`` if any bus in the file is, else ``CAN``),
  ``DBName`` and, in a one-bus file, ``Baudrate`` (nominal bit/s).

Two buses, one file. A DBC database has one ID space, while a harness may reuse an ID on
two buses. The thesis harness does not (its IDs are unique across the sensor and control
buses), so by default one DBC describes the whole harness and every message names its
bus in the ``HilbridgeBus`` attribute. Its ``BusType`` can only be that of the FD bus, so the
per-bus files (``bus=NAME``, ``hilbridge dbc --bus sensor``; committed as
``protocols/hilbridge_<bus>.dbc``) are the ones to give a tool that configures a bus from
the file: there the classic control bus is ``BusType "CAN"``. A harness that does reuse an
ID is refused with a message naming the clash; generate one file per bus instead.
"""

from __future__ import annotations

import enum
import struct

from protocols.decode import EVENT_ENUMS, EVENT_LAYOUTS, harness_items
from protocols.errors import HarnessError
from protocols.frames import EVENT_FIELDS, EventCodec, StreamCodec
from protocols.wires import BusSpec, EventFrame, Harness, StreamWire, WireKind

#: Choices of the VFrameFormat attribute, in the order cantools and Vector tools use
#: (the BA_ value is the index: 0 StandardCAN, 1 ExtendedCAN, 14 StandardCAN_FD, 15 ExtendedCAN_FD).
VFRAME_FORMATS = (
    "StandardCAN", "ExtendedCAN", "reserved", "J1939PG", "reserved", "reserved", "reserved",
    "reserved", "reserved", "reserved", "reserved", "reserved", "reserved", "reserved",
    "StandardCAN_FD", "ExtendedCAN_FD",
)

_STRUCT_CODES = {"B": (8, False), "b": (8, True), "H": (16, False), "h": (16, True),
                 "I": (32, False), "i": (32, True)}
_KIND_BITS = {WireKind.ANALOG: (16, True), WireKind.ENCODER: (32, True), WireKind.DISCRETE: (8, False)}


def _num(x: float) -> str:
    """Shortest text that reads back as the same float (integers without '.0')."""
    if float(x).is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(float(x))


def _text(s: str) -> str:
    """A DBC string: ASCII, no double quotes."""
    s = s.replace("µ", "u").replace('"', "'")
    return s.encode("ascii", "replace").decode("ascii")


def _ident(name: str, what: str) -> str:
    if not (name.isascii() and (name[:1].isalpha() or name[:1] == "_") and name.replace("_", "a").isalnum()):
        raise HarnessError(f"{what} {name!r} is not a valid DBC identifier (letters, digits, '_'; not starting with a digit)")
    return name


def _frame_id(can_id: int, extended: bool) -> int:
    return can_id | 0x80000000 if extended else can_id


def _signal(name: str, start: int, bits: int, signed: bool, scale: float, unit: str,
            receivers: tuple[str, ...]) -> str:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    rx = ",".join(receivers) or "Vector__XXX"
    return (f' SG_ {name} : {start}|{bits}@1{"-" if signed else "+"} ({_num(scale)},0) '
            f'[{_num(lo * scale)}|{_num(hi * scale)}] "{_text(unit)}" {rx}')


def _layout_fields(layout: struct.Struct) -> list[tuple[int, int, bool]]:
    """(start bit, bits, signed) of each field of a little-endian, unpadded struct."""
    fmt = layout.format
    if fmt[:1] != "<":
        raise HarnessError(f"event layout {fmt!r} must be little-endian ('<') to map onto a DBC")
    out, pos = [], 0
    for code in fmt[1:]:
        bits, signed = _STRUCT_CODES[code]
        out.append((pos, bits, signed))
        pos += bits
    return out


def _nodes(harness: Harness, items: list[StreamWire | EventFrame]) -> list[str]:
    seen: dict[str, None] = {}
    for x in items:
        seen[x.producer] = None
        for c in x.consumers:
            seen[c] = None
    return [_ident(n, "node") for n in seen]


def _check_unique_ids(items: list[StreamWire | EventFrame]) -> None:
    seen: dict[int, StreamWire | EventFrame] = {}
    for x in items:
        fid = _frame_id(x.can_id, isinstance(x, StreamWire) and x.extended)
        if fid in seen:
            other = seen[fid]
            raise HarnessError(
                f"ID 0x{x.can_id:03X} is used by {other.name!r} on bus {other.bus!r} and by {x.name!r} on bus "
                f"{x.bus!r}: one DBC cannot hold both. Generate one DBC per bus "
                f"(generate_dbc(harness, bus=...) / `hilbridge dbc --bus NAME`) or give them distinct IDs"
            )
        seen[fid] = x


def cycle_time_ms(item: StreamWire | EventFrame) -> float | None:
    """The frame's period in ms (``GenMsgCycleTime``), or None if it is sent only on events.

    Stream frame: ``samples_per_frame / rate_hz`` (one frame per that many samples); event
    frame with a rate (heartbeats): ``1 / rate_hz``; other event frames are sporadic.
    """
    if isinstance(item, StreamWire):
        return 1e3 * item.frame_period_s
    return 1e3 / item.rate_hz if item.rate_hz > 0 else None


def frame_format(item: StreamWire | EventFrame) -> str:
    """The frame's ``VFrameFormat`` (one of :data:`VFRAME_FORMATS`)."""
    if isinstance(item, StreamWire):
        fd, extended = StreamCodec(item).is_fd, item.extended
    else:
        fd, extended = False, False
    return ("ExtendedCAN" if extended else "StandardCAN") + ("_FD" if fd else "")


def bus_type(buses: list[BusSpec]) -> str:
    """``BusType`` of a file holding ``buses``: "CAN FD" if any of them is, else "CAN"."""
    return "CAN FD" if any(b.fd for b in buses) else "CAN"


def _stream_signal_comment(w: StreamWire, channel: str, k: int) -> str:
    n = w.samples_per_frame
    where = (f"one sample per frame at {w.rate_hz:g} Hz" if n == 1 else
             f"sample {k} of {n} in the frame, sample number index + {k} at {w.rate_hz:g} Hz")
    return f"{channel} ({w.unit}), {where}: {w.description or w.name}"


def generate_dbc(harness: Harness, bus: str | None = None) -> str:
    """DBC text for every stream wire and event frame of ``harness`` (or of one ``bus``).

    Deterministic: the same harness gives the same text, byte for byte. Raises
    HarnessError if two frames in the file would share an ID, or a name is not a valid
    DBC identifier.
    """
    buses = [harness.bus(bus)] if bus is not None else list(harness.buses)
    names = {b.name for b in buses}
    items = [x for x in harness_items(harness) if x.bus in names]
    _check_unique_ids(items)
    by_bus = {b.name: b for b in buses}

    bo: list[str] = []
    cm: list[str] = []
    ba: list[str] = []
    val: list[str] = []
    for x in items:
        _ident(x.name, "frame")
        spec: BusSpec = by_bus[x.bus]
        if isinstance(x, StreamWire):
            codec = StreamCodec(x)
            dlc, is_fd, extended = codec.dlc, codec.is_fd, x.extended
        else:
            dlc, is_fd, extended = EventCodec(x).dlc, False, False
        fid = _frame_id(x.can_id, extended)
        bo.append(f"BO_ {fid} {x.name}: {dlc} {_ident(x.producer, 'node')}")
        if isinstance(x, StreamWire):
            factor = StreamCodec(x).factor()
            bits, signed = _KIND_BITS[x.kind]
            bo.append(_signal("index", 0, 16, False, 1.0, "", x.consumers))
            per_s = f"{x.rate_hz:g} Hz, {x.samples_per_frame} sample(s) per frame"
            cm.append(f'CM_ BO_ {fid} "{_text(x.description or x.name)} ({per_s}, {x.unit})";')
            cm.append(f'CM_ SG_ {fid} index "index of the first sample in this frame, modulo 65536";')
            for k, name in enumerate(x.signal_names()):
                bo.append(_signal(_ident(name, "signal"), 16 + k * bits, bits, signed, factor, x.unit, x.consumers))
                sample, channel = divmod(k, len(x.channels))
                text = _stream_signal_comment(x, x.channels[channel], sample)
                cm.append(f'CM_ SG_ {fid} {name} "{_text(text)}";')
        else:
            cm.append(f'CM_ BO_ {fid} "{_text(x.description or x.name)} ({x.kind.value} frame)";')
            for f, (start, bits, signed) in zip(EVENT_FIELDS[x.kind], _layout_fields(EVENT_LAYOUTS[x.kind]),
                                                strict=True):
                bo.append(_signal(f.name, start, bits, signed, f.scale, f.unit, x.consumers))
                cm.append(f'CM_ SG_ {fid} {f.name} "{_text(f.doc)}";')
            for fname, (cls, _) in EVENT_ENUMS[x.kind].items():
                val.append(_val_line(fid, fname, cls))
        bo.append("")
        ba.append(f'BA_ "HilbridgeBus" BO_ {fid} "{x.bus}";')
        ba.append(f'BA_ "VFrameFormat" BO_ {fid} {VFRAME_FORMATS.index(frame_format(x))};')
        if is_fd:
            brs = spec.data_bitrate > 0 and spec.data_bitrate != spec.bitrate
            ba.append(f'BA_ "CANFD_BRS" BO_ {fid} {int(brs)};')
        period_ms = cycle_time_ms(x)
        if period_ms is not None:
            ba.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {_num(period_ms)};')

    def bus_text(b: BusSpec) -> str:
        if b.fd:
            return f"{b.name}: CAN FD {b.bitrate} bit/s nominal, {b.data_bitrate or b.bitrate} bit/s data"
        return f"{b.name}: classic CAN {b.bitrate} bit/s"

    net = ("hilbridge harness, generated by protocols/dbc.py from protocols/wires.py; do not edit. "
           "Buses: " + "; ".join(bus_text(b) for b in buses))
    if len(buses) > 1:
        net += (". Each frame's bus is its HilbridgeBus attribute and its format its VFrameFormat; BusType is "
                "CAN FD if any bus is. One file per bus, with that bus's BusType: hilbridge dbc --bus NAME")
    db_attrs = [f'BA_ "BusType" "{bus_type(buses)}";',
                f'BA_ "DBName" "{"hilbridge" if bus is None else _ident("hilbridge_" + bus, "bus")}";']
    if bus is not None:
        db_attrs.append(f'BA_ "Baudrate" {buses[0].bitrate};')
    lines = [
        'VERSION ""',
        "",
        "NS_ :",
        *(f"\t{ns}" for ns in ("NS_DESC_", "CM_", "BA_DEF_", "BA_", "VAL_", "BA_DEF_DEF_")),
        "",
        "BS_:",
        "",
        "BU_: " + " ".join(_nodes(harness, items)),
        "",
        *bo,
        f'CM_ "{_text(net)}";',
        *cm,
        'BA_DEF_ "BusType" STRING ;',
        'BA_DEF_ "DBName" STRING ;',
        'BA_DEF_ "Baudrate" INT 0 16000000;',
        'BA_DEF_ BO_ "HilbridgeBus" STRING ;',
        'BA_DEF_ BO_ "VFrameFormat" ENUM ' + ",".join(f'"{f}"' for f in VFRAME_FORMATS) + ";",
        'BA_DEF_ BO_ "CANFD_BRS" ENUM "0","1";',
        # FLOAT, not the customary INT: 752 Hz and 2500 Hz frames have periods of 1.3298 ms
        # and 0.4 ms, which whole milliseconds cannot state.
        'BA_DEF_ BO_ "GenMsgCycleTime" FLOAT 0 65535;',
        'BA_DEF_DEF_ "BusType" "CAN";',
        'BA_DEF_DEF_ "DBName" "";',
        'BA_DEF_DEF_ "Baudrate" 0;',
        'BA_DEF_DEF_ "HilbridgeBus" "";',
        'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";',
        'BA_DEF_DEF_ "CANFD_BRS" "0";',
        'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
        *db_attrs,
        *ba,
        *val,
        "",
    ]
    return "\n".join(lines)


def _val_line(fid: int, signal: str, cls: type[enum.IntEnum]) -> str:
    pairs = " ".join(f'{m.value} "{m.name}"' for m in sorted(cls, key=lambda m: m.value, reverse=True))
    return f"VAL_ {fid} {signal} {pairs} ;"
