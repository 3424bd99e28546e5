"""Bus-load model against hand-computed bit counts (Linux can_frame_bits(), intermission included)."""

from __future__ import annotations

import pytest

from protocols.busload import bus_loads, check_harness, format_budget, frame_bits, frame_time_s
from protocols.errors import HarnessError
from protocols.wires import BusSpec, Harness, StreamWire, WireKind, thesis_harness


def test_classic_8_bytes_11_bit_is_111_without_and_135_with_stuffing() -> None:
    # header 19 + data 64 + CRC field 16 = 99 stuffable bits; + ACK/EOF 9 + intermission 3.
    assert frame_bits(8, fd=False, stuffing=False) == (99 + 9 + 3, 0) == (111, 0)
    # worst case: 99 + (99 - 1) // 4 = 99 + 24 = 123; + 12 = 135.
    assert frame_bits(8, fd=False, stuffing=True) == (123 + 12, 0) == (135, 0)


def test_classic_0_bytes() -> None:
    # 19 + 0 + 16 = 35 -> 47 plain; 35 + 34 // 4 = 43 -> 55 worst case.
    assert frame_bits(0, fd=False, stuffing=False) == (47, 0)
    assert frame_bits(0, fd=False) == (55, 0)


def test_classic_29_bit_id() -> None:
    # header 39 + 64 + 16 = 119 -> 131 plain; 119 + 118 // 4 = 148 -> 160 worst case.
    assert frame_bits(8, fd=False, extended=True, stuffing=False) == (131, 0)
    assert frame_bits(8, fd=False, extended=True) == (160, 0)


def test_fd_64_bytes_without_brs() -> None:
    # header 22 + 512 = 534 dynamically stuffed: 534 + 533 // 4 = 667;
    # + CRC21 field 33 (stuff count 4, CRC 21, delimiter 1, fixed stuff 7) + 9 + 3 = 712.
    assert frame_bits(64, fd=True) == (712, 0)
    assert frame_bits(64, fd=True, stuffing=False) == (534 + 33 + 12, 0) == (579, 0)
    # all at 1 Mbit/s: 712 us
    assert frame_time_s(64, fd=True, bitrate=1_000_000) == pytest.approx(712e-6, rel=1e-12)


def test_fd_64_bytes_with_brs_splits_phases() -> None:
    # nominal: arbitration 17 bits stuffed 17 + 16 // 4 = 21, + CRC delimiter 1 + 9 + 3 = 34;
    # data: 712 - 34 = 678 bits.  At 1 / 5 Mbit/s: 34 us + 135.6 us = 169.6 us.
    assert frame_bits(64, fd=True, brs=True) == (34, 678)
    t = frame_time_s(64, fd=True, brs=True, bitrate=1_000_000, data_bitrate=5_000_000)
    assert t == pytest.approx(34e-6 + 678 / 5e6, rel=1e-12)
    # 29-bit: header 41 + 512 = 553 -> 553 + 138 = 691 + 33 + 12 = 736; arbitration 36 -> 44 + 13 = 57.
    assert frame_bits(64, fd=True, extended=True, brs=True) == (57, 679)


def test_fd_crc17_up_to_16_bytes() -> None:
    # 16 bytes: 22 + 128 = 150 -> 150 + 37 = 187; + CRC17 field 28 + 12 = 227.
    assert sum(frame_bits(16, fd=True)) == 227
    # 20 bytes uses CRC21: 22 + 160 = 182 -> 182 + 45 = 227; + 33 + 12 = 272.
    assert sum(frame_bits(20, fd=True)) == 272


@pytest.mark.parametrize("n", [9, 13, 65])
def test_invalid_fd_lengths_are_refused(n: int) -> None:
    with pytest.raises(ValueError, match="not a CAN FD data length"):
        frame_bits(n, fd=True)


def test_classic_refuses_more_than_8_bytes_and_brs() -> None:
    with pytest.raises(ValueError, match=r"0\.\.8 bytes"):
        frame_bits(12, fd=False)
    with pytest.raises(ValueError, match="needs a CAN FD frame"):
        frame_bits(8, fd=False, brs=True)


def test_thesis_harness_fits_and_loads_match_hand_values() -> None:
    h = thesis_harness()
    loads = {bl.bus.name: bl for bl in check_harness(h)}
    # sensor: encoder 2500/s x (34/1e6 + 193/5e6) + force 1000/s x (34/1e6 + 678/5e6)
    #         + daq_out 1000/s x (34/1e6 + 278/5e6)
    sensor = 2500 * (34e-6 + 193 / 5e6) + 1000 * (34e-6 + 678 / 5e6) + 1000 * (34e-6 + 278 / 5e6)
    assert loads["sensor"].load == pytest.approx(sensor, rel=1e-12)
    # control: servo 752/s + three heartbeats 100/s, each 135 bits at 1 Mbit/s.
    assert loads["control"].load == pytest.approx((752 + 300) * 135e-6, rel=1e-12)
    assert all(bl.fits for bl in loads.values())


def test_load_moves_with_the_data_bitrate() -> None:
    slow = {bl.bus.name: bl.load for bl in bus_loads(thesis_harness(sensor_data_bitrate=2_000_000))}
    fast = {bl.bus.name: bl.load for bl in bus_loads(thesis_harness(sensor_data_bitrate=8_000_000))}
    assert slow["sensor"] > fast["sensor"]
    assert slow["control"] == fast["control"]


def _frame_per_sample_classic() -> Harness:
    bus = BusSpec("can0", fd=False, bitrate=1_000_000)
    wire = StreamWire("force3", "machine", ("daq",), WireKind.ANALOG, ("fx", "fy", "fz"), "N",
                      rate_hz=10_000.0, bus="can0", can_id=0x200, samples_per_frame=1)
    return Harness((bus,), (wire,))


def test_frame_per_sample_force_on_classic_bus_is_refused() -> None:
    # 10 000 frames/s x 135 bits = 1.35 Mbit/s: 135 % of the bus.
    with pytest.raises(HarnessError) as err:
        check_harness(_frame_per_sample_classic())
    msg = str(err.value)
    assert "bus 'can0'" in msg and "135.0%" in msg and "ceiling of 80%" in msg
    assert "force3" in msg and "10000 frames/s x 135 bits" in msg
    assert "CAN FD" in msg  # says what to do


def test_budget_table_lists_every_wire() -> None:
    text = format_budget(bus_loads(thesis_harness()))
    for name in ("sensor", "control", "force", "encoder", "daq_out", "servo", "heartbeat_pmac"):
        assert name in text
    sensor = bus_loads(thesis_harness())[0]
    assert f"| {100 * sensor.load:.2f} |" in format_budget([sensor], markdown=True)
