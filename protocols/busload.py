"""Bus-load model: bits per frame, time per frame, load per bus, and the harness check.

Bits on the wire follow the Linux kernel's ``can_frame_bits()`` (include/linux/can/length.h,
kernel 6.x), intermission included:

classic CAN (CAN 2.0)::

    L       = header + 8·n + 16          header = 19 (11-bit ID) or 39 (29-bit ID); 16 = CRC15 + delimiter
    stuffed = L + (L − 1) // 4           worst case: one stuff bit every 4 bits after the first
    bits    = stuffed + 9 + 3            ACK slot, ACK delimiter, 7 EOF; 3 intermission

CAN FD::

    L       = header + 8·n               header = 22 (11-bit) or 41 (29-bit)
    stuffed = L + (L − 1) // 4           dynamic stuffing (worst case) up to the end of the data
    crc     = 28 if n <= 16 else 33      stuff count 4 + CRC17/CRC21 + delimiter 1 + fixed stuff bits 6/7
    bits    = stuffed + crc + 9 + 3

Without stuffing, ``stuffed = L`` (CAN FD's fixed stuff bits stay). Anchor: a classic
8-byte frame with an 11-bit ID is 19 + 64 + 16 = 99 → 99 + 12 = 111 bits without
stuffing and 99 + 98 // 4 + 12 = 135 bits worst case.

Bit-rate switch. With BRS an FD frame is sent at the nominal bitrate from SOF to the BRS
bit and after the CRC delimiter, and at the data bitrate in between (ESI, DLC, data,
stuff count, CRC, fixed stuff bits). :func:`frame_bits` splits the kernel's total into
those two phases: the nominal phase is the arbitration field (SOF, ID, RRS/SRR, IDE,
FDF, res, BRS: 17 bits with an 11-bit ID, 36 with a 29-bit ID, stuffed the same worst-case
way), the CRC delimiter, ACK, EOF and intermission (1 + 9 + 3); the rest is data phase.
The CRC delimiter is counted in the nominal phase (the switch back happens at its sample
point; counting it at the slower rate errs on the safe side).

Load of a bus = Σ over its frames of frames/s × time per frame, with worst-case stuffing at
the bus's bitrates: the fraction of time the bus is busy. vcan has no bitrate, so this
model is what keeps a harness honest about the physical bus it stands in for.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from protocols.decode import harness_items
from protocols.errors import HarnessError
from protocols.frames import EventCodec, StreamCodec
from protocols.wires import FD_LENGTHS, INDEX_HEADER_BYTES, BusSpec, EventFrame, Harness, StreamWire

CAN_FRAME_HEADER_SFF_BITS = 19
CAN_FRAME_HEADER_EFF_BITS = 39
CANFD_FRAME_HEADER_SFF_BITS = 22
CANFD_FRAME_HEADER_EFF_BITS = 41
CAN_FRAME_CRC_FIELD_BITS = 16
CANFD_FRAME_CRC17_FIELD_BITS = 28
CANFD_FRAME_CRC21_FIELD_BITS = 33
CAN_FRAME_FOOTER_BITS = 9
CAN_INTERMISSION_BITS = 3
#: FD arbitration field (SOF … BRS) before the data phase starts: header minus ESI and DLC.
CANFD_ARBITRATION_SFF_BITS = CANFD_FRAME_HEADER_SFF_BITS - 5
CANFD_ARBITRATION_EFF_BITS = CANFD_FRAME_HEADER_EFF_BITS - 5
CRC_DELIMITER_BITS = 1


def _stuffed(bits: int, stuffing: bool) -> int:
    """Worst-case stuffed length of a destuffed run of ``bits`` (kernel can_bitstuffing_len)."""
    return bits + (bits - 1) // 4 if stuffing else bits


def frame_bits(
    dlc_bytes: int, *, fd: bool, extended: bool = False, brs: bool = False, stuffing: bool = True
) -> tuple[int, int]:
    """Bits of one frame, intermission included, as (nominal-rate bits, data-rate bits).

    Parameters
    ----------
    dlc_bytes : payload length in bytes (0..8 classic; one of 0..8, 12, 16, 20, 24, 32, 48, 64 FD)
    fd : CAN FD frame
    extended : 29-bit identifier
    brs : bit-rate switch (FD only): the data phase runs at the data bitrate
    stuffing : worst-case dynamic bit stuffing (True) or none (False)

    Returns
    -------
    (nominal_bits, data_bits) : their sum is the kernel's ``can_frame_bits(fd, extended,
    stuffing, true, dlc_bytes)``; ``data_bits`` is 0 unless ``fd`` and ``brs``.
    """
    if fd:
        if dlc_bytes not in FD_LENGTHS:
            raise ValueError(f"{dlc_bytes} bytes is not a CAN FD data length (valid: {FD_LENGTHS})")
    elif not 0 <= dlc_bytes <= 8:
        raise ValueError(f"a classic CAN frame holds 0..8 bytes, got {dlc_bytes}")
    if brs and not fd:
        raise ValueError("bit-rate switch (brs) needs a CAN FD frame")
    if not fd:
        header = CAN_FRAME_HEADER_EFF_BITS if extended else CAN_FRAME_HEADER_SFF_BITS
        total = _stuffed(header + 8 * dlc_bytes + CAN_FRAME_CRC_FIELD_BITS, stuffing)
        return total + CAN_FRAME_FOOTER_BITS + CAN_INTERMISSION_BITS, 0
    header = CANFD_FRAME_HEADER_EFF_BITS if extended else CANFD_FRAME_HEADER_SFF_BITS
    crc = CANFD_FRAME_CRC17_FIELD_BITS if dlc_bytes <= 16 else CANFD_FRAME_CRC21_FIELD_BITS
    dynamic = _stuffed(header + 8 * dlc_bytes, stuffing)
    total = dynamic + crc + CAN_FRAME_FOOTER_BITS + CAN_INTERMISSION_BITS
    if not brs:
        return total, 0
    arbitration = CANFD_ARBITRATION_EFF_BITS if extended else CANFD_ARBITRATION_SFF_BITS
    nominal = _stuffed(arbitration, stuffing) + CRC_DELIMITER_BITS + CAN_FRAME_FOOTER_BITS + CAN_INTERMISSION_BITS
    return nominal, total - nominal


def frame_time_s(
    dlc_bytes: int, *, fd: bool, bitrate: int, data_bitrate: int = 0, extended: bool = False,
    brs: bool = False, stuffing: bool = True,
) -> float:
    """Time on the bus of one frame in s: nominal_bits / bitrate + data_bits / data_bitrate.

    ``data_bitrate`` 0 means the nominal bitrate.
    """
    if bitrate <= 0 or data_bitrate < 0:
        raise ValueError(f"bitrates must be positive (bitrate={bitrate}, data_bitrate={data_bitrate})")
    nominal, data = frame_bits(dlc_bytes, fd=fd, extended=extended, brs=brs, stuffing=stuffing)
    return nominal / bitrate + data / (data_bitrate or bitrate)


@dataclass(frozen=True)
class FrameLoad:
    """One wire's or event frame's share of a bus (worst-case stuffing)."""

    name: str
    can_id: int
    is_stream: bool
    dlc_bytes: int
    fd: bool
    brs: bool
    frames_per_s: float
    nominal_bits: int
    data_bits: int
    time_s: float  # per frame

    @property
    def bits(self) -> int:
        return self.nominal_bits + self.data_bits

    @property
    def bits_per_s(self) -> float:
        return self.frames_per_s * self.bits

    @property
    def load(self) -> float:
        """Fraction of the bus's time this frame occupies."""
        return self.frames_per_s * self.time_s


