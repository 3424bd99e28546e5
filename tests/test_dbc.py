"""The generated DBC: committed file up to date, cantools agrees with our decoder, golden bytes."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import cast

import can
import cantools
import numpy as np
import pytest

from bridge.experiments.registry import experiment_rig
from bridge.rig.orchestrate import run_rig
from bridge.transports.busmap import Transport
from protocols.dbc import generate_dbc
from protocols.decode import FrameDecoder
from protocols.errors import HarnessError
from protocols.frames import (
    EVENT_FIELDS,
    Command,
    Conditions,
    Control,
    EventCodec,
    Fault,
    FaultCode,
    Heartbeat,
    Mode,
    NodeState,
    StreamCodec,
)
from protocols.wires import (
    BusSpec,
    EventFrame,
    EventKind,
    Harness,
    StreamWire,
    WireKind,
    thesis_harness,
)

REPO = Path(__file__).resolve().parents[1]
H = thesis_harness()
DEC = FrameDecoder(H)
# rtol for scaled values: cantools computes raw * (V/count * units/V) in one product, we compute
# (raw * V/count) * units/V; the two roundings differ by at most a few ulp (~1e-16 relative).
RTOL = 1e-12


def _load(name: str) -> cantools.database.can.Database:
    """A committed DBC, loaded by cantools in strict mode (overlapping signals and bits
    beyond the frame are errors)."""
    db = cantools.database.load_file(str(REPO / "protocols" / name), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    return db


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return _load("hilbridge.dbc")


def _gen_doc_module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("gen_protocol_doc", REPO / "tools" / "gen_protocol_doc.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


DBC_FILES = {"hilbridge.dbc": None, "hilbridge_sensor.dbc": "sensor", "hilbridge_control.dbc": "control"}


@pytest.mark.parametrize("name", sorted(DBC_FILES))
def test_committed_dbc_is_the_generated_one(name: str) -> None:
    committed = (REPO / "protocols" / name).read_text(encoding="ascii")
    assert committed == generate_dbc(H, bus=DBC_FILES[name]), \
        f"protocols/{name} is stale: run python tools/gen_protocol_doc.py"


def _harness_period_ms(item: StreamWire | EventFrame) -> float | None:
    """The frame period from the harness: samples per frame over the sample rate for a stream
    wire, one over the rate for an event frame with a rate, None for a sporadic one."""
    if isinstance(item, StreamWire):
        return item.samples_per_frame / item.rate_hz * 1e3
    return 1e3 / item.rate_hz if item.rate_hz else None


@pytest.mark.parametrize("name", sorted(DBC_FILES))
def test_strict_load_cycle_times_formats_comments(name: str) -> None:
    """cantools loads every file strictly; every message's cycle time, frame format and bus
    type follow from the harness, and every signal has a comment and the harness's unit."""
    db = _load(name)
    bus = DBC_FILES[name]
    items = [x for x in H.items() if bus is None or x.bus == bus]
    assert sorted(m.name for m in db.messages) == sorted(x.name for x in items)
    for x in items:
        m = db.get_message_by_name(x.name)
        want = _harness_period_ms(x)
        if want is None:
            assert m.cycle_time is None, x.name
        else:
            assert m.cycle_time == pytest.approx(want, rel=1e-12), x.name
        fd = isinstance(x, StreamWire) and StreamCodec(x).is_fd
        assert m.is_fd is fd and H.bus(x.bus).fd >= fd, x.name
        assert m.dbc is not None and m.dbc.attributes["VFrameFormat"].value == (14 if fd else 0), x.name
        units = ([x.unit] * len(x.signal_names()) if isinstance(x, StreamWire)
                 else [f.unit for f in EVENT_FIELDS[x.kind]])
        signals = m.signals[1:] if isinstance(x, StreamWire) else m.signals
        assert [s.unit or "" for s in signals] == units, x.name
        for s in m.signals:
            assert s.comment and len(s.comment) > 10, f"{x.name}.{s.name} has no comment"
    fd_buses = {b.name for b in H.buses if b.fd and (bus is None or b.name == bus)}
    assert db.dbc is not None and db.dbc.attributes["BusType"].value == ("CAN FD" if fd_buses else "CAN")
    if bus is not None:
        assert db.buses[0].name == f"hilbridge_{bus}" and db.buses[0].baudrate == H.bus(bus).bitrate


