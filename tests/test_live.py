"""The live view: a run served to Foxglove over its WebSocket protocol (bridge/recording/live.py).

A WebSocket client on loopback subscribes to everything the server advertises while a run is
recorded and served at once; every message it gets must be the recording's (same topic, log
time and bytes), and the plot topics must hold the recorded signals' values.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest
from _traffic import thesis_frames
from mcap.reader import make_reader

from bridge.cli import main
from bridge.experiments.registry import experiment_rig
from bridge.experiments.run import run_experiment
from bridge.recording.live import PLOT_BUS_LOAD, PLOT_DEFLECTION, PLOT_FORCE, LiveServer
from bridge.transports.busmap import Transport
from bridge.transports.hub import HubServer
from protocols.busload import bus_loads
from protocols.decode import FrameDecoder, StreamIndexTracker
from tests._foxglove_client import FoxgloveClient

REPO = Path(__file__).resolve().parents[1]

DURATION_S = 0.3


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    path = tmp_path_factory.mktemp("live") / "run.mcap"
    clients: list[FoxgloveClient] = []

    def connect(url: str) -> None:  # called before the nodes start
        client = FoxgloveClient(url)
        assert client.first_subscribed.wait(30), "the live view advertised nothing"
        clients.append(client)

    summary = run_experiment("linear-groove", compensation="deflection", transport=Transport.VIRTUAL,
                             duration_s=DURATION_S, seed=3, record=path, live_port=0, on_live=connect,
                             show_progress=False).summary
    (client,) = clients
    client.close()
    assert not client.errors, client.errors
    with path.open("rb") as f:
        recorded = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    return {"summary": summary, "client": client, "recorded": recorded}


def test_the_recordings_channels_and_schemas_are_served(live_run: dict[str, Any]) -> None:
    client: FoxgloveClient = live_run["client"]
    served = {c.topic: (c.schema_name, c.schema) for c in client.channels.values()}
    with Path(live_run["summary"]["recording"]).open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for ch in summary.channels.values():
        sch = summary.schemas[ch.schema_id]
        assert served[ch.topic] == (sch.name, json.loads(sch.data)), ch.topic
    assert {PLOT_FORCE, PLOT_DEFLECTION, PLOT_BUS_LOAD} <= set(served)
    assert live_run["summary"]["live"].startswith("ws://127.0.0.1:")


def test_every_message_served_is_the_recordings(live_run: dict[str, Any]) -> None:
    client: FoxgloveClient = live_run["client"]
    recorded = set(live_run["recorded"])
    served = [m for m in client.messages if not m[0].startswith("/plot/")]
    assert len(served) > 0.5 * len(recorded)  # subscribed before the run: (almost) all of it
    assert [m for m in served if m not in recorded] == []
    topics = {t for t, _, _ in served}
    assert {"/can/sensor", "/can/control", "/signals/force", "/signals/daq_out", "/events/control"} <= topics
    for topic in topics:  # in log-time order per channel, as in the file
        times = [t for tp, t, _ in client.messages if tp == topic]
        assert times == sorted(times), topic


def _recorded_samples(live_run: dict[str, Any], wire: str) -> dict[int, dict[str, float]]:
    """Virtual time ns -> channel values of every recorded sample of ``wire``."""
    period_ns = experiment_rig("linear-groove").harness.wire(wire).period_ns
    out: dict[int, dict[str, float]] = {}
    for topic, _, data in live_run["recorded"]:
        if topic == f"/signals/{wire}":
            block = json.loads(data)
            channels = [k for k in block if k not in ("index", "period_s", "t_s")]
            for k in range(len(block["t_s"])):
                out[(block["index"] + k) * period_ns] = {c: block[c][k] for c in channels}
    return out


@pytest.mark.parametrize(("topic", "wire"), [(PLOT_FORCE, "force"), (PLOT_DEFLECTION, "daq_out")])
def test_plot_topics_hold_the_recorded_values(live_run: dict[str, Any], topic: str, wire: str) -> None:
    samples = _recorded_samples(live_run, wire)
    w = experiment_rig("linear-groove").harness.wire(wire)
    points = live_run["client"].by_topic(topic)
    assert len(points) > 0.5 * DURATION_S * w.frames_per_s  # one per frame
    origin = _origin(live_run)
    for t, data in points:
        p = json.loads(data)
        t_ns = round(p.pop("t_s") * 1e9)
        assert t - origin == t_ns and p == samples[t_ns]


def _origin(live_run: dict[str, Any]) -> int:
    with Path(live_run["summary"]["recording"]).open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return int(meta["run"]["time_origin_ns"])


def test_bus_load_is_the_budgets_in_steady_state(live_run: dict[str, Any]) -> None:
    """Each 10 ms window's measured load, once the run is going, is the modelled bus load of
    hilbridge budget (same frames, same bit model): within a frame's worth per window."""
    budget = {b.bus.name: b.load for b in bus_loads(experiment_rig("linear-groove").harness)}
    points = [json.loads(d) for _, d in live_run["client"].by_topic(PLOT_BUS_LOAD)]
    steady = [p for p in points if 0.05 <= p["t_s"] <= DURATION_S - 0.05]
    assert len(steady) >= 10
    for p in steady:
        for bus, load in budget.items():
            assert p[bus] == pytest.approx(load, rel=0.1), (p["t_s"], bus)


