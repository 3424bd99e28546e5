"""The Nanoform 600 as a device: slides, spindle, tool, cutting process, load cell.

Interface
---------
inputs   ``servo``   3 ch (x, y, z) servo volts from the PMAC's DAC, held
outputs  ``force``   3 ch (fx, fy, fz) charge-amplifier volts at ``machine.sample_hz``
         ``encoder`` 3 ch slide positions in counts at ``machine.encoder_hz``
events   ``conditions`` (spindle speed), ``control`` (START / STOP / ABORT)
params   :data:`Machine.PARAMS` (units, ranges and sources); docs/machine-model.md

Coordinates (all devices): axis positions are the tool relative to the workpiece;
x along the groove, z the tool axis, z > 0 away from the work; the nominal surface is
z = 0 and the depth of cut is d = surface − tip (µm). Forces are the load cell's
reading: the force on the tool, F_z > 0 when the tool pushes into the work.

Physics (per call of :meth:`Machine.advance`, vectorised over the call)
-----------------------------------------------------------------------
* **Slides** ``ẍ = K·V − p·ẋ + F/m`` per axis, solved exactly (ZOH) from an anchor
  state at each servo change instant (``k·T_servo + latency``): results do not
  depend on how the runtime slices time. ``F`` is the revolution-mean cutting force
  evaluated at the anchor (one servo period of coupling delay).
* **Spindle** angle ϑ(t) = ϑ_a + ω·(t − t_a); a conditions frame changes ω.
* **Cutting** (see :mod:`firmware_sim.cutting`): flute j's normal force at the slot
  bottom is ``F_j = c_j·g_b(d)·F_fig2(d_j)`` with the slot depth
  ``d_j = surface − (z + δ_j) + reach_j`` solved exactly (quadratic);
  ``c_j = w·h_j/h_ref + 1 − w`` from the runout-dependent chip thickness h_j and
  the eq. 1–2 chip share w; the time shape over a revolution is
  :class:`~firmware_sim.cutting.WaveformTable` (tilted-ball engagement geometry).
* **Tool deflection**: the tip's z deflection is row z of the tool's compliance matrix
  (:func:`~firmware_sim.cutting.compliance_matrix_m_per_n` from k_a, k_r, scaled to the
  physical tool's normal stiffness) times the whole force vector: at the bottom pass
  ``δ_j = F_j·c_b(d_j)``, ``c_b = (C_zx·g_x + C_zy·g_y + C_zz·g_z)/g_z`` with g the
  bottom-pass shape — the feed force lifts a tool leaning along the feed.
* **Groove**: at each tooth pass the ball's lower profile at that flute's tip height
  ``z + δ_j − reach_j`` is stamped into the surface map: the surface left is the min
  envelope of every pass.
* **Load cell**: ``ωn²/(s² + 2ζωn·s + ωn²)·τs/(τs + 1)`` per axis (structure and
  charge-amplifier leakage), exact ZOH at ``oversample × sample_hz``; gain from the
  harness ``force`` wire; seeded noise and drift; optional drop-out window.
* **Encoders** quantize the slide positions to the harness's counts.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from firmware_sim import kernels
from firmware_sim.base import (
    ArrayF,
    Device,
    DeviceState,
    Inputs,
    Outputs,
    Param,
    ParamError,
    Params,
    Pin,
    pin_in,
    pin_out,
)
from firmware_sim.cutting import (
    FIG6_TREND_N_PER_M,
    TABLE1_MEASURED_N_PER_M,
    TOOL2_NORMAL_N_PER_M,
    CoupledCut,
    Material,
    ToolGeometry,
    WaveformTable,
    chip_share,
    compliance_matrix_m_per_n,
    flute_radial_offsets_um,
    flute_reach_um,
    normal_stiffness_n_per_m,
    second_tool_runout,
)
from firmware_sim.design_cache import memoised
from firmware_sim.dsp import NormalStream
from firmware_sim.plant import expm1_libm, zoh_terms
from protocols.frames import Command, Conditions, Control, Event
from protocols.wires import Harness, WireKind

Plan = tuple[tuple[int, ...], tuple[int, ...], tuple[float, ...]]
#: A hold interval: (start ns, x m, v m/s, a m/s², servo V, coupling plan, flute chips µm).
Segment = tuple[int, ArrayF, ArrayF, ArrayF, ArrayF, Plan, tuple[float, ...]]

AXES = ("x", "y", "z")
#: Half-width of the ball profile stamped per tooth pass, and how far ahead/behind the
#: tool the surface is read for the depth of cut (must exceed the stamp + one chunk's travel).
STAMP_HALF_WIDTH_UM = 30.0
READ_OFFSET_UM = 40.0
MAX_CHUNK_TRAVEL_UM = 8.0

_ID = "identified by tools/identify_axes.py from Table 2, Table 3 and Fig. 11 (0.1 mm step, 15 % overshoot)"
_IDENTIFIED = {  # python tools/identify_axes.py --json
    "x": (0.0984913, 48.719),
    "y": (2.96311, 928.96),
    "z": (0.0887116, 48.371),
}


def _axis_params() -> tuple[Param, ...]:
    out: list[Param] = []
    for ax in AXES:
        k, p = _IDENTIFIED[ax]
        out += [
            Param(f"axis.{ax}.gain_m_per_s2_per_v", k, "m/s^2/V", 1e-4, 1e4,
                  f"{ax} slide: acceleration per servo volt K = K_a/m", source=_ID),
            Param(f"axis.{ax}.pole_per_s", p, "1/s", 0.0, 1e5,
                  f"{ax} slide: viscous pole p = b/m (hydrostatic damping or amplifier velocity loop)", source=_ID),
            Param(f"axis.{ax}.mass_kg", 100.0, "kg", 0.1, 1e4,
                  f"{ax} slide moving mass: turns the cutting force into acceleration F/m",
                  source="assumed (not in the thesis); sets the servo stiffness K·m·Kp against the cutting force"),
            Param(f"axis.{ax}.initial_um", 0.0, "um", -1e6, 1e6, f"{ax} position at t = 0",
                  source="modelling choice: the tool starts at the touch-off point"),
        ]
    return tuple(out)


class Machine(Device):
    """Nanoform 600 DTM with Westwind spindle, 0.8 mm ball end mill and Kistler load cell."""

    name: ClassVar[str] = "machine"
    PINS: ClassVar[tuple[Pin, ...]] = (
        pin_in("servo", WireKind.ANALOG, 3, "x, y, z amplifier commands (volts)"),
        pin_out("force", WireKind.ANALOG, 3, "load cell F_x, F_y, F_z (charge amplifier volts)"),
        pin_out("encoder", WireKind.ENCODER, 3, "x, y, z slide position (counts)"),
    )
    noise: NormalStream  # load-cell noise and drift: seed_load_cell
    drift_v_per_s: ArrayF
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("machine.seed", 1, "", 0, 2**63 - 1, "seed of all noise (load cell, drift, workpiece form)",
              source="modelling choice"),
        Param("machine.sample_hz", 10_000.0, "Hz", 100.0, 1e6, "load-cell output sample rate (the force wire)",
              source="DAQ rate, Hood 2003 §4.3 (10 kHz); must equal the harness force wire rate"),
        Param("machine.encoder_hz", 2_500.0, "Hz", 10.0, 1e6, "encoder sample rate (the encoder wire)",
              source="modelling choice: > 3 samples per PMAC loop; must equal the harness encoder wire rate"),
        Param("machine.oversample", 4, "", 1, 64, "internal physics ticks per force sample",
              source="modelling choice: 40 kHz resolves the ~1 ms flute pulses and the kHz load-cell resonance"),
        Param("machine.log_decimation", 1, "", 1, 10_000, "log every n-th force sample in logs()",
              source="modelling choice"),
        Param("spindle.speed_rpm", 10_000.0, "rpm", 0.0, 60_000.0, "spindle speed from t = 0 (conditions frames change it)",
              source="Hood 2003 §4.2.1: 10,000 rpm; Westwind turbine max 60,000 rpm"),
        Param("machine.tool_instance", 1, "", 1, 2,
              "which physical tool (repeatability, §5.4): 1 = tool.runout_* and the Table 1 measured stiffness; "
              "2 = the second tool: runout seeded within 8-10 um at a seeded phase (tool.runout_um and "
              "tool.runout_phase_deg are then refused), normal stiffness 516,480 N/m (Fig. 6's trend is the "
              "mean of the two tools) when tool.stiffness_source = measured",
              source="§5.4, Table 1, Fig. 6, §4.3; docs/machine-model.md"),
        Param("tool.diameter_mm", 0.8, "mm", 0.05, 20.0, "ball end mill diameter", source="Hood 2003 §4"),
        Param("tool.flutes", 2, "", 1, 8, "number of flutes", source="Hood 2003 §4"),
        Param("tool.tilt_deg", 25.0, "deg", 0.0, 60.0, "tool tilt from the z axis", source="Hood 2003 §2.3, Fig. 19"),
        Param("tool.tilt_azimuth_deg", 0.0, "deg", -180.0, 180.0,
              "direction the shank leans in the x-y plane (0 = along +x, the feed)",
              source="assumed: the thesis does not say; leaning along the feed keeps the zero-speed tip out of the cut"),
        Param("tool.axial_stiffness_n_per_m", 1_421_000.0, "N/m", 1e3, 1e9,
              "axial tool stiffness k_a; with k_r it sets the direction dependence of the tool's compliance "
              "(the feed force's share of the z deflection) in every stiffness mode, and the normal stiffness "
              "too when tool.stiffness_source = model", source="Table 1"),
        Param("tool.radial_stiffness_n_per_m", 98_930.0, "N/m", 1e3, 1e9,
              "radial tool stiffness k_r; acts as tool.axial_stiffness_n_per_m does (k_r = k_a: an isotropic "
              "tool, whose z deflection is F_z/k)", source="Table 1"),
        Param("tool.stiffness_source", "measured", "", doc=(
              "which normal stiffness the physical tool has (its compliance matrix from k_a, k_r is scaled to "
              "it); model = eq. 4 from tool.axial/radial_stiffness_n_per_m, custom = tool.true_stiffness_n_per_m"),
              choices=("measured", "trend", "model", "custom"),
              source="Table 1 measured at 25 deg (455,120 N/m) is the default physical tool; 'trend' = Fig. 6 "
                     "(485,800 N/m, mean of two tools); 'model' = eq. 4 from k_a, k_r (419,565 N/m, what the "
                     "DAQ's stiffness model assumes); 'custom' = tool.true_stiffness_n_per_m"),
        Param("tool.true_stiffness_n_per_m", 455_120.0, "N/m", 1e3, 1e9,
              "normal stiffness of the physical tool with tool.stiffness_source = custom (refused otherwise)",
              source="Table 1 (measured, 25 deg)"),
        Param("tool.runout_um", 9.0, "um", 0.0, 100.0, "spindle radial runout, total indicator reading",
              source="Hood 2003 §4.3: 8-10 um"),
        Param("tool.runout_phase_deg", 70.0, "deg", -180.0, 180.0,
              "angle between the runout direction and flute 0",
              source="assumed: Fig. 12 shows two unequal peaks, so both flutes cut; below ~52 deg flute 1 stops "
                     "cutting at 5 um/tooth; 70 deg gives chips of 7.8 and 2.2 um"),
        Param("tool.flute_offset_um", 0.0, "um", -20.0, 20.0, "radius of flute 0 minus the others (manufacture)",
              source="Hood 2003 §4.3 (flutes differ); size not given"),
        Param("tool.wear_land_um", 3.0, "um", 0.0, 50.0, "flank wear land VB", source="Fig. 2 conditions"),
        Param("process.hardness_gpa", 5.5, "GPa", 0.1, 20.0, "volumetric work W ~ hardness of S-7 (eq. 1-2)",
              source="Dow et al. 2004 (FACTS §1)"),
        Param("process.youngs_gpa", 210.0, "GPa", 1.0, 1000.0, "Young's modulus E (eq. 1-2)", source="FACTS §1"),
        Param("process.rake_friction", 0.46, "", 0.0, 2.0, "rake-face friction mu (eq. 1-2)", source="FACTS §1"),
        Param("process.flank_friction", 0.2, "", 0.0, 2.0, "flank friction mu_f (eq. 1-2)", source="FACTS §1"),
        Param("process.calibration_rpm", 10_000.0, "rpm", 1.0, 60_000.0, "spindle speed of the Fig. 2 calibration",
              source="Fig. 2 conditions"),
        Param("process.calibration_feed_mm_per_min", 100.0, "mm/min", 0.01, 10_000.0,
              "feed rate of the Fig. 2 calibration (sets the reference feed per tooth)", source="Fig. 2 conditions"),
        Param("process.min_chip_um", 1.0, "um", 0.0, 50.0,
              "minimum chip thickness: a flute with a thinner chip ploughs (no material removed)",
              source="modelling choice: h_min ~ 0.3 x cutting-edge radius for steel (Weule et al., CIRP Annals "
                     "2001; Son et al. 2005), edge radius ~3 um assumed for the worn tool (3 um wear land, Fig. 2)"),
        Param("process.dropout_start_s", 0.0, "s", 0.0, 1e6, "start of a load-cell signal drop-out",
              source="experiment option (Hood 2003 §3.1.2 force drop-out)"),
        Param("process.dropout_duration_s", 0.0, "s", 0.0, 1e6, "length of the drop-out (0 = none)",
              source="experiment option"),
        Param("loadcell.natural_hz_xy", 2_500.0, "Hz", 10.0, 1e5, "x/y resonance of load cell + workpiece",
              source="assumed: Kistler 3-axis dynamometers ~3-5 kHz unloaded, lower with the workpiece"),
        Param("loadcell.natural_hz_z", 3_000.0, "Hz", 10.0, 1e5, "z resonance of load cell + workpiece",
              source="assumed (as above)"),
        Param("loadcell.damping_ratio", 0.05, "", 0.001, 2.0, "structural damping ratio of the load cell",
              source="assumed: lightly damped piezo structure; gives Fig. 12's small negative excursions"),
        Param("loadcell.time_constant_s", 1000.0, "s", 0.01, 1e7, "charge-amplifier time constant (leakage)",
              source="assumed: Kistler charge amplifier in 'long' mode"),
        Param("loadcell.noise_rms_v", 0.002, "V", 0.0, 1.0, "white noise at the charge-amplifier output",
              source="assumed: mV level (4 mN at 0.5 V/N)"),
        Param("loadcell.drift_n_per_s", 0.004, "N/s", 0.0, 10.0, "rms of the per-axis drift rate (seeded)",
              source="assumed: ~0.03 pC/s charge-amplifier drift at ~7.5 pC/N"),
        Param("workpiece.form_pv_um", 8.0, "um", 0.0, 100.0, "peak-to-valley of the surface form over the groove",
              source="Fig. 40: -5...+3 um over 25 mm"),
        Param("workpiece.form_wavelength_min_mm", 3.0, "mm", 0.01, 1e3, "shortest form wavelength",
              source="assumed from Fig. 40's smooth shape"),
        Param("workpiece.form_wavelength_max_mm", 60.0, "mm", 0.01, 1e4, "longest form wavelength",
              source="assumed from Fig. 40's smooth shape"),
        Param("workpiece.form_components", 4, "", 0, 64, "number of sinusoids in the seeded form",
              source="modelling choice"),
        Param("workpiece.form_x0_mm", 0.0, "mm", -1e3, 1e3, "start of the range the form PV applies to",
              source="Fig. 40 (0..25 mm)"),
        Param("workpiece.form_x1_mm", 25.0, "mm", -1e3, 1e3, "end of the range the form PV applies to",
              source="Fig. 40 (0..25 mm)"),
        Param("workpiece.touch_off_x_mm", 0.0, "mm", -1e3, 1e3, "x where the surface is z = 0 (touch-off point)",
              source="Hood 2003 §5.4.1: touch-off defines the surface"),
        Param("workpiece.z_offset_um", 0.0, "um", -1e4, 1e4,
              "height of the surface at the touch-off point (below 0: the part sits lower than the program "
              "thinks; a few hundred um below = a non-cutting run, §5.6.2 Fig. 50-51)",
              source="experiment option"),
        Param("workpiece.x_min_mm", -3.0, "mm", -1e3, 1e3, "start of the workpiece (surface map)",
              source="modelling choice: groove plus margins"),
        Param("workpiece.x_max_mm", 28.0, "mm", -1e3, 1e3, "end of the workpiece (surface map)",
              source="modelling choice"),
        Param("workpiece.grid_um", 1.0, "um", 0.05, 100.0, "surface map grid along x", source="modelling choice"),
        *_axis_params(),
    )

    # --- set-up ------------------------------------------------------------------------

    def __init__(self, params: Params, harness: Harness) -> None:
        self._configure(params, harness)
        super().__init__(params, harness)

    def _configure(self, params: Params, harness: Harness) -> None:
        """Derived constants from the parameters and the harness (wire rates, gains)."""
        p = params
        fw, ew, sw = harness.wire("force"), harness.wire("encoder"), harness.wire("servo")
        for key, wire in (("machine.sample_hz", fw), ("machine.encoder_hz", ew)):
            if abs(wire.rate_hz - p.f(key)) > 1e-9 * wire.rate_hz:
                raise ParamError(
                    f"{key} = {p.f(key):g} Hz but the harness's {wire.name!r} wire runs at {wire.rate_hz:g} Hz: "
                    "build the harness with the same rate (thesis_harness(machine_sample_hz=..., encoder_hz=...))"
                )
        self.force_period_ns = fw.period_ns
        self.oversample = p.i("machine.oversample")
        if self.force_period_ns % self.oversample:
            raise ParamError(
                f"machine.oversample = {self.oversample} does not divide the force period "
                f"{self.force_period_ns} ns: choose a divisor"
            )
        self.tick_ns = self.force_period_ns // self.oversample
        self.enc_period_ns = ew.period_ns
        self.um_per_count = ew.units_per_count
        self.servo_period_ns, self.servo_latency_ns = sw.period_ns, sw.latency_ns
        self.volts_per_n = 1.0 / fw.units_per_volt
        if p.f("workpiece.x_max_mm") <= p.f("workpiece.x_min_mm"):
            raise ParamError("workpiece.x_max_mm must be > workpiece.x_min_mm")
        self.log_step = self.oversample * p.i("machine.log_decimation")
        # axes
        self.k_axis = np.array([p.f(f"axis.{a}.gain_m_per_s2_per_v") for a in AXES])
        self.p_axis = np.array([p.f(f"axis.{a}.pole_per_s") for a in AXES])
        self.m_axis = np.array([p.f(f"axis.{a}.mass_kg") for a in AXES])
        self.p_positive = bool(np.all(self.p_axis > 0))
        self.p_list = [float(v) for v in self.p_axis]
        self.neg_p = -self.p_axis
        self.inv_p = 1.0 / np.where(self.p_axis > 0, self.p_axis, 1.0)
        # tool
        self.flutes = p.i("tool.flutes")
        self.flute_phase = (2 * np.pi / self.flutes) * np.arange(self.flutes)
        self.radius_um = 500.0 * p.f("tool.diameter_mm")
        tilt = p.f("tool.tilt_deg")
        self.k_model = normal_stiffness_n_per_m(
            p.f("tool.axial_stiffness_n_per_m"), p.f("tool.radial_stiffness_n_per_m"), tilt)
        source = p.s("tool.stiffness_source")
        k_custom = p.f("tool.true_stiffness_n_per_m")
        defaults = Params(self.PARAMS)
        if source != "custom" and k_custom != defaults.f("tool.true_stiffness_n_per_m"):
            raise ParamError(f"tool.true_stiffness_n_per_m = {k_custom:g} N/m does nothing with "
                             f"tool.stiffness_source={source}: add --set tool.stiffness_source=custom")
        tool2 = p.i("machine.tool_instance") == 2
        k_measured = TOOL2_NORMAL_N_PER_M if tool2 else TABLE1_MEASURED_N_PER_M
        self.k_true = {"measured": k_measured, "trend": FIG6_TREND_N_PER_M, "model": self.k_model,
                       "custom": k_custom}[source]
        self.compliance_um_per_n = 1e6 / self.k_true
        # the physical tool's compliance: eq. 3's direction dependence (k_a, k_r) scaled to its
        # normal stiffness k_true; row z gives the tip's z deflection from the whole force
        c_shape = compliance_matrix_m_per_n(p.f("tool.axial_stiffness_n_per_m"), p.f("tool.radial_stiffness_n_per_m"),
                                            tilt, p.f("tool.tilt_azimuth_deg"))
        self.z_compliance_um_per_n: ArrayF = c_shape[2] * (self.compliance_um_per_n / c_shape[2, 2])
        self.min_chip_um = p.f("process.min_chip_um")
        if tool2:
            for key in ("tool.runout_um", "tool.runout_phase_deg"):
                if p.f(key) != defaults.f(key):
                    raise ParamError(f"{key} does nothing with machine.tool_instance=2 (the second tool's runout "
                                     "is seeded): drop it or use machine.tool_instance=1")
            tir, phase = second_tool_runout(p.i("machine.seed"))
        else:
            tir, phase = p.f("tool.runout_um"), p.f("tool.runout_phase_deg")
        self.runout_um, self.runout_phase_deg = tir, phase
        runout = (tir, phase, p.f("tool.flute_offset_um"), tilt)
        self.offsets_um = flute_radial_offsets_um(self.flutes, *runout)
        self.reach_um = flute_reach_um(self.flutes, *runout)
        self._reach_list: list[float] = self.reach_um.tolist()
        self.offsets_list = [float(v) for v in self.offsets_um]
        self.material = Material(p.f("process.hardness_gpa") * 1e9, p.f("process.youngs_gpa") * 1e9,
                                 p.f("process.rake_friction"), p.f("process.flank_friction"))
        self.h_ref_um = (p.f("process.calibration_feed_mm_per_min") * 1000.0 / 60.0) / (
            self.flutes * p.f("process.calibration_rpm") / 60.0)
        self.wave = WaveformTable(
            ToolGeometry(self.radius_um, tilt, p.f("tool.tilt_azimuth_deg"), p.f("tool.wear_land_um")),
            self.material, reference_chip_um=self.h_ref_um)
        self._wave_mean: list[list[float]] = self.wave.mean.tolist()
        self.flute_phase_index = np.arange(self.flutes, dtype=np.float64) * (self.wave.n_angle / self.flutes)
        d_fine = np.linspace(0.0, self.wave.max_depth_um, 2001)
        share = chip_share(d_fine, self.h_ref_um, radius_um=self.radius_um,
                           wear_land_um=p.f("tool.wear_land_um"), material=self.material)
        bottom = self.wave.per_depth(self.wave.bottom, d_fine)
        # z deflection per newton of the bottom pass's z force: its x and y force deflect z too
        self.bottom_compliance_um_per_n: ArrayF = (bottom @ self.z_compliance_um_per_n) / bottom[:, 2]
        self._comp_depth = d_fine
        self.cut = CoupledCut(d_fine, share, bottom[:, 2], self.reach_um, self.bottom_compliance_um_per_n,
                              self.h_ref_um)
        # load cell: exact ZOH of the structure x charge-amp high-pass, per channel group
        dt = self.tick_ns * 1e-9
        zeta, tau = p.f("loadcell.damping_ratio"), p.f("loadcell.time_constant_s")
        self.lc_filters = [self._loadcell_tf(p.f("loadcell.natural_hz_xy"), zeta, tau, dt),
                           self._loadcell_tf(p.f("loadcell.natural_hz_z"), zeta, tau, dt)]
        t0 = p.f("process.dropout_start_s")
        self.dropout_ns = (round(t0 * 1e9), round((t0 + p.f("process.dropout_duration_s")) * 1e9))
        self.noise_rms_v = p.f("loadcell.noise_rms_v")
        # the compiled chunk (firmware_sim.kernels) covers the default slide model (p > 0)
        self.use_kernel = kernels.compiled() and self.p_positive

    @staticmethod
    def _loadcell_tf(fn_hz: float, zeta: float, tau_s: float, dt_s: float) -> tuple[ArrayF, ArrayF]:
        """(b, a) of ``ωn²/(s² + 2ζωn s + ωn²) · τs/(τs + 1)`` discretized exactly (ZOH) at ``dt_s``."""

        def design() -> tuple[ArrayF, ...]:
            wn = 2 * math.pi * fn_hz
            num = np.polymul([wn * wn], [tau_s, 0.0])
            den = np.polymul([1.0, 2 * zeta * wn, wn * wn], [tau_s, 1.0])
            # imported here, not with the module: a process that only reads the parameters skips it
            from scipy import signal

            a_c, b_c, c_c, d_c = signal.tf2ss(num, den)
            a_d, b_d, c_d, d_d, _ = signal.cont2discrete((a_c, b_c, c_c, d_c), dt_s, method="zoh")
            b, a = signal.ss2tf(a_d, b_d, c_d, d_d)
            return np.asarray(b[0], dtype=np.float64), np.asarray(a, dtype=np.float64)

        b, a = memoised("loadcell_zoh", (float(fn_hz), float(zeta), float(tau_s), float(dt_s)), design)
        return b, a

    @property
    def loadcell_filters(self) -> list[tuple[ArrayF, ArrayF]]:
        """The discrete load-cell filters [(b, a) for x/y, (b, a) for z] at the internal tick."""
        return list(self.lc_filters)

    def reset(self) -> None:
        p = self.params
        self.state = DeviceState.READY
        self.t_ns = 0
        rng_setup = seed_load_cell(self, p)
        # slides: state at the anchor (the last servo change instant), its input and force
        self.anchor_ns = 0
        self.anchor_x = np.array([p.f(f"axis.{a}.initial_um") for a in AXES]) * 1e-6
        self.anchor_v = np.zeros(3)
        self.anchor_u = np.zeros(3)
        self.anchor_a = np.zeros(3)
        self.f_mean = np.zeros(3)  # revolution-mean cutting force on the tool (N) acting on the slides
        self.next_change = 0  # index m of the next servo change instant m*T + latency
        self.rpm = p.f("spindle.speed_rpm")
        self.anchor_chips = self._chips(0.0)
        self.anchor_plan = self.cut.segment(self.anchor_chips)
        # spindle: angle at the anchor time; tooth pass m happens at angle 2*pi*m/N
        self.spin_anchor_ns, self.spin_anchor_rad = 0, 0.0
        self.next_pass = 0
        # output counters and filter states
        self.next_tick = 0
        self.next_enc = 0
        self.lc_state = [np.zeros((len(self.lc_filters[0][1]) - 1, 2)),
                         np.zeros((len(self.lc_filters[1][1]) - 1, 1))]
        self.saturated = np.zeros(3, dtype=np.int64)
        self._sat_noted = False
        self.pending: list[tuple[int, Event]] = []
        self.conditions_feed_mm_per_min = float("nan")
        self._build_surface(rng_setup)
        #: one row per tooth pass, the columns of _PASS_KEYS
        self._pass_log = self.logbook.table("pass", dict.fromkeys(_PASS_KEYS))
        self._process_log = self.logbook.table(
            "process", {"tick_t": (), "force": (3,), "z_um": (), "d_nom": (), "turns": ()}, self._process_columns)
        self._slide_log = self.logbook.table("slide", {"slide_t": (), "slide_um": (3,)}, self._slide_columns)
        self._servo_hist_t: list[int] = [0]
        #: the compiled path's anchor as kernel rows (None: take it from the attributes above)
        self._anchor_rows: tuple[npt.NDArray[np.int64], ArrayF, ArrayF] | None = None
        self._servo_hist_u: list[ArrayF] = [np.zeros(3)]

    def _build_surface(self, rng: np.random.Generator) -> None:
        """Surface map: seeded form (sum of sinusoids, Fig. 40) with S(touch-off) = 0."""
        p = self.params
        self.grid_um = p.f("workpiece.grid_um")
        self.x0_um = p.f("workpiece.x_min_mm") * 1000.0
        n = math.floor((p.f("workpiece.x_max_mm") * 1000.0 - self.x0_um) / self.grid_um) + 1
        self.x_grid_um: ArrayF = self.x0_um + np.arange(n, dtype=np.float64) * self.grid_um
        ncomp = p.i("workpiece.form_components")
        lo, hi = p.f("workpiece.form_wavelength_min_mm"), p.f("workpiece.form_wavelength_max_mm")
        lam = np.exp(rng.uniform(math.log(min(lo, hi)), math.log(max(lo, hi)), ncomp)) * 1000.0
        amp = rng.standard_normal(ncomp) * np.sqrt(lam / lam.max()) if ncomp else np.zeros(0)
        ph = rng.uniform(0, 2 * np.pi, ncomp)

        def form(x_um: ArrayF) -> ArrayF:
            return (amp[:, None] * np.sin(2 * np.pi * x_um[None, :] / lam[:, None] + ph[:, None])).sum(axis=0)

        xs = np.linspace(p.f("workpiece.form_x0_mm"), p.f("workpiece.form_x1_mm"), 2001) * 1000.0
        pv = float(np.ptp(form(xs))) if ncomp else 0.0
        scale = p.f("workpiece.form_pv_um") / pv if pv > 0 else 0.0
        ref = float(form(np.array([p.f("workpiece.touch_off_x_mm") * 1000.0]))[0])
        self.surface_before_um = (form(self.x_grid_um) - ref) * scale + p.f("workpiece.z_offset_um")
        self.surface_um = self.surface_before_um.copy()
        half = math.ceil(STAMP_HALF_WIDTH_UM / self.grid_um)
        self.stencil_idx = np.arange(-half, half + 1)

    # --- helpers -----------------------------------------------------------------------

    def _chips(self, vx_m_per_s: float) -> tuple[float, ...]:
        """Per-flute chip thickness (µm) for the x feed velocity at the current spindle speed.

        ``h_j = min_m (m·f_t + r_j − r_(j−m))`` (:func:`~firmware_sim.cutting.flute_chip_thickness_um`);
        a flute with ``h_j <= 0`` does not touch the material and gets −1 (no force,
        :func:`~firmware_sim.cutting.flute_in_contact`); without feed the flute(s) of
        largest reach rub with zero chip. A stopped spindle: no flute cuts.
        """
        rev_per_s = self.rpm / 60.0
        n = self.flutes
        if rev_per_s <= 0:
            return (-1.0,) * n
        ft = abs(vx_m_per_s) * 1e6 / (n * rev_per_s)
        r = self.offsets_list
        if ft <= 0.0:
            top = max(r)
            return tuple(0.0 if rj >= top - 1e-12 else -1.0 for rj in r)
        # (r_j − r_(j−m)) first: for m = N it is exactly 0, so a feed far below the offsets'
        # rounding still leaves the top flute touching (as at zero feed)
        h = [min(m * ft + (r[j] - r[(j - m) % n]) for m in range(1, n + 1)) for j in range(n)]
        return tuple(v if v > 0.0 else -1.0 for v in h)

    @property
    def omega_rad_per_s(self) -> float:
        return 2 * math.pi * self.rpm / 60.0

    @property
    def tooth_pass_hz(self) -> float:
        """flutes × rpm / 60."""
        return self.flutes * self.rpm / 60.0

    def warm_up(self, max_feed_factor: float = 6.0, columns: int = 1000) -> None:
        """Build the lazily computed cutting-solution columns for feeds 0 .. ``max_feed_factor`` ×
        the calibration feed now (~0.5 s), so a real-time run's first cycles are not slowed by them."""
        v_max = max_feed_factor * self.params.f("process.calibration_feed_mm_per_min") / 60e3
        for v in np.linspace(0.0, v_max, columns):
            self.cut.segment(self._chips(float(v)))

    @property
    def tool_stiffness_n_per_m(self) -> float:
        """Normal stiffness of the physical tool (``tool.stiffness_source``)."""
        return self.k_true

    def _slot_surface(self, x_um: ArrayF) -> ArrayF:
        """Height (µm) of the material the ball engages: the higher of behind and ahead.

        Reads the surface map ±:data:`READ_OFFSET_UM` around the tool, outside the stamp
        of the last tooth passes: ahead of a feeding tool that is the uncut slot wall,
        behind it the groove just cut; a plunging tool reads its own bottom on both
        sides. No material outside the workpiece.
        """
        n = x_um.size
        q = np.concatenate((x_um - READ_OFFSET_UM, x_um + READ_OFFSET_UM))
        s = np.interp(q, self.x_grid_um, self.surface_um, left=-1e9, right=-1e9)
        return np.maximum(s[:n], s[n:])

    # --- events ------------------------------------------------------------------------

    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        if t_ns > self.t_ns:
            self.pending.append((t_ns, event))
            self.pending.sort(key=lambda e: e[0])
            return
        self._apply_event(self.t_ns, event, outputs)

    def _apply_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        if isinstance(event, Conditions):
            self.spin_anchor_rad += self.omega_rad_per_s * (t_ns - self.spin_anchor_ns) * 1e-9
            self.spin_anchor_ns = t_ns
            if event.spindle_rpm != self.rpm:
                outputs.note(t_ns, f"machine: spindle {self.rpm:g} -> {event.spindle_rpm} rpm")
            self.rpm = float(event.spindle_rpm)
            self.conditions_feed_mm_per_min = event.feed_mm_per_min
        elif isinstance(event, Control):
            if event.command in (Command.STOP, Command.ABORT):
                self.state = DeviceState.DONE
                outputs.note(t_ns, f"machine: {event.command.name} -> done")
            elif event.command is Command.START and self.state is DeviceState.READY:
                self.state = DeviceState.RUNNING

    # --- time advance ------------------------------------------------------------------

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        if self.state is DeviceState.READY:
            self.state = DeviceState.RUNNING
        while self.t_ns < t_end_ns:
            while self.pending and self.pending[0][0] <= self.t_ns:
                self._apply_event(self.t_ns, self.pending.pop(0)[1], outputs)
            t1 = t_end_ns
            if self.pending:
                t1 = min(t1, self.pending[0][0])
            # bound a chunk's length (memory) and its x travel (the surface read-ahead)
            vx = abs(float(self.anchor_v[0])) * 1e6  # µm/s
            max_ns = 2 * self.servo_period_ns
            if vx * max_ns * 1e-9 > MAX_CHUNK_TRAVEL_UM:
                max_ns = max(self.tick_ns, int(MAX_CHUNK_TRAVEL_UM / vx * 1e9))
            t1 = min(t1, self.t_ns + max_ns)
            self._chunk(t1, inputs, outputs)
            self.t_ns = t1
        while self.pending and self.pending[0][0] <= self.t_ns:
            self._apply_event(self.t_ns, self.pending.pop(0)[1], outputs)

    def _propagate(self, x: ArrayF, v: ArrayF, a: ArrayF, h_s: float) -> tuple[ArrayF, ArrayF]:
        """Exact slide state after ``h_s`` seconds of constant acceleration input ``a`` (per axis).

        ``x(h) = x0 + v0·E1 + a·E2``, ``v(h) = v0·e^(−ph) + a·E1`` (:func:`~firmware_sim.plant.zoh_terms`).
        """
        xn, vn = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        for i in range(3):
            p = self.p_list[i]
            ph = p * h_s
            if ph < 1e-4:
                e1 = h_s * (1.0 - ph / 2.0 + ph * ph / 6.0)
                e2 = h_s * h_s * (0.5 - ph / 6.0 + ph * ph / 24.0 - ph**3 / 120.0)
            else:
                e1 = -math.expm1(-ph) / p
                e2 = (h_s - e1) / p
            xi, vi, ai = float(x[i]), float(v[i]), float(a[i])
            xn[i] = xi + vi * e1 + ai * e2
            vn[i] = vi * math.exp(-ph) + ai * e1
        return np.array(xn), np.array(vn)

    def _new_anchors(self, t1: int, inputs: Inputs) -> list[Segment]:
        """Hold intervals touching [t_ns, t1): (start ns, x m, v m/s, a m/s², servo V, coupling plan).

        The first is the current anchor; one more per servo change instant
        ``c_m = m·T + latency < t1``. An interval's acceleration is ``K·V + F_mean/m``
        with F_mean the revolution-mean cutting force at its start
        (:meth:`_mean_force`); its chips follow from ẋ at its start.
        """
        segs = [(self.anchor_ns, self.anchor_x, self.anchor_v, self.anchor_a, self.anchor_u, self.anchor_plan,
                 self.anchor_chips)]
        ps, lat = self.servo_period_ns, self.servo_latency_ns
        m0 = self.next_change
        m1 = max(m0, -(-(t1 - lat) // ps))
        if m1 == m0:
            return segs
        if m1 - m0 == 1:  # the usual case: one servo change per chunk (no array round trip)
            c_list = [m0 * ps + lat]
            u_new = [inputs.at("servo", c_list[0])]
        else:
            c_times = np.arange(m0, m1, dtype=np.int64) * ps + lat
            c_list, u_new = c_times.tolist(), list(inputs.sample("servo", c_times))
        for i in range(m1 - m0):
            t_c = c_list[i]
            t_prev, x_prev, v_prev, a_prev = segs[-1][:4]
            x, v = self._propagate(x_prev, v_prev, a_prev, (t_c - t_prev) * 1e-9)
            self.anchor_chips = self._chips(float(v[0]))
            plan = self.cut.segment(self.anchor_chips)
            self.f_mean = self._mean_force(x, plan)
            segs.append((t_c, x, v, self.k_axis * u_new[i] + self.f_mean / self.m_axis, u_new[i], plan,
                         self.anchor_chips))
            self._servo_hist_t.append(t_c)
            self._servo_hist_u.append(u_new[i])
        self.anchor_ns, self.anchor_x, self.anchor_v, self.anchor_a, self.anchor_u, self.anchor_plan, _ = segs[-1]
        self.next_change = m1
        return segs

    def _mean_force(self, x_m: ArrayF, plan: Plan) -> ArrayF:
        """Revolution-mean force on the tool (N, 3) at slide position ``x_m`` (scalar path).

        ``Σ_j F_peak,j · mean_ϑ shape(ϑ; d_j)`` with the coupled solution at the nominal
        depth under the tool; the same numbers as the vectorised path, for one instant.
        """
        x_um, z_um = float(x_m[0]) * 1e6, float(x_m[2]) * 1e6
        d_nom = max(self._surface_one(x_um - READ_OFFSET_UM), self._surface_one(x_um + READ_OFFSET_UM)) - z_um
        tx = ty = tz = 0.0
        wv = self.wave
        mean = self._wave_mean  # rows as Python floats: the same IEEE operations, no numpy per scalar
        for _, f_peak, depth in self.cut.lookup_one(d_nom, plan):
            if f_peak <= 0.0:
                continue
            fi = math.sqrt(min(max(depth, 0.0), wv.max_depth_um)) / wv.sqrt_step
            i0 = min(int(fi), wv.depth_um.size - 2)
            w = fi - i0
            m0, m1 = mean[i0], mean[i0 + 1]
            tx += f_peak * (m0[0] * (1.0 - w) + m1[0] * w)
            ty += f_peak * (m0[1] * (1.0 - w) + m1[1] * w)
            tz += f_peak * (m0[2] * (1.0 - w) + m1[2] * w)
        return np.array([tx, ty, tz])

    def _surface_one(self, x_um: float) -> float:
        """Material height at one x (µm), −1e9 outside the workpiece."""
        fi = (x_um - self.x0_um) / self.grid_um
        n = self.surface_um.size
        if fi < 0.0 or fi > n - 1:
            return -1e9
        i0 = min(int(fi), n - 2)
        w = fi - i0
        s = self.surface_um
        return float(s[i0]) * (1.0 - w) + float(s[i0 + 1]) * w

    def _pass_times(self, t1: int) -> list[int]:
        """Instants (ns) of the tooth passes before ``t1`` not yet processed."""
        w = self.omega_rad_per_s
        out: list[int] = []
        if w <= 0:
            return out
        step = 2 * math.pi / self.flutes
        m = self.next_pass
        while True:
            tp = self.spin_anchor_ns + round((m * step - self.spin_anchor_rad) / w * 1e9)
            if tp >= t1:
                break
            out.append(tp)
            m += 1
        return out

    def _chunk(self, t1: int, inputs: Inputs, outputs: Outputs) -> None:
        """All ticks, tooth passes and encoder samples with t < ``t1``, vectorised."""
        if self.use_kernel:
            self._chunk_compiled(t1, inputs, outputs)
            return
        segs = self._new_anchors(t1, inputs)
        while len(segs) > 1 and segs[1][0] <= self.t_ns:  # intervals that end before this chunk
            segs.pop(0)
        k0, k1 = self.next_tick, -(-t1 // self.tick_ns)
        j0, j1 = self.next_enc, -(-t1 // self.enc_period_ns)
        pass_t = self._pass_times(t1)
        m_first = self.next_pass
        nt, ne, npass = k1 - k0, j1 - j0, len(pass_t)
        nc = nt + npass  # instants where the tool cuts: ticks, then passes
        all_t = np.concatenate((np.arange(k0 * self.tick_ns, k1 * self.tick_ns, self.tick_ns, dtype=np.int64),
                                np.array(pass_t, dtype=np.int64),
                                np.arange(j0 * self.enc_period_ns, j1 * self.enc_period_ns, self.enc_period_ns,
                                          dtype=np.int64)))
        # slide positions: exact ZOH solution from each instant's hold interval
        if len(segs) == 1:
            seg = None
            t_s, xa, va, aa, _, plan, _ = segs[0]
            h = ((all_t - t_s) * 1e-9)[:, None]
            plans = (np.array(plan[0], dtype=np.intp)[None, :], np.array(plan[1], dtype=np.intp)[None, :],
                     np.array(plan[2])[None, :])
        else:
            st = np.array([s[0] for s in segs], dtype=np.int64)
            seg = np.searchsorted(st, all_t, side="right") - 1
            h = ((all_t - st[seg]) * 1e-9)[:, None]
            state = np.array([s[1:4] for s in segs])[seg]  # (n, 3 [x, v, a], 3 axes)
            xa, va, aa = state[:, 0], state[:, 1], state[:, 2]
            plans = (np.array([s[5][0] for s in segs], dtype=np.intp), np.array([s[5][1] for s in segs], dtype=np.intp),
                     np.array([s[5][2] for s in segs]))
        if self.p_positive:
            e1 = expm1_libm(h * self.neg_p) * (-self.inv_p)  # the kernel's expm1, bit for bit
            e2 = (h - e1) * self.inv_p
        else:
            _, e1, e2 = zoh_terms(self.p_axis, h)
        pos_um = (xa + va * e1 + aa * e2) * 1e6  # (n, 3)
        self.next_tick, self.next_enc, self.next_pass = k1, j1, m_first + npass

        # cutting at the internal ticks and the tooth passes, one lookup of the coupled solution
        if nc:
            zc = pos_um[:nc, 2]
            d_nom = self._slot_surface(pos_um[:nc, 0]) - zc
            sol = self.cut.lookup(d_nom, plans, None if seg is None else seg[:nc])
            if nt:
                self._ticks(all_t[:nt], k0, zc[:nt], d_nom[:nt], sol[:nt], outputs)
            if npass:
                chips = np.array([s[6] for s in segs])[np.zeros(npass, dtype=np.intp) if seg is None else seg[nt:nc]]
                self._passes(all_t[nt:nc], m_first, pos_um[nt:nc], sol[nt:nc], chips.reshape(npass, -1))
        if ne:
            enc_um = pos_um[nc:]
            outputs.emit("encoder", np.rint(enc_um * (1.0 / self.um_per_count)))
            self._slide_log.append(all_t[nc:], enc_um)

    def _anchors_compiled(self, t1: int, inputs: Inputs) -> tuple[npt.NDArray[np.int64], ArrayF, ArrayF]:
        """:meth:`_new_anchors` (and the trimming of :meth:`_chunk`) in
        :func:`firmware_sim.kernels.machine_anchors`, bit for bit: the hold intervals as rows
        ``seg_i`` [start ns, low columns, high columns], ``seg_f`` [x, v, a, chip weights] and
        their chips. A solution column the kernel finds missing is built here and the call
        repeated. The anchor is kept as its rows; ``anchor_x``/``_v``/``_a``/``_u`` follow them
        (the plan, chips and mean force of the numpy path's anchor tuple are not kept).
        """
        ps, lat = self.servo_period_ns, self.servo_latency_ns
        m0 = self.next_change
        m1 = max(m0, -(-(t1 - lat) // ps))
        rows = self._anchor_rows
        if rows is None:  # the power-on anchor, from reset()
            plan = self.anchor_plan
            rows = (np.array((self.anchor_ns, *plan[0], *plan[1]), dtype=np.int64),
                    np.array((*self.anchor_x.tolist(), *self.anchor_v.tolist(), *self.anchor_a.tolist(), *plan[2])),
                    np.array(self.anchor_chips))
        if m1 == m0:
            change_t, servo, u_rows = _NO_CHANGES, _NO_SERVO, []
        elif m1 - m0 == 1:  # the usual case: one servo change per chunk
            t_c = m0 * ps + lat
            u = inputs.at("servo", t_c)
            change_t, servo, u_rows = np.array((t_c,), dtype=np.int64), u.reshape(1, 3), [u]
        else:
            change_t = np.arange(m0, m1, dtype=np.int64) * ps + lat
            servo = inputs.sample("servo", change_t)
            u_rows = list(servo)
        cut, wv = self.cut, self.wave
        while True:
            seg_i, seg_f, chips, missing, flute, chip_index = kernels.machine_anchors(
                self.anchor_ns, rows[0], rows[1], rows[2], change_t, servo, self.t_ns,
                self.p_axis, self.k_axis, self.m_axis, self.rpm, self.offsets_um, cut.chip_step_um,
                cut.column_table, cut.zero_column_offset, self.x0_um, self.grid_um, self.surface_um,
                READ_OFFSET_UM, cut.grid_um, cut.store, wv.mean, wv.sqrt_step, wv.max_depth_um)
            if missing < 0:
                break
            cut.build_column(flute, chip_index)  # then again: the kernel is pure until it completes
        if u_rows:
            self._anchor_rows = (seg_i[-1], seg_f[-1], chips[-1])
            self.anchor_ns = int(seg_i[-1, 0])
            self.anchor_x, self.anchor_v, self.anchor_a = seg_f[-1, 0:3], seg_f[-1, 3:6], seg_f[-1, 6:9]
            self.anchor_u = u_rows[-1]
            self._servo_hist_t.extend(change_t.tolist())
            self._servo_hist_u.extend(u_rows)
            self.next_change = m1
        else:
            self._anchor_rows = rows
        return seg_i, seg_f, chips

    def _chunk_compiled(self, t1: int, inputs: Inputs, outputs: Outputs) -> None:
        """:meth:`_chunk` in two calls, :func:`firmware_sim.kernels.machine_anchors` and
        :func:`firmware_sim.kernels.machine_chunk` (the same arithmetic as the numpy path, bit
        for bit); the tooth passes stay in :meth:`_passes`."""
        seg_i, seg_f, seg_chips = self._anchors_compiled(t1, inputs)
        k0, k1 = self.next_tick, -(-t1 // self.tick_ns)
        j0, j1 = self.next_enc, -(-t1 // self.enc_period_ns)
        pass_t = self._pass_times(t1)
        nt, ne, npass = k1 - k0, j1 - j0, len(pass_t)
        nc = nt + npass
        first = (-k0) % self.oversample
        n_out = len(range(first, nt, self.oversample))
        noise = self.noise.take((n_out, 3)) if n_out and self.noise_rms_v > 0 else _NO_NOISE
        wv, cut = self.wave, self.cut
        (bxy, axy), (bz, az) = self.lc_filters
        all_t, pos, d_nom, sol, force, turns, volts, counts, sat = kernels.machine_chunk(
            k0, k1, self.tick_ns, np.array(pass_t, dtype=np.int64) if npass else _NO_PASSES, j0, j1,
            self.enc_period_ns, seg_i, seg_f, self.flutes, self.neg_p, self.inv_p,
            self.x_grid_um, self.surface_um, self.x0_um, self.grid_um, READ_OFFSET_UM,
            cut.grid_um, cut.grid_index, cut.last, cut.store,
            self.spin_anchor_rad, self.omega_rad_per_s, self.spin_anchor_ns, wv.n_angle / (2 * np.pi),
            self.flute_phase_index, wv.n_angle, wv.uniform_flat, 1.0 / wv.uniform_step_um, float(wv.uniform_last),
            bxy, axy, self.lc_state[0], bz, az, self.lc_state[1], self.oversample, self.volts_per_n,
            self.drift_v_per_s, self.dropout_ns[0], self.dropout_ns[1], noise, self.noise_rms_v,
            1.0 / self.um_per_count)
        m_first = self.next_pass
        self.next_tick, self.next_enc, self.next_pass = k1, j1, m_first + npass
        if nt:
            tick_t = all_t[:nt]
            if n_out:
                if sat:
                    count_load_cell_saturation(self, tick_t[first::self.oversample], volts, outputs)
                outputs.emit("force", volts)
            self._log_ticks(tick_t, k0, force, pos[:nt, 2], d_nom[:nt], turns)
        if npass:
            starts = seg_i[:, 0].tolist()
            chips = seg_chips[[_segment_of(starts, t) for t in pass_t]]
            self._passes(all_t[nt:nc], m_first, pos[nt:nc], sol[nt:nc], chips)
        if ne:
            outputs.emit("encoder", counts)
            self._slide_log.append(all_t[nc:], pos[nc:])

    def _ticks(self, tick_t: npt.NDArray[np.int64], k0: int, z_um: ArrayF, d_nom: ArrayF, sol: ArrayF,
               outputs: Outputs) -> None:
        """Force waveform at the internal ticks -> load cell -> force wire; process log."""
        wv = self.wave
        # rotation angle of each flute as a table index (nearest of n_angle per turn)
        turns = (self.spin_anchor_rad + self.omega_rad_per_s * (tick_t - self.spin_anchor_ns) * 1e-9) * (
            wv.n_angle / (2 * np.pi))
        ia = (turns[:, None] - self.flute_phase_index + 0.5).astype(np.intp) % wv.n_angle
        shape = wv.lookup_index(sol[:, :, 2], ia)
        force = (sol[:, :, 1, None] * shape).sum(axis=1)  # (n, 3) N on the tool
        self._loadcell(tick_t, k0, force, outputs)
        self._log_ticks(tick_t, k0, force, z_um, d_nom, np.asarray(turns, dtype=np.float64))

    def _log_ticks(self, tick_t: npt.NDArray[np.int64], k0: int, force: ArrayF, z_um: ArrayF, d_nom: ArrayF,
                   turns: ArrayF) -> None:
        """Process log of the ticks (every ``log_step``-th): time, force on the tool, slide z, depth, angle."""
        if self.log_step == 1:  # every tick (the default): no slicing
            self._process_log.append(tick_t, force, z_um, d_nom, turns)
            return
        s0 = (-k0) % self.log_step
        if s0 < tick_t.size:
            sl = slice(s0, None, self.log_step)
            self._process_log.append(tick_t[sl], force[sl], z_um[sl], d_nom[sl], turns[sl])

    def _passes(self, pass_t: npt.NDArray[np.int64], m_first: int, pos_um: ArrayF, sol: ArrayF,
                chips_um: ArrayF) -> None:
        """Each tooth pass leaves the ball's profile at the tip height it reaches at the slot bottom.

        Only a flute whose chip reaches the minimum chip thickness ``process.min_chip_um``
        removes material; below it the edge ploughs and the work springs back (no stamp),
        so a rotating tool pressed in without feed keeps its contact force (the touch-off).
        """
        # per pass in Python floats (a chunk holds 0 or 1 of them): the same operations as
        # the array form, without numpy's per-call cost on one-element arrays
        reach_um, min_chip = self._reach_list, self.min_chip_um
        d_tab, c_tab = self._comp_depth, self.bottom_compliance_um_per_n
        pos, chips, rows = pos_um.tolist(), chips_um.tolist(), self._pass_log
        for i, t in enumerate(pass_t.tolist()):
            j = (m_first + i) % self.flutes
            f_b, _, depth = sol[i, j].tolist()  # this pass's flute: F at the bottom, peak F, depth cut
            # the surface left is the envelope of every pass: this flute's ball at its own tip height
            defl = f_b * float(np.interp(depth, d_tab, c_tab))
            bottom = pos[i][2] + defl - reach_um[j]
            if chips[i][j] >= min_chip:
                self._stamp_one(pos[i][0], bottom)
            rows.append(t * 1e-9, float(j), pos[i][0], pos[i][2], f_b, defl, depth, bottom)

    def _stamp_one(self, xp: float, bp: float) -> None:
        """Material removed = min envelope of the ball's lower profile ``R − √(R² − Δx²)``,
        the ball's bottom at height ``bp`` (µm) over ``x = xp``."""
        r, n = self.radius_um, self.surface_um.size
        half = self.stencil_idx[-1]
        c = round((xp - self.x0_um) / self.grid_um)
        i0, i1 = max(c - half, 0), min(c + half + 1, n)
        if i1 <= i0:
            return
        dx = self.x_grid_um[i0:i1] - xp
        view = self.surface_um[i0:i1]
        np.minimum(view, bp + r - np.sqrt(np.maximum(r * r - dx * dx, 0.0)), out=view)

    def _loadcell(self, tick_t: npt.NDArray[np.int64], k0: int, force_n: ArrayF, outputs: Outputs) -> None:
        """Load-cell dynamics at the internal tick, then gain, drift, drop-out, noise at the force rate."""
        emit_load_cell(self, tick_t, k0, force_n, outputs)

    # --- results -----------------------------------------------------------------------

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Logged arrays; see docs/machine-model.md for the list and units.

        Per logged force sample (``process_t_s``): ``force_true_n`` (n, 3) force on the
        tool before the load cell, ``tip_z_um``, ``deflection_um`` (F_z/k), ``slot_depth_um``
        (surface − slide z), ``spindle_angle_rad``. Per encoder sample (``slide_t_s``):
        ``slide_um`` (n, 3), ``servo_v`` (n, 3) as applied. Per tooth pass (``pass_t_s``):
        flute, x, slide z, force at the slot bottom, deflection, depth cut, bottom height.
        The surface map: ``surface_x_mm``, ``surface_um`` (now), ``surface_before_um``.
        """
        return self.logbook.result({
            "surface_x_mm": np.asarray(self.x_grid_um / 1000.0, dtype=np.float64),
            "surface_um": self.surface_um.copy(),
            "surface_before_um": self.surface_before_um.copy(),
            "saturated_samples": self.saturated.astype(np.float64),
            "tool_stiffness_n_per_m": np.array([self.k_true]),
        })

    def _process_columns(self, raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        """The process table's columns from its raw blocks (elementwise: chunk by chunk).

        The tip's z deflection is row z of the compliance matrix times the force, summed in a
        fixed order per row (a matrix product's rows depend on how many rows it is given, in the
        last bit: BLAS handles a block's tail rows with another kernel).
        """
        force = raw["force"]
        c = self.z_compliance_um_per_n
        defl = force[:, 0] * c[0] + force[:, 1] * c[1] + force[:, 2] * c[2]
        return {
            "process_t_s": raw["tick_t"] * 1e-9,
            "force_true_n": force,
            "tip_z_um": raw["z_um"] + defl,
            "deflection_um": defl,
            "slot_depth_um": raw["d_nom"],
            "spindle_angle_rad": np.mod(raw["turns"] * (2 * np.pi / self.wave.n_angle), 2 * np.pi),
        }

    def _slide_columns(self, raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        """The slide table's columns; ``servo_v`` is the servo input held at each encoder instant.

        The servo history is complete up to the chunk's last instant (a chunk is logged
        after the anchors up to its end were read); entries older than the last one at or
        before that instant are no longer needed and are dropped.
        """
        slide_t = raw["slide_t"]
        hist_t = np.array(self._servo_hist_t, dtype=np.int64)
        if not slide_t.size:
            return {"slide_t_s": slide_t * 1e-9, "slide_um": raw["slide_um"], "servo_v": np.zeros((0, 3))}
        hist_u = np.array(self._servo_hist_u)
        idx = np.searchsorted(hist_t, slide_t, side="right") - 1
        keep = int(idx[-1])
        del self._servo_hist_t[:keep], self._servo_hist_u[:keep]
        return {"slide_t_s": slide_t * 1e-9, "slide_um": raw["slide_um"], "servo_v": hist_u[idx]}


def seed_load_cell(dev: Any, p: Params) -> np.random.Generator:
    """Seeded load-cell noise (``dev.noise``, stream 1 of ``machine.seed``) and drift
    (``dev.drift_v_per_s``, the first draws of stream 2) of a machine device; returns stream 2
    for the device's further setup draws."""
    seed = p.i("machine.seed")
    dev.noise = NormalStream(np.random.default_rng([seed, 1]))
    rng_setup = np.random.default_rng([seed, 2])
    dev.drift_v_per_s = rng_setup.standard_normal(3) * p.f("loadcell.drift_n_per_s") * dev.volts_per_n
    return rng_setup


def emit_load_cell(dev: Any, tick_t: npt.NDArray[np.int64], k0: int, force_n: ArrayF, outputs: Outputs) -> None:
    """The Kistler chain of a machine device, from the force on the tool to the ``force`` wire.

    Inputs: ``force_n`` (n, 3) N at the internal ticks ``tick_t`` (tick index of the first: ``k0``).
    Per axis ``ωn²/(s² + 2ζωn·s + ωn²)·τs/(τs + 1)`` (``dev.lc_filters``, states ``dev.lc_state``),
    every ``dev.oversample``-th tick kept, × ``dev.volts_per_n``, + drift ``dev.drift_v_per_s``·t,
    zero inside ``dev.dropout_ns`` (start, end), + seeded noise ``dev.noise_rms_v`` (``dev.noise``);
    samples beyond ±10 V are counted in ``dev.saturated`` and noted once.
    """
    (bxy, axy), (bz, az) = dev.lc_filters
    first = (-k0) % dev.oversample
    yxy, dev.lc_state[0] = _lfilter(bxy, axy, force_n[:, :2], dev.lc_state[0])
    yz, dev.lc_state[1] = _lfilter(bz, az, force_n[:, 2:], dev.lc_state[1])
    out_t = tick_t[first::dev.oversample]
    if out_t.size == 0:
        return
    volts = np.empty((out_t.size, 3))
    volts[:, :2] = yxy[first::dev.oversample]
    volts[:, 2:] = yz[first::dev.oversample]
    volts *= dev.volts_per_n
    volts += (out_t * 1e-9)[:, None] * dev.drift_v_per_s
    lo, hi = dev.dropout_ns
    if hi > lo and out_t[0] < hi and out_t[-1] >= lo:
        volts[(out_t >= lo) & (out_t < hi)] = 0.0
    if dev.noise_rms_v > 0:
        volts += dev.noise.take(volts.shape) * dev.noise_rms_v
    if np.abs(volts).max() > 10.0:
        count_load_cell_saturation(dev, out_t, volts, outputs)
    outputs.emit("force", volts)


def count_load_cell_saturation(dev: Any, out_t: npt.NDArray[np.int64], volts: ArrayF, outputs: Outputs) -> None:
    """Count the load-cell samples beyond ±10 V per axis (``dev.saturated``); note the first once."""
    sat = np.abs(volts) > 10.0
    dev.saturated += sat.sum(axis=0)
    if not dev._sat_noted:
        dev._sat_noted = True
        outputs.note(int(out_t[np.nonzero(sat.any(axis=1))[0][0]]),
                     f"{dev.name}: load-cell output beyond ±10 V (the converter will clip)")


def _lfilter_public(b: ArrayF, a: ArrayF, x: ArrayF, zi: ArrayF) -> tuple[ArrayF, ArrayF]:
    from scipy import signal

    y, zf = signal.lfilter(b, a, x, axis=0, zi=zi)
    return y, zf


def _pick_lfilter() -> Callable[[ArrayF, ArrayF, ArrayF, ArrayF], tuple[ArrayF, ArrayF]]:
    """scipy's lfilter kernel without its ~10 µs argument checking, if it agrees exactly.

    ``scipy.signal._sigtools._linear_filter`` is what ``lfilter`` calls (direct form II
    transposed); it is private, so it is used only after checking bit-identical
    results against the public function, with the public one as the fallback.
    """
    try:
        from scipy.signal._sigtools import _linear_filter

        b, a = np.array([0.1, 0.2, 0.05]), np.array([1.0, -0.9, 0.2])
        x = np.random.default_rng(0).standard_normal((7, 2))
        zi = np.array([[0.3, -0.1], [0.05, 0.2]])

        def fast(b: ArrayF, a: ArrayF, x: ArrayF, zi: ArrayF) -> tuple[ArrayF, ArrayF]:
            y, zf = _linear_filter(b, a, x, 0, zi)
            return y, zf

        y1, z1 = fast(b, a, x, zi)
        y2, z2 = _lfilter_public(b, a, x, zi)
        if np.array_equal(y1, y2) and np.array_equal(z1, z2):
            return fast
    except Exception:
        pass
    return _lfilter_public


_pick_lfilter_once = functools.cache(_pick_lfilter)  # chosen at the first filtering, not at import


def _lfilter(b: ArrayF, a: ArrayF, x: ArrayF, zi: ArrayF) -> tuple[ArrayF, ArrayF]:
    return _pick_lfilter_once()(b, a, x, zi)

def _segment_of(starts: list[int], t_ns: int) -> int:
    """Index of the hold interval holding ``t_ns``: the last start <= t (numpy's
    ``searchsorted(…, "right") − 1``, −1 wrapping to the last as numpy's indexing does)."""
    return (bisect.bisect_right(starts, t_ns) - 1) % len(starts)


_NO_NOISE = np.zeros((0, 3))
_NO_CHANGES = np.zeros(0, dtype=np.int64)
_NO_SERVO = np.zeros((0, 3))
_NO_PASSES = np.zeros(0, dtype=np.int64)

#: Columns of Machine._pass_rows, in order.
_PASS_KEYS = (
    "pass_t_s", "pass_flute", "pass_x_um", "pass_z_um", "pass_force_n", "pass_deflection_um",
    "pass_depth_um", "pass_bottom_um",
)

__all__ = ["Machine"]
