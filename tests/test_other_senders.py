"""A second sender using the rig's IDs is named as such, not taken for lost frames.

A node that hears one of its own IDs (buses do not echo a sender's frames) counts it as a
foreign frame; a stream whose sample indexes cannot come from its one producer (not at a
frame boundary, two different frames for the same samples, frames after the producer
ended) says "second sender" instead of "lost samples … check the bus for dropped frames".
The run's summary counts them and ``hilbridge run`` warns.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import can
import numpy as np
import pytest

from bridge.cli.main import main
from bridge.experiments.registry import experiment_rig
from bridge.runtime.node import NodeError, NodeRuntime
from bridge.transports.hub import HubServer
from bridge.transports.virtual import shutdown_all
from protocols.frames import EventCodec, Heartbeat, NodeState, StreamCodec

pytestmark = pytest.mark.timeout(300)
RIG = experiment_rig("linear-groove")
H = RIG.harness
_COUNTER = iter(range(1_000_000))


@pytest.fixture
def node(request: pytest.FixtureRequest) -> Iterator[NodeRuntime]:
    """A node of the thesis rig on its own virtual buses; frames are handed to it with ``deliver``."""
    name = request.param
    tag = f"others-{next(_COUNTER)}"
    buses = {b: can.Bus(interface="virtual", channel=f"{tag}-{b}") for b in H.buses_of(name)}
    rt = NodeRuntime(RIG.make_device(name), H, buses, input_timeout_s=5)
    try:
        yield rt
    finally:
        shutdown_all(buses.values())


def _stream(wire: str, first: int, value: float) -> can.Message:
    w = H.wire(wire)
    counts = np.full((w.samples_per_frame, len(w.channels)), value)
    codec = StreamCodec(w)
    return can.Message(arbitration_id=w.can_id, is_extended_id=w.extended, is_fd=codec.is_fd,
                       data=codec.encode(first, counts))


def _ended(producer: str, t_us: int) -> can.Message:
    e = H.event(f"heartbeat_{producer}")
    return can.Message(arbitration_id=e.can_id, is_extended_id=False, data=EventCodec(e).encode(Heartbeat(NodeState.STOPPED, 0, 9, t_us)))


def _give(rt: NodeRuntime, msg: can.Message, bus: str) -> None:
    rt.deliver(rt.buses[bus], msg)


@pytest.mark.parametrize("node", ["machine"], indirect=True)
def test_own_ids_from_another_sender_are_counted_and_named(node: NodeRuntime, caplog: pytest.LogCaptureFixture) -> None:
    _give(node, _stream("force", 0, 1.0), "sensor")  # the machine's own wire
    _give(node, _stream("force", 10, 1.0), "sensor")
    e = H.event("heartbeat_machine")
    _give(node, can.Message(arbitration_id=e.can_id, is_extended_id=False, data=EventCodec(e).encode(Heartbeat(NodeState.RUNNING, 0, 1, 0))),
          "control")
    stats = node.stats()
    assert stats["foreign_frames"] == 3 and stats["foreign_by_frame"] == {"force": 2, "heartbeat_machine": 1}
    assert stats["frame_errors"] == 0
    assert "another sender on the bus uses machine's IDs" in caplog.text
    # the hub is never asked to drop our own IDs: they only ever come from someone else
    assert H.wire("force").can_id not in node.ignored_ids(node.buses["sensor"])


@pytest.mark.parametrize("node", ["daq"], indirect=True)
def test_misplaced_stream_frames_are_dropped_and_change_nothing(node: NodeRuntime) -> None:
    _give(node, _stream("force", 0, 100.0), "sensor")
    _give(node, _stream("force", 5, -7.0), "sensor")  # not a frame boundary of the 10-sample frames
    _give(node, _stream("force", 10, 100.0), "sensor")
    s = node.inputs["force"]
    assert (s.n, s.foreign, s.conflicts, len(s.future)) == (20, 1, 0, 0)
    _give(node, _ended("machine", 2000), "control")  # ends cleanly: the misplaced frame was never used
    assert node.stats()["inputs"]["force"]["foreign"] == 1


@pytest.mark.parametrize("node", ["daq"], indirect=True)
def test_a_second_frame_for_the_same_samples_names_a_second_sender(node: NodeRuntime) -> None:
    for k in range(3):
        _give(node, _stream("force", 10 * k, 100.0), "sensor")
    _give(node, _stream("force", 10, -5.0), "sensor")  # different values for samples 10..19
    _give(node, _stream("force", 10, 100.0), "sensor")  # a true duplicate is only a duplicate
    s = node.inputs["force"]
    assert (s.duplicates, s.foreign, s.conflicts) == (1, 1, 1)
    with pytest.raises(NodeError, match=r"wire 'force' \(ID 0x200 on bus 'sensor'\) has a second sender besides "
                                        r"machine: 1 frames with sample indexes machine cannot have sent"):
        _give(node, _ended("machine", 3000), "control")


@pytest.mark.parametrize("node", ["machine"], indirect=True)
def test_frames_after_the_producer_ended_name_a_second_sender(node: NodeRuntime) -> None:
    """The issue's case: spoofed PMAC servo frames used to end in "lost samples … dropped frames"."""
    for k in range(5):
        _give(node, _stream("servo", k, 0.1), "control")
    _give(node, _stream("servo", 4000, 3.0), "control")  # far ahead of where the PMAC ends
    with pytest.raises(NodeError, match="has a second sender besides pmac: 1 frames for samples after pmac ended") as e:
        _give(node, _ended("pmac", 5 * 1330), "control")
    assert "dropped frames" not in str(e.value)


@pytest.mark.parametrize("node", ["machine"], indirect=True)
def test_a_frame_really_lost_is_still_a_lost_frame(node: NodeRuntime) -> None:
    for k in (0, 1, 3, 4):  # frame 2 lost on the link
        _give(node, _stream("servo", k, 0.1), "control")
    with pytest.raises(NodeError, match="lost samples 2 to 2 on the link"):
        _give(node, _ended("pmac", 5 * 1330), "control")


def _spoof(port: int, stop: threading.Event, sent: list[int]) -> None:
    """Send the machine's heartbeat ID into a running hub run (as a second 'machine')."""
    force_id = H.wire("force").can_id
    e = H.event("heartbeat_machine")
    with can.Bus(interface="hilbridge", channel="sensor", host="127.0.0.1", port=port, fd=True) as sensor, \
            can.Bus(interface="hilbridge", channel="control", host="127.0.0.1", port=port) as control:
        while not stop.is_set():
            msg = sensor.recv(0.5)
            if msg is not None and msg.arbitration_id == force_id:
                break
        else:
            return
        data = EventCodec(e).encode(Heartbeat(NodeState.RUNNING, 0, 1, 0))
        for _ in range(3):
            control.send(can.Message(arbitration_id=e.can_id, is_extended_id=False, data=data))
            sent.append(1)


def test_the_run_counts_them_and_warns(capsys: pytest.CaptureFixture[str]) -> None:
    with HubServer(host="127.0.0.1", port=0) as hub:
        stop, sent = threading.Event(), []
        t = threading.Thread(target=_spoof, args=(hub.port, stop, sent), daemon=True)
        t.start()
        try:
            code = main(["run", "linear-groove", "--transport", "hub", "--hub", f"127.0.0.1:{hub.port}",
                         "--duration", "0.3", "--quiet"])
        finally:
            stop.set()
            t.join(30)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert len(sent) == 3
    assert '"machine": 3' in captured.out.split('"foreign_frames"')[1].split("}")[0]
    assert "warning: 3 received frames carried the rig's own IDs" in captured.err
