"""§5.7 large grooves, bus-free: the ArcSweep program, the PMAC's compensation along n(γ), the DAQ's 'yz' mode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.base import Params, ParamValue
from firmware_sim.daq import Daq
from firmware_sim.large_groove_model import normal_compliance_um_per_n
from firmware_sim.motion import (
    LARGE_GROOVE_AXIS_Z_MM,
    ArcSweep,
    MotionEngine,
    Program,
    ProgramError,
    catalogue_program,
)
from firmware_sim.pmac import Pmac
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.converter import Converter16
from protocols.frames import Command, Control, Mode
from protocols.wires import thesis_harness


def test_arc_sweep_keeps_the_ball_centre_on_its_circle_with_the_normal_as_direction() -> None:
    prog = catalogue_program("large-groove-finish")
    eng = MotionEngine(prog, 1_329_787, lambda: 0.0)
    eng.start((0.0, 0.0, 0.0))
    rows = []
    while not eng.ended:
        eng.tick()
        if eng.in_groove:
            rows.append((eng.y_m, eng.z_m, eng.comp_dir_y, eng.comp_dir_z))
    r = np.array(rows)
    cy, cz = r[:, 0], r[:, 1] + 0.4e-3 - LARGE_GROOVE_AXIS_Z_MM * 1e-3  # ball centre about the groove axis
    assert np.hypot(cy, cz) == pytest.approx(np.full(len(r), 1.2e-3), abs=1e-12)
    # the compensation direction is the unit normal into the material m = (sin γ, −cos γ)
    gamma = np.arctan2(cy, -cz)
    assert r[:, 2] == pytest.approx(np.sin(gamma), abs=1e-9)
    assert r[:, 3] == pytest.approx(-np.cos(gamma), abs=1e-9)
    assert math.degrees(gamma.min()) == pytest.approx(-62.0, abs=0.1)
    assert math.degrees(gamma.max()) == pytest.approx(62.0, abs=0.1)  # within one loop tick (0.064°)
    # 1.2 mm × 124° at 100 mm/min
    sweep = next(s for s in prog.steps if isinstance(s, ArcSweep))
    assert sweep.duration_s == pytest.approx(1.2 * math.radians(124.0) / (100.0 / 60.0), rel=1e-12)
    assert len(r) * 1.329787e-3 == pytest.approx(sweep.duration_s, abs=2e-3)


def test_arc_sweep_round_trips_and_refuses_bad_fields() -> None:
    prog = catalogue_program("large-groove-finish")
    assert Program.from_json(prog.to_json()) == prog
    with pytest.raises(ProgramError, match="path_radius_mm"):
        ArcSweep(0.0, 0.4, -10.0, 10.0, 100.0)
    with pytest.raises(ProgramError, match="differ"):
        ArcSweep(1.2, 0.4, 10.0, 10.0, 100.0)


def test_pmac_applies_the_compensation_along_the_commanded_normal() -> None:
    h = thesis_harness()
    vals: dict[str, ParamValue] = {"pmac.program": "large-groove-finish", "pmac.compensation": "deflection"}
    vals.update({f"pmac.{a}.ferr_{k}_um": 1e6 for a in "xyz" for k in ("warn", "fatal")})  # encoders held at 0
    pmac = Pmac(Pmac.default_params(vals), h)
    t_s = 1.2
    conv = Converter16()
    daq_v = conv.quantize(np.full((round(t_s * 10_000), 1), 2.0))  # 20 µm predicted deflection
    inputs = ArrayInputs(h, {"force": np.zeros((round(t_s * 10_000), 3)), "daq_out": daq_v,
                             "encoder": np.zeros((round(t_s * 2500), 3))})
    pmac.advance(round(t_s * 1e9), inputs, CollectOutputs())
    lg = pmac.logs()
    sel = lg["in_groove"] > 0
    assert sel.sum() > 300
    comp = lg["compensation_m"][sel]
    assert comp.max() > 10e-6  # the eq. 7 filter is rising toward 20 µm
    cy = lg["y_desired_m"][sel]
    cz = lg["z_desired_m"][sel] + 0.4e-3 - LARGE_GROOVE_AXIS_Z_MM * 1e-3
    gamma = np.arctan2(cy, -cz)
    # e = desired − encoder + δ̂·m(γ): y gets +δ̂ sin γ, z gets −δ̂ cos γ (eq. 6 along the normal)
    assert lg["y_error_m"][sel] - lg["y_ferr_m"][sel] == pytest.approx(comp * np.sin(gamma), abs=1e-15)
    assert lg["z_error_m"][sel] - lg["z_ferr_m"][sel] == pytest.approx(-comp * np.cos(gamma), abs=1e-15)


@pytest.mark.parametrize("gamma_deg", [0.0, 30.0, -45.0])
def test_daq_yz_mode_predicts_the_deflection_along_the_measured_normal(gamma_deg: float) -> None:
    h = thesis_harness()
    vals = {"daq.normal_channel": "yz", "daq.capture": "improved"}
    daq = Daq(Params(Daq.PARAMS, vals), h)
    out = CollectOutputs()
    daq.on_event(0, Control(Command.START, Mode.DEFLECTION, 0, 0), out)
    n = 3000
    g = math.radians(gamma_deg)
    f_n = 8.0
    force = np.zeros((n, 3))
    force[:, 1], force[:, 2] = -f_n * math.sin(g), f_n * math.cos(g)  # force on the tool along −m(γ)
    w = h.wire("force")
    inputs = ArrayInputs(h, {"force": Converter16().quantize(force / w.units_per_volt)})
    daq.advance(round((n - 20) * 1e5), inputs, out)
    pred = daq.logs()["daq_deflection_um"][-1]
    # reference: F·(cos²θ/k_a + sin²θ/k_r), cos θ = cos 25°·cos γ; the 16-bit A/D and the settled
    # filters leave < 0.1 %
    expected = f_n * float(normal_compliance_um_per_n(1_421_000.0, 98_930.0, 25.0, g))
    assert pred == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize("tool", ["3.0mm", "0.8mm"])
def test_machine_result_does_not_depend_on_how_time_is_sliced(tool: str) -> None:
    from bridge.experiments.registry import experiment_rig

    # start inside the material (rough: 50 µm deep; finish: on the stock at the bottom), servo at 0 V
    z0 = -50.0 if tool == "3.0mm" else -600.0 + 30.0
    rig = experiment_rig("large-groove", tool=tool, values={"axis.z.initial_um": z0}, seed=3)
    n = 600  # 60 ms
    outs = []
    for step_ns in (1_000_000, 370_001):
        m = rig.make_device("machine")
        inputs = ArrayInputs(rig.harness, {"servo": np.zeros((100, 3))})
        out = CollectOutputs()
        t = 0
        while t < n * 100_000:
            t = min(t + step_ns, n * 100_000)
            m.advance(t, inputs, out)
        outs.append((out.array("force"), out.array("encoder"), m.logs()["section_radius_um"]))
    assert outs[0][0].shape == (n, 3)
    assert np.abs(outs[0][0]).max() > 0.05  # it cuts (or rubs): volts on the force wire
    for a, b in zip(outs[0], outs[1], strict=True):
        assert np.array_equal(a, b)  # bit-identical
