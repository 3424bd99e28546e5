"""The Device contract, checked once for every device class of every rig.

A device is driven only by ``advance(t_end_ns, inputs, outputs)`` and ``on_event``; the runtime may
slice time however it likes. So for every Device class:

* its outputs, events, notes and logs do not depend on how ``advance`` is chunked;
* the same seed gives the same run (and a device with random streams gives another run for
  another seed);
* it emits every output sample whose time is before ``t_end`` (while it is not finished), and
  nothing on a wire it does not produce;
* it reads only wires the harness gives it (a sample request for any other wire fails).

Inputs are seeded synthetic streams of the right kind (analog volts, encoder counts, discrete
flags), so each device runs alone, bus-free (firmware_sim.testing).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest

from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.config import Rig
from firmware_sim.base import Device, Inputs, check_pins
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.errors import HarnessError
from protocols.wires import WireKind

T_END_NS = 300_000_000  # 0.3 s: past every program's start-up, short enough for CI
#: experiment whose rig each device class is checked in (one per class)
CASES: dict[str, tuple[str, str]] = {
    "pmac": ("linear-groove", "pmac"),
    "daq": ("linear-groove", "daq"),
    "machine": ("linear-groove", "machine"),
    "large-groove-machine": ("large-groove", "machine"),
    "cascade-controller": ("feed-drive-step", "pmac"),
    "feed-drive": ("feed-drive-step", "feed_drive"),
}


def _rig(experiment: str, seed: int = 1) -> Rig:
    return experiment_rig(experiment, seed=seed)


def _inputs(rig: Rig, node: str, seed: int) -> ArrayInputs:
    """Seeded synthetic streams on every input wire of ``node``, covering [0, T_END]."""
    rng = np.random.default_rng(seed)
    streams: dict[str, npt.ArrayLike] = {}
    for w in rig.harness.inputs_of(node):
        n = T_END_NS // w.period_ns + 2
        shape = (n, len(w.channels))
        if w.kind is WireKind.ANALOG:
            streams[w.name] = rng.normal(0.0, 0.05, shape)  # a few tens of mV: quiet but not zero
        elif w.kind is WireKind.ENCODER:
            streams[w.name] = np.cumsum(rng.integers(-1, 2, shape), axis=0).astype(float)
        else:
            streams[w.name] = np.zeros(shape)
    return ArrayInputs(rig.harness, streams)


class _OnlyOwnInputs(Inputs):
    """Refuses a sample request for a wire the harness does not route to the device."""

    def __init__(self, inner: ArrayInputs, allowed: set[str]) -> None:
        self.inner, self.allowed = inner, allowed

    def sample(self, wire: str, t_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        assert wire in self.allowed, f"the device read {wire!r}, which the harness does not route to it"
        return self.inner.sample(wire, t_ns)


def _run(device: Device, inputs: Inputs, edges_ns: list[int]) -> CollectOutputs:
    out = CollectOutputs()
    for e in edges_ns:
        device.advance(e, inputs, out)
    return out


def _make(case: str, seed: int = 1) -> tuple[Rig, str, Device]:
    experiment, node = CASES[case]
    rig = _rig(experiment, seed)
    return rig, node, rig.make_device(node)


CHUNKINGS: dict[str, Callable[[int], list[int]]] = {
    "one call": lambda t: [t],
    "ragged": lambda t: [1, 250_000, 3_333_333, 77_777_777, 123_456_789, t],
    "every 1.3 ms": lambda t: [*range(1_300_000, t, 1_300_000), t],
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _signature(dev: Device, out: CollectOutputs) -> tuple[dict[str, npt.NDArray[np.float64]], list[object],
                                                          list[tuple[int, str]], dict[str, npt.NDArray[np.float64]]]:
    return ({w: out.array(w) for w in out.samples}, list(out.events), list(out.notes), dev.logs())


def _assert_same(a: tuple, b: tuple, what: str) -> None:  # type: ignore[type-arg]
    (sa, ea, na, la), (sb, eb, nb, lb) = a, b
    assert sa.keys() == sb.keys(), what
    for w in sa:
        np.testing.assert_array_equal(sa[w], sb[w], err_msg=f"{what}: wire {w}")
    assert ea == eb, f"{what}: events"
    assert na == nb, f"{what}: notes"
    assert la.keys() == lb.keys(), f"{what}: log keys"
    for k in la:
        np.testing.assert_array_equal(la[k], lb[k], err_msg=f"{what}: log {k}")


def test_results_do_not_depend_on_how_advance_is_chunked(case: str) -> None:
    runs = []
    for name, chunking in CHUNKINGS.items():
        rig, node, dev = _make(case)
        out = _run(dev, _inputs(rig, node, 3), chunking(T_END_NS))
        runs.append((name, _signature(dev, out)))
    for name, sig in runs[1:]:
        _assert_same(runs[0][1], sig, f"{case}: {name} vs {runs[0][0]}")


def test_the_same_seed_gives_the_same_run(case: str) -> None:
    sigs = []
    for _ in range(2):
        rig, node, dev = _make(case)
        sigs.append(_signature(dev, _run(dev, _inputs(rig, node, 3), [T_END_NS])))
    _assert_same(sigs[0], sigs[1], f"{case}: two runs at seed 1")


@pytest.mark.parametrize("case_", ["machine", "large-groove-machine"])
def test_a_device_with_random_streams_follows_the_seed(case_: str) -> None:
    outs = []
    for seed in (1, 2):
        rig, node, dev = _make(case_, seed)
        outs.append(_run(dev, _inputs(rig, node, 3), [T_END_NS]).array("force"))
    assert outs[0].shape == outs[1].shape
    assert not np.array_equal(outs[0], outs[1]), "the load-cell noise must follow run.seed"


def test_every_sample_before_t_end_is_emitted_on_its_own_wires_only(case: str) -> None:
    rig, node, dev = _make(case)
    inputs = _inputs(rig, node, 3)
    allowed = {w.name for w in rig.harness.inputs_of(node)}
    out = _run(dev, _OnlyOwnInputs(inputs, allowed), [T_END_NS])
    produced = {w.name: w for w in rig.harness.outputs_of(node)}
    assert set(out.samples) <= set(produced), f"{case} emitted on wires it does not produce"
    own_events = {e.name for e in rig.harness.events if e.producer == node}
    assert {frame for frame, _ in out.events} <= own_events, f"{case} sent frames it does not produce"
    if dev.finished:
        return  # a device that finished early (e.g. a fault) stops emitting: nothing more to count
    for name, w in produced.items():
        expected = -(-T_END_NS // w.period_ns)  # samples at k·period < t_end, k = 0, 1, …
        got = out.array(name).shape[0] if name in out.samples else 0
        assert got == expected, f"{case}: {got} samples on {name}, expected {expected} before t_end"


def test_every_device_class_of_every_rig_is_covered() -> None:
    classes = {EXPERIMENTS[e].spec.devices[n] for e, n in CASES.values()}
    every = {path for exp in EXPERIMENTS.values() for path in exp.spec.devices.values()}
    assert classes == every


def test_pins_match_the_harness_and_a_mismatch_is_refused_by_name(case: str) -> None:
    rig, node, dev = _make(case)
    routed = {w.name for w in (*rig.harness.inputs_of(node), *rig.harness.outputs_of(node))}
    assert {p.wire for p in dev.PINS} == routed
    for pin in dev.PINS:
        w = rig.harness.wire(pin.wire)
        other = ("a",) if len(w.channels) > 1 else ("a", "b")
        bad = dataclasses.replace(rig.harness, wires=tuple(
            dataclasses.replace(x, channels=other) if x.name == pin.wire else x for x in rig.harness.wires))
        with pytest.raises(HarnessError, match=rf"{node}: wire '{pin.wire}' must be {pin.kind.value}"):
            check_pins(node, dev.PINS, bad)
    with pytest.raises(HarnessError, match="has no pin"):
        check_pins(node, dev.PINS[1:], rig.harness)
