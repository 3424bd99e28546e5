"""The feed-drive harness: a PMAC-like controller in cascade mode against a 3-axis feed drive.

Tera et al. (2014) model a Haas MiniMill feed axis: a position PID and a velocity PID
in the CNC, a torque-controlled Yaskawa SGMGV-09ADA6C servomotor, a 6 mm-lead ball
screw and an 8192 pulses/rev encoder. Here the two loops run in the controller node
(``pmac``) and the motor + mechanics in the drive node (``feed_drive``). The commands go
on a classic CAN bus (``drive_cmd``), the feedback on a CAN FD bus (``drive_fb``): an
8-byte torque frame is a classic frame either way (135 bits worst case), and at the
4 kHz servo rate it alone takes 54 % of a 1 Mbit/s bus, so the 16-byte encoder frames
go on an FD bus with a 5 Mbit/s data phase beside it:

* ``torque_cmd`` (pmac -> feed_drive, ``drive_cmd``): torque command per axis, analog
  ±10 V = ±13.8 N·m through the 16-bit converter;
* ``drive_encoder`` (feed_drive -> pmac, ``drive_fb``): motor encoder counts per axis,
  int32, lead/8192 = 0.732 µm of slide travel per count;
* ``drive_status`` (feed_drive -> pmac, ``drive_fb``): one :class:`DriveStatus` byte per axis;
* ``fault_feed_drive`` (feed_drive -> pmac): EMCY-style fault, OVERLOAD when the static
  torque exceeds M_st,max (detail = axis 1..3);
* ``heartbeat_pmac`` / ``heartbeat_feed_drive``: node state and time (the runtime sends them).

IDs are disjoint from :func:`protocols.wires.thesis_harness` (its stream wires use
0x100/0x180/0x200/0x210, its events 0x010/0x011, 0x081–0x083 and 0x701–0x703), so the
two harnesses' frames can live in one DBC. The controller's heartbeat is 0x711
rather than CANopen's 0x700 + node for that reason.

The overload status travels in-band on ``drive_status`` (a stream, so the controller's
reaction is deterministic in virtual time: it sees the bit exactly one link latency after
the status sample that carries it); the fault frame is the record a monitor or a real
CNC reads.
"""

from __future__ import annotations

import enum

from protocols.wires import BusSpec, EventFrame, EventKind, Harness, Node, StreamWire, WireKind

__all__ = [
    "CMD_BUS",
    "ENCODER_COUNTS_PER_REV",
    "FB_BUS",
    "FEED_DRIVE_NODES",
    "SCREW_LEAD_MM",
    "TORQUE_FULL_SCALE_NM",
    "DriveStatus",
    "feed_drive_harness",
]

#: Ball-screw lead on X, Y, Z (Tera et al. 2014, §2: "the step of the lead ball-screw … = 6 mm").
SCREW_LEAD_MM = 6.0
#: Encoder gain K_e = 8192/(2π) pulses/rad (eq. 10; "8192/[2π]" with the 2π lost in extraction).
ENCODER_COUNTS_PER_REV = 8192
#: ±10 V on the torque-command wire is ± the SGMGV-09 peak torque, 13.8 N·m.
TORQUE_FULL_SCALE_NM = 13.8
CMD_BUS = "drive_cmd"
FB_BUS = "drive_fb"
FEED_DRIVE_NODES = ("pmac", "feed_drive")
#: Controller heartbeat ID in this harness (0x701 is the thesis PMAC's).
PMAC_HEARTBEAT_ID = 0x711


class DriveStatus(enum.IntFlag):
    """Bits of one axis's ``drive_status`` byte."""

    OK = 0
    OVERLOAD = 0x01  # static (technological) torque above M_st,max: the CNC must halt every axis (latched)
    TORQUE_LIMIT = 0x02  # the torque command was clipped at the peak torque since the last status sample
    STICK = 0x04  # the axis is at rest held by static friction


