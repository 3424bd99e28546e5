"""The compiled device kernels give bit-identical results to the numpy path (firmware_sim.kernels)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from firmware_sim import kernels
from firmware_sim.base import Params
from firmware_sim.daq import Daq
from firmware_sim.machine import Machine
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.frames import Command, Conditions, Control, Mode
from protocols.wires import thesis_harness

needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba not installed (or HILBRIDGE_KERNELS=numpy)")

H = thesis_harness()
SERVO_NS = H.wire("servo").period_ns


@pytest.fixture
def restore_path() -> Iterator[None]:
    before = "numba" if kernels.compiled() else "numpy"
    yield
    kernels.select(before)


def run_machine(path: str, seconds: float, step_ns: int, params: dict[str, float | int | str],
                events: tuple[tuple[int, object], ...] = ()) -> tuple[Machine, CollectOutputs]:
    """A slotting cut (x at 100 mm/min, z pushed down, a feed change half-way) on ``path``."""
    kernels.select(path)
    m = Machine(Params(Machine.PARAMS, params), H)
    assert m.use_kernel == (path == "numba")
    n = int(seconds * 1e9 / SERVO_NS) + 2
    u = np.zeros((n, 3))
    u[:, 0] = 100.0 / 60.0 * 1e-3 * m.p_axis[0] / m.k_axis[0]
    u[n // 2:, 0] *= 1.7
    u[:, 2] = -0.25
    u[:, 1] = 0.01 * np.sin(np.arange(n) * 0.05)
    inp = ArrayInputs(H, {"servo": u})
    out = CollectOutputs()
    t, t_end, ev = 0, int(seconds * 1e9), list(events)
    while t < t_end:
        t = min(t + step_ns, t_end)
        while ev and ev[0][0] <= t:
            te, e = ev.pop(0)
            m.advance(te, inp, out)
            m.on_event(te, e, out)  # type: ignore[arg-type]
        m.advance(t, inp, out)
    return m, out


def assert_same(a: tuple[Machine, CollectOutputs], b: tuple[Machine, CollectOutputs]) -> None:
    """Every output sample, note and logged array equal to the bit (signed zeros included)."""
    for wire in ("force", "encoder"):
        x, y = a[1].array(wire), b[1].array(wire)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), wire
    assert a[1].notes == b[1].notes
    la, lb = a[0].logs(), b[0].logs()
    assert la.keys() == lb.keys()
    for k in la:
        assert la[k].shape == lb[k].shape and la[k].tobytes() == lb[k].tobytes(), k
    np.testing.assert_array_equal(a[0].saturated, b[0].saturated)


CASES = {
    "default": {},
    "runout, odd chunks": {"tool.runout_um": 14.0, "tool.flute_offset_um": 2.0},
    "three flutes, drop-out": {"tool.flutes": 3, "process.dropout_start_s": 0.1, "process.dropout_duration_s": 0.05},
    "oversample 5, log every 3rd": {"machine.oversample": 5, "machine.log_decimation": 3},
    "no noise, no chip threshold, trend stiffness": {"loadcell.noise_rms_v": 0.0, "process.min_chip_um": 0.0,
                                                      "tool.stiffness_source": "trend"},
    "saturating load cell": {"axis.z.initial_um": -400.0, "tool.runout_um": 20.0},
}


@needs_numba
@pytest.mark.usefixtures("restore_path")
@pytest.mark.parametrize("case", sorted(CASES))
def test_machine_kernel_equals_numpy(case: str) -> None:
    step = SERVO_NS // 3 + 17 if "odd" in case else SERVO_NS
    a = run_machine("numpy", 0.3, step, CASES[case])
    b = run_machine("numba", 0.3, step, CASES[case])
    assert_same(a, b)
    if "saturating" in case:
        assert a[0].saturated.any()  # the case reaches the rail it is meant to test


@needs_numba
@pytest.mark.usefixtures("restore_path")
def test_machine_kernel_spindle_events_and_chunking() -> None:
    """Spindle-speed changes (several tooth passes per chunk at 40,000 rpm), a stop, and a
    chunking the runtime would not choose: the same on both paths and for both chunkings."""
    events = ((40_000_000, Conditions(spindle_rpm=40_000, feed_mm_per_min=100.0, time_us=40_000)),
              (120_000_000, Conditions(spindle_rpm=7_000, feed_mm_per_min=100.0, time_us=120_000)),
              (250_000_000, Control(Command.STOP, Mode.NONE, 1, 250_000)))
    a = run_machine("numpy", 0.3, SERVO_NS, {}, events)
    b = run_machine("numba", 0.3, SERVO_NS, {}, events)
    c = run_machine("numba", 0.3, 2 * SERVO_NS + 999, {}, events)
    assert_same(a, b)
    for wire in ("force", "encoder"):
        assert b[1].array(wire).tobytes() == c[1].array(wire).tobytes()
    assert b[0].logs()["surface_um"].tobytes() == c[0].logs()["surface_um"].tobytes()


@needs_numba
@pytest.mark.usefixtures("restore_path")
def test_rig_logs_identical_on_both_paths() -> None:
    """The whole one-process rig: every node's logs hash is the same on both paths."""
    from bridge.analysis.hashing import logs_hash
    from bridge.experiments.registry import experiment_rig
    from bridge.rig.orchestrate import run_rig
    from bridge.transports.busmap import Transport

    hashes = []
    for path in ("numpy", "numba"):
        kernels.select(path)
        out = run_rig(experiment_rig("linear-groove", compensation="deflection", duration_s=0.4), Transport.DIRECT)
        hashes.append(logs_hash(out.logs))
    assert hashes[0] == hashes[1]