def frame_load(item: StreamWire | EventFrame, bus: BusSpec) -> FrameLoad:
    """The load ``item`` puts on ``bus`` at its nominal rate."""
    if isinstance(item, StreamWire):
        codec = StreamCodec(item)
        dlc, fd, ext, rate = codec.dlc, codec.is_fd, item.extended, item.frames_per_s
    else:
        dlc, fd, ext, rate = EventCodec(item).dlc, False, False, item.rate_hz
    brs = fd and bus.data_bitrate > 0 and bus.data_bitrate != bus.bitrate
    nominal, data = frame_bits(dlc, fd=fd, extended=ext, brs=brs, stuffing=True)
    t = frame_time_s(dlc, fd=fd, extended=ext, brs=brs, bitrate=bus.bitrate, data_bitrate=bus.data_bitrate)
    return FrameLoad(item.name, item.can_id, isinstance(item, StreamWire), dlc, fd, brs, rate, nominal, data, t)


@dataclass(frozen=True)
class BusLoad:
    """Load of one bus: its frames at their rates, worst-case stuffing, the bus's bitrates."""

    bus: BusSpec
    frames: tuple[FrameLoad, ...]

    @property
    def frames_per_s(self) -> float:
        return sum(f.frames_per_s for f in self.frames)

    @property
    def bits_per_s(self) -> float:
        return sum(f.bits_per_s for f in self.frames)

    @property
    def load(self) -> float:
        """Busy fraction of the bus (1.0 = saturated)."""
        return sum(f.load for f in self.frames)

    @property
    def fits(self) -> bool:
        return self.load <= self.bus.ceiling

    @property
    def wires(self) -> list[str]:
        return [f.name for f in self.frames]


def bus_loads(harness: Harness) -> list[BusLoad]:
    """Load of every bus of ``harness``, in harness order."""
    items = harness_items(harness)
    return [BusLoad(b, tuple(frame_load(x, b) for x in items if x.bus == b.name)) for b in harness.buses]