def feed_drive_harness(
    *,
    servo_hz: float = 4000.0,
    status_hz: float = 1000.0,
    heartbeat_hz: float = 100.0,
    screw_lead_mm: float = SCREW_LEAD_MM,
    encoder_counts_per_rev: int = ENCODER_COUNTS_PER_REV,
    torque_full_scale_nm: float = TORQUE_FULL_SCALE_NM,
    cmd_bitrate: int = 1_000_000,
    fb_bitrate: int = 1_000_000,
    fb_data_bitrate: int = 5_000_000,
    ceiling: float = 0.80,
    link_latency_s: float = 100e-6,
) -> Harness:
    """The feed-drive rig's wiring: a classic command bus and a CAN FD feedback bus.

    Parameters
    ----------
    servo_hz : controller servo rate in Hz; the torque command and the encoder run at it
    status_hz : rate of the drive's status bytes in Hz (sets the failsafe reaction, ≤ 1/status_hz + latency)
    heartbeat_hz : node heartbeat rate in Hz (for the bus budget; the runtime sends them)
    screw_lead_mm, encoder_counts_per_rev : set the encoder scaling, lead/counts µm per count
    torque_full_scale_nm : N·m at +10 V on ``torque_cmd``
    cmd_bitrate : bitrate of the classic command bus ``drive_cmd`` in bit/s
    fb_bitrate, fb_data_bitrate : nominal and data-phase bitrates of the CAN FD feedback bus ``drive_fb``
    ceiling : refuse a load above this fraction of a bus (checked by ``protocols.busload``)
    link_latency_s : transmission + driver latency of every link in s (all frames hold one sample)

    Worst-case loads at the defaults (``protocols.busload``): ``drive_cmd`` 4000 torque frames/s
    (8 bytes, classic, 135 bits) + the controller heartbeat = 55.4 %; ``drive_fb`` 4000 encoder
    frames/s (16 bytes FD, 34 + 193 bits) + 1000 status frames/s (5 bytes, classic) + the drive
    heartbeat = 40.9 %.
    """
    if not (servo_hz > 0 and status_hz > 0 and heartbeat_hz > 0):
        raise ValueError(f"rates must be > 0 Hz (servo {servo_hz}, status {status_hz}, heartbeat {heartbeat_hz})")
    if not (screw_lead_mm > 0 and encoder_counts_per_rev > 0 and torque_full_scale_nm > 0):
        raise ValueError(
            f"screw_lead_mm ({screw_lead_mm}), encoder_counts_per_rev ({encoder_counts_per_rev}) and "
            f"torque_full_scale_nm ({torque_full_scale_nm}) must be > 0"
        )
    axes = ("x", "y", "z")
    buses = (
        BusSpec(CMD_BUS, fd=False, bitrate=cmd_bitrate, ceiling=ceiling),
        BusSpec(FB_BUS, fd=True, bitrate=fb_bitrate, data_bitrate=fb_data_bitrate, ceiling=ceiling),
    )
    wires = (
        StreamWire(
            "torque_cmd", "pmac", ("feed_drive",), WireKind.ANALOG, axes, "N*m",
            rate_hz=servo_hz, bus=CMD_BUS, can_id=0x140, latency_s=link_latency_s,
            units_per_volt=torque_full_scale_nm / 10.0,
            description="cascade controller torque commands -> servo amplifiers (torque mode)",
        ),
        StreamWire(
            "drive_encoder", "feed_drive", ("pmac",), WireKind.ENCODER, axes, "um",
            rate_hz=servo_hz, bus=FB_BUS, can_id=0x1C0, latency_s=link_latency_s,
            units_per_count=screw_lead_mm * 1000.0 / encoder_counts_per_rev,
            description="motor encoders (8192 counts/rev on a 6 mm lead) -> controller",
        ),
        StreamWire(
            "drive_status", "feed_drive", ("pmac",), WireKind.DISCRETE, axes, "",
            rate_hz=status_hz, bus=FB_BUS, can_id=0x1C8, latency_s=link_latency_s,
            description="drive status bits per axis (overload, torque limit, stick)",
        ),
    )
    nid = Node.FEED_DRIVE.value
    events = (
        EventFrame("fault_feed_drive", EventKind.FAULT, "feed_drive", FB_BUS, 0x080 + nid, ("pmac",),
                   latency_s=link_latency_s, description="feed drive fault (EMCY-style): OVERLOAD, detail = axis 1..3"),
        EventFrame("heartbeat_feed_drive", EventKind.HEARTBEAT, "feed_drive", FB_BUS, 0x700 + nid, ("pmac",),
                   rate_hz=heartbeat_hz, latency_s=link_latency_s, description="feed drive heartbeat"),
        EventFrame("heartbeat_pmac", EventKind.HEARTBEAT, "pmac", CMD_BUS, PMAC_HEARTBEAT_ID, ("feed_drive",),
                   rate_hz=heartbeat_hz, latency_s=link_latency_s,
                   description="cascade controller heartbeat (0x711: 0x701 is the thesis PMAC's)"),
    )
    return Harness(buses, wires, events)
