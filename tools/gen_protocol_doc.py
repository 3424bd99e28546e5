"""Generate docs/protocol.md and protocols/hilbridge*.dbc from the wire contract.

    python tools/gen_protocol_doc.py            # rewrite both files
    python tools/gen_protocol_doc.py --check    # exit 1 if either is out of date

Everything in the two files comes from protocols/wires.py (thesis_harness()),
protocols/frames.py and protocols/busload.py; tests/test_dbc.py fails when the committed
files differ from what this script generates.
"""

from __future__ import annotations

import argparse
import enum
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from protocols.busload import bus_loads, format_budget, frame_bits, frame_time_s  # noqa: E402
from protocols.dbc import cycle_time_ms, frame_format, generate_dbc  # noqa: E402
from protocols.decode import EVENT_ENUMS, EVENT_LAYOUTS  # noqa: E402
from protocols.frames import EVENT_FIELDS, EventCodec, StreamCodec  # noqa: E402
from protocols.wires import EventFrame, Harness, StreamWire, thesis_harness  # noqa: E402

DOC = REPO / "docs" / "protocol.md"
DBC = REPO / "protocols" / "hilbridge.dbc"


def _table(header: list[str], rows: list[list[str]], right: set[int] | None = None) -> str:
    right = right or set()
    out = ["| " + " | ".join(header) + " |",
           "|" + "|".join("---:" if i in right else "---" for i in range(len(header))) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _g(x: float) -> str:
    return f"{x:g}"


def _wires(h: Harness) -> str:
    rows = []
    for w in h.wires:
        c = StreamCodec(w)
        rows.append([
            f"`{w.name}`", f"0x{w.can_id:03X}", w.bus, w.producer, ", ".join(w.consumers), w.kind.value,
            ", ".join(w.channels), w.unit, _g(w.rate_hz), str(w.samples_per_frame),
            f"{w.payload_bytes} / {c.dlc}{' FD' if c.is_fd else ''}", repr(c.factor()),
            f"{w.latency_s * 1e6:.1f}", w.description,
        ])
    return _table(["wire", "ID", "bus", "from", "to", "kind", "channels", "unit", "rate Hz", "samples/frame",
                   "bytes used / DLC", "unit per count", "latency µs", "what"], rows, {8, 9, 11, 12})


def _events(h: Harness) -> str:
    rows = []
    for e in h.events:
        fields = []
        pos = 0
        for f, code in zip(EVENT_FIELDS[e.kind], EVENT_LAYOUTS[e.kind].format[1:], strict=True):
            size = {"B": 1, "H": 2, "I": 4}[code]
            extra = f" ×{_g(f.scale)}" if f.scale != 1 else ""
            fields.append(f"{f.name}[{pos}:{pos + size}]{extra}{' ' + f.unit if f.unit else ''}")
            pos += size
        rate = _g(e.rate_hz) if e.rate_hz else "sporadic"
        rows.append([f"`{e.name}`", e.kind.value, f"0x{e.can_id:03X}", e.bus, e.producer, ", ".join(e.consumers),
                     rate, str(EventCodec(e).dlc), "; ".join(fields), e.description])
    return _table(["frame", "kind", "ID", "bus", "from", "to", "rate Hz", "DLC", "fields [bytes] (scale, unit)",
                   "what"], rows)


def _enums() -> str:
    seen: dict[str, type[enum.IntEnum]] = {}
    for fields in EVENT_ENUMS.values():
        for fname, (cls, closed) in fields.items():
            seen.setdefault(f"{cls.__name__} (`{fname}`{'' if closed else ', open: other codes allowed'})", cls)
    parts = []
    for title, cls in seen.items():
        parts.append(f"**{title}**: " + ", ".join(f"{m.value if m.value < 256 else hex(m.value)} {m.name}"
                                                  for m in cls))
    return "\n\n".join(parts) + "\n"


def _bit_counts() -> str:
    rows = []
    cases = [(0, False, False, False), (8, False, False, False), (0, False, True, False), (8, False, True, False),
             (8, True, False, False), (16, True, False, True), (24, True, False, True), (64, True, False, False),
             (64, True, False, True), (64, True, True, True)]
    for n, fd, ext, brs in cases:
        plain = sum(frame_bits(n, fd=fd, extended=ext, brs=brs, stuffing=False))
        nom, dat = frame_bits(n, fd=fd, extended=ext, brs=brs, stuffing=True)
        t = frame_time_s(n, fd=fd, extended=ext, brs=brs, bitrate=1_000_000, data_bitrate=5_000_000 if brs else 0)
        rows.append([
            "CAN FD" if fd else "classic", "29" if ext else "11", str(n), "yes" if brs else "no", str(plain),
            str(nom + dat), f"{nom} + {dat}" if brs else "-", f"{t * 1e6:.1f}",
        ])
    return _table(["frame", "ID bits", "bytes", "BRS", "bits, no stuffing", "bits, worst case",
                   "nominal + data bits", "µs at 1 (/5) Mbit/s"], rows, {2, 4, 5, 7})


def _force_note(h: Harness) -> str:
    """Why the force wire is packed on CAN FD, computed (not typed in)."""
    w = h.wire("force")
    classic_bytes = 2 + 2 * len(w.channels)
    bits = sum(frame_bits(classic_bytes, fd=False))
    t = frame_time_s(classic_bytes, fd=False, bitrate=1_000_000)
    fd = next(f for bl in bus_loads(h) for f in bl.frames if f.name == w.name)
    bus = h.bus(w.bus)
    return (
        f"The force wire cannot run frame-per-sample on a classic bus: {len(w.channels)} channels at "
        f"{_g(w.rate_hz)} Hz in {classic_bytes}-byte frames need {w.rate_hz:,.0f} frames/s × {bits} bits = "
        f"{w.rate_hz * bits / 1e6:g} Mbit/s, {100 * w.rate_hz * t:.0f} % of a 1 Mbit/s bus. Packing "
        f"{w.samples_per_frame} samples into one {fd.dlc_bytes}-byte CAN FD frame with a "
        f"{bus.data_bitrate / 1e6:g} Mbit/s data phase brings it to {100 * fd.load:.1f} % of the {bus.name} bus."
    )


def _dbc_table(h: Harness) -> str:
    rows = []
    items: list[StreamWire | EventFrame] = [*h.wires, *h.events]
    for x in items:
        period = cycle_time_ms(x)
        rows.append([f"`{x.name}`", x.bus, frame_format(x), "-" if period is None else f"{period:.6g}"])
    files = ", ".join(f"`{p.relative_to(REPO).as_posix()}`" for p in dbc_files(h))
    return (f"Committed: {files} (all buses, then one per bus).\n\n"
            + _table(["frame", "bus", "VFrameFormat", "GenMsgCycleTime ms"], rows, {3}))


def _event_field_docs() -> str:
    rows = [[kind.value, f"`{f.name}`", f.unit or "-", f.doc] for kind, fields in EVENT_FIELDS.items()
            for f in fields]
    return "Event fields:\n\n" + _table(["kind", "field", "unit", "meaning"], rows)


def dbc_files(h: Harness) -> dict[Path, str]:
    """The committed DBC files: all buses in one, then one per bus."""
    out = {DBC: generate_dbc(h)}
    for b in h.buses:
        out[DBC.with_name(f"{DBC.stem}_{b.name}.dbc")] = generate_dbc(h, bus=b.name)
    return out


def render() -> str:
    h = thesis_harness()
    buses = _table(
        ["bus", "kind", "bitrate bit/s", "data bitrate bit/s", "ceiling"],
        [[b.name, "CAN FD" if b.fd else "classic CAN", f"{b.bitrate:,}",
          f"{b.data_bitrate:,}" if b.fd and b.data_bitrate else "-", f"{b.ceiling:.0%}"] for b in h.buses],
        {2, 3, 4},
    )
    return f"""<!-- Generated by tools/gen_protocol_doc.py from protocols/wires.py; do not edit by hand. -->
# Wire protocol

Every frame of the thesis harness (`protocols.wires.thesis_harness()`), generated from the
definitions. The DBC file `protocols/hilbridge.dbc` is generated from the same definitions
(`hilbridge dbc`); `protocols.decode.FrameDecoder` decodes every frame to the signal names
and units below.

## Buses

{buses}
## Stream wires

A stream frame carries `samples/frame` consecutive samples of every channel, little-endian:

```
byte 0..1   uint16  index of the first sample, modulo 65536
byte 2..    samples x channels, sample-major: ch0[s0], ch1[s0], ..., ch0[s1], ...
            int16 (analog, ±10 V = ±32768 counts), int32 (encoder), uint8 (discrete)
            zero padding up to the next CAN FD length
```

Engineering value = counts × *unit per count* (analog: 10 V / 32768 × units per volt).
DBC signal names: `index`, then `<channel>` (one sample per frame) or `<channel>_<k>`
(sample k of the frame, 0-based). Sample k of a frame with first index n was taken at
producer time (n + k) × period.

{_wires(h)}
## Event frames

Little-endian, 8 bytes; `time_us` is the producer's time stamp in µs (modulo 2³²).

{_events(h)}
{_enums()}
## Bits per frame

Following the Linux kernel's `can_frame_bits()` (include/linux/can/length.h), intermission
(3 bits) included, worst-case stuffing = one stuff bit per 4 bits of the dynamically
stuffed part (`protocols/busload.py` gives the formulas). With BRS, the arbitration field,
CRC delimiter, ACK, EOF and intermission run at the nominal bitrate, the rest at the data
bitrate.

{_bit_counts()}
## Bus budget (thesis harness)

Worst-case stuffing at each bus's bitrates; `hilbridge budget [--config RIG.toml]` prints
this table for any rig and refuses a rig whose bus load exceeds the bus's ceiling. Bits
"a+b" = nominal-rate + data-rate bits.

{format_budget(bus_loads(h), markdown=True)}
{_force_note(h)}

## DBC files

{_dbc_table(h)}
A DBC database has a single ID space, so `generate_dbc()` puts all buses in one file only
when no ID is used on two buses (true of the thesis harness) and records each frame's bus
in the `HilbridgeBus` message attribute. Every frame carries `VFrameFormat`
(`StandardCAN` on the classic control bus, `StandardCAN_FD` on the sensor bus) and FD
frames `CANFD_BRS`; frames sent at a fixed rate carry `GenMsgCycleTime`, the period in ms
(a FLOAT: 1/752 Hz and 1/2500 Hz are not whole milliseconds). A file's `BusType` is
`CAN FD` if any of its buses is, so for a tool that sets up a bus from the DBC use the
per-bus file: `hilbridge_control.dbc` is `BusType "CAN"`. Every signal has a comment
(channel, unit, which sample of the frame; event fields as below). A harness that reuses
an ID across buses is refused with a message naming both frames; write one DBC per bus
instead: `hilbridge dbc --bus sensor -o sensor.dbc`.

{_event_field_docs()}"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check that the committed files are up to date")
    args = ap.parse_args(argv)
    wanted = {DOC: render(), **dbc_files(thesis_harness())}
    stale = [p for p, text in wanted.items() if not p.is_file() or p.read_text(encoding="utf-8") != text]
    if args.check:
        for p in stale:
            print(f"{p.relative_to(REPO)} is out of date: run python tools/gen_protocol_doc.py", file=sys.stderr)
        return 1 if stale else 0
    for p in stale:
        p.write_text(wanted[p], encoding="utf-8")
        print(f"wrote {p.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