def _advice(harness: Harness, bl: BusLoad) -> list[str]:
    """Concrete ways to bring ``bl`` under its ceiling."""
    tips: list[str] = []
    bus = bl.bus
    for f in sorted(bl.frames, key=lambda f: f.load, reverse=True):
        if not f.is_stream or f.load < 0.05:
            continue
        w = harness.wire(f.name)
        fit = (bus.max_payload - INDEX_HEADER_BYTES) // (len(w.channels) * w.sample_bytes)
        if fit > w.samples_per_frame:
            tips.append(f"pack more samples per frame on {w.name!r} (up to {fit} fit a {bus.max_payload}-byte "
                        f"frame, now {w.samples_per_frame}): fewer, longer frames, less overhead, but "
                        f"(n - 1)/{w.rate_hz:g} s more latency")
        elif not bus.fd:
            tips.append(f"move {w.name!r} to a CAN FD bus: a 64-byte frame carries up to "
                        f"{(64 - INDEX_HEADER_BYTES) // (len(w.channels) * w.sample_bytes)} samples")
    if bus.fd:
        tips.append(f"raise the data bitrate of {bus.name!r} (now {bus.data_bitrate or bus.bitrate} bit/s)")
    else:
        tips.append(f"make {bus.name!r} a CAN FD bus with a data bitrate (fd = true, data_bitrate = 5000000)")
    tips.append("put some of these wires on another bus, or lower their rates")
    return tips


def check_harness(harness: Harness) -> list[BusLoad]:
    """Bus loads of ``harness``; HarnessError if any bus is above its ``ceiling``.

    The message names the bus, its load and ceiling, every frame on it with its share,
    and what to do about it.
    """
    loads = bus_loads(harness)
    bad = [bl for bl in loads if not bl.fits]
    if not bad:
        return loads
    parts = []
    for bl in bad:
        b = bl.bus
        rates = f"{b.bitrate} bit/s" + (f" nominal, {b.data_bitrate} bit/s data" if b.fd and b.data_bitrate else "")
        shares = ", ".join(f"{f.name} {f.load:.1%} ({f.frames_per_s:g} frames/s x {f.bits} bits)"
                           for f in sorted(bl.frames, key=lambda f: f.load, reverse=True) if f.frames_per_s > 0)
        tips = "; ".join(_advice(harness, bl))
        parts.append(
            f"bus {b.name!r} would be {bl.load:.1%} loaded ({'CAN FD' if b.fd else 'classic CAN'}, {rates}, "
            f"worst-case bit stuffing), above its ceiling of {b.ceiling:.0%}. Wires on it: {shares}. "
            f"To fix: {tips}"
        )
    raise HarnessError("harness does not fit its buses: " + " | ".join(parts))


def budget_rows(loads: Sequence[BusLoad]) -> list[dict[str, str]]:
    """Rows of the budget table: one per bus, then one per frame on it."""
    rows: list[dict[str, str]] = []
    for bl in loads:
        b = bl.bus
        kind = f"FD {b.bitrate / 1e6:g}/{(b.data_bitrate or b.bitrate) / 1e6:g} Mbit/s" if b.fd \
            else f"classic {b.bitrate / 1e6:g} Mbit/s"
        rows.append({
            "bus": b.name, "frame": f"({kind}, ceiling {b.ceiling:.0%})", "id": "", "bytes": "",
            "bits": "", "frames/s": f"{bl.frames_per_s:,.1f}", "bits/s": f"{bl.bits_per_s:,.0f}",
            "load %": f"{100 * bl.load:.2f}",
        })
        for f in bl.frames:
            bits = f"{f.nominal_bits}+{f.data_bits}" if f.brs else f"{f.bits}"
            sporadic = not f.is_stream and f.frames_per_s == 0
            rows.append({
                "bus": "", "frame": f.name, "id": f"0x{f.can_id:03X}",
                "bytes": f"{f.dlc_bytes}{' FD' if f.fd else ''}", "bits": bits,
                "frames/s": "sporadic" if sporadic else f"{f.frames_per_s:,.1f}",
                "bits/s": "-" if sporadic else f"{f.bits_per_s:,.0f}",
                "load %": "-" if sporadic else f"{100 * f.load:.2f}",
            })
    return rows


def format_budget(loads: Sequence[BusLoad], *, markdown: bool = False) -> str:
    """The budget table as aligned text (or a Markdown table)."""
    rows = budget_rows(loads)
    cols = list(rows[0]) if rows else []
    right = {"bytes", "bits", "frames/s", "bits/s", "load %"}
    if markdown:
        out = ["| " + " | ".join(cols) + " |",
               "|" + "|".join("---:" if c in right else "---" for c in cols) + "|"]
        out += ["| " + " | ".join(r[c] for c in cols) + " |" for r in rows]
        return "\n".join(out) + "\n"
    width = {c: max(len(c), *(len(r[c]) for r in rows)) for c in cols}

    def line(r: dict[str, str]) -> str:
        return "  ".join(r[c].rjust(width[c]) if c in right else r[c].ljust(width[c]) for c in cols).rstrip()

    return "\n".join([line({c: c for c in cols}), *(line(r) for r in rows)]) + "\n"