def test_cycle_times_are_what_a_run_sends() -> None:
    """The frames of a 0.2 s run, decoded with the DBC: stream frames advance their sample index
    by one frame's worth and heartbeats their time stamp by one period per cycle time."""
    db = _load("hilbridge.dbc")
    rig = experiment_rig("linear-groove", duration_s=0.2, seed=1)
    frames: dict[str, list[bytes]] = {}

    def on_frame(bus: str, msg: can.Message, sent: bool) -> None:
        frames.setdefault(db.get_message_by_frame_id(msg.arbitration_id).name, []).append(bytes(msg.data))

    run_rig(rig, Transport.VIRTUAL, on_frame=on_frame)
    checked = 0
    for m in db.messages:
        if m.cycle_time is None:
            continue
        decoded = [cast(dict[str, float], m.decode(d, decode_choices=False)) for d in frames[m.name]]
        if "index" in decoded[0]:
            w = rig.harness.wire(m.name)
            steps = np.diff(np.unwrap([float(d["index"]) for d in decoded], period=65536))
            step_ms = np.median(steps) / w.rate_hz * 1e3
        else:
            step_ms = np.median(np.diff([float(d["time_us"]) for d in decoded])) / 1e3
        assert len(decoded) >= 10 and step_ms == pytest.approx(m.cycle_time, rel=1e-9), m.name
        checked += 1
    assert checked == 7  # 4 stream wires, 3 heartbeats


