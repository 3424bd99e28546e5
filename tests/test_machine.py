"""The machine device: cutting, load cell, encoders, events, determinism (bus-free)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import signal

from firmware_sim.base import DeviceState, ParamError, Params
from firmware_sim.cutting import (
    chip_share,
    compliance_matrix_m_per_n,
    force_n_from_depth,
    second_tool_runout,
)
from firmware_sim.machine import Machine
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.frames import Command, Conditions, Control, Mode
from protocols.wires import thesis_harness

H = thesis_harness()
SERVO_NS = H.wire("servo").period_ns
FEED_M_PER_S = 100.0 / 60.0 * 1e-3  # Fig. 2: 100 mm/min


def make(**over: float | int | str) -> Machine:
    return Machine(Params(Machine.PARAMS, {k.replace("__", "."): v for k, v in over.items()}), H)


def cut_servo(m: Machine, seconds: float, z_volts: float) -> np.ndarray:
    """Constant servo volts: x at ~100 mm/min (steady state K·V/p = v), z pushed down."""
    n = int(seconds * 1e9 / SERVO_NS) + 2
    u = np.zeros((n, 3))
    u[:, 0] = FEED_M_PER_S * m.p_axis[0] / m.k_axis[0]
    u[:, 2] = z_volts
    return u


@dataclass
class Run:
    machine: Machine
    out: CollectOutputs
    logs: dict[str, np.ndarray]


def run(m: Machine, seconds: float, z_volts: float = -0.25, step_ns: int = SERVO_NS,
        events: tuple[tuple[int, object], ...] = ()) -> Run:
    inp = ArrayInputs(H, {"servo": cut_servo(m, seconds, z_volts)})
    out = CollectOutputs()
    t_end = int(seconds * 1e9)
    t = 0
    ev = list(events)
    while t < t_end:
        t = min(t + step_ns, t_end)
        while ev and ev[0][0] <= t:
            te, e = ev.pop(0)
            m.advance(te, inp, out)
            m.on_event(te, e, out)  # type: ignore[arg-type]
        m.advance(t, inp, out)
    return Run(m, out, m.logs())


@pytest.fixture(scope="module")
def steady() -> Run:
    """1.6 s of slotting, no runout (equal flutes): z settles where the force holds it."""
    return run(make(tool__runout_um=0.0), 1.6)


def test_output_counts_and_rates(steady: Run) -> None:
    f, e = steady.out.array("force"), steady.out.array("encoder")
    assert f.shape == (16_000, 3)  # every 100 µs sample with t < 1.6 s
    assert e.shape == (4_000, 3)  # every 400 µs sample
    np.testing.assert_array_equal(e, np.rint(e))  # integer counts
    # counts are the slide position at the sample instants in nm (units_per_count 0.001 µm)
    np.testing.assert_allclose(e * 0.001, steady.logs["slide_um"], atol=0.0005 + 1e-9)


def test_force_follows_fig2_for_the_depth_reached(steady: Run) -> None:
    lg = steady.logs
    t = lg["process_t_s"]
    late = t > 1.2
    # feed per tooth actually cut (the x slide also feels the cutting force)
    x = lg["slide_um"][:, 0]
    ts = lg["slide_t_s"]
    v_um_s = np.polyfit(ts[ts > 1.2], x[ts > 1.2], 1)[0]
    h = v_um_s / (2 * 10_000 / 60)
    # depth reached, read from the surface map the tool left (an independent path)
    xs = lg["surface_x_mm"] * 1000
    span = (xs > x[ts > 1.2][0]) & (xs < x[-1] - 100)
    depth = float(np.mean(lg["surface_before_um"][span] - lg["surface_um"][span]))
    assert 10 < depth < 100
    # peak force per tooth pass from the sampled waveform
    fz = lg["force_true_n"][late, 2]
    per_tooth = round(40_000 / 333.33)
    n = fz.size // per_tooth * per_tooth
    peaks = fz[:n].reshape(-1, per_tooth).max(axis=1)
    w = float(chip_share(depth, 5.0))
    expected = (w * h / 5.0 + 1 - w) * float(force_n_from_depth(depth))
    # 2 %: the waveform sampled at 40 kHz (1.5° of rotation) misses the exact peak by < 1 %
    # and the depth map is averaged over ~0.5 mm of a slowly settling groove
    assert np.median(peaks) == pytest.approx(expected, rel=0.02)
    # the load cell reads the same mean force (DC gain 1; 0.5 V/N from the harness)
    volts = steady.out.array("force")[-4000:, 2]
    assert volts.mean() / 0.5 == pytest.approx(lg["force_true_n"][t > 1.2, 2].mean(), rel=0.02)


def _bottom_deflection_um(m: Machine, force_n: np.ndarray, depth_um: np.ndarray) -> np.ndarray:
    """z deflection of the tip at the bottom pass, from the tool's compliance matrix and the
    bottom-pass force vector of the waveform (an independent path to the machine's table)."""
    c = compliance_matrix_m_per_n(1_421_000.0, 98_930.0, 25.0, 0.0)
    cz = c[2] * (1e6 / 455_120.0) / c[2, 2]  # scaled to the measured normal stiffness
    shape = m.wave.per_depth(m.wave.bottom, depth_um)
    return force_n * (shape @ cz) / shape[:, 2]


def test_groove_bottom_is_tip_at_pass(steady: Run) -> None:
    lg, m = steady.logs, steady.machine
    # each pass's bottom = slide z + the tip's z deflection from the pass's whole force
    # vector (no runout here: no reach), and the feed force lifts the tip beyond F_z/k
    defl = _bottom_deflection_um(m, lg["pass_force_n"], lg["pass_depth_um"])
    np.testing.assert_allclose(lg["pass_deflection_um"], defl, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(lg["pass_bottom_um"], lg["pass_z_um"] + lg["pass_deflection_um"], rtol=1e-12,
                               atol=1e-9)
    late = lg["pass_t_s"] > 1.2
    assert np.all(lg["pass_deflection_um"][late] > 1.2 * lg["pass_force_n"][late] * 1e6 / 455_120)
    # the map is the min envelope of the ball profiles R − √(R² − Δx²) stamped at every pass
    xs = lg["surface_x_mm"] * 1000
    r = 400.0
    for i in np.searchsorted(xs, lg["pass_x_um"][[-300, -200, -100]]):
        dx = xs[i] - lg["pass_x_um"]
        near = np.abs(dx) <= 30.0
        env = np.min(lg["pass_bottom_um"][near] + r - np.sqrt(r * r - dx[near] ** 2))
        assert lg["surface_um"][i] == pytest.approx(min(env, lg["surface_before_um"][i]), abs=1e-9)


def test_every_flute_pass_cuts_the_envelope() -> None:
    # with runout the two flutes leave different bottoms; the groove keeps the deeper
    # reach of every pass, whichever flute carries the larger force
    r = run(make(), 0.8)
    lg = r.logs
    late = lg["pass_t_s"] > 0.6
    f, fl, bottom = lg["pass_force_n"][late], lg["pass_flute"][late], lg["pass_bottom_um"][late]
    assert f[fl == 0].mean() > f[fl == 1].mean()
    low = 1.0 if bottom[fl == 1].mean() < bottom[fl == 0].mean() else 0.0
    xs = lg["surface_x_mm"] * 1000
    rr = 400.0
    for k in np.flatnonzero(fl == low)[-40::10]:
        i = int(np.searchsorted(xs, lg["pass_x_um"][late][k]))
        dx = xs[i] - lg["pass_x_um"]
        near = np.abs(dx) <= 30.0
        env = np.min(lg["pass_bottom_um"][near] + rr - np.sqrt(rr * rr - dx[near] ** 2))
        assert lg["surface_um"][i] == pytest.approx(env, abs=1e-9)


def test_feed_force_coupling_follows_the_lean() -> None:
    # an isotropic tool (k_a = k_r) deflects along the force: z deflection = F_z/k exactly;
    # the Table 1 tool leaning along the feed is lifted further by the feed force, leaning
    # against it less (C_xz·F_x changes sign with the lean)
    iso = run(make(tool__runout_um=0.0, tool__radial_stiffness_n_per_m=1_421_000.0), 0.5)
    ok = iso.logs["pass_force_n"] > 0.1
    np.testing.assert_allclose(iso.logs["pass_deflection_um"][ok] / iso.logs["pass_force_n"][ok], 1e6 / 455_120,
                               rtol=1e-12)
    fwd = make(tool__runout_um=0.0)
    back = make(tool__runout_um=0.0, tool__tilt_azimuth_deg=180.0)
    d = np.array([20.0, 50.0])
    kz = 1e6 / 455_120
    assert np.all(np.interp(d, fwd._comp_depth, fwd.bottom_compliance_um_per_n) > 1.2 * kz)
    assert np.all(np.interp(d, back._comp_depth, back.bottom_compliance_um_per_n) < 0.9 * kz)


def test_fz_spectrum_peaks_at_tooth_pass(steady: Run) -> None:
    f = steady.out.array("force")[-8000:, 2]
    spec = np.abs(np.fft.rfft(f - f.mean()))
    freq = np.fft.rfftfreq(f.size, 1e-4)
    assert freq[np.argmax(spec)] == pytest.approx(2 * 10_000 / 60, abs=1.0)  # 333 Hz, 1.25 Hz bins


def _peak_hz(r: Run, n: int = 4000) -> float:
    f = r.out.array("force")[-n:, 2]
    spec = np.abs(np.fft.rfft(f - f.mean()))
    return float(np.fft.rfftfreq(f.size, 1e-4)[np.argmax(spec)])


def test_tooth_pass_doubles_with_spindle_speed() -> None:
    fast = run(make(tool__runout_um=0.0, spindle__speed_rpm=20_000.0), 0.8, z_volts=-0.4)
    assert _peak_hz(fast) == pytest.approx(4 * 20_000 / 120, abs=2.5)  # 667 Hz
    # the same via a conditions frame at 0.4 s
    ev = ((400_000_000, Conditions(20_000, 100.0, 400_000)),)
    switched = run(make(tool__runout_um=0.0), 0.8, z_volts=-0.4, events=ev)
    assert _peak_hz(switched) == pytest.approx(666.67, abs=2.5)
    assert switched.machine.tooth_pass_hz == pytest.approx(2 * 20_000 / 60, rel=1e-12)


def test_runout_gives_unequal_flutes() -> None:
    r = run(make(), 0.8)
    f = r.logs["pass_force_n"][-100:]
    fl = r.logs["pass_flute"][-100:]
    assert f[fl == 0].mean() > 1.2 * f[fl == 1].mean()  # Fig. 12: two unequal peaks
    # and the spectrum of F_z gains a line at the spindle frequency (167 Hz)
    fz = r.out.array("force")[-4000:, 2]
    spec = np.abs(np.fft.rfft(fz - fz.mean()))
    freq = np.fft.rfftfreq(fz.size, 1e-4)
    line = spec[np.argmin(np.abs(freq - 166.67))]
    assert line > 0.2 * spec.max()


def test_halving_tool_stiffness_doubles_deflection() -> None:
    a = run(make(tool__stiffness_source="custom", tool__true_stiffness_n_per_m=450_000.0), 0.3)
    b = run(make(tool__stiffness_source="custom", tool__true_stiffness_n_per_m=225_000.0), 0.3)
    # the whole compliance scales: twice the deflection per newton at every depth
    np.testing.assert_allclose(b.machine.bottom_compliance_um_per_n, 2 * a.machine.bottom_compliance_um_per_n,
                               rtol=1e-12)
    ok_a, ok_b = a.logs["pass_force_n"] > 0.1, b.logs["pass_force_n"] > 0.1
    assert ok_a.any() and ok_b.any()
    ca = a.logs["pass_deflection_um"][ok_a] / a.logs["pass_force_n"][ok_a]
    cb = b.logs["pass_deflection_um"][ok_b] / b.logs["pass_force_n"][ok_b]
    assert ca.min() > 1e6 / 450_000 and cb.min() > 2e6 / 450_000  # the feed force adds to F_z/k
    # a softer tool cuts less deep for the same slide motion
    assert b.logs["pass_depth_um"][-1] < a.logs["pass_depth_um"][-1]


def test_stiffness_keys_act_or_are_refused() -> None:
    # k_a and k_r set the direction dependence in every stiffness mode ...
    for source in ("measured", "trend", "model"):
        a = make(tool__stiffness_source=source)
        b = make(tool__stiffness_source=source, tool__radial_stiffness_n_per_m=2 * 98_930.0)
        assert not np.allclose(a.bottom_compliance_um_per_n, b.bottom_compliance_um_per_n), source
    # ... and the normal stiffness only where the source is the model
    assert make(tool__stiffness_source="model", tool__axial_stiffness_n_per_m=2e6).tool_stiffness_n_per_m != \
        make(tool__stiffness_source="model").tool_stiffness_n_per_m
    assert make(tool__axial_stiffness_n_per_m=2e6).tool_stiffness_n_per_m == 455_120.0
    # a custom stiffness without the custom source would do nothing: refused, with the fix
    with pytest.raises(ParamError, match=r"tool\.true_stiffness_n_per_m.*tool\.stiffness_source=custom"):
        make(tool__true_stiffness_n_per_m=300_000.0)


def test_loadcell_step_matches_lsim() -> None:
    m = make()
    dt = m.tick_ns * 1e-9
    for (b, a), fn in zip(m.loadcell_filters, (2500.0, 3000.0), strict=True):
        n = 200
        y = signal.lfilter(b, a, np.ones(n))
        wn, zeta, tau = 2 * np.pi * fn, 0.05, 1000.0
        sys = signal.lti(np.polymul([wn * wn], [tau, 0.0]), np.polymul([1, 2 * zeta * wn, wn * wn], [tau, 1.0]))
        t = np.arange(n) * dt
        _, y_ref, _ = signal.lsim(sys, np.ones(n), t)
        # ZOH discretization is exact at the sample instants for a step: rounding only
        np.testing.assert_allclose(y, y_ref, rtol=1e-7, atol=1e-9)
        assert y.max() > 1.1  # lightly damped: overshoot, ringing (Fig. 12's negative dips)



def test_force_dropout_window() -> None:
    r = run(make(process__dropout_start_s=0.3, process__dropout_duration_s=0.1, loadcell__drift_n_per_s=0.0), 0.5)
    f = r.out.array("force")[:, 2]
    t = np.arange(f.size) * 1e-4
    gone = (t >= 0.3) & (t < 0.4)
    assert abs(f[gone].mean()) < 1e-3 and f[gone].std() == pytest.approx(0.002, rel=0.2)  # noise only
    assert f[(t > 0.4) & (t < 0.5)].mean() > 0.3  # the signal returns
    assert r.logs["force_true_n"][(r.logs["process_t_s"] >= 0.3) & (r.logs["process_t_s"] < 0.4), 2].mean() > 0.5


def test_no_contact_no_force() -> None:
    r = run(make(axis__z__initial_um=20.0, loadcell__noise_rms_v=0.0, loadcell__drift_n_per_s=0.0), 0.1,
            z_volts=0.0)
    assert np.all(r.logs["force_true_n"] == 0.0)
    assert np.all(r.out.array("force") == 0.0)
    np.testing.assert_array_equal(r.logs["surface_um"], r.logs["surface_before_um"])


def test_stop_event_finishes() -> None:
    m = make()
    out = CollectOutputs()
    inp = ArrayInputs(H, {"servo": np.zeros((10, 3))})
    m.advance(SERVO_NS, inp, out)
    assert m.state is DeviceState.RUNNING and not m.finished
    m.on_event(SERVO_NS, Control(Command.STOP, Mode.NONE, 1, 1329), out)
    assert m.finished


def test_harness_mismatch_is_reported() -> None:
    with pytest.raises(ParamError, match=r"machine\.sample_hz"):
        Machine(Params(Machine.PARAMS, {"machine.sample_hz": 20_000.0}), H)
    with pytest.raises(ParamError, match="oversample"):
        Machine(Params(Machine.PARAMS, {"machine.oversample": 3}), H)


def test_params_are_documented() -> None:
    for p in Machine.PARAMS:
        assert p.key == p.key.lower() and "." in p.key
        assert p.doc and p.source, p.key
        assert p.unit or isinstance(p.default, str) or p.key in ("machine.seed", "machine.oversample", "machine.tool_instance",
                                                                  "machine.log_decimation", "tool.flutes",
                                                                  "workpiece.form_components",
                                                                  "process.rake_friction",
                                                                  "process.flank_friction",
                                                                  "loadcell.damping_ratio"), p.key


def test_doubling_spindle_speed_halves_the_chip_and_lowers_the_force() -> None:
    # same feed, twice the tooth passes: h = 2.5 instead of 5 µm; the eq. 1-2 chip share w
    # of the Fig. 2 force scales with h, the flank share does not: F = F_fig2·(w·h/5 + 1 − w)
    ratios = []
    for rpm in (10_000.0, 20_000.0):
        r = run(make(tool__runout_um=0.0, spindle__speed_rpm=rpm), 0.6, z_volts=-0.3)
        m, lg = r.machine, r.logs
        late = lg["pass_t_s"] > 0.4
        d = lg["pass_depth_um"][late]
        g_b = m.wave.per_depth(m.wave.bottom[:, 2], d)
        ratios.append(np.median(lg["pass_force_n"][late] / (g_b * force_n_from_depth(d))))
    v = FEED_M_PER_S * 1e6
    for ratio, rpm in zip(ratios, (10_000.0, 20_000.0), strict=True):
        h = v / (2 * rpm / 60)
        w = float(chip_share(40.0, 5.0))
        assert ratio == pytest.approx(w * h / 5.0 + 1 - w, rel=0.03)  # x speed ±3 % under the cutting force
    assert ratios[1] < 0.85 * ratios[0]


def test_second_tool_has_its_own_runout_and_stiffness() -> None:
    one, two = make(), make(machine__tool_instance=2, machine__seed=3)
    tir, phase = second_tool_runout(3)
    assert 8.0 <= tir <= 10.0 and (two.runout_um, two.runout_phase_deg) == (tir, phase)
    assert (one.runout_um, one.runout_phase_deg) == (9.0, 70.0)
    # Fig. 6's trend line is the mean of the two tools' normal stiffness
    assert (one.tool_stiffness_n_per_m + two.tool_stiffness_n_per_m) / 2 == pytest.approx(485_800.0, rel=1e-12)
    assert not np.allclose(one.reach_um, two.reach_um)
    # the second tool's runout is seeded: setting tool 1's runout would do nothing
    with pytest.raises(ParamError, match=r"tool\.runout_phase_deg does nothing with machine\.tool_instance=2"):
        make(machine__tool_instance=2, tool__runout_phase_deg=30.0)
