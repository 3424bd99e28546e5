"""The Nanoform 600 cutting a §5.7 large groove: slides, spindle, one ball tool, load cell.

A machine device for the large-groove rig (``hilbridge run large-groove``), on the thesis
harness wires; model and sources in docs/large-grooves.md.

Interface
---------
inputs   ``servo``   3 ch (x, y, z) servo volts from the PMAC, held
outputs  ``force``   3 ch (fx, fy, fz) charge-amplifier volts at ``machine.sample_hz``
         ``encoder`` 3 ch slide positions in counts at ``machine.encoder_hz``
events   ``conditions`` (spindle speed), ``control`` (STOP / ABORT end the run)
params   :data:`LargeGrooveMachine.PARAMS`

Which pass (``large_groove.tool``)
----------------------------------
* ``3.0mm`` — rough pass: the 3.0 mm ball feeds along x (the PMAC's ``large-groove-rough``
  program); its depth of cut is the flat stock above the tip, ``d = −z`` (µm), the thrust
  is eq. 1–2 (Clayton/Dow) with R = 1.5 mm, along +z. Every tooth pass stamps the
  sphere's slice at the measuring station x_s into the cross-section.
* ``0.8mm`` — finish pass: the stock is the rough pass's steady-state section
  (:func:`~firmware_sim.large_groove_model.rough_cross_section_um` with the 3.0 mm tool of
  the same instance); the 0.8 mm ball sweeps γ (``large-groove-finish``, Fig. 54). Its
  radial depth of cut along the local normal is ``d = ρ_c + r − ρ_stock(γ_c)`` (ρ_c, γ_c
  the ball centre about the groove axis, ρ_stock the uncut stock ±``READ_OFFSET_DEG``
  around it), the thrust the Fig. 2 fit with the runout chip factor.

For both: flute j cuts ``d_j = d + reach_j − c(γ)·F_j`` (solved exactly), with
``c(γ) = 10⁶·(cos²θ/k_a + sin²θ/k_r)``, ``cos θ = cos φ·cos γ`` (eq. 3–4 along the local
normal); the tool deflects by ``c·F_j`` along the normal, away from the material. The
time shape over a revolution is a :class:`~firmware_sim.cutting.WaveformTable` in the
local (feed, lateral, normal) frame, rotated to machine axes. Slides, load cell and
encoders are those of :class:`firmware_sim.machine.Machine` (same parameters).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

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
)
from firmware_sim.cutting import (
    TABLE1_AXIAL_N_PER_M,
    TABLE1_MEASURED_N_PER_M,
    TABLE1_RADIAL_N_PER_M,
    TOOL2_NORMAL_N_PER_M,
    Material,
    ToolGeometry,
    WaveformTable,
    second_tool_runout,
)
from firmware_sim.large_groove_model import (
    ChipLinearThrust,
    CrossSection,
    Flutes,
    beam_scaled_stiffness_n_per_m,
    flutes_at,
    normal_compliance_um_per_n,
    rough_cross_section_um,
    solve_coupled_depth_um,
)
from firmware_sim.machine import Machine, emit_load_cell, seed_load_cell
from firmware_sim.motion import (
    LARGE_GROOVE_AXIS_Z_MM,
    LARGE_GROOVE_DEPTH_MM,
    LARGE_GROOVE_FINISH_TOOL_RADIUS_MM,
    LARGE_GROOVE_ROUGH_RADIUS_MM,
    LARGE_GROOVE_STATION_X_MM,
)
from firmware_sim.plant import zoh_terms
from protocols.frames import Command, Conditions, Control, Event
from protocols.wires import Harness

TOOLS = ("3.0mm", "0.8mm")
#: Finish pass: each tooth pass stamps the ball within ±STAMP_HALF_DEG of its centre angle;
#: the stock is read READ_OFFSET_DEG ahead and behind (outside the stamp, as machine.py's
#: READ_OFFSET_UM > STAMP_HALF_WIDTH_UM).
STAMP_HALF_DEG = 0.5
READ_OFFSET_DEG = 1.0
#: Rough pass along x: the centreline height map (as machine.py's surface map): stamp
#: ±STAMP_X_UM per tooth pass, read ±READ_X_UM ahead and behind, over X_RANGE_UM.
STAMP_X_UM = 30.0
READ_X_UM = 40.0
X_RANGE_UM = (-2000.0, 8000.0)
_REUSED_PREFIXES = ("axis.", "loadcell.", "process.hardness", "process.youngs", "process.rake", "process.flank",
                    "process.calibration")
_REUSED_KEYS = ("machine.seed", "machine.sample_hz", "machine.encoder_hz", "machine.oversample",
                "machine.log_decimation", "spindle.speed_rpm", "tool.flutes", "tool.tilt_deg", "tool.runout_um",
                "tool.runout_phase_deg", "tool.flute_offset_um", "tool.wear_land_um")


def _reused() -> tuple[Param, ...]:
    return tuple(p for p in Machine.PARAMS if p.key in _REUSED_KEYS or p.key.startswith(_REUSED_PREFIXES))


def tool_stiffness_n_per_m(params: Params, tool: str) -> tuple[float, float, float, float]:
    """(true k_a, true k_r, model k_a, model k_r) of ``tool`` for ``machine.tool_instance`` (N/m).

    Model: 0.8 mm = Table 1; 3.0 mm = :func:`beam_scaled_stiffness_n_per_m` at
    ``large_groove.rough_tool_length_mm``. True: the model times the measured-over-model
    ratio at 25° (455,120/419,565 for tool 1, :data:`TOOL2_NORMAL_N_PER_M`/419,565 for tool 2),
    times ``large_groove.stiffness_scale``.
    """
    if tool == "0.8mm":
        ka, kr = TABLE1_AXIAL_N_PER_M, TABLE1_RADIAL_N_PER_M
    elif tool == "3.0mm":
        ka, kr = beam_scaled_stiffness_n_per_m(2 * LARGE_GROOVE_ROUGH_RADIUS_MM, params.f("large_groove.rough_tool_length_mm"))
    else:
        raise ParamError(f"large_groove.tool = {tool!r}: use one of {', '.join(TOOLS)}")
    k_model = 1e6 / float(normal_compliance_um_per_n(TABLE1_AXIAL_N_PER_M, TABLE1_RADIAL_N_PER_M, 25.0, 0.0))
    measured = TABLE1_MEASURED_N_PER_M if params.i("machine.tool_instance") == 1 else TOOL2_NORMAL_N_PER_M
    f = measured / k_model * params.f("large_groove.stiffness_scale")
    return ka * f, kr * f, ka, kr


class LargeGrooveMachine(Device):
    """Nanoform 600 with one ball tool cutting the rough or the finish pass of a large groove."""

    name: ClassVar[str] = "machine"
    PINS: ClassVar[tuple[Pin, ...]] = Machine.PINS
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("large_groove.tool", "0.8mm", doc="which tool and pass: 3.0mm = rough pass along x, 0.8mm = finish "
              "sweep of γ over the rough pass's section", choices=TOOLS, source="Hood 2003 §5.7, Fig. 56"),
        Param("machine.tool_instance", 1, "", 1, 2, "which physical tool (repeatability §5.7.1): 1 = Table 1 "
              "measured stiffness and tool.runout_*, 2 = the second tool (stiffness from the Fig. 6 mean, "
              "seeded runout 8-10 um at a seeded phase)", source="Table 1, Fig. 6, §4.3; docs/large-grooves.md"),
        Param("large_groove.rough_tool_length_mm", 15.0, "mm", 1.0, 100.0,
              "stick-out of the 3.0 mm ball (beam scaling of Table 1)",
              source="assumed: the 0.8 mm tool's slenderness L/D = 5 (Table 1: 4 mm / 0.8 mm)"),
        Param("large_groove.stiffness_scale", 1.0, "", 1e-3, 1e9, "factor on the true stiffness of the tool "
              "(studies; the DAQ's model is not changed)", source="experiment knob"),
        Param("large_groove.grid_deg", 0.02, "deg", 0.001, 1.0, "cross-section grid step in γ",
              source="modelling choice: 0.5 um at the 1.6 mm radius"),
        *_reused(),
    )

    def __init__(self, params: Params, harness: Harness) -> None:
        self._configure(params, harness)
        super().__init__(params, harness)

    # --- set-up ------------------------------------------------------------------------

    def _configure(self, p: Params, harness: Harness) -> None:
        fw, ew, sw = harness.wire("force"), harness.wire("encoder"), harness.wire("servo")
        for key, wire in (("machine.sample_hz", fw), ("machine.encoder_hz", ew)):
            if abs(wire.rate_hz - p.f(key)) > 1e-9 * wire.rate_hz:
                raise ParamError(f"{key} = {p.f(key):g} Hz but the harness's {wire.name!r} wire runs at "
                                 f"{wire.rate_hz:g} Hz")
        self.oversample = p.i("machine.oversample")
        if fw.period_ns % self.oversample:
            raise ParamError(f"machine.oversample = {self.oversample} does not divide {fw.period_ns} ns")
        self.tick_ns = fw.period_ns // self.oversample
        self.enc_period_ns = ew.period_ns
        self.um_per_count = ew.units_per_count
        self.servo_period_ns, self.servo_latency_ns = sw.period_ns, sw.latency_ns
        self.volts_per_n = 1.0 / fw.units_per_volt
        self.tool = p.s("large_groove.tool")
        self.rough = self.tool == "3.0mm"
        self.k_axis = np.array([p.f(f"axis.{a}.gain_m_per_s2_per_v") for a in "xyz"])
        self.p_axis = np.array([p.f(f"axis.{a}.pole_per_s") for a in "xyz"])
        self.m_axis = np.array([p.f(f"axis.{a}.mass_kg") for a in "xyz"])
        self.flutes = p.i("tool.flutes")
        self.tilt_deg = p.f("tool.tilt_deg")
        self.material = Material(p.f("process.hardness_gpa") * 1e9, p.f("process.youngs_gpa") * 1e9,
                                 p.f("process.rake_friction"), p.f("process.flank_friction"))
        self.h_ref_um = (p.f("process.calibration_feed_mm_per_min") * 1000.0 / 60.0) / (
            self.flutes * p.f("process.calibration_rpm") / 60.0)
        vb = p.f("tool.wear_land_um")
        self.runout = self._runout(p)
        self.axis_z_um = LARGE_GROOVE_AXIS_Z_MM * 1000.0
        self.station_x_um = LARGE_GROOVE_STATION_X_MM * 1000.0
        r_rough = LARGE_GROOVE_ROUGH_RADIUS_MM * 1000.0
        ka, kr, _, _ = tool_stiffness_n_per_m(p, "3.0mm")
        rough_thrust = ChipLinearThrust.clayton(r_rough, vb, self.material)
        flat = CrossSection.flat(self.axis_z_um, p.f("large_groove.grid_deg"))
        if self.rough:
            self.radius_um = r_rough
            self.k_a, self.k_r = ka, kr
            self.thrust: Any = rough_thrust
            self.wave = WaveformTable(ToolGeometry(r_rough, self.tilt_deg, 0.0, vb), self.material,
                                      reference_chip_um=self.h_ref_um, max_depth_um=800.0)
            self.section_before = flat
        else:
            self.radius_um = LARGE_GROOVE_FINISH_TOOL_RADIUS_MM * 1000.0
            self.k_a, self.k_r, _, _ = tool_stiffness_n_per_m(p, "0.8mm")
            self.thrust = ChipLinearThrust.fig2(self.h_ref_um, self.radius_um, vb, self.material)
            self.wave = WaveformTable(ToolGeometry(self.radius_um, self.tilt_deg, -90.0, vb), self.material,
                                      reference_chip_um=self.h_ref_um)
            c_rough = float(normal_compliance_um_per_n(ka, kr, self.tilt_deg, 0.0))
            self.section_before, _ = rough_cross_section_um(
                flat, radius_um=r_rough, depth_um=LARGE_GROOVE_DEPTH_MM * 1000.0, axis_z_um=self.axis_z_um,
                compliance_um_per_n=c_rough, flutes=self._flutes(0.0, math.cos(math.radians(self.tilt_deg))),
                feed_per_tooth_um=self.h_ref_um, thrust=rough_thrust)
        self.flute_phase_index = np.arange(self.flutes) * (self.wave.n_angle // self.flutes)
        dt = self.tick_ns * 1e-9
        zeta, tau = p.f("loadcell.damping_ratio"), p.f("loadcell.time_constant_s")
        self.lc_filters = [Machine._loadcell_tf(p.f("loadcell.natural_hz_xy"), zeta, tau, dt),
                           Machine._loadcell_tf(p.f("loadcell.natural_hz_z"), zeta, tau, dt)]
        self.noise_rms_v = p.f("loadcell.noise_rms_v")
        self.dropout_ns = (0, 0)  # no force drop-out in this rig
        self.log_step = p.i("machine.log_decimation")

    def _runout(self, p: Params) -> tuple[float, float, float]:
        """(TIR µm, phase deg, flute offset µm): tool 1 from tool.*, tool 2 seeded within 8–10 µm."""
        if p.i("machine.tool_instance") == 1:
            return p.f("tool.runout_um"), p.f("tool.runout_phase_deg"), p.f("tool.flute_offset_um")
        return (*second_tool_runout(p.i("machine.seed")), p.f("tool.flute_offset_um"))

    def _flutes(self, gamma_rad: float, feed_factor: float) -> Flutes:
        cos_t = math.cos(math.radians(self.tilt_deg)) * math.cos(gamma_rad)
        return flutes_at(self.flutes, *self.runout[:2], self.runout[2], feed_factor,
                         math.sqrt(max(0.0, 1.0 - cos_t * cos_t)))

    def reset(self) -> None:
        p = self.params
        self.state = DeviceState.READY
        self.t_ns = 0
        seed_load_cell(self, p)  # noise and drift exactly as the thesis machine's
        self.anchor = (0, np.array([p.f(f"axis.{a}.initial_um") for a in "xyz"]) * 1e-6, np.zeros(3), np.zeros(3))
        self.next_change = 0
        self.f_mean = np.zeros(3)
        self.rpm = p.f("spindle.speed_rpm")
        self.spin_anchor_ns, self.spin_anchor_rad = 0, 0.0
        self.next_pass = 0
        self.next_tick = 0
        self.next_enc = 0
        self.section = self.section_before.copy()
        self.x_grid_um = np.arange(X_RANGE_UM[0], X_RANGE_UM[1] + 0.5, 1.0)
        self.centreline_um = np.zeros(self.x_grid_um.size)  # material height along y = 0 (rough pass)
        self.cut_flutes = self._flutes(0.0, math.cos(math.radians(self.tilt_deg)))
        self.chips = self.cut_flutes.chips_um(0.0)
        self.lc_state = [np.zeros((len(self.lc_filters[0][1]) - 1, 2)),
                         np.zeros((len(self.lc_filters[1][1]) - 1, 1))]
        self.saturated = np.zeros(3, dtype=np.int64)
        self._sat_noted = False
        self._ticks_logged = 0  # internal ticks handed to the process table's chunks so far
        self._process_log = self.logbook.table("process", {"tick_t": (), "force": (3,), "gamma": (), "d_nom": ()},
                                               self._process_columns)
        self._slide_log = self.logbook.table("slide", {"slide_t": (), "slide_um": (3,)}, _slide_columns)
        self._pass_log = self.logbook.table("pass", dict.fromkeys(_PASS_FIELDS), _pass_columns)

    # --- events ------------------------------------------------------------------------

    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        if isinstance(event, Conditions):
            t = max(t_ns, self.t_ns)
            self.spin_anchor_rad += self._omega() * (t - self.spin_anchor_ns) * 1e-9
            self.spin_anchor_ns = t
            self.rpm = float(event.spindle_rpm)
            self.next_pass = self._pass_index_after(t)
        elif isinstance(event, Control) and event.command in (Command.STOP, Command.ABORT):
            self.state = DeviceState.DONE
            outputs.note(t_ns, f"machine: {event.command.name} -> done")

    def _omega(self) -> float:
        return 2 * math.pi * self.rpm / 60.0

    def _pass_time(self, m: int) -> int | None:
        w = self._omega()
        if w <= 0:
            return None
        return self.spin_anchor_ns + round((m * 2 * math.pi / self.flutes - self.spin_anchor_rad) / w * 1e9)

    def _pass_index_after(self, t_ns: int) -> int:
        m = math.ceil(self.spin_anchor_rad / (2 * math.pi / self.flutes) - 1e-9)
        while (tp := self._pass_time(m)) is not None and tp < t_ns:
            m += 1
        return m

    # --- time advance ------------------------------------------------------------------

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        if self.state is DeviceState.READY:
            self.state = DeviceState.RUNNING
        while self.t_ns < t_end_ns:
            tp = self._pass_time(self.next_pass)
            t1 = t_end_ns if tp is None else min(t_end_ns, max(tp, self.t_ns))
            if t1 > self.t_ns:
                self._chunk(t1, inputs, outputs)
                self.t_ns = t1
            if tp is not None and tp <= self.t_ns and tp < t_end_ns:
                self._pass(tp, inputs)
                self.next_pass += 1

    def _anchors(self, t1: int, inputs: Inputs) -> list[tuple[int, ArrayF, ArrayF, ArrayF]]:
        """Hold intervals up to ``t1``: (start ns, x m, v m/s, a m/s²), one per servo change instant."""
        segs = [self.anchor]
        ps, lat = self.servo_period_ns, self.servo_latency_ns
        m1 = max(self.next_change, -(-(t1 - lat) // ps))
        if m1 > self.next_change:
            times = np.arange(self.next_change, m1, dtype=np.int64) * ps + lat
            volts = inputs.sample("servo", times)
            for i, t_c in enumerate(times.tolist()):
                t0, x0, v0, a0 = segs[-1]
                x, v = _propagate(x0, v0, a0, self.p_axis, np.array([(t_c - t0) * 1e-9]))
                segs.append((t_c, x[0], v[0], self.k_axis * volts[i] + self.f_mean / self.m_axis))
            self.next_change = m1
            self.anchor = segs[-1]
        return segs

    def _state_at(self, times: npt.NDArray[np.int64], inputs: Inputs) -> tuple[ArrayF, ArrayF]:
        """Slide positions (µm) and velocities (µm/s), (n, 3), at ``times`` (< the next servo change)."""
        segs = self._anchors(int(times.max()) + 1, inputs) if times.size else [self.anchor]
        st = np.array([s[0] for s in segs], dtype=np.int64)
        k = np.searchsorted(st, times, side="right") - 1
        k = np.maximum(k, 0)
        x0 = np.array([s[1] for s in segs])[k]
        v0 = np.array([s[2] for s in segs])[k]
        a0 = np.array([s[3] for s in segs])[k]
        x, v = _propagate(x0, v0, a0, self.p_axis, np.asarray((times - st[k]) * 1e-9, dtype=np.float64))
        return x * 1e6, v * 1e6

    def _geometry(self, pos_um: ArrayF) -> tuple[ArrayF, ArrayF, ArrayF]:
        """(nominal depth along the normal µm, γ of the normal rad, ball-centre radius µm) per row."""
        if self.rough:
            n = pos_um.shape[0]
            x = pos_um[:, 0]
            q = np.concatenate((x - READ_X_UM, x + READ_X_UM))
            h = np.interp(q, self.x_grid_um, self.centreline_um)
            return np.maximum(h[:n], h[n:]) - pos_um[:, 2], np.zeros(n), np.full(n, np.nan)
        cy = pos_um[:, 1]
        cz = pos_um[:, 2] + self.radius_um - self.axis_z_um
        rho_c = np.hypot(cy, cz)
        gamma = np.arctan2(cy, -cz)
        off = math.radians(READ_OFFSET_DEG)
        stock = np.minimum(self.section.at(gamma - off), self.section.at(gamma + off))
        return rho_c + self.radius_um - stock, gamma, rho_c

    def _cut(self, pos_um: ArrayF) -> tuple[ArrayF, ArrayF, ArrayF, ArrayF, ArrayF]:
        """Per row and flute: (thrust N, depth cut µm, compliance µm/N), plus d_nom and γ per row."""
        d_nom, gamma, _ = self._geometry(pos_um)
        comp = normal_compliance_um_per_n(self.k_a, self.k_r, self.tilt_deg, gamma)[:, None]
        chips = np.broadcast_to(self.chips, (d_nom.size, self.flutes))
        reach = self.cut_flutes.reach_um[None, :]
        depth, force = solve_coupled_depth_um(d_nom[:, None] + reach, chips, comp, self.thrust)
        return force, depth, np.broadcast_to(comp, force.shape), d_nom, gamma

    def _to_machine(self, local: ArrayF, gamma: ArrayF) -> ArrayF:
        """Local (feed, lateral, normal) force on the tool -> machine (x, y, z) axes.

        Rough: feed = +x, lateral = +y, normal = +z. Finish (sweep toward +γ): feed =
        t(γ) = (0, cos γ, sin γ), normal = −m = (0, −sin γ, cos γ), lateral = −x (right-handed).
        """
        if self.rough:
            return local
        c, s = np.cos(gamma), np.sin(gamma)
        out = np.empty_like(local)
        out[..., 0] = -local[..., 1]
        out[..., 1] = local[..., 0] * c - local[..., 2] * s
        out[..., 2] = local[..., 0] * s + local[..., 2] * c
        return out

    def _chunk(self, t1: int, inputs: Inputs, outputs: Outputs) -> None:
        k0, k1 = self.next_tick, -(-t1 // self.tick_ns)
        j0, j1 = self.next_enc, -(-t1 // self.enc_period_ns)
        tick_t = np.arange(k0, k1, dtype=np.int64) * self.tick_ns
        enc_t = np.arange(j0, j1, dtype=np.int64) * self.enc_period_ns
        all_t = np.concatenate((tick_t, enc_t))
        if all_t.size == 0:
            return
        pos, _ = self._state_at(all_t, inputs)
        self.next_tick, self.next_enc = k1, j1
        nt = tick_t.size
        if nt:
            force, depth, _, d_nom, gamma = self._cut(pos[:nt])
            wv = self.wave
            turns = (self.spin_anchor_rad + self._omega() * (tick_t - self.spin_anchor_ns) * 1e-9) * (
                wv.n_angle / (2 * np.pi))
            ia = (turns[:, None] - self.flute_phase_index + 0.5).astype(np.intp) % wv.n_angle
            shape = wv.lookup_index(np.minimum(depth, wv.max_depth_um), ia)  # (n, N, 3)
            local = (force[:, :, None] * shape).sum(axis=1)
            f_xyz = self._to_machine(local, gamma)
            self._loadcell(tick_t, k0, f_xyz, outputs)
            self._process_log.append(tick_t, f_xyz, gamma, d_nom)
        if enc_t.size:
            enc_um = pos[nt:]
            outputs.emit("encoder", np.rint(enc_um / self.um_per_count))
            self._slide_log.append(enc_t, enc_um)

    def _pass(self, t_ns: int, inputs: Inputs) -> None:
        """Tooth pass: the flute stamps the ball at its deflected position; chips and mean force update."""
        pos, vel = self._state_at(np.array([t_ns], dtype=np.int64), inputs)
        j = self.next_pass % self.flutes
        force, depth, comp, d_nom, gamma = self._cut(pos)
        f_j, c_j, g = float(force[0, j]), float(comp[0, j]), float(gamma[0])
        defl = f_j * c_j
        reach = float(self.cut_flutes.reach_um[j])
        if self.rough:
            dx = float(pos[0, 0]) - self.station_x_um
            r_eff = self.radius_um + reach
            if self.chips[j] >= 0 and f_j > 0:
                if abs(dx) < r_eff:
                    zc = float(pos[0, 2]) + self.radius_um + defl - self.axis_z_um
                    self.section.stamp(abs(zc), 0.0 if zc <= 0 else math.pi, math.sqrt(r_eff * r_eff - dx * dx),
                                       None)
                self._stamp_centreline(float(pos[0, 0]), float(pos[0, 2]) + defl - reach, r_eff)
            speed = abs(float(vel[0, 0]))
            feed_factor = math.cos(math.radians(self.tilt_deg))
        else:
            _, _, rho_c = self._geometry(pos)
            if self.chips[j] >= 0 and f_j > 0:
                self.section.stamp(float(rho_c[0]) - defl, g, self.radius_um + reach, math.radians(STAMP_HALF_DEG))
            speed = math.hypot(float(vel[0, 1]), float(vel[0, 2]))
            u_t = math.cos(math.radians(self.tilt_deg)) * math.sin(g)
            feed_factor = math.sqrt(max(0.0, 1.0 - u_t * u_t))
        # chips for the next tooth period from the feed speed along the path (µm per tooth)
        rev_per_s = self.rpm / 60.0
        ft = speed / (self.flutes * rev_per_s) if rev_per_s > 0 else 0.0
        self.cut_flutes = self._flutes(g, feed_factor)
        self.chips = self.cut_flutes.chips_um(ft) if rev_per_s > 0 else np.full(self.flutes, -1.0)
        mean_local = (force[0, :, None] * self.wave.per_depth(self.wave.mean, np.minimum(
            depth[0], self.wave.max_depth_um))).sum(axis=0)
        self.f_mean = self._to_machine(mean_local[None, :], gamma)[0]  # acts on the tool slide (machine.py)
        self._pass_log.append(t_ns, float(j), g, f_j, defl, float(depth[0, j]), float(d_nom[0]), float(pos[0, 0]))

    def _stamp_centreline(self, x_um: float, bottom_um: float, radius_um: float) -> None:
        """Rough pass: the ball's lower profile ``bottom + R − √(R² − Δx²)`` along the centreline."""
        i0 = max(0, math.floor(x_um - STAMP_X_UM - self.x_grid_um[0]))
        i1 = min(self.x_grid_um.size, math.ceil(x_um + STAMP_X_UM - self.x_grid_um[0]) + 1)
        if i1 <= i0:
            return
        dx = self.x_grid_um[i0:i1] - x_um
        view = self.centreline_um[i0:i1]
        np.minimum(view, bottom_um + radius_um - np.sqrt(np.maximum(radius_um**2 - dx * dx, 0.0)), out=view)

    def _loadcell(self, tick_t: npt.NDArray[np.int64], k0: int, force_n: ArrayF, outputs: Outputs) -> None:
        """Load-cell dynamics at the internal tick, then gain, drift, noise at the force rate
        (the thesis machine's chain, :func:`firmware_sim.machine.emit_load_cell`; no drop-out)."""
        emit_load_cell(self, tick_t, k0, force_n, outputs)

    # --- results -----------------------------------------------------------------------

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Logged arrays (units in the names).

        Per internal tick (every ``machine.log_decimation``-th): ``process_t_s``,
        ``force_true_n`` (n, 3) force on the tool before the load cell, ``gamma_rad`` the
        normal's sweep angle, ``depth_nominal_um``. Per encoder sample: ``slide_t_s``,
        ``slide_um`` (n, 3). Per tooth pass: ``pass_t_s``, ``pass_flute``, ``pass_gamma_rad``,
        ``pass_force_n`` (thrust along the normal), ``pass_deflection_um``, ``pass_depth_um``,
        ``pass_depth_nominal_um``, ``pass_x_um``. Section: ``section_gamma_rad``,
        ``section_radius_um`` (now), ``section_before_um``; ``tool_stiffness_n_per_m`` (k_a, k_r).
        """
        return self.logbook.result({
            "section_gamma_rad": self.section.gamma_rad.copy(),
            "section_radius_um": self.section.rho_um.copy(),
            "section_before_um": self.section_before.rho_um.copy(),
            "tool_stiffness_n_per_m": np.array([self.k_a, self.k_r]),
            "saturated_samples": self.saturated.astype(np.float64),
        })

    def _process_columns(self, raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        """Every ``log_step``-th internal tick of the run (counted from the first), chunk by chunk."""
        sl = slice((-self._ticks_logged) % self.log_step, None, self.log_step)
        self._ticks_logged += len(raw["tick_t"])
        return {
            "process_t_s": raw["tick_t"][sl] * 1e-9,
            "force_true_n": raw["force"][sl],
            "gamma_rad": raw["gamma"][sl],
            "depth_nominal_um": raw["d_nom"][sl],
        }


def _slide_columns(raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
    return {"slide_t_s": raw["slide_t"] * 1e-9, "slide_um": raw["slide_um"]}


def _pass_columns(raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
    out = {key: raw[key].copy() for key in _PASS_FIELDS[1:]}
    out["pass_t_s"] = raw["pass_t"] * 1e-9
    return out


def _propagate(x: ArrayF, v: ArrayF, a: ArrayF, p: ArrayF, h_s: ArrayF) -> tuple[ArrayF, ArrayF]:
    """Exact slide state after h s of constant acceleration input a: ``ẍ = a − p·ẋ`` per axis."""
    h = np.asarray(h_s, dtype=np.float64).reshape(-1, 1)
    decay, e1, e2 = zoh_terms(p, h)
    return x + v * e1 + a * e2, v * decay + a * e1


#: One row per tooth pass: its time (ns), then the logged columns.
_PASS_FIELDS = ("pass_t", "pass_flute", "pass_gamma_rad", "pass_force_n", "pass_deflection_um", "pass_depth_um",
                "pass_depth_nominal_um", "pass_x_um")

__all__ = ["TOOL2_NORMAL_N_PER_M", "TOOLS", "LargeGrooveMachine", "tool_stiffness_n_per_m"]
