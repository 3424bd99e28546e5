"""The Haas MiniMill feed drives of Tera et al. (2014): three torque-controlled PMSM axes.

One device, three axes (x, y horizontal; z vertical, no counterweight, motor with a
holding brake), each a Yaskawa SGMGV-09ADA6C servomotor directly coupled to a 6 mm-lead
ball screw (η = 0.9) with a motor encoder of 8192 counts/rev. The cascade controller
(:mod:`firmware_sim.cascade`) closes the loops over the bus; this device is the
amplifier's current loop, the motor, the mechanics and the encoder.

Interface (wires of :func:`protocols.feed_drive_wires.feed_drive_harness`)
---------------------------------------------------------------------------
inputs
    ``torque_cmd``     3 ch volts × the wire's N·m/V: torque command per axis.
outputs
    ``drive_encoder``  3 ch counts, ⌊θ·8192/2π⌋ of each motor angle, at the wire's rate.
    ``drive_status``   3 ch :class:`~protocols.feed_drive_wires.DriveStatus` bytes.
    ``fault_feed_drive`` Fault(OVERLOAD, detail = axis 1..3, severity 2) once, when the
                       static torque of an axis first exceeds ``feed_drive.max_static_torque_nm``.

Model (per axis, motor side; SI, θ in rad)::

    k_F   = p / (2π η)                                  N·m per N of axial force at the nut
    J     = J_M (+ J_brake on z) + J_screw + m·p²/(4π² η)  equivalent inertia, eq. 2's J_t
    τ_c·dτ_m/dt = sat(τ_cmd, ±M_max) − τ_m             current loop: first-order lag,
                                                          τ_c = 1/(2π f_c)
    J·dω/dt = τ_m + τ_ext − τ_f·sgn(ω)                  stick when ω = 0 and |τ_m + τ_ext| <= τ_f
    τ_ext = k_F·(F_t + F_g)                             F_g = −m g on z (weight, no counterweight)
    τ_f   = k_F·μ m g (x, y; neglected on z, §2) + M_r  Coulomb friction + nut preload torque
    M_st  = |τ_ext| + τ_f                               static torque, eq. 1/3 without m·a

The paper's eq. 1 puts m·a in the static torque; here the slide's inertia is in J (eq. 2's
J_t is "the equivalent moment of inertia of the feed drive") and M_st excludes every
acceleration torque, so a fast start cannot trip the failsafe — as the CNC's limit
(eq. 7: M_st,max = F_max·p/(2π·0.9) = 6.66 N·m) is stated for the feed force alone.

Load profile ``paper`` (Fig. 7): on ``feed_drive.load_axis`` the static torque is
M_st(t) = 5.39 N·m for t < 0.2 s and 6.66 N·m after, resisting motion toward + (or −,
``feed_drive.paper_load_resists``): that axis's
technological force is set so that |τ_ext| + τ_f = M_st(t) exactly (its own force and
weight parameters are not added). Other axes carry their ``force_n`` (and weight on z).
A drag force ``feed_drive.drag_force_n`` opposes the XY velocity (a forming tool's
tangential force): F = −F_d·v_xy/√(|v_xy|² + v_0²), v_0 = 1 mm/min.

Failsafe: M_st > M_st,max on any axis (strictly: 6.66 N·m itself runs) latches the
OVERLOAD bit of that axis on ``drive_status`` and sends one fault frame; the CNC
(the controller) halts every axis when it reads the bit.

Numerics: the linear part (current lag + rigid body) is integrated exactly over each
plant step h with the torque command and the external torque held (ZOH), so for
inputs that change only on the step grid the result does not depend on h; Coulomb
friction is held over a step and zero crossings are resolved to the step (O(h)).
h = ``feed_drive.plant_step_us`` (25 µs) must divide the encoder and status periods.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from firmware_sim.base import (
    Device,
    Inputs,
    Outputs,
    Param,
    ParamError,
    Params,
    ParamValue,
    pin_in,
    pin_out,
)
from protocols.errors import HarnessError
from protocols.feed_drive_wires import DriveStatus
from protocols.frames import Event, Fault, FaultCode, event_stamp_us
from protocols.wires import WireKind

__all__ = [
    "AXES",
    "BRAKE_INERTIA_KG_M2",
    "MAX_STATIC_TORQUE_NM",
    "MOTOR_INERTIA_KG_M2",
    "NOMINAL_TORQUE_NM",
    "PEAK_TORQUE_NM",
    "FeedDrive",
    "LoadProfile",
    "axis_inertia_kg_m2",
    "max_feed_force_n",
    "static_torque_nm",
]

AXES = ("x", "y", "z")
#: Yaskawa SGMGV-09ADA6C (Tera et al. 2014, §2): 850 W, 5.39 N·m nominal, 13.8 N·m peak.
RATED_POWER_W = 850.0
NOMINAL_TORQUE_NM = 5.39
PEAK_TORQUE_NM = 13.8
#: Rotor inertia and holding-brake inertia, Yaskawa catalogue for the SGMGV/SGMGH-09 frame
#: (the paper's J_M and J_M + J_b digits are lost): rated angular acceleration
#: 5.39/13.9e-4 = 3880 rad/s² (x, y) and 5.39/16.0e-4 = 3370 rad/s² (z, with brake).
MOTOR_INERTIA_KG_M2 = 13.9e-4
BRAKE_INERTIA_KG_M2 = 2.1e-4
#: Ball screw: efficiency 0.9 (§2); inertia fitted so that the x axis's nominal-torque
#: acceleration M_n/J_t is the paper's ε = 2π·a/p = 2806 rad/s² (a = 2.68 m/s²), with
#: the 150 kg x slide; a 32 mm steel screw of 0.47 m has the same inertia.
SCREW_EFFICIENCY = 0.9
SCREW_INERTIA_KG_M2 = 3.79e-4
#: eq. 7–9: M_st,max = F_max·p/(2π·0.9) = 6.66 N·m on every axis (F_max ≈ 6.28 kN).
MAX_STATIC_TORQUE_NM = 6.66
#: Moving masses (modelling choice, Haas MiniMill class): x = table + fixture + blank holder,
#: y = x + saddle, z = spindle head.
MASS_KG = {"x": 150.0, "y": 250.0, "z": 180.0}
DRAG_V0_MM_PER_S = 1.0 / 60.0


class LoadProfile(enum.Enum):
    NONE = "none"
    PAPER = "paper"  # Fig. 7: 5.39 N·m, then 6.66 N·m after 0.2 s, on the load axis


def max_feed_force_n(max_static_torque_nm: float = MAX_STATIC_TORQUE_NM, lead_mm: float = 6.0,
                     efficiency: float = SCREW_EFFICIENCY) -> float:
    """F_max = 2π·η·M_st,max / p (eq. 7 solved for the force): 6277 N at the defaults."""
    return 2.0 * math.pi * efficiency * max_static_torque_nm / (lead_mm * 1e-3)


def static_torque_nm(force_n: float, *, mass_kg: float = 0.0, accel_m_per_s2: float = 0.0,
                     friction_coefficient: float = 0.0, vertical: bool = False, upward: bool = True,
                     lead_mm: float = 6.0, efficiency: float = SCREW_EFFICIENCY, preload_torque_nm: float = 0.0,
                     gravity_m_per_s2: float = 9.81) -> float:
    """Total static torque of a feed drive, eq. 1 (horizontal) and eq. 3 (vertical), in N·m.

    ``M = [F_t + m(a + μg)]·p/(2π η) + M_r`` horizontally; vertically
    ``M = [F_t + m(a ± g)]·p/(2π η) + M_r`` with + for up movements (``upward``), friction
    neglected (§2). The paper's formula, kept for reference and tests; the device's
    failsafe uses it without the m·a term (see the module docstring).
    """
    g = (gravity_m_per_s2 if upward else -gravity_m_per_s2) if vertical else friction_coefficient * gravity_m_per_s2
    return (force_n + mass_kg * (accel_m_per_s2 + g)) * lead_mm * 1e-3 / (2.0 * math.pi * efficiency) \
        + preload_torque_nm


def axis_inertia_kg_m2(axis: str, mass_kg: float, *, motor_kg_m2: float = MOTOR_INERTIA_KG_M2,
                       brake_kg_m2: float = BRAKE_INERTIA_KG_M2, screw_kg_m2: float = SCREW_INERTIA_KG_M2,
                       lead_mm: float = 6.0, efficiency: float = SCREW_EFFICIENCY) -> float:
    """Equivalent inertia at the motor shaft, J = J_M (+ J_b on z) + J_screw + m·(p/2π)²/η, in kg·m²."""
    k = lead_mm * 1e-3 / (2.0 * math.pi)
    return motor_kg_m2 + (brake_kg_m2 if axis == "z" else 0.0) + screw_kg_m2 + mass_kg * k * k / efficiency


def _axis_params(a: str) -> tuple[Param, ...]:
    return (
        Param(f"feed_drive.{a}.mass_kg", MASS_KG[a], "kg", 0.0, 5000.0,
              f"{a}: moving mass (slide, workpiece{', spindle head' if a == 'z' else ''})",
              source="modelling choice (Haas MiniMill class); x fixes J_t with the screw inertia"),
        Param(f"feed_drive.{a}.force_n", 0.0, "N", -1e5, 1e5,
              f"{a}: technological force on the slide, + pushes it toward +{a} (not used on the paper load axis)",
              source="experiment input"),
    )


class FeedDrive(Device):
    """Three feed axes: current loop, PMSM, ball screw, slide, friction, gravity, encoder, failsafe."""

    name = "feed_drive"
    PINS = (
        pin_in("torque_cmd", WireKind.ANALOG, 3, "x, y, z torque commands (volts)"),
        pin_out("drive_encoder", WireKind.ENCODER, 3, "x, y, z motor encoders (counts)"),
        pin_out("drive_status", WireKind.DISCRETE, 3, "drive status flags per axis"),
    )
    PARAMS = (
        Param("feed_drive.plant_step_us", 25.0, "us", 0.5, 250.0,
              "plant integration step; must divide the encoder and status periods",
              source="numerics: exact ZOH discretisation, converged (docs/validation-feed-drive.md)"),
        Param("feed_drive.status_hz", 1000.0, "Hz", 10.0, 20_000.0,
              "rate of the drive_status bytes (the failsafe reaches the controller within 1/rate + latency)",
              source="modelling choice: 1 kHz fits the feedback bus budget (protocols.feed_drive_wires)"),
        Param("feed_drive.screw_lead_mm", 6.0, "mm", 0.1, 100.0, "ball-screw lead p (X, Y, Z)",
              source="Tera et al. 2014 §2"),
        Param("feed_drive.screw_efficiency", SCREW_EFFICIENCY, "", 0.1, 1.0, "ball-screw efficiency η_s",
              source="Tera et al. 2014 §2 (eq. 4–9)"),
        Param("feed_drive.encoder_counts_per_rev", 8192, "counts", 1, 1 << 24, "motor encoder counts per rev",
              source="Tera et al. 2014 eq. 10: K_e = 8192/(2π) pulses/rad"),
        Param("feed_drive.motor_inertia_kg_m2", MOTOR_INERTIA_KG_M2, "kg*m^2", 1e-6, 1.0, "rotor inertia J_M",
              source="Yaskawa SGMGV-09 catalogue (paper's digits lost)"),
        Param("feed_drive.brake_inertia_kg_m2", BRAKE_INERTIA_KG_M2, "kg*m^2", 0.0, 1.0,
              "holding-brake inertia J_b (z motor only)", source="Yaskawa SGMG-09 catalogue (paper's digits lost)"),
        Param("feed_drive.screw_inertia_kg_m2", SCREW_INERTIA_KG_M2, "kg*m^2", 0.0, 1.0,
              "ball-screw + coupling inertia", source="fit: M_n/J_t,x = 2π·2.68 m/s²/p (paper's a and ε)"),
        *[p for a in AXES for p in _axis_params(a)],
        Param("feed_drive.friction_coefficient", 0.01, "", 0.0, 0.5, "guideway friction μ (x, y; z neglected)",
              source="modelling choice: linear roller guides"),
        Param("feed_drive.preload_torque_nm", 0.2, "N*m", 0.0, 5.0, "nut preload (drag) torque M_r",
              source="modelling choice: preloaded 32 mm nut + support bearings"),
        Param("feed_drive.torque_limit_nm", PEAK_TORQUE_NM, "N*m", 0.1, 100.0, "peak torque M_max",
              source="Tera et al. 2014 §2"),
        Param("feed_drive.current_loop_hz", 2000.0, "Hz", 50.0, 50_000.0,
              "current (torque) loop bandwidth f_c (first-order lag)",
              source="modelling choice: Σ-V class amplifier (paper: Simulink PMSM drive)"),
        Param("feed_drive.max_static_torque_nm", MAX_STATIC_TORQUE_NM, "N*m", 0.01, 100.0,
              "failsafe: static torque above this halts every axis (M_st,max)", source="Tera et al. 2014 eq. 7–9"),
        Param("feed_drive.gravity_m_per_s2", 9.81, "m/s^2", 0.0, 20.0, "gravity (z weight, guide friction)"),
        Param("feed_drive.load_profile", LoadProfile.PAPER.value, choices=tuple(p.value for p in LoadProfile),
              doc="technological torque profile on the load axis", source="Tera et al. 2014 Fig. 7"),
        Param("feed_drive.load_axis", "x", choices=AXES, doc="axis carrying the paper's load profile"),
        Param("feed_drive.paper_load_resists", "+", choices=("+", "-"),
              doc="the paper load resists motion toward + (default: the paper's move) or - of the load axis"),
        Param("feed_drive.paper_load_initial_nm", NOMINAL_TORQUE_NM, "N*m", 0.0, 100.0,
              "static torque from the start (M_n)", source="Tera et al. 2014 Fig. 7"),
        Param("feed_drive.paper_load_final_nm", MAX_STATIC_TORQUE_NM, "N*m", 0.0, 100.0,
              "static torque after the step (M_st,max)", source="Tera et al. 2014 Fig. 7"),
        Param("feed_drive.paper_load_step_s", 0.2, "s", 0.0, 1e4, "time of the load step",
              source="Tera et al. 2014 Fig. 7 ('after 0.2 [s]')"),
        Param("feed_drive.drag_force_n", 0.0, "N", 0.0, 1e5, "XY drag force opposing the tool velocity",
              source="experiment input (forming-hemisphere)"),
    )

    # -- set-up ---------------------------------------------------------------------------
    def reset(self) -> None:
        p = self.params
        h = self.harness
        self._w_cmd = h.wire("torque_cmd")
        self._w_enc = h.wire("drive_encoder")
        self._w_stat = h.wire("drive_status")
        self.lead_m = p.f("feed_drive.screw_lead_mm") * 1e-3
        self.cpr = p.i("feed_drive.encoder_counts_per_rev")
        upc = self.lead_m * 1e6 / self.cpr
        if not math.isclose(self._w_enc.units_per_count, upc, rel_tol=1e-12):
            raise HarnessError(
                f"feed_drive: drive_encoder carries {self._w_enc.units_per_count} um/count but the drive's "
                f"lead/counts give {upc} um/count: build the harness with the same screw_lead_mm and "
                "encoder_counts_per_rev"
            )
        self.nm_per_volt = self._w_cmd.units_per_volt
        if self._w_stat.period_ns != round(1e9 / p.f("feed_drive.status_hz")):
            raise HarnessError(
                f"feed_drive.status_hz = {p.f('feed_drive.status_hz'):g} Hz but drive_status runs at "
                f"{self._w_stat.rate_hz:g} Hz: build the harness with feed_drive_harness(status_hz=...)"
            )
        self.h_ns = round(p.f("feed_drive.plant_step_us") * 1000.0)
        for w in (self._w_enc, self._w_stat):
            if w.period_ns % self.h_ns:
                raise ParamError(
                    f"feed_drive.plant_step_us = {p.f('feed_drive.plant_step_us')} us does not divide the "
                    f"{w.name} period ({w.period_ns} ns): choose a divisor, e.g. 25, 12.5 or 5 us"
                )
        self.enc_every = self._w_enc.period_ns // self.h_ns
        self.stat_every = self._w_stat.period_ns // self.h_ns
        eta = p.f("feed_drive.screw_efficiency")
        self.k_f = self.lead_m / (2.0 * math.pi * eta)  # N*m per N
        g = p.f("feed_drive.gravity_m_per_s2")
        mu = p.f("feed_drive.friction_coefficient")
        masses = [p.f(f"feed_drive.{a}.mass_kg") for a in AXES]
        self.J = [axis_inertia_kg_m2(a, m, motor_kg_m2=p.f("feed_drive.motor_inertia_kg_m2"),
                                     brake_kg_m2=p.f("feed_drive.brake_inertia_kg_m2"),
                                     screw_kg_m2=p.f("feed_drive.screw_inertia_kg_m2"),
                                     lead_mm=self.lead_m * 1e3, efficiency=eta) for a, m in zip(AXES, masses, strict=True)]
        mr = p.f("feed_drive.preload_torque_nm")
        self.tau_f = [(mu * m * g * self.k_f if a != "z" else 0.0) + mr for a, m in zip(AXES, masses, strict=True)]
        self.tau_gravity = [-m * g * self.k_f if a == "z" else 0.0 for a, m in zip(AXES, masses, strict=True)]
        self.tau_force = [p.f(f"feed_drive.{a}.force_n") * self.k_f for a in AXES]
        self.tau_max = p.f("feed_drive.torque_limit_nm")
        self.m_st_max = p.f("feed_drive.max_static_torque_nm")
        self.profile = LoadProfile(p.s("feed_drive.load_profile"))
        self.load_axis = AXES.index(p.s("feed_drive.load_axis"))
        self.load_sign = 1.0 if p.s("feed_drive.paper_load_resists") == "+" else -1.0
        self.load_initial = p.f("feed_drive.paper_load_initial_nm")
        self.load_final = p.f("feed_drive.paper_load_final_nm")
        self.load_step_ns = round(p.f("feed_drive.paper_load_step_s") * 1e9)
        if self.profile is LoadProfile.PAPER:
            tf = self.tau_f[self.load_axis]
            if min(self.load_initial, self.load_final) < tf:
                raise ParamError(
                    f"feed_drive.paper_load_*_nm must be >= the {AXES[self.load_axis]} axis's friction torque "
                    f"{tf:.4f} N*m (the profile is the total static torque, friction included)"
                )
        self.drag_nm = p.f("feed_drive.drag_force_n") * self.k_f
        self.drag_v0 = DRAG_V0_MM_PER_S * 1e-3 * 2.0 * math.pi / self.lead_m  # rad/s at the motor
        # exact ZOH coefficients of the current lag + rigid body over one step h
        hs = self.h_ns * 1e-9
        tc = 1.0 / (2.0 * math.pi * p.f("feed_drive.current_loop_hz"))
        alpha = math.exp(-hs / tc)
        self._c = (hs, alpha, tc * (1.0 - alpha), tc * (hs - tc * (1.0 - alpha)))
        # state
        self.theta = [0.0, 0.0, 0.0]
        self.omega = [0.0, 0.0, 0.0]
        self.tau_m = [0.0, 0.0, 0.0]
        self.stuck = [True, True, True]
        self.j = 0  # next plant step index
        self.overload = [False, False, False]
        self.limited = [False, False, False]  # torque clipped since the last status sample
        self.fault_t_ns: int | None = None
        self._rows = self.logbook.table("log", dict.fromkeys(self.LOG_COLUMNS))

    # -- loads ----------------------------------------------------------------------------
    def _ext_torques(self, t_ns: int) -> tuple[list[float], list[float]]:
        """External torque τ_ext (signed) and static torque M_st per axis at t (N·m)."""
        ext = [self.tau_force[a] + self.tau_gravity[a] for a in range(3)]
        if self.drag_nm:
            wx, wy = self.omega[0], self.omega[1]
            inv = self.drag_nm / math.sqrt(wx * wx + wy * wy + self.drag_v0 * self.drag_v0)
            ext[0] -= wx * inv
            ext[1] -= wy * inv
        mst = [abs(ext[a]) + self.tau_f[a] for a in range(3)]
        if self.profile is LoadProfile.PAPER:
            a = self.load_axis
            m = self.load_initial if t_ns < self.load_step_ns else self.load_final
            ext[a] = -self.load_sign * (m - self.tau_f[a])  # resists motion; |τ_ext| + τ_f = M_st(t) exactly
            mst[a] = m
        return ext, mst

    # -- time advance ---------------------------------------------------------------------
    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        h_ns = self.h_ns
        j0, j1 = self.j, -(-t_end_ns // h_ns)
        if j1 <= j0:
            return
        t_steps = np.arange(j0, j1, dtype=np.int64) * h_ns
        cmd = (inputs.sample("torque_cmd", t_steps) * self.nm_per_volt).tolist()
        enc_out: list[list[float]] = []
        stat_out: list[list[float]] = []
        hs, alpha, c1, c2 = self._c
        th, om, tm, stuck, J, tf = self.theta, self.omega, self.tau_m, self.stuck, self.J, self.tau_f
        tmax = self.tau_max
        drag = self.drag_nm != 0.0
        loads = (self._ext_torques(0), self._ext_torques(self.load_step_ns)) if not drag else None
        step_ns = self.load_step_ns
        for i in range(j1 - j0):
            j = j0 + i
            t_ns = j * h_ns
            if loads is not None:  # piecewise constant in time: two states
                ext, mst = loads[0] if t_ns < step_ns else loads[1]
            else:
                ext, mst = self._ext_torques(t_ns)
            if j % self.enc_every == 0:
                enc_out.append([float(math.floor(th[a] * self.cpr / (2.0 * math.pi))) for a in range(3)])
                self._log(t_ns, cmd[i], ext, mst)
            for a in range(3):
                if mst[a] > self.m_st_max and not self.overload[a]:
                    self._trip(a, t_ns, mst[a], outputs)
            if j % self.stat_every == 0:
                stat_out.append([float(int(DriveStatus.OVERLOAD) * self.overload[a]
                                       | int(DriveStatus.TORQUE_LIMIT) * self.limited[a]
                                       | int(DriveStatus.STICK) * stuck[a]) for a in range(3)])
                self.limited = [False, False, False]
            u_row = cmd[i]
            for a in range(3):
                u = u_row[a]
                if u > tmax or u < -tmax:
                    u = tmax if u > 0 else -tmax
                    self.limited[a] = True
                w = om[a]
                d = tm[a] - u
                tm_new = u + d * alpha
                if stuck[a]:
                    # τ_m moves monotonically over the step: the drive torque's extremes are its ends
                    d0, d1 = tm[a] + ext[a], tm_new + ext[a]
                    if abs(d0) <= tf[a] and abs(d1) <= tf[a]:
                        tm[a] = tm_new
                        continue
                    drive = d1 if abs(d1) > tf[a] else d0
                    fric = -tf[a] if drive > 0 else tf[a]
                else:
                    fric = -tf[a] if w > 0 else tf[a]
                c = u + ext[a] + fric
                w_new = w + (c * hs + d * c1) / J[a]
                th_new = th[a] + w * hs + (0.5 * c * hs * hs + d * c2) / J[a]
                if stuck[a]:
                    if w_new * drive <= 0:  # broke away but could not accelerate against friction
                        tm[a] = tm_new
                        continue
                    stuck[a] = False
                elif w_new * w <= 0 and abs(tm_new + ext[a]) <= tf[a]:
                    # velocity reversed within the step and friction can hold: stick at the crossing
                    frac = w / (w - w_new) if w != w_new else 1.0
                    th_new = th[a] + 0.5 * w * frac * hs
                    w_new = 0.0
                    stuck[a] = True
                th[a], om[a], tm[a] = th_new, w_new, tm_new
        self.j = j1
        if enc_out:
            outputs.emit("drive_encoder", enc_out)
        if stat_out:
            outputs.emit("drive_status", stat_out)

    def _trip(self, axis: int, t_ns: int, m_st: float, outputs: Outputs) -> None:
        self.overload[axis] = True
        if self.fault_t_ns is None:
            self.fault_t_ns = t_ns
        outputs.send("fault_feed_drive", Fault(FaultCode.OVERLOAD, axis + 1, 2, event_stamp_us(t_ns)))
        outputs.note(t_ns, f"feed_drive: {AXES[axis]} static torque {m_st:.4f} N*m > {self.m_st_max} N*m: OVERLOAD")

    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        """The drive takes no commands in this rig (heartbeats only)."""

    # -- logs -----------------------------------------------------------------------------
    LOG_COLUMNS = ("t_s",
                   *(f"{a}_{q}" for q in ("pos_mm", "vel_mm_per_min", "torque_nm", "torque_cmd_nm",
                                          "ext_torque_nm", "static_torque_nm") for a in AXES))

    def _log(self, t_ns: int, cmd: list[float], ext: list[float], mst: list[float]) -> None:
        mm = self.lead_m * 1e3 / (2.0 * math.pi)
        self._rows.append(t_ns * 1e-9, *(x * mm for x in self.theta), *(w * mm * 60.0 for w in self.omega),
                          *self.tau_m, *cmd, *ext, *mst)

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Encoder-rate arrays (:attr:`LOG_COLUMNS`, time ``t_s``): true slide position (mm),
        velocity (mm/min), motor torque, commanded torque, external and static torque (N·m),
        sampled at the encoder instants before the step; ``fault_t_s`` (0 or 1 element)."""
        return self.logbook.result({"fault_t_s": np.array([] if self.fault_t_ns is None else [self.fault_t_ns * 1e-9])})


def drive_params(values: Mapping[str, ParamValue] | None = None) -> Params:
    """Validated :class:`FeedDrive` parameters (defaults overridden by ``values``)."""
    return Params(FeedDrive.PARAMS, values)
