"""bridge.diagnostics.monitor: rates, loads and errors from frame timestamps; the CLI run on a virtual bus."""

from __future__ import annotations

import io

import can
import pytest
from _traffic import thesis_frames

from bridge.diagnostics.monitor import MonitorState, run_monitor
from protocols.busload import bus_loads
from protocols.wires import thesis_harness


def test_rates_and_loads_from_one_second_of_traffic_match_the_model() -> None:
    h = thesis_harness()
    st = MonitorState(h, window_s=0.5)
    for m in thesis_frames(1.0, seed=2):
        st.feed(m)
    # the last 0.5 s of traffic: each stream wire at its nominal frame rate (±1 frame in the window)
    for w in h.wires:
        assert st.rate_hz(w.name) == pytest.approx(w.frames_per_s, abs=1 / 0.5)
    model = {bl.bus.name: bl.load for bl in bus_loads(h)}
    # measured load = the model's (same frame lengths, same stuffing), within one frame per wire
    assert st.load("sensor") == pytest.approx(model["sensor"], abs=4 * 170e-6 / 0.5)
    # control bus: the model has no control/conditions/fault frames (sporadic); ≤ 4 of them in the window
    assert st.load("control") == pytest.approx(model["control"], abs=6 * 135e-6 / 0.5)
    assert st.lost_samples() == (0, 0, 0)


def test_errors_and_gaps_are_counted() -> None:
    h = thesis_harness()
    st = MonitorState(h)
    frames = [m for m in thesis_frames(0.01) if m.arbitration_id == 0x200]
    for m in frames[:3] + frames[4:]:  # one force frame lost: 10 samples
        st.feed(m)
    st.feed(can.Message(timestamp=101.0, arbitration_id=0x333, is_extended_id=False, data=b"\x01"))
    st.feed(can.Message(timestamp=101.0, arbitration_id=0x200, is_extended_id=False, data=b"\x01\x02"))
    st.feed(can.Message(timestamp=101.0, is_error_frame=True))
    text = st.render("test")
    assert st.lost_samples()[0] == 10
    assert "1 error frames, 1 unknown IDs, 1 bad frames" in text and "samples lost 10" in text
    assert "wire 'force'" in st.errors.last_problem


def test_render_shows_latest_values_with_units_and_labels() -> None:
    st = MonitorState(thesis_harness())
    for m in thesis_frames(0.02):
        st.feed(m)
    text = st.render()
    force = next(ln for ln in text.splitlines() if ln.startswith("force "))
    assert "fx=" in force and force.rstrip().endswith("#199") and " N " in force
    control = next(ln for ln in text.splitlines() if ln.startswith("control "))
    assert "command=RESET_PEAK" in control and "mode=DEFLECTION" in control


def test_unknown_bus_is_refused() -> None:
    with pytest.raises(ValueError, match="no bus called 'x'"):
        MonitorState(thesis_harness(), bus="x")


def test_run_monitor_on_a_virtual_bus() -> None:
    msgs = thesis_frames(0.01)
    with can.Bus(interface="virtual", channel="mon-test") as rx, can.Bus(interface="virtual", channel="mon-test") as tx:
        for m in msgs:  # queued in rx before the monitor starts: no timing involved
            tx.send(m)
        out = io.StringIO()
        n = run_monitor(rx, MonitorState(thesis_harness()), out=out, max_frames=len(msgs), duration_s=30,
                        interactive=False)
    assert n == len(msgs)
    text = out.getvalue()
    assert f"frames {len(msgs)}" in text and "\x1b[" not in text
    assert "0 unknown IDs, 0 bad frames" in text


def test_monitor_cli_once_on_a_virtual_bus(capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli.main import main

    assert main(["monitor", "-i", "virtual", "-c", "mon-cli", "--once", "--duration", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "hilbridge monitor - virtual:mon-cli" in out and "heartbeat_pmac" in out
    assert main(["monitor", "-i", "virtual", "-c", "mon-cli", "--once", "--bus", "nope"]) == 2