def test_a_taken_port_is_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    server = LiveServer(port=0)
    port = server.port
    try:
        rc = main(["run", "linear-groove", "--transport", "virtual", "--duration", "0.01", "--quiet",
                   "--live", str(port)])
    finally:
        server.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"hilbridge: error: live view: cannot serve the live view on 127.0.0.1:{port}: "), err


def test_the_layout_file_is_generated_and_uses_served_topics(live_run: dict[str, Any]) -> None:
    spec = importlib.util.spec_from_file_location("gen_foxglove_layout", REPO / "tools" / "gen_foxglove_layout.py")
    assert spec is not None and spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    committed = (REPO / "docs" / "foxglove-layout.json").read_text()
    assert committed == gen.render(), "docs/foxglove-layout.json is stale: python tools/gen_foxglove_layout.py"
    paths: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("value", "topicToRender") and isinstance(v, str):
                    paths.append(v)
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(json.loads(committed))
    served = {c.topic for c in live_run["client"].channels.values()}
    topics = {re.match(r"(/[\w/]+)", p).group(1) for p in paths}  # type: ignore[union-attr]
    assert len(paths) >= 10 and topics <= served, topics - served


def test_monitor_live_serves_what_it_hears(tmp_path: Path) -> None:
    """`hilbridge monitor --live 0` on a hub channel: a Foxglove client gets the frames it hears,
    decoded (plot points equal to protocols.decode's values of the frames sent)."""
    harness = experiment_rig("linear-groove").harness
    frames = [m for m in thesis_frames(0.5) if m.channel == "sensor"]
    decoder, tracker = FrameDecoder(harness), StreamIndexTracker()
    want: dict[float, dict[str, float]] = {}
    for m in frames:
        f = tracker.decode(decoder, "sensor", m.arbitration_id, m.data)
        if f.name == "force" and f.samples is not None and f.sample_times_ns is not None:
            want[f.sample_times_ns[-1] / 1e9] = dict(zip(f.channels, f.samples[-1].tolist(), strict=True))
    with HubServer(host="127.0.0.1", port=0) as hub:
        proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "monitor", "-i", "hilbridge", "-c", "sensor", "--fd",
             "--bus-kwargs", f"port={hub.port}", "--bus", "sensor", "--live", "0", "--once", "--duration", "300"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        try:
            assert proc.stderr is not None
            line = proc.stderr.readline()
            m = re.match(r"live view: (ws://127\.0\.0\.1:\d+) ", line)
            assert m, line + proc.stderr.read()
            client = FoxgloveClient(m.group(1))
            assert client.first_subscribed.wait(30)
            hub.wait_until(lambda h: h.raw_clients("sensor") >= 1, timeout_s=60)
            with can.Bus(interface="hilbridge", channel="sensor", port=hub.port, fd=True) as tx:
                for msg in frames:
                    tx.send(msg)
                deadline = time.monotonic() + 120
                while len(client.by_topic(PLOT_FORCE)) < 100:  # the 0.2 s still held come at the stop
                    assert time.monotonic() < deadline and proc.poll() is None, "no plot points"
                    time.sleep(0.05)  # polling what the client received
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=60)
            client.close()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert not client.errors, client.errors
    points = [json.loads(d) for _, d in client.by_topic(PLOT_FORCE)]
    assert len(points) >= 100
    for p in points:
        t_s = p.pop("t_s")
        assert p == want[t_s], t_s
    assert {"/can/sensor", "/signals/force", "/signals/encoder"} <= {t for t, _, _ in client.messages}