def run_daq(path: str, params: dict[str, float | int | str], cuts: list[int], amplitude_v: float
            ) -> tuple[Daq, CollectOutputs]:
    """0.2 s of a noisy two-flute force on the DAQ, the mode switched and the peak reset by
    events, time advanced to the given instants."""
    kernels.select(path)
    daq = Daq(Params(Daq.PARAMS, params), H)
    assert daq.use_kernel == (path == "numba")
    rng = np.random.default_rng(3)
    t = np.arange(2100) / 10_000.0
    fz = amplitude_v * np.abs(np.sin(2 * np.pi * 166.7 * t)) ** 3 + 0.01 * rng.standard_normal(t.size)
    volts = np.stack([0.1 * rng.standard_normal(t.size), -0.0 * t, fz], axis=1)
    inp = ArrayInputs(H, {"force": np.clip(volts, -10.0, 10.0) + 1e-3 * (volts > 10.0)})
    out = CollectOutputs()
    events = [(0, Control(Command.START, Mode.DEFLECTION, 0, 0)),
              (61_234_567, Control(Command.RESET_PEAK, Mode.DEFLECTION, 1, 61_234)),
              (90_000_000, Control(Command.SET_MODE, Mode.DEPTH, 2, 90_000)),
              (150_000_000, Control(Command.SET_MODE, Mode.NONE, 3, 150_000))]
    for t_ns in cuts:
        while events and events[0][0] <= t_ns:
            te, e = events.pop(0)
            daq.advance(te, inp, out)
            daq.on_event(te, e, out)
        daq.advance(t_ns, inp, out)
    return daq, out


DAQ_CASES = {
    "default": ({}, 3.0),
    "saturating in and out": ({"daq.out_volts_per_um": 0.5}, 12.0),
    "no filter, no delay, no reset timer": ({"daq.filter_enabled": False, "daq.output_delay_samples": 0,
                                              "daq.capture.old_reset_period_s": 0.0}, 3.0),
    "delay 3, reset every 7 ms, log every 3rd": ({"daq.output_delay_samples": 3, "daq.log_every": 3,
                                                  "daq.capture.old_reset_period_s": 0.007}, 3.0),
}


@needs_numba
@pytest.mark.usefixtures("restore_path")
@pytest.mark.parametrize("case", sorted(DAQ_CASES))
def test_daq_kernel_equals_numpy(case: str) -> None:
    params, amplitude = DAQ_CASES[case]
    rng = np.random.default_rng(7)
    servo = [*range(SERVO_NS + 100_000, 200_000_000, SERVO_NS), 200_000_000]
    odd = sorted({*rng.integers(1, 200_000_000, 150).tolist(), 200_000_000})
    a = run_daq("numpy", params, servo, amplitude)
    b = run_daq("numba", params, servo, amplitude)
    c = run_daq("numba", params, odd, amplitude)
    assert a[1].notes == b[1].notes
    assert sorted(a[1].notes) == sorted(c[1].notes)  # the same notes at the same instants, whatever the blocks
    for x, y in ((a, b), (a, c)):
        assert x[1].array("daq_out").tobytes() == y[1].array("daq_out").tobytes()
        lx, ly = x[0].logs(), y[0].logs()
        for k in lx:
            assert lx[k].shape == ly[k].shape and lx[k].tobytes() == ly[k].tobytes(), k
    if "saturating" in case:
        assert a[0].input_saturated_samples > 0 and a[0].output_saturated_samples > 0


def test_bad_backend_name_is_one_line_and_falls_back() -> None:
    r = subprocess.run([sys.executable, "-c", "from firmware_sim import kernels; print(kernels.compiled())"],
                       capture_output=True, text=True, env={"HILBRIDGE_KERNELS": "fast", "PATH": ""}, check=True)
    assert r.stderr.count("\n") == 1 and "HILBRIDGE_KERNELS='fast'" in r.stderr
    r = subprocess.run([sys.executable, "-c", "from firmware_sim import kernels; print(kernels.compiled())"],
                       capture_output=True, text=True, env={"HILBRIDGE_KERNELS": "numpy", "PATH": ""}, check=True)
    assert r.stdout.strip() == "False" and r.stderr == ""


def test_select_rejects_unknown_path() -> None:
    with pytest.raises(ValueError, match="not 'numba' or 'numpy'"):
        kernels.select("fortran")


def test_an_interrupt_during_a_kernel_call_is_an_interrupt() -> None:
    """A signal's KeyboardInterrupt that numba's dispatcher wraps in a SystemError (its cause)
    comes out as the KeyboardInterrupt (a recording run then closes its file: exit 130, not
    'unexpected SystemError'); any other SystemError is left as it is."""
    def interrupted() -> None:  # the chain a timer signal gave in a run (numba 0.68)
        try:
            try:
                raise KeyboardInterrupt("signal SIGTERM")
            except KeyboardInterrupt as cause:
                raise SystemError("<function _numba_unpickle> returned a result with an exception set") from cause
        except SystemError as inner:
            raise SystemError("CPUDispatcher(<function machine_chunk>) returned a result with an exception set") \
                from inner

    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        kernels.interruptible(interrupted)()

    def broken() -> None:
        raise SystemError("something else")

    with pytest.raises(SystemError, match="something else"):
        kernels.interruptible(broken)()
    assert kernels.interruptible(lambda a, b: a + b)(2, 3) == 5
