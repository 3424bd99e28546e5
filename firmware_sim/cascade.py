"""The PMAC-like CNC controller in cascade mode: position PID -> velocity PID per axis.

Tera et al. (2014, §3, Fig. 4 and 6) control each Haas MiniMill feed axis with a
discrete position PID (K_PP, K_IP, K_DP) whose output is the command of a discrete
velocity PID (K_PV, K_IV, K_DV) driving a torque-controlled PMSM, fed by a trapezoidal
kinematic generator. They compare the factory tuning (milling) with one for incremental
forming (ASPIF). :class:`CascadeController` is that controller as a device on the bus
(node ``pmac``) against :class:`firmware_sim.feed_drive.FeedDrive`.

Interface (wires of :func:`protocols.feed_drive_wires.feed_drive_harness`)
---------------------------------------------------------------------------
inputs   ``drive_encoder`` (3 ch counts), ``drive_status`` (3 ch status bytes)
outputs  ``torque_cmd`` (3 ch volts, the wire's N·m/V), one sample per servo tick; the
         servo rate is the ``torque_cmd`` wire's rate.

Control law, per axis, at servo tick k (period T; angles of the motor in rad,
θ = x·2π/p; gains in the units below)::

    e_k    = θ_ref,k − θ_k                                   position error
    ω_k    = (θ_k − θ_k−1)/T                                 velocity from encoder counts
    ω*_k   = K_PP·[e_k + K_IP·2⁻²³·Σe − (K_DP/128)·(θ_k − θ_k−1)] + k_vff·ω_ref,k
    τ_k    = 2π·J_set·[K_PV·(b·ω*_k − ω_k) + K_IV·Σ(ω*_j − ω_j)·T − K_PV·(K_DV/128)·(ω_k − ω_k−1)]

Gain units and why (docs/validation-feed-drive.md §"Gain units"):

* K_PP in 1/s: the position-loop gain ("K_v factor") of every CNC; 40/s is the Yaskawa
  Σ-V factory Pn102, and v/K_PP is the ramp following error.
* K_PV in Hz, normalised by the inertia setting J_set (Yaskawa Pn100 with Pn103 set):
  the velocity loop's bandwidth. Yaskawa's rigidity table recommends 50–70 Hz for
  machines directly driving ball screws and 10–20 Hz for low-rigidity machines: the
  paper's 60 and "15, recommended by the manufacturer for low-rigidity systems".
* K_IV = K_PV/T_IV in Hz/s (eq. 13) with T_IV = c/(2π·K_PV) (eq. 12, digits lost;
  c = 4 is Yaskawa's Σ-V guideline Pn101 = 4000/(2π·Pn100) ms). With the I-P form
  (b = 0, Yaskawa's alternative to PI) the velocity loop on a pure inertia is then
  critically damped (s² + ω_v·s + ω_v²/4: both poles at ω_v/2): no overshoot, as the
  paper's Fig. 8 shows. A PI loop (b = 1) on an integrator *must* overshoot a step
  (the error integral of a type-2 loop is zero), whatever c.
* K_IP, K_DP, K_DV in Delta Tau PMAC servo-filter units (Ixx33: integral of the error
  per servo cycle × 2⁻²³, Ixx31: velocity in counts per servo cycle × 1/128), relative
  to their loop's proportional gain. In SI (1/s², s) K_IP = 64 would give the forming
  tuning a 0.3 mm overshoot and the milling tuning a 60 µm one — the position integral
  of a type-2 loop must cancel the whole ramp following error after the stop — and
  K_DP = 500 s would be a 12.5 s derivative time: neither is a factory tuning. In PMAC
  units they are minor terms, which is why the paper could leave them unchanged.
  ``pmac.integrate_at_rest_only`` (PMAC Ixx34 = 1, its default) integrates the position
  error only while the commanded velocity is zero.
* The text's own convention (Table 1 calls all six "gains"; eq. 13 makes K_IV = K_PV/T_IV a
  parallel gain; Fig. 6: "the same structure" for both loops) would make K_IP = 64 a parallel
  integral gain in 1/s² — but K_DP = 500 read the same way multiplies the velocity loop's gain
  by 501, which no loop survives, and K_IP = 64 1/s² with K_PP = 4 is a ζ ≈ 0.25 position loop
  that rings for seconds after the move (steady-state errors the paper says are absent). That
  reading is a sensitivity case, not the default (docs/validation-feed-drive.md §5–6).

The failsafe: when any axis's ``drive_status`` carries OVERLOAD, the controller halts
every axis at once (the references freeze where they are and the loops hold them),
holds ``pmac.halt_hold_s`` and ends in FAULT.

:func:`run_bus_free` runs devices in lock step without a bus (same numbers as the node
runtime), :func:`feed_drive_summary` / :func:`hemisphere_summary` reduce the logs.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_sim.base import (
    Device,
    DeviceState,
    Inputs,
    Outputs,
    Param,
    ParamError,
    Params,
    ParamValue,
    pin_in,
    pin_out,
)
from firmware_sim.feed_drive import AXES, MASS_KG, PEAK_TORQUE_NM, axis_inertia_kg_m2
from firmware_sim.trajectory import PathProgram, Phase, hemisphere_program, step_program
from protocols.errors import HarnessError
from protocols.feed_drive_wires import DriveStatus
from protocols.frames import Event, EventCodec, Fault, StreamCodec
from protocols.wires import Harness, StreamWire, WireKind

#: PMAC servo-filter normalisation: integral gain × 2⁻²³ per servo cycle (Ixx33) …
KI_SCALE = 2.0**-23
#: … and derivative gain × 1/128 per servo cycle (Ixx31).
KD_SCALE = 1.0 / 128.0


class Tuning(enum.Enum):
    MILLING = "milling"  # factory settings
    FORMING = "forming"  # retuned for incremental forming (ASPIF)
    CUSTOM = "custom"  # the pmac.k_* parameters


class Program(enum.Enum):
    STEP = "step"  # the paper's linear displacement on pmac.move_axis
    VELOCITY_STEP = "velocity-step"  # velocity loop alone, velocity step on pmac.move_axis (Fig. 8)
    HEMISPHERE = "hemisphere"  # XY circles at equal Z steps (§4)
    HOLD = "hold"  # hold position


#: (K_PP 1/s, K_IP PMAC, K_DP PMAC, K_PV Hz, K_DV PMAC) of the paper's two tunings (§3).
PAPER_TUNINGS: dict[Tuning, tuple[float, float, float, float, float]] = {
    Tuning.MILLING: (40.0, 64.0, 500.0, 60.0, 0.1),
    Tuning.FORMING: (4.0, 64.0, 500.0, 15.0, 0.1),
}


def t_iv_s(k_pv_hz: float, numerator: float = 4.0) -> float:
    """Velocity-loop integral time, eq. 12 (reconstructed): T_IV = c/(2π·K_PV) in s."""
    if not (k_pv_hz > 0 and numerator > 0):
        raise ParamError(f"t_iv_s: K_PV ({k_pv_hz} Hz) and the numerator ({numerator}) must be > 0")
    return numerator / (2.0 * math.pi * k_pv_hz)


@dataclass(frozen=True)
class CascadeGains:
    """Gains of one cascade (units: see the module docstring)."""

    k_pp: float  # 1/s
    k_ip: float  # PMAC Ixx33 units (× 2⁻²³ per servo cycle)
    k_dp: float  # PMAC Ixx31 units (× 1/128 per servo cycle)
    k_pv: float  # Hz
    k_iv: float  # Hz/s  (eq. 13: K_PV / T_IV)
    k_dv: float  # PMAC units, relative to K_PV

    @property
    def t_iv_s(self) -> float:
        return self.k_pv / self.k_iv if self.k_iv > 0 else math.inf

    @classmethod
    def from_params(cls, p: Mapping[str, ParamValue]) -> CascadeGains:
        tuning = Tuning(str(p["pmac.tuning"]))
        if tuning is Tuning.CUSTOM:
            kpp, kip, kdp, kpv, kdv = (float(p[f"pmac.{k}"]) for k in ("k_pp", "k_ip", "k_dp", "k_pv", "k_dv"))
            kiv = float(p["pmac.k_iv"])
        else:
            kpp, kip, kdp, kpv, kdv = PAPER_TUNINGS[tuning]
            kiv = 0.0
        if kiv == 0.0 and kpv > 0:
            tiv = float(p["pmac.t_iv_s"]) or t_iv_s(kpv, float(p["pmac.t_iv_numerator"]))
            kiv = kpv / tiv
        return cls(kpp, kip, kdp, kpv, kiv, kdv)


def _axis_params(a: str) -> tuple[Param, ...]:
    return (
        Param(f"pmac.{a}.inertia_kg_m2", axis_inertia_kg_m2(a, MASS_KG[a]), "kg*m^2", 1e-6, 10.0,
              f"{a}: inertia setting J_set of the velocity loop (Yaskawa Pn103: J_M x (1 + ratio))",
              source="the drive's nominal equivalent inertia (firmware_sim.feed_drive)"),
    )


class CascadeController(Device):
    """Position PID -> velocity PID per axis, a path generator, and the CNC's overload halt."""

    name = "pmac"
    PINS = (
        pin_in("drive_encoder", WireKind.ENCODER, 3, "x, y, z motor encoders (counts)"),
        pin_in("drive_status", WireKind.DISCRETE, 3, "drive status flags per axis"),
        pin_out("torque_cmd", WireKind.ANALOG, 3, "x, y, z torque commands (volts)"),
    )
    PARAMS = (
        Param("pmac.servo_hz", 4000.0, "Hz", 100.0, 20_000.0,
              "servo rate: torque_cmd and drive_encoder run at it (the harness is built from it)",
              source="modelling choice: 4 kHz CNC servo loop over CAN (docs/validation-feed-drive.md)"),
        Param("pmac.tuning", Tuning.MILLING.value, choices=tuple(t.value for t in Tuning),
              doc="gain set: the paper's milling (factory) or forming tuning, or pmac.k_*",
              source="Tera et al. 2014 §3"),
        Param("pmac.k_pp", 40.0, "1/s", 0.0, 1e4, "custom: position proportional gain K_PP"),
        Param("pmac.k_ip", 64.0, "PMAC Ixx33", 0.0, 1e9, "custom: position integral gain K_IP"),
        Param("pmac.k_dp", 500.0, "PMAC Ixx31", 0.0, 1e6, "custom: position derivative gain K_DP"),
        Param("pmac.k_pv", 60.0, "Hz", 0.0, 2000.0, "custom: velocity proportional gain K_PV"),
        Param("pmac.k_iv", 0.0, "Hz/s", 0.0, 1e7, "custom: velocity integral gain K_IV (0 = from T_IV, eq. 12-13)"),
        Param("pmac.k_dv", 0.1, "PMAC", 0.0, 1e6, "custom: velocity derivative gain K_DV"),
        Param("pmac.t_iv_numerator", 4.0, "", 0.1, 100.0, "eq. 12: T_IV = c / (2 pi K_PV), this is c",
              source="reconstruction: Yaskawa Sigma-V guideline Pn101 = 4000/(2 pi Pn100) ms"),
        Param("pmac.t_iv_s", 0.0, "s", 0.0, 10.0, "velocity integral time T_IV (0 = eq. 12)",
              source="e.g. 0.020 = Yaskawa factory Pn101 (sensitivity of the lost factory K_IV)"),
        Param("pmac.velocity_setpoint_weight", 0.0, "", 0.0, 1.0,
              "b: 0 = I-P velocity loop (no step overshoot), 1 = PI on the error",
              source="structure choice (Yaskawa/Fanuc I-P); see module docstring"),
        Param("pmac.integrate_at_rest_only", True, doc="position integral only while the reference is at rest",
              source="PMAC Ixx34 = 1 (its default)"),
        Param("pmac.velocity_ff", 0.0, "", 0.0, 1.5, "velocity feed-forward fraction",
              source="0: Table 1 lists every panel parameter of the loops and no feed-forward gain (the "
                     "kinematic generator's velocity output, Fig. 4-5, is a sensitivity case)"),
        Param("pmac.torque_limit_nm", PEAK_TORQUE_NM, "N*m", 0.1, 100.0, "torque command limit (M_max)"),
        Param("pmac.screw_lead_mm", 6.0, "mm", 0.1, 100.0, "ball-screw lead (mm of slide per motor rev)"),
        *[p for a in AXES for p in _axis_params(a)],
        Param("pmac.program", Program.STEP.value, choices=tuple(p.value for p in Program), doc="motion program"),
        Param("pmac.move_axis", "x", choices=AXES, doc="axis of the step / velocity-step programs"),
        Param("pmac.move_mm", 2.0, "mm", -500.0, 500.0, "step program displacement", source="Tera et al. 2014 §3"),
        Param("pmac.feed_mm_per_min", 240.0, "mm/min", 0.1, 20_000.0, "feed F", source="Tera et al. 2014 §3"),
        Param("pmac.accel_m_per_s2", 2.68, "m/s^2", 0.001, 100.0, "path acceleration a", source="Tera et al. 2014 §3"),
        Param("pmac.move_start_s", 0.0, "s", 0.0, 100.0, "start of the first move"),
        Param("pmac.velocity_step_mm_per_min", 240.0, "mm/min", -20_000.0, 20_000.0, "velocity-step program: step size"),
        Param("pmac.hemisphere_radius_mm", 3.0, "mm", 0.1, 500.0, "hemisphere program: radius R"),
        Param("pmac.hemisphere_z_step_mm", 0.5, "mm", 0.01, 50.0, "hemisphere program: Z step between contours"),
        Param("pmac.hemisphere_contours", 2, "", 1, 1000, "hemisphere program: number of circles"),
        Param("pmac.settle_s", 2.0, "s", 0.0, 100.0, "run on after the program's last move (settling)"),
        Param("pmac.stop_after_s", 0.0, "s", 0.0, 1e5, "end the run at this time (0 = program end + settle)"),
        Param("pmac.halt_hold_s", 0.05, "s", 0.0, 10.0, "after an overload halt, hold this long, then end (FAULT)"),
    )

    # -- set-up ---------------------------------------------------------------------------
    def reset(self) -> None:
        p = self.params
        h = self.harness
        self._w_cmd = h.wire("torque_cmd")
        self._w_enc = h.wire("drive_encoder")
        self._w_stat = h.wire("drive_status")
        self.period_ns = self._w_cmd.period_ns
        if self.period_ns != round(1e9 / p.f("pmac.servo_hz")) or self._w_enc.period_ns != self.period_ns:
            raise HarnessError(
                f"pmac.servo_hz = {p.f('pmac.servo_hz'):g} Hz but torque_cmd runs at {self._w_cmd.rate_hz:g} Hz and "
                f"drive_encoder at {self._w_enc.rate_hz:g} Hz: build the harness with "
                "feed_drive_harness_from_params(params) (or feed_drive_harness(servo_hz=...))"
            )
        self.T = self.period_ns * 1e-9
        self.lead_mm = p.f("pmac.screw_lead_mm")
        self.rad_per_mm = 2.0 * math.pi / self.lead_mm
        self.rad_per_count = self._w_enc.units_per_count * 1e-3 * self.rad_per_mm
        self.volts_per_nm = 1.0 / self._w_cmd.units_per_volt
        self.gains = CascadeGains.from_params(p)
        self.b = p.f("pmac.velocity_setpoint_weight")
        self.at_rest_only = p.b("pmac.integrate_at_rest_only")
        self.vff = p.f("pmac.velocity_ff")
        self.tau_max = p.f("pmac.torque_limit_nm")
        self.J = [p.f(f"pmac.{a}.inertia_kg_m2") for a in AXES]
        self.program_kind = Program(p.s("pmac.program"))
        self.move_axis = AXES.index(p.s("pmac.move_axis"))
        self.path = program_path(p)
        self.t_stop_ns = round(run_duration_s(p) * 1e9)
        self.v_step = p.f("pmac.velocity_step_mm_per_min") / 60.0 * self.rad_per_mm
        self.t_vstep_ns = round(p.f("pmac.move_start_s") * 1e9)
        self.halt_hold_ns = round(p.f("pmac.halt_hold_s") * 1e9)
        # state
        self.k = 0
        self.theta_prev: list[float] | None = None
        self.omega_prev = [0.0, 0.0, 0.0]
        self.ie = [0.0, 0.0, 0.0]  # Σ position error (rad·cycles)
        self.iv = [0.0, 0.0, 0.0]  # ∫ velocity error dt (rad)
        self.halted_at_ns: int | None = None
        self.hold_ref: list[float] | None = None
        self.faults: list[tuple[int, Fault]] = []
        self._ref_k0 = 0
        self._ref: tuple[list[list[float]], list[list[float]], list[int], list[int]] = ([], [], [], [])
        self._rows = self.logbook.table("log", dict.fromkeys(self.LOG_COLUMNS))

    # -- events ---------------------------------------------------------------------------
    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        """Fault frames are recorded; the halt itself follows the in-band status bits (deterministic)."""
        if isinstance(event, Fault):
            self.faults.append((t_ns, event))

    # -- time advance ---------------------------------------------------------------------
    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        if self.state is DeviceState.READY:
            self.state = DeviceState.RUNNING
        k0, k1 = self.k, -(-t_end_ns // self.period_ns)
        if k1 <= k0 or self.finished:
            return
        t_ticks = np.arange(k0, k1, dtype=np.int64) * self.period_ns
        counts = inputs.sample("drive_encoder", t_ticks).tolist()
        status = inputs.sample("drive_status", t_ticks).astype(np.int64).tolist()
        ref_pos, ref_vel, phase, move = self._reference(t_ticks)
        volts: list[list[float]] = []
        for i in range(k1 - k0):
            t_ns = (k0 + i) * self.period_ns
            if self.finished:
                volts.append(volts[-1] if volts else [0.0, 0.0, 0.0])  # the DAC holds its last output
                continue
            volts.append(self._tick(t_ns, counts[i], status[i], ref_pos[i], ref_vel[i], phase[i], move[i], outputs))
        self.k = k1
        outputs.emit("torque_cmd", volts)

    _REF_BLOCK = 8192  # ticks of reference computed at once (the path is sampled in blocks)

    def _reference(self, t_ns: npt.NDArray[np.int64]) -> tuple[list[list[float]], list[list[float]],
                                                             list[int], list[int]]:
        """Reference position (rad) and velocity (rad/s) per axis, phase and move, at the ticks."""
        n = t_ns.size
        if self.path is None:
            zeros = [[0.0, 0.0, 0.0] for _ in range(n)]
            return zeros, [row[:] for row in zeros], [int(Phase.IDLE)] * n, [-1] * n
        k0 = int(t_ns[0]) // self.period_ns
        k1 = k0 + n
        if not (self._ref_k0 <= k0 and k1 <= self._ref_k0 + len(self._ref[0])):
            kb = np.arange(k0, max(k1, k0 + self._REF_BLOCK), dtype=np.int64)
            smp = self.path.sample(kb * self.period_ns * 1e-9)
            self._ref_k0 = k0
            self._ref = ((smp.pos_mm * self.rad_per_mm).tolist(), (smp.vel_mm_per_s * self.rad_per_mm).tolist(),
                         smp.phase.tolist(), smp.move.tolist())
        i0, i1 = k0 - self._ref_k0, k1 - self._ref_k0
        pos, vel, ph, mv = self._ref
        return pos[i0:i1], vel[i0:i1], ph[i0:i1], mv[i0:i1]

    def _tick(self, t_ns: int, counts: list[float], status: list[int], ref: list[float], vref: list[float],
              phase: int, move: int, outputs: Outputs) -> list[float]:
        g = self.gains
        T = self.T
        theta = [c * self.rad_per_count for c in counts]
        if self.theta_prev is None:
            self.theta_prev = theta
        if self.halted_at_ns is None and any(s & DriveStatus.OVERLOAD for s in status):
            self.halted_at_ns = t_ns
            self.hold_ref = list(ref)
            outputs.note(t_ns, "pmac: drive OVERLOAD (static torque above M_st,max): halting every axis")
        halted = self.halted_at_ns is not None
        if halted:
            assert self.hold_ref is not None  # set together with halted_at_ns
            ref, vref, phase = self.hold_ref, [0.0, 0.0, 0.0], int(Phase.IDLE)
        vstep = self.program_kind is Program.VELOCITY_STEP and not halted
        at_rest = all(v == 0.0 for v in vref)
        out: list[float] = []
        row_cmd: list[float] = []
        for a in range(3):
            th = theta[a]
            dth = th - self.theta_prev[a]
            w = dth / T
            if vstep and a == self.move_axis:
                w_cmd = self.v_step if t_ns >= self.t_vstep_ns else 0.0
            else:
                e = ref[a] - th
                if at_rest or not self.at_rest_only:
                    self.ie[a] += e
                w_cmd = g.k_pp * (e + g.k_ip * KI_SCALE * self.ie[a] - g.k_dp * KD_SCALE * dth) + self.vff * vref[a]
            ew = w_cmd - w
            iv_new = self.iv[a] + ew * T
            k2j = 2.0 * math.pi * self.J[a]
            tau = k2j * (g.k_pv * (self.b * w_cmd - w) + g.k_iv * iv_new
                         - g.k_pv * g.k_dv * KD_SCALE * (w - self.omega_prev[a]))
            if tau > self.tau_max or tau < -self.tau_max:
                sat = self.tau_max if tau > 0 else -self.tau_max
                if (tau > 0) != (ew < 0):  # conditional integration: do not wind further into the limit
                    iv_new = self.iv[a]
                tau = sat
            self.iv[a] = iv_new
            self.omega_prev[a] = w
            out.append(tau * self.volts_per_nm)
            row_cmd.append(w_cmd)
        self._rows.append(t_ns * 1e-9, *(r / self.rad_per_mm for r in ref),
                          *(v / self.rad_per_mm * 60.0 for v in vref),
                          *(x / self.rad_per_mm for x in theta), *(v / self.rad_per_mm * 60.0 for v in self.omega_prev),
                          *(v / self.rad_per_mm * 60.0 for v in row_cmd), *(o / self.volts_per_nm for o in out),
                          float(phase), float(move), 1.0 if halted else 0.0)
        self.theta_prev = theta
        if halted and t_ns >= self.halted_at_ns + self.halt_hold_ns:  # type: ignore[operator]
            self.state = DeviceState.FAULT
            self.fault_text = (f"failsafe trip: a drive reported OVERLOAD (static torque above M_st,max) at "
                               f"{self.halted_at_ns / 1e9:.4f} s; every axis halted")  # type: ignore[operator]
        elif t_ns + self.period_ns >= self.t_stop_ns:
            self.state = DeviceState.DONE
        return out

    # -- logs -----------------------------------------------------------------------------
    LOG_COLUMNS = ("t_s",
                   *(f"{a}_{q}" for q in ("ref_mm", "ref_vel_mm_per_min", "meas_mm", "vel_est_mm_per_min",
                                          "vel_cmd_mm_per_min", "torque_cmd_nm") for a in AXES),
                   "phase", "move", "halted")

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Servo-rate arrays (:attr:`LOG_COLUMNS`, time ``t_s``; positions in mm of slide, velocities
        in mm/min, torques in N·m), ``halt_t_s`` and ``fault_t_s`` (0 or 1 element each)."""
        return self.logbook.result({
            "halt_t_s": np.array([] if self.halted_at_ns is None else [self.halted_at_ns * 1e-9]),
            "fault_t_s": np.array([self.faults[0][0] * 1e-9] if self.faults else []),
        })


# -- bus-free lock-step runner -----------------------------------------------------------------
class _Link(Inputs, Outputs):
    """What one device sees of the others, without a bus: quantised samples and delayed events."""

    def __init__(self, runner: _BusFree, device: Device) -> None:
        self.r = runner
        self.dev = device

    def sample(self, wire: str, t_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        w = self.r.wires[wire]
        data, n = self.r.data[wire], self.r.n[wire]
        t = np.asarray(t_ns, dtype=np.int64)
        idx = (t - w.latency_ns) // w.period_ns
        if idx.size and int(idx.max()) >= n:
            raise RuntimeError(f"run_bus_free: {self.dev.name} read {wire!r} sample {int(idx.max())}, only {n} held")
        out = np.zeros((t.size, len(w.channels)))
        ok = idx >= 0
        out[ok] = data[idx[ok]]
        return out

    def emit(self, wire: str, values: npt.ArrayLike) -> None:
        self.r.store(wire, values)

    def send(self, frame: str, event: Event) -> None:
        ef = self.r.harness.event(frame)
        ev = EventCodec(ef).decode(EventCodec(ef).encode(event))  # what the wire carries
        for c in ef.consumers:
            self.r.events[c].append((ev.time_us * 1000 + ef.latency_ns, len(self.r.events[c]), ev))
            self.r.events[c].sort(key=lambda x: (x[0], x[1]))

    def note(self, t_ns: int, text: str) -> None:
        self.r.notes.append((t_ns, self.dev.name, text))


class _BusFree:
    def __init__(self, harness: Harness, devices: Sequence[Device]) -> None:
        self.harness = harness
        self.wires: dict[str, StreamWire] = {w.name: w for w in harness.wires}
        self.codecs = {w.name: StreamCodec(w) for w in harness.wires}
        self.data = {w.name: np.zeros((1024, len(w.channels))) for w in harness.wires}
        self.n = {w.name: 0 for w in harness.wires}
        self.events: dict[str, list[tuple[int, int, Event]]] = {d.name: [] for d in devices}
        self.notes: list[tuple[int, str, str]] = []

    def store(self, wire: str, values: npt.ArrayLike) -> None:
        codec = self.codecs[wire]
        arr = np.atleast_2d(np.asarray(values, dtype=np.float64))
        counts, _ = codec.to_counts(arr)
        vals = codec.to_wire_values(counts)
        n = self.n[wire]
        if n + len(vals) > len(self.data[wire]):
            grown = np.zeros((max(2 * len(self.data[wire]), n + len(vals)), vals.shape[1]))
            grown[:n] = self.data[wire][:n]
            self.data[wire] = grown
        self.data[wire][n:n + len(vals)] = vals
        self.n[wire] = n + len(vals)

    def horizon(self, dev: Device) -> int:
        hs = [self.n[w.name] * w.period_ns + w.latency_ns for w in self.harness.inputs_of(dev.name)]
        return min(hs) if hs else 1 << 62


def run_bus_free(harness: Harness, devices: Sequence[Device], t_end_ns: int) -> list[tuple[int, str, str]]:
    """Run ``devices`` against each other without a bus, in lock step, up to ``t_end_ns``.

    Each device is advanced as far as its inputs are known (held samples + link latency,
    as :class:`bridge.runtime.node.NodeRuntime` does); stream values go through the wires' codecs
    (16-bit DACs, int32 encoders) and events through their frame codecs, applied at
    stamp + latency. Stops at ``t_end_ns`` or when any device finishes. Returns the notes.
    """
    r = _BusFree(harness, devices)
    links = {d.name: _Link(r, d) for d in devices}
    done = {d.name: 0 for d in devices}
    for d in devices:
        d.state = DeviceState.RUNNING
    while True:
        if any(d.finished for d in devices) or all(done[d.name] >= t_end_ns for d in devices):
            return r.notes
        moved = False
        for d in devices:
            h = min(r.horizon(d), t_end_ns)
            if h <= done[d.name]:
                continue
            queue = r.events[d.name]
            while queue and queue[0][0] < h:
                t_ev, _, ev = queue.pop(0)
                if t_ev > done[d.name]:
                    d.advance(t_ev, links[d.name], links[d.name])
                    done[d.name] = t_ev
                d.on_event(t_ev, ev, links[d.name])
            d.advance(h, links[d.name], links[d.name])
            done[d.name] = h
            moved = True
            if d.finished:
                break
        if not moved:
            raise RuntimeError("run_bus_free: no device can advance (a wire without a producer among the devices?)")


# -- parameters, harness and program of a rig ------------------------------------------------
def param_value(params: Mapping[str, ParamValue], key: str) -> ParamValue:
    if key in params:
        return params[key]
    for decl in CascadeController.PARAMS:
        if decl.key == key:
            return decl.default
    raise KeyError(key)


def controller_params(values: Mapping[str, ParamValue] | None = None) -> Params:
    """Validated :class:`CascadeController` parameters (defaults overridden by ``values``)."""
    return Params(CascadeController.PARAMS, values)


def feed_drive_harness_from_params(p: Mapping[str, ParamValue]) -> Harness:
    """The feed-drive harness the parameters imply (what a rig's harness builder calls).

    Reads ``pmac.servo_hz``, ``feed_drive.status_hz``, ``feed_drive.screw_lead_mm``,
    ``feed_drive.encoder_counts_per_rev``, ``feed_drive.torque_limit_nm`` (±10 V full scale)
    and, when the rig declares them, ``node.heartbeat_hz``, ``link.latency_s``, ``bus.ceiling``,
    ``bus.drive_cmd.bitrate``, ``bus.drive_fb.bitrate``, ``bus.drive_fb.data_bitrate``.
    """
    from protocols.feed_drive_wires import feed_drive_harness

    def f(key: str, default: float) -> float:
        return float(p.get(key, default))

    return feed_drive_harness(
        servo_hz=f("pmac.servo_hz", 4000.0), status_hz=f("feed_drive.status_hz", 1000.0),
        heartbeat_hz=f("node.heartbeat_hz", 100.0), screw_lead_mm=f("feed_drive.screw_lead_mm", 6.0),
        encoder_counts_per_rev=int(f("feed_drive.encoder_counts_per_rev", 8192)),
        torque_full_scale_nm=f("feed_drive.torque_limit_nm", PEAK_TORQUE_NM),
        ceiling=f("bus.ceiling", 0.80), link_latency_s=f("link.latency_s", 100e-6),
        cmd_bitrate=int(f("bus.drive_cmd.bitrate", 1_000_000)), fb_bitrate=int(f("bus.drive_fb.bitrate", 1_000_000)),
        fb_data_bitrate=int(f("bus.drive_fb.data_bitrate", 5_000_000)),
    )


def program_path(p: Mapping[str, ParamValue]) -> PathProgram | None:
    """The reference path of ``pmac.program`` (None for the velocity-step and hold programs)."""
    def f(key: str) -> float:
        return float(param_value(p, key))

    kind = Program(str(param_value(p, "pmac.program")))
    feed, acc, t0 = f("pmac.feed_mm_per_min"), f("pmac.accel_m_per_s2"), f("pmac.move_start_s")
    if kind is Program.STEP:
        return step_program(AXES.index(str(param_value(p, "pmac.move_axis"))), f("pmac.move_mm"), feed_mm_per_min=feed,
                            accel_m_per_s2=acc, start_s=t0)
    if kind is Program.HEMISPHERE:
        return hemisphere_program(f("pmac.hemisphere_radius_mm"), f("pmac.hemisphere_z_step_mm"),
                                  int(f("pmac.hemisphere_contours")), feed_mm_per_min=feed, accel_m_per_s2=acc,
                                  start_s=t0)
    return None


def run_duration_s(p: Mapping[str, ParamValue]) -> float:
    """Simulated length of a feed-drive run: program end + ``pmac.settle_s``, capped by ``pmac.stop_after_s``."""
    path = program_path(p)
    end = path.duration_s if path is not None else float(param_value(p, "pmac.move_start_s")) + 0.2
    d = end + float(param_value(p, "pmac.settle_s"))
    stop = float(param_value(p, "pmac.stop_after_s"))
    return min(d, stop) if stop > 0 else d


def rig_params(values: Mapping[str, ParamValue] | None = None) -> Params:
    """One :class:`Params` over the controller's and the drive's declarations (as a rig holds them)."""
    from firmware_sim.feed_drive import FeedDrive

    return Params((*CascadeController.PARAMS, *FeedDrive.PARAMS), values)
