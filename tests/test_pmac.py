"""The emulated PMAC: clocks, A/D, error-law signs, frames, faults, host-link API."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from scipy import signal

from firmware_sim.base import DeviceState, Inputs
from firmware_sim.cutting import depth_um_from_force
from firmware_sim.motion import (
    DepthProfile,
    Dwell,
    Groove,
    LinearMove,
    ProfileKind,
    Program,
    SpindleOn,
)
from firmware_sim.pmac import (
    LOG_COLUMNS,
    SEVERITY_FATAL,
    SEVERITY_WARNING,
    Pmac,
    PmacError,
    program_duration_s,
)
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.converter import Converter16
from protocols.errors import HarnessError
from protocols.frames import Command, Conditions, Control, Fault, FaultCode, Mode
from protocols.wires import thesis_harness

H = thesis_harness()
P_NS = H.wire("servo").period_ns
A_NS = round(1e9 / 2273)
LSB = Converter16().volts_per_count
NO_FAULT = {"pmac.x.ferr_fatal_um": 1e6, "pmac.y.ferr_fatal_um": 1e6, "pmac.z.ferr_fatal_um": 1e6,
            "pmac.x.ferr_warn_um": 1e6, "pmac.y.ferr_warn_um": 1e6, "pmac.z.ferr_warn_um": 1e6}


def make(program: Program | None = None, **values) -> Pmac:
    pm = Pmac(Pmac.default_params({k.replace("__", "."): v for k, v in values.items()}), H)
    if program is not None:
        pm.load_program(program)
    return pm


def const_inputs(seconds: float, *, force_v=(0.0, 0.0, 0.0), daq_v=0.0, enc_counts=(0, 0, 0)) -> ArrayInputs:
    n_fast = int(seconds * 10_000) + 20
    n_enc = int(seconds * 2_500) + 20
    return ArrayInputs(H, {
        "force": np.tile(force_v, (n_fast, 1)),
        "daq_out": np.full((n_fast, 1), daq_v),
        "encoder": np.tile(enc_counts, (n_enc, 1)),
    })


def run(pm: Pmac, inputs: Inputs, seconds: float, chunk_s: float | None = None) -> CollectOutputs:
    out = CollectOutputs()
    t_end = round(seconds * 1e9)
    if chunk_s is None:
        pm.advance(t_end, inputs, out)
    else:
        t = 0
        while t < t_end:
            t = min(t_end, t + round(chunk_s * 1e9))
            pm.advance(t, inputs, out)
    return out


def groove(depth_um: float, start_depth_um: float | None = None, length_mm: float = 1.0) -> Program:
    prof = DepthProfile(ProfileKind.LINEAR_RAMP, depth_um,
                        start_depth_um=depth_um if start_depth_um is None else start_depth_um)
    return Program("g", (Groove(length_mm, 100.0, prof),))


#: Analog inputs reach the PMAC after the wire latency (daq_out, force: 10 samples a frame,
#: 1 ms): the laws are compared from 2 ms on.
SETTLED_S = 2e-3


def in_groove(pm: Pmac) -> npt.NDArray[np.bool_]:
    lg = pm.logs()
    return (lg["in_groove"] == 1) & (lg["loop_t_s"] >= SETTLED_S)


def z_servo_in_groove(out: CollectOutputs, pm: Pmac) -> npt.NDArray[np.float64]:
    return out.array("servo")[in_groove(pm), 2]


# --- frames and clocks ------------------------------------------------------------------------


def test_start_frames_then_stop_at_program_end() -> None:
    pm = make(Program("p", (SpindleOn(10_000), Dwell(0.01))), pmac__compensation="deflection")
    out = run(pm, const_inputs(0.05), 0.05)
    names = [n for n, _ in out.events]
    assert names == ["conditions", "control", "control"]
    cond, start, stop = (e for _, e in out.events)
    assert cond == Conditions(10_000, 100.0, 0)
    assert isinstance(start, Control) and start.command is Command.START and start.mode is Mode.DEFLECTION
    assert isinstance(stop, Control) and stop.command is Command.STOP
    assert stop.time_us == pytest.approx(10_000, abs=P_NS / 1000)  # the 10 ms dwell, rounded up to a tick
    assert start.sequence == 0 and stop.sequence == 1
    assert pm.state is DeviceState.DONE and pm.finished


@pytest.mark.parametrize(("text", "mode"), [("none", Mode.NONE), ("depth", Mode.DEPTH),
                                            ("deflection", Mode.DEFLECTION), ("pmac-only", Mode.PMAC_ONLY),
                                            ("depth-pmac", Mode.DEPTH_PMAC)])
def test_compensation_param_sets_the_mode_sent(text: str, mode: Mode) -> None:
    pm = make(pmac__compensation=text, pmac__program="sine-groove-2")
    out = run(pm, const_inputs(0.01), 0.01)
    start = next(e for n, e in out.events if n == "control")
    assert isinstance(start, Control) and start.mode is mode
    assert pm.program.name == "sine-groove-2"


def test_one_servo_sample_per_loop_tick_quantised_by_the_dac() -> None:
    pm = make(groove(10.0), **NO_FAULT)
    out = run(pm, const_inputs(0.3, enc_counts=(0, 0, 3_000)), 0.3, chunk_s=0.0007)
    servo = out.array("servo")
    assert servo.shape == (-(-300_000_000 // P_NS), 3)
    counts = servo / LSB
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-9)
    lg = pm.logs()
    np.testing.assert_array_equal(lg["loop_t_s"], np.arange(len(servo)) * P_NS * 1e-9)
    assert set(LOG_COLUMNS) <= set(lg)


def test_adc_converts_at_2273_hz_and_the_loop_reads_the_latest_conversion() -> None:
    seconds = 0.2
    n = int(seconds * 10_000) + 20
    rng = np.random.default_rng(3)
    force = rng.uniform(-9.0, 9.0, (n, 3))  # arbitrary volts, not LSB-aligned
    daq = rng.uniform(-9.0, 9.0, (n, 1))
    inputs = ArrayInputs(H, {"force": force, "daq_out": daq, "encoder": np.zeros((1000, 3))})
    pm = make(Program("d", (Dwell(1.0),)))
    run(pm, inputs, seconds, chunk_s=0.00093)  # chunk edges fall between ticks of both clocks
    lg = pm.logs()
    j = np.arange(-(-round(seconds * 1e9) // A_NS))
    np.testing.assert_array_equal(np.rint(lg["adc_t_s"] * 1e9), j * A_NS)
    # what the pins see at each conversion (ZOH + link latency), quantised by a 16-bit ±10 V ADC
    w = H.wire("force")
    idx = (j * A_NS - w.latency_ns) // w.period_ns
    ok = idx >= 0
    exp_fz = np.where(ok, Converter16().quantize(force[np.maximum(idx, 0), 2]), 0.0)
    exp_daq = np.where(ok, Converter16().quantize(daq[np.maximum(idx, 0), 0]), 0.0)
    np.testing.assert_array_equal(lg["adc_fz_v"], exp_fz)
    np.testing.assert_array_equal(lg["adc_daq_v"], exp_daq)
    # every loop tick uses the conversion at or just before it (A/D first on equal times)
    latest = (np.rint(lg["loop_t_s"] * 1e9).astype(np.int64)) // A_NS
    np.testing.assert_allclose(lg["fz_n"], exp_fz[latest] * 2.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lg["daq_value_um"], exp_daq[latest] * 10.0, rtol=0, atol=1e-12)
    # the loop samples the force at 752 Hz: about one conversion in three is ever used
    assert len(np.unique(latest)) == len(lg["loop_t_s"])
    assert len(lg["adc_t_s"]) / len(lg["loop_t_s"]) == pytest.approx(2273 / 752, rel=0.01)



def test_loop_rate_must_match_the_servo_wire() -> None:
    with pytest.raises(HarnessError, match="pmac_loop_hz=1000"):
        make(pmac__loop_hz=1000.0)


# --- error laws ---------------------------------------------------------------------------------


def test_deflection_compensation_drives_z_deeper() -> None:
    # DAQ says the tool deflects 10 µm (+1 V at 0.1 V/µm); the axes sit at the target (zero-depth groove)
    outs = {}
    for mode in ("none", "deflection"):
        pm = make(groove(0.0), pmac__compensation=mode, pmac__daq_filter_enabled=False)
        outs[mode] = (run(pm, const_inputs(0.2, daq_v=1.0), 0.2), pm)
    zn = z_servo_in_groove(*outs["none"])
    zd = z_servo_in_groove(*outs["deflection"])
    assert np.all(zn == 0.0)
    assert np.all(zd < 0.0)  # negative volts: toward the workpiece (−z)
    lg = outs["deflection"][1].logs()
    comp = lg["compensation_m"][in_groove(outs["deflection"][1])]
    np.testing.assert_allclose(comp, Converter16().quantize(1.0) * 10.0 * 1e-6, rtol=1e-12)
    err = lg["z_error_m"][in_groove(outs["deflection"][1])]
    np.testing.assert_allclose(err, -comp, rtol=1e-12)  # ε = z_d − δ̂ − z with z_d = z = 0


@pytest.mark.parametrize(("daq_v", "sign"), [(3.0, -1.0), (7.0, +1.0)])
def test_depth_mode_drives_toward_the_desired_depth(daq_v: float, sign: float) -> None:
    # desired depth 50 µm; predicted 30 µm -> go deeper (−z); predicted 70 µm -> back away (+z)
    results = []
    for enc_z in (0, -20_000):  # the z encoder (counts, 1 nm) must not enter the depth law
        pm = make(groove(50.0), pmac__compensation="depth", pmac__daq_filter_enabled=False)
        out = run(pm, const_inputs(0.2, daq_v=daq_v, enc_counts=(0, 0, enc_z)), 0.2)
        z = z_servo_in_groove(out, pm)
        assert np.all(np.sign(z) == sign)
        lg = pm.logs()
        err = lg["z_error_m"][in_groove(pm)]
        np.testing.assert_allclose(err, Converter16().quantize(daq_v) * 10e-6 - 50e-6, rtol=1e-12)
        results.append(z)
    np.testing.assert_array_equal(results[0], results[1])


def test_daq_prediction_is_filtered_by_eq7_at_the_loop_rate() -> None:
    # A 1 V step of the DAQ's prediction (10 µm) enters the error law through eq. 7:
    # comp(k) = 10 µm · (1 − α^k) at the loop ticks inside the groove, α = 0.99.
    pm = make(groove(0.0), pmac__compensation="deflection")
    run(pm, const_inputs(0.2, daq_v=1.0), 0.2)
    lg = pm.logs()
    filt = lg["daq_filtered_um"]
    k = np.arange(len(filt))
    # the input pins read zero before the link latency has passed, so tick 0 filters a zero
    ref = Converter16().quantize(1.0) * 10.0 * (1 - 0.99**k)
    np.testing.assert_allclose(filt, ref, rtol=1e-9, atol=1e-12)
    comp = lg["compensation_m"][in_groove(pm)]
    np.testing.assert_allclose(comp, filt[in_groove(pm)] * 1e-6, rtol=1e-12)


def test_depth_mode_start_transient_backs_away() -> None:
    # §5.2.2: at zero desired depth a measured force gives a predicted depth > 0: the loop retracts
    pm = make(groove(80.0, 0.0, length_mm=20.0), pmac__compensation="depth")
    out = run(pm, const_inputs(0.1, daq_v=0.2), 0.1)  # predicted 2 µm at the start
    assert np.all(z_servo_in_groove(out, pm)[:20] > 0.0)


def test_pmac_only_predicts_from_the_filtered_force_and_applies_on_request() -> None:
    fz_v = 1.5  # 3 N at 2 N/V
    prog = groove(0.0)
    results = {}
    cases: dict[str, dict[str, object]] = {
        "none": {"pmac__compensation": "none"},
        "predict": {"pmac__compensation": "pmac-only", "pmac__multiplication_factor": 2.9},
        "apply": {"pmac__compensation": "pmac-only", "pmac__multiplication_factor": 2.9, "pmac__pmac_only_apply": True},
    }
    for key, values in cases.items():
        pm = make(prog, **values)
        out = run(pm, const_inputs(0.2, force_v=(0.0, 0.0, fz_v)), 0.2)
        results[key] = (z_servo_in_groove(out, pm), pm.logs())
    np.testing.assert_array_equal(results["predict"][0], results["none"][0])  # prediction only
    assert np.all(results["apply"][0] < 0.0)
    lg = results["predict"][1]
    f = lg["fz_n"]
    assert f[0] == 0.0 and f[-1] == pytest.approx(Converter16().quantize(fz_v) * 2.0)
    filt = signal.lfilter([0.01], [1.0, -0.99], f)  # eq. 7, α = 0.99
    np.testing.assert_allclose(lg["fz_filtered_n"], filt, rtol=1e-12, atol=1e-15)
    phi = np.radians(25.0)
    k_n = 1.0 / (np.cos(phi) ** 2 / 1_421_000 + np.sin(phi) ** 2 / 98_930)
    assert k_n == pytest.approx(419_565, abs=1)  # Table 1
    np.testing.assert_allclose(lg["pmac_deflection_m"], 2.9 * filt / k_n, rtol=1e-12)


def test_depth_pmac_predicts_depth_from_its_own_filtered_force() -> None:
    # §5.2.1: no DAQ; x̂ = Fig. 2 depth of 2.90 × the eq.-7 filtered F_z, ε = x̂ − d_d
    fz_v = 1.0  # 2 N at 2 N/V
    results = {}
    for daq_v in (0.0, 5.0):  # the DAQ's analog out must not enter this law
        pm = make(groove(50.0), pmac__compensation="depth-pmac")
        out = run(pm, const_inputs(0.3, force_v=(0.0, 0.0, fz_v), daq_v=daq_v), 0.3)
        lg = pm.logs()
        f_hat = 2.90 * lg["fz_filtered_n"]
        np.testing.assert_allclose(lg["pmac_depth_m"], depth_um_from_force(f_hat) * 1e-6, rtol=1e-12, atol=1e-18)
        g = in_groove(pm)
        np.testing.assert_allclose(lg["z_error_m"][g], lg["pmac_depth_m"][g] - lg["depth_desired_m"][g], rtol=1e-12)
        results[daq_v] = z_servo_in_groove(out, pm)
    np.testing.assert_array_equal(results[0.0], results[5.0])
    # the filtered 2 N × 2.90 predicts ~ 29 µm by the end, short of 50 µm: the law drives deeper (−z)
    assert np.all(results[0.0][-50:] < 0.0)


# --- faults ---------------------------------------------------------------------------------------


def test_fatal_following_error_zeroes_outputs_and_sends_a_fault() -> None:
    # z commanded down at 6 m/min while its encoder is stuck: FE grows 0.1 mm per ms
    pm = make(Program("crash", (LinearMove(6000.0, z_mm=-1.0),)))
    out = run(pm, const_inputs(0.05), 0.05)
    faults = [e for n, e in out.events if n == "fault_pmac" and isinstance(e, Fault)]
    assert [f.severity for f in faults] == [SEVERITY_WARNING, SEVERITY_FATAL]
    assert all(isinstance(f, Fault) and f.code == FaultCode.FOLLOWING_ERROR and f.detail == 3 for f in faults)
    assert pm.state is DeviceState.FAULT and pm.finished
    aborts = [e for n, e in out.events if isinstance(e, Control) and e.command is Command.ABORT]
    assert len(aborts) == 1
    servo = out.array("servo")
    t_fault = faults[1].time_us * 1000
    after = np.arange(len(servo)) * P_NS >= t_fault
    assert np.any(servo[~after] != 0) and np.all(servo[after] == 0.0)
    assert any("FAULT" in text for _, text in out.notes)
    # the fault is at 500 µm (5 ms); the warning at 100 µm (1 ms)
    assert t_fault == pytest.approx(5e6, abs=P_NS)
    assert faults[0].time_us * 1000 == pytest.approx(1e6, abs=P_NS)


def test_fatal_fault_from_another_node_kills_all_axes() -> None:
    pm = make(groove(10.0), **NO_FAULT)
    inputs = const_inputs(0.2, enc_counts=(0, 0, 5_000))
    out = CollectOutputs()
    pm.advance(50_000_000, inputs, out)
    pm.on_event(50_000_000, Fault(FaultCode.OVERLOAD, 0, SEVERITY_FATAL, 50_000), out)
    pm.advance(100_000_000, inputs, out)
    servo = out.array("servo")
    t = np.arange(len(servo)) * P_NS
    assert np.all(servo[t >= 50_000_000] == 0.0) and np.any(servo[t < 50_000_000] != 0.0)
    assert pm.state is DeviceState.FAULT


# --- host-link API ------------------------------------------------------------------------------


def test_i_variable_map_and_a_gain_change_takes_effect_next_cycle() -> None:
    pm = make(pmac__autostart=False)
    iv = pm.i_variables
    assert (iv[130], iv[133], iv[131]) == (39_000, 190_000, 373)
    assert (iv[230], iv[233], iv[231]) == (45_000, 1_400_000, 15)
    assert (iv[330], iv[333], iv[331], iv[369], iv[311], iv[312]) == (48_000, 200_000, 422, 10, 500, 100)
    assert len(iv) == 18 and 369 in iv
    inputs = const_inputs(0.1)
    out = CollectOutputs()
    pm.advance(P_NS, inputs, out)  # tick 0: hold at the encoder (0)
    pm.jog("z", increment_m=10e-6)  # a 10 µm step of the z setpoint
    pm.advance(2 * P_NS, inputs, out)
    T = P_NS * 1e-9
    e = 10e-6
    assert out.array("servo")[1, 2] == pytest.approx(round((48_000 * e + 200_000 * e * T + 422 * e / T) / LSB) * LSB)
    iv[330] = 0.0
    iv[331] = 0.0
    pm.advance(3 * P_NS, inputs, out)
    assert out.array("servo")[2, 2] == pytest.approx(round(200_000 * 2 * e * T / LSB) * LSB)
    with pytest.raises(PmacError, match="I340 is not an emulated I-variable"):
        iv[340] = 1.0
    with pytest.raises(PmacError, match="out of range"):
        iv[369] = 20.0


def test_kill_opens_the_loop_and_enable_holds_the_current_position() -> None:
    pm = make(pmac__autostart=False)
    inputs = const_inputs(0.1, enc_counts=(0, 0, 0))
    out = CollectOutputs()
    pm.advance(P_NS, inputs, out)
    pm.jog("z", position_m=50e-6)
    pm.kill("z")
    pm.advance(10 * P_NS, inputs, out)
    assert np.all(out.array("servo")[1:, 2] == 0.0)
    with pytest.raises(PmacError, match="killed"):
        pm.jog("z", increment_m=1e-6)
    pm.enable("z")
    pm.advance(20 * P_NS, inputs, out)
    assert np.all(out.array("servo")[10:, 2] == 0.0)  # holds where it is: no error
    assert pm.desired_m("z") == 0.0


def test_jog_step_closes_the_loop_on_a_plant() -> None:
    # velocity amplifier, 1 mm/s per volt: the z loop settles on a 100 µm jog step (Fig. 11 style)
    class Plant(Inputs):
        def __init__(self) -> None:
            self.z_m = 0.0

        def sample(self, wire, t_ns):
            n = np.asarray(t_ns).size
            if wire == "encoder":
                return np.tile([0.0, 0.0, np.rint(self.z_m / 1e-9)], (n, 1))
            return np.zeros((n, 3 if wire == "force" else 1))

    pm = make(pmac__autostart=False)
    plant = Plant()
    out = CollectOutputs()
    for k in range(1500):  # 2 s
        if k == 1:
            pm.jog("z", increment_m=-100e-6)
        pm.advance((k + 1) * P_NS, plant, out)
        plant.z_m += 1e-3 * out.samples["servo"][-1][0, 2] * P_NS * 1e-9
    assert pm.position_m("z") == pytest.approx(-100e-6, abs=0.5e-6)
    assert abs(pm.following_error_m("z")) < 0.5e-6
    assert abs(pm.velocity_m_per_s("z")) < 1e-5
    with pytest.raises(PmacError, match="exactly one"):
        pm.jog("z")


def test_jog_is_refused_while_a_program_runs() -> None:
    pm = make(groove(10.0), **NO_FAULT)
    run(pm, const_inputs(0.01), 0.01)
    with pytest.raises(PmacError, match="while program"):
        pm.jog("x", increment_m=1e-3)
    with pytest.raises(PmacError, match="unknown axis"):
        pm.position_m("w")


def test_loaded_program_survives_reset_and_runs_on_request() -> None:
    prog = Program.from_json(Program("j", (Dwell(0.005),), 9).to_json())
    pm = make(prog, pmac__autostart=False)
    pm.reset()
    assert pm.program == prog
    inputs = const_inputs(0.05)
    out = CollectOutputs()
    pm.advance(10 * P_NS, inputs, out)
    assert pm.state is DeviceState.READY and not out.events
    pm.run_program()
    pm.advance(40 * P_NS, inputs, out)
    assert [e.command for _, e in out.events if isinstance(e, Control)] == [Command.START, Command.STOP]
    assert pm.state is DeviceState.DONE


def test_stop_after_ends_the_program_early_and_duration_helper() -> None:
    pm = make(pmac__stop_after_s=0.05)
    out = run(pm, const_inputs(0.1), 0.1)
    stops = [e for _, e in out.events if isinstance(e, Control) and e.command is Command.STOP]
    assert len(stops) == 1 and stops[0].time_us == pytest.approx(50_000, abs=P_NS / 1000)
    assert pm.state is DeviceState.DONE
    # linear groove from the origin: 0.1 s lead-in + 12 s groove + 180 µm retract at 100 mm/min
    assert program_duration_s({}) == pytest.approx(0.1 + 12.0 + 180e-6 / (0.1 / 60))
    assert program_duration_s({"pmac.stop_after_s": 3.0}) == 3.0
    assert program_duration_s({"pmac.program": "sine-groove-2", "pmac.feed_mm_per_min": 200.0}) == pytest.approx(
        0.1 + 6.0 + 100e-6 / (0.2 / 60))