def test_committed_protocol_doc_is_the_generated_one() -> None:
    committed = (REPO / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert committed == _gen_doc_module().render(), "docs/protocol.md is stale: run python tools/gen_protocol_doc.py"


def test_generation_is_deterministic() -> None:
    assert generate_dbc(thesis_harness()) == generate_dbc(thesis_harness())


def test_messages_match_the_codecs(db: cantools.database.can.Database) -> None:
    for w in H.wires:
        m = db.get_message_by_name(w.name)
        c = StreamCodec(w)
        assert (m.frame_id, m.length, m.is_fd, m.senders) == (w.can_id, c.dlc, c.is_fd, [w.producer])
        assert [s.name for s in m.signals] == ["index", *w.signal_names()]
        assert m.signals[1].scale == c.factor() and m.signals[1].unit == w.unit
        assert m.dbc.attributes["HilbridgeBus"].value == w.bus
    for e in H.events:
        m = db.get_message_by_name(e.name)
        assert (m.frame_id, m.length, m.is_fd) == (e.can_id, 8, False)
    assert sorted(n.name for n in db.nodes) == ["daq", "machine", "pmac"]
    assert db.get_message_by_name("control").get_signal_by_name("command").choices[1] == "START"


def _compare(got: dict[str, float], ours: dict[str, float], integers: set[str]) -> None:
    assert set(got) == set(ours)
    for k, v in ours.items():
        if k in integers:
            assert got[k] == v, k  # integer fields: exact
        else:
            assert got[k] == pytest.approx(v, rel=RTOL, abs=0), k


def test_cantools_decodes_random_stream_frames_like_we_do(db: cantools.database.can.Database) -> None:
    rng = np.random.default_rng(20030101)
    for w in H.wires:
        codec = StreamCodec(w)
        info = np.iinfo(np.dtype(w.dtype))
        m = db.get_message_by_frame_id(w.can_id)
        for _ in range(50):
            counts = rng.integers(info.min, info.max, size=(w.samples_per_frame, len(w.channels)), endpoint=True)
            first = int(rng.integers(0, 2**16))
            data = codec.encode(first, counts)
            ours = dict(DEC.decode(w.bus, w.can_id, data).values)
            _compare(m.decode(data, decode_choices=False), ours, {"index"})
            raw = m.decode(data, scaling=False)
            assert [raw[n] for n in w.signal_names()] == counts.reshape(-1).tolist()


def _random_event(kind: EventKind, rng: np.random.Generator) -> Control | Conditions | Heartbeat | Fault:
    t = int(rng.integers(0, 2**32))
    if kind is EventKind.CONTROL:
        return Control(Command(int(rng.integers(0, 6))), Mode(int(rng.integers(0, 4))), int(rng.integers(0, 2**16)), t)
    if kind is EventKind.CONDITIONS:
        return Conditions(int(rng.integers(0, 2**16)), int(rng.integers(0, 2**16)) / 10, t)
    if kind is EventKind.HEARTBEAT:
        return Heartbeat(NodeState(int(rng.integers(0, 5))), int(rng.integers(0, 256)), int(rng.integers(0, 2**16)), t)
    code = FaultCode.OVERLOAD if rng.random() < 0.5 else int(rng.integers(0, 2**16))
    return Fault(code, int(rng.integers(0, 256)), int(rng.integers(0, 256)), t)


def test_cantools_decodes_random_event_frames_like_we_do(db: cantools.database.can.Database) -> None:
    rng = np.random.default_rng(7)
    for e in H.events:
        codec = EventCodec(e)
        m = db.get_message_by_frame_id(e.can_id)
        for _ in range(50):
            data = codec.encode(_random_event(e.kind, rng))
            ours = dict(DEC.decode(e.bus, e.can_id, data).values)
            _compare(m.decode(data, decode_choices=False), ours, set(ours) - {"feed_mm_per_min"})


GOLDEN = {
    # servo: index 0x0102, x = 1, y = -1, z = 0x1234 counts
    "servo": (0x0102, [[1, -1, 0x1234]], bytes.fromhex("0201 0100 ffff 3412")),
    # encoder: index 7, counts -2, 1000, 2**31 - 1, padded to 16 bytes
    "encoder": (7, [[-2, 1000, 2**31 - 1]], bytes.fromhex("0700 feffffff e8030000 ffffff7f 0000")),
}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_stream_bytes(name: str, db: cantools.database.can.Database) -> None:
    first, counts, golden = GOLDEN[name]
    w = H.wire(name)
    assert StreamCodec(w).encode(first, counts) == golden
    m = db.get_message_by_name(name)
    raw = {"index": first, **dict(zip(w.signal_names(), np.asarray(counts).reshape(-1).tolist(), strict=True))}
    assert m.encode(raw, scaling=False) == golden
    physical = dict(DEC.decode(w.bus, w.can_id, golden).values)
    assert m.encode(physical) == golden  # scaled values round back to the same counts
    assert m.decode(golden, scaling=False) == raw


def test_golden_event_bytes(db: cantools.database.can.Database) -> None:
    cases = [
        ("control", Control(Command.START, Mode.DEFLECTION, 0x0A0B, 0x01020304), "0102 0b0a 04030201"),
        ("conditions", Conditions(10000, 100.0, 5), "1027 e803 05000000"),
        ("heartbeat_pmac", Heartbeat(NodeState.RUNNING, 0x80, 0xBEEF, 1), "0280 efbe 01000000"),
        ("fault_machine", Fault(FaultCode.OVERLOAD, 3, 2, 0), "0120 0302 00000000"),
    ]
    for name, event, hexbytes in cases:
        golden = bytes.fromhex(hexbytes)
        e = H.event(name)
        assert EventCodec(e).encode(event) == golden, name
        m = db.get_message_by_name(name)
        assert m.encode(dict(DEC.decode(e.bus, e.can_id, golden).values)) == golden, name
        assert EventCodec(e).decode(golden) == event


def _two_bus_harness(same_id: bool) -> Harness:
    a = StreamWire("a", "n1", ("n2",), WireKind.ANALOG, ("v",), "V", 100.0, "bus1", 0x100)
    b = StreamWire("b", "n2", ("n1",), WireKind.ENCODER, ("p",), "um", 100.0, "bus2",
                   0x100 if same_id else 0x1ABCDE, extended=not same_id, samples_per_frame=3,
                   units_per_count=0.5)
    return Harness((BusSpec("bus1", fd=False), BusSpec("bus2", fd=True, data_bitrate=2_000_000)), (a, b))


def test_id_reused_across_buses_is_refused_unless_per_bus() -> None:
    h = _two_bus_harness(same_id=True)
    with pytest.raises(HarnessError) as err:
        generate_dbc(h)
    msg = str(err.value)
    assert "0x100" in msg and "'a' on bus 'bus1'" in msg and "'b' on bus 'bus2'" in msg and "--bus" in msg
    one = cantools.database.load_string(generate_dbc(h, bus="bus2"))
    assert [m.name for m in one.messages] == ["b"]


def test_extended_fd_frame(tmp_path: Path) -> None:
    h = _two_bus_harness(same_id=False)
    db = cantools.database.load_string(generate_dbc(h))
    m = db.get_message_by_name("b")
    assert m.is_extended_frame and m.is_fd and m.frame_id == 0x1ABCDE and m.length == 16
    data = StreamCodec(h.wire("b")).encode(3, [[-5], [0], [7]])
    assert m.decode(data) == {"index": 3, "p_0": -2.5, "p_1": 0.0, "p_2": 3.5}


def test_cli_writes_the_dbc(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli.main import main

    out = tmp_path / "x.dbc"
    assert main(["dbc", "-o", str(out)]) == 0
    assert out.read_text(encoding="ascii") == generate_dbc(H)
    assert main(["dbc", "--bus", "control"]) == 0
    assert "BO_ 256 servo" in capsys.readouterr().out
    assert main(["dbc", "--bus", "nope"]) == 2
    assert "no bus called 'nope'" in capsys.readouterr().err
