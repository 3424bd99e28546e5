"""The compiled device kernels give bit-identical results to the numpy path (firmware_sim.kernels)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from firmware_sim import kernels
from firmware_sim.base import Params
from firmware_sim.machine import Machine
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.frames import Command, Conditions, Control, Mode
from protocols.wires import thesis_harness

needs_numba = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed (or HILBRIDGE_KERNELS=numpy)")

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
    "no noise, deepest-pass bottom": {"loadcell.noise_rms_v": 0.0, "process.bottom_flute": "deepest"},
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
    from bridge.analysis import logs_hash
    from bridge.experiments import experiment_rig
    from bridge.run import run_rig
    from bridge.transport import Transport

    hashes = []
    for path in ("numpy", "numba"):
        kernels.select(path)
        out = run_rig(experiment_rig("linear-groove", compensation="deflection", duration_s=0.4), Transport.DIRECT)
        hashes.append(logs_hash(out.logs))
    assert hashes[0] == hashes[1]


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
