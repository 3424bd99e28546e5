"""The Delta Tau PMAC of the reference rig, running the thesis's custom motion program.

Hood (2003) §4.1–4.3: the axes are put in dwell mode and a G-code ``while`` loop
computes the desired path, reads the encoders and the force, applies the error law
and a custom PID per axis and writes the three servo voltages — 752 times a second,
although the ACC-28A A/D board converts at 2273 Hz. This module emulates exactly
that split.

Interface
---------
inputs (wires of :func:`protocols.wires.thesis_harness`)
    ``force``    3 ch (fx, fy, fz) volts, ``force_n_per_volt`` N/V — converted by the
                 ACC-28A at ``pmac.adc_hz``.
    ``daq_out``  1 ch volts, ``daq_um_per_volt`` µm/V (the DAQ's predicted deflection or
                 predicted depth) — converted by the ACC-28A at ``pmac.adc_hz``.
    ``encoder``  3 ch (x, y, z) counts, the wire's ``units_per_count`` µm each — read by
                 the motion program at every loop tick.
outputs
    ``servo``    3 ch (x, y, z) volts, one sample per loop tick (its rate is the loop
                 rate), quantised by a 16-bit ±10 V DAC. Positive volts drive the axis
                 in its + direction.
    ``control``  START (with the Mode) at program start, SET_MODE on a SetMode step,
                 STOP at program end, ABORT on a fatal fault.
    ``conditions`` spindle speed and feed at program start and when they change.
    ``fault_pmac`` following-error warning (severity 1) / fatal (severity 2), program
                 errors (severity 2). ``detail`` is the motor number 1..3 (x, y, z), 0
                 for a program error.

Clocks: the A/D conversion clock (period round(1e9/adc_hz) ns) and the loop clock
(the ``servo`` wire's period) are integer-ns tick trains k·period from t = 0. An A/D
conversion at time t_a samples both analog inputs at t_a; a loop tick at t_l uses
the latest conversion with t_a <= t_l (A/D first on equal times) and the encoder
value at t_l.

Error laws (z up, depth d = −z_work; δ the predicted deflection, x̂ the predicted
depth; all in m)::

    none          ε_a = a_d − a                            every axis
    deflection    ε_z = (z_d − δ̂) − z,  δ̂ from daq_out    eq. 6: the tool goes δ̂ deeper
    depth         ε_z = x̂ − d_d,        x̂ from daq_out    eq. 5 in z-up form; no encoder
    pmac-only     δ̂ = m·F̄_z/k_n, F̄_z the eq.-7 filtered ACC-28A F_z; applied like
                  deflection when ``pmac.pmac_only_apply``, else only logged
    depth-pmac    ε_z = x̂ − d_d, x̂ = Fig. 2 depth of m_d·F̄_z (``pmac.depth_pmac_factor``):
                  §5.2.1's predicted-depth experiment, run before the DAQ existed

x and y always run position control; the laws act only during a Groove step, outside
it z runs position control too. Following error (the readback and the limits) is
always the programmed position minus the encoder, whatever the law.

Host-link API (for the PMAC terminal): :attr:`Pmac.i_variables` (I-variables, see
:data:`I_VARIABLE_SUFFIXES`), :meth:`Pmac.jog`, :meth:`Pmac.kill`, :meth:`Pmac.enable`,
:meth:`Pmac.position_m`, :meth:`Pmac.velocity_m_per_s`, :meth:`Pmac.following_error_m`,
:meth:`Pmac.load_program`, :meth:`Pmac.run_program`, :meth:`Pmac.abort_program`,
:meth:`Pmac.quit_program`, :attr:`Pmac.run_pending`, :meth:`Pmac.jog_active`,
:meth:`Pmac.following_error_flags`, :meth:`Pmac.adc_volts`, :meth:`Pmac.constant` /
:meth:`Pmac.set_constant` (:data:`LIVE_CONSTANTS`); ``pmac.hold_after_end`` keeps the
PMAC up (READY/FAULT, servoing) after a program, as a real one stays (the terminal:
:mod:`firmware_sim.pmac_terminal`, docs/pmac-host-link.md).
Changes made between two ``advance`` calls take effect at the next loop tick.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator, Mapping, MutableMapping
from typing import Any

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
from firmware_sim.blocks import FirstOrderFilter, Pid
from firmware_sim.cutting import FIG2_A_UM_PER_N2, FIG2_B_UM_PER_N, normal_stiffness_n_per_m
from firmware_sim.motion import (
    FEED_MM_PER_MIN,
    GROOVE_DEPTH_UM,
    GROOVE_LENGTH_MM,
    PROGRAM_NAMES,
    SPINDLE_RPM,
    TOUCH_OFF_THRESHOLD_N,
    EngineEventKind,
    MotionEngine,
    Program,
    catalogue_program,
    mode_from_text,
    mode_to_text,
)
from protocols.converter import Converter16
from protocols.errors import HarnessError, HilbridgeError
from protocols.frames import (
    SEVERITY_FATAL,
    SEVERITY_WARNING,
    Command,
    Conditions,
    Control,
    Event,
    Fault,
    FaultCode,
    Mode,
    event_stamp_us,
)
from protocols.wires import Harness, WireKind

__all__ = ["I_VARIABLE_SUFFIXES", "LIVE_CONSTANTS", "SEVERITY_FATAL", "SEVERITY_WARNING", "Axis", "IVariables", "Pmac", "PmacError",
           "program_duration_s", "program_from_params"]

#: Fault-frame severities used by the PMAC.


class Axis(enum.IntEnum):
    """Axes; the PMAC motor number is ``axis + 1`` (#1 = x, #2 = y, #3 = z)."""

    X = 0
    Y = 1
    Z = 2

    @property
    def motor(self) -> int:
        return int(self) + 1


class PmacError(HilbridgeError, ValueError):
    """A host-link request the PMAC refuses (the message says why and what to do)."""


_AXES = ("x", "y", "z")
#: Table 2 (Hood 2003): K_p [V/m], K_i [V/(m·s)], K_d [V·s/m] per axis.
TABLE2_GAINS = {"x": (39_000.0, 190_000.0, 373.0), "y": (45_000.0, 1_400_000.0, 15.0),
                "z": (48_000.0, 200_000.0, 422.0)}
COMPENSATION_CHOICES = tuple(mode_to_text(m) for m in Mode)  # none, depth, deflection, pmac-only, depth-pmac


def _axis_params(a: str) -> tuple[Param, ...]:
    kp, ki, kd = TABLE2_GAINS[a]
    src = "Table 2 (Hood 2003); error in m, output in V"
    return (
        Param(f"pmac.{a}.kp", kp, "V/m", 0, 1e7, f"{a} proportional gain (I{Axis[a.upper()].motor}30)", source=src),
        Param(f"pmac.{a}.ki", ki, "V/(m*s)", 0, 1e8, f"{a} integral gain (I{Axis[a.upper()].motor}33)", source=src),
        Param(f"pmac.{a}.kd", kd, "V*s/m", 0, 1e5, f"{a} derivative gain (I{Axis[a.upper()].motor}31)", source=src),
        Param(f"pmac.{a}.output_limit_v", 10.0, "V", 0.01, 10.0, f"{a} servo output limit (I{Axis[a.upper()].motor}69)",
              source="±10 V servo DAC"),
        Param(f"pmac.{a}.ferr_warn_um", 100.0, "um", 0.001, 1e6,
              f"{a} following-error warning limit (I{Axis[a.upper()].motor}12)",
              source="modelling choice: above the ~25 µm deflection compensation offset"),
        Param(f"pmac.{a}.ferr_fatal_um", 500.0, "um", 0.001, 1e6,
              f"{a} fatal following-error limit: kill all axes (I{Axis[a.upper()].motor}11)",
              source="modelling choice: 5x the 100 µm tuning step"),
    )


class Acc28a:
    """The ACC-28A A/D board: 4 channels, 16-bit signed, ±10 V (vectorised over ticks).

    Channels: 0..2 = load cell fx, fy, fz; 3 = the DAQ's analog out.
    """

    CHANNELS = ("fx", "fy", "fz", "daq_out")

    def __init__(self, converter: Converter16 | None = None) -> None:
        self.converter = c = converter or Converter16()
        self._lsb = c.volts_per_count
        self._lo = float(c.min_count)
        self._hi = float(c.max_count)

    def convert(self, volts: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_] | None]:
        """Volts at the pins (n, 4) -> (quantised volts (n, 4), saturated per channel (4,) or None).

        Same arithmetic as :meth:`Converter16.to_counts` (round half to even, clip to
        the count range), on the fast path: the per-channel saturation flags are
        only computed when some sample is out of range (None otherwise).
        """
        raw = np.rint(volts / self._lsb)
        lo, hi = self._lo, self._hi
        if not (raw.min(initial=0.0) >= lo and raw.max(initial=0.0) <= hi):  # also catches NaN
            sat = ~((raw >= lo) & (raw <= hi))
            raw = np.clip(np.nan_to_num(raw), lo, hi)
            return np.asarray(raw * self._lsb, dtype=np.float64), np.asarray(sat.any(axis=0), dtype=np.bool_)
        return np.asarray(raw * self._lsb, dtype=np.float64), None


#: I-variable suffixes per motor n (I{n}{suffix}), with the value's attribute and unit.
#: Units are engineering units (not a real PMAC's scaled integers): see docs/pmac.md.
I_VARIABLE_SUFFIXES: dict[int, tuple[str, str, str]] = {
    11: ("ferr_fatal_um", "um", "fatal following-error limit"),
    12: ("ferr_warn_um", "um", "following-error warning limit"),
    30: ("kp", "V/m", "proportional gain"),
    31: ("kd", "V*s/m", "derivative gain"),
    33: ("ki", "V/(m*s)", "integral gain"),
    69: ("output_limit_v", "V", "servo output limit"),
}


class IVariables(MutableMapping[int, float]):
    """The PMAC's motor I-variables, live: ``I{n}{ss}`` for motor n = 1..3 (x, y, z).

    ``ivars[330] = 50000`` sets the z proportional gain from the next servo cycle.
    Values are range-checked against the matching ``pmac.<axis>.*`` parameter.
    """

    def __init__(self, pmac: Pmac) -> None:
        self._pmac = pmac

    @staticmethod
    def split(number: int) -> tuple[Axis, str]:
        """I-variable number -> (axis, attribute name); clear error if unsupported."""
        motor, suffix = divmod(int(number), 100)
        if not (1 <= motor <= 3) or suffix not in I_VARIABLE_SUFFIXES:
            have = ", ".join(f"I{m}{s}" for m in (1, 2, 3) for s in I_VARIABLE_SUFFIXES)
            raise PmacError(f"I{number} is not an emulated I-variable (supported: {have})")
        return Axis(motor - 1), I_VARIABLE_SUFFIXES[suffix][0]

    def __getitem__(self, number: int) -> float:
        axis, attr = self.split(number)
        return self._pmac._axis_value(axis, attr)

    def __setitem__(self, number: int, value: float) -> None:
        axis, attr = self.split(number)
        self._pmac._set_axis_value(axis, attr, value)

    def __delitem__(self, number: int) -> None:
        raise PmacError(f"I{number}: I-variables cannot be deleted, only set")

    def __iter__(self) -> Iterator[int]:
        return iter([m * 100 + s for m in (1, 2, 3) for s in I_VARIABLE_SUFFIXES])

    def __len__(self) -> int:
        return 3 * len(I_VARIABLE_SUFFIXES)

    @staticmethod
    def describe(number: int) -> str:
        axis, _ = IVariables.split(number)
        _, unit, text = I_VARIABLE_SUFFIXES[int(number) % 100]
        return f"I{number}: motor {axis.motor} ({axis.name.lower()}) {text} [{unit}]"


#: Motion-program constants the host link may change while the PMAC runs (:meth:`Pmac.set_constant`).
LIVE_CONSTANTS = ("pmac.alpha", "pmac.multiplication_factor", "pmac.pmac_only_apply", "pmac.compensation",
                  "pmac.axial_stiffness_n_per_m", "pmac.radial_stiffness_n_per_m", "pmac.tilt_deg",
                  "pmac.daq_um_per_volt", "pmac.force_n_per_volt")


def program_from_params(params: Mapping[str, ParamValue]) -> Program:
    """The catalogue program the ``pmac.*`` values select (defaults for missing keys)."""
    d = {p.key: p.default for p in Pmac.PARAMS}
    d.update({k: v for k, v in params.items() if k in d})
    return catalogue_program(str(d["pmac.program"]), length_mm=float(d["pmac.groove_length_mm"]),
                             depth_um=float(d["pmac.groove_depth_um"]),
                             feed_mm_per_min=float(d["pmac.feed_mm_per_min"]),
                             spindle_rpm=int(d["pmac.spindle_rpm"]),
                             touch_off_threshold_n=float(d["pmac.touch_off_threshold_n"]))


def program_duration_s(params: Mapping[str, ParamValue]) -> float:
    """Simulated length of the configured program from the work origin (for progress bars),
    capped by ``pmac.stop_after_s`` when set."""
    d = program_from_params(params).nominal_duration_s()
    stop = float(params.get("pmac.stop_after_s", 0.0) or 0.0)
    return min(d, stop) if stop > 0 else d


#: Loop-rate log columns, in row order (see :meth:`Pmac.logs`).
LOG_COLUMNS = (
    "loop_t_s",
    "x_desired_m", "y_desired_m", "z_desired_m",
    "x_encoder_m", "y_encoder_m", "z_encoder_m",
    "x_ferr_m", "y_ferr_m", "z_ferr_m",
    "x_error_m", "y_error_m", "z_error_m",
    "x_p_v", "x_i_v", "x_d_v", "y_p_v", "y_i_v", "y_d_v", "z_p_v", "z_i_v", "z_d_v",
    "x_servo_v", "y_servo_v", "z_servo_v",
    "fz_n", "fz_filtered_n", "pmac_deflection_m", "pmac_depth_m", "daq_value_um", "daq_filtered_um",
    "depth_desired_m", "compensation_m", "mode", "in_groove", "step", "state",
)
_STATE_CODE = {DeviceState.READY: 0, DeviceState.RUNNING: 1, DeviceState.DONE: 2, DeviceState.FAULT: 3}


class Pmac(Device):
    """The emulated PMAC with its custom motion program (module docstring)."""

    name = "pmac"
    PINS = (
        pin_in("encoder", WireKind.ENCODER, 3, "x, y, z slide position (counts)"),
        pin_in("force", WireKind.ANALOG, 3, "load cell F_x, F_y, F_z into the ACC-28A A/D"),
        pin_in("daq_out", WireKind.ANALOG, 1, "the DAQ's predicted deflection or depth into the A/D"),
        pin_out("servo", WireKind.ANALOG, 3, "x, y, z amplifier commands (DAC volts)"),
    )
    PARAMS = (
        Param("pmac.loop_hz", 752.0, "Hz", 1.0, 20_000.0,
              "motion-program loop rate = force sampling and control rate; must equal the servo wire's rate",
              source="Table 3 (Hood 2003)"),
        Param("pmac.adc_hz", 2273.0, "Hz", 1.0, 100_000.0, "ACC-28A A/D conversion clock",
              source="§4.2.1 (Hood 2003): 2273 Hz (440 µs)"),
        Param("pmac.program", "linear-groove", doc="motion program run at start", choices=PROGRAM_NAMES,
              source="§5.2–5.4 (Hood 2003)"),
        Param("pmac.compensation", "none", doc="error law (protocols.frames.Mode)", choices=COMPENSATION_CHOICES,
              source="eq. 5–6, §5.2.1 (Hood 2003)"),
        Param("pmac.autostart", True, doc="run the program from the first loop tick (else wait for run_program)"),
        Param("pmac.hold_after_end", False,
              doc="after the program ends, is stopped or faults, stay READY/FAULT and keep servoing (as a real "
                  "PMAC does) instead of finishing the node; `hilbridge node pmac --host-link` sets it"),
        Param("pmac.stop_after_s", 0.0, "s", 0.0, 1e6,
              "stop the program (control STOP) at the first loop tick at or after this time; 0 = run it to the end"),
        Param("pmac.spindle_rpm", SPINDLE_RPM, "rpm", 1, 65535, "spindle speed in the catalogue programs",
              source="§4.2.1 (Hood 2003)"),
        Param("pmac.touch_off_threshold_n", TOUCH_OFF_THRESHOLD_N, "N", 0.001, 50.0,
              "F_z at which a touch-off stops stepping (the contact the groove then starts from)",
              source="§5.2.2 (Hood 2003): about 0.1 N"),
        Param("pmac.feed_mm_per_min", FEED_MM_PER_MIN, "mm/min", 0.1, 6000.0, "groove feed in the catalogue programs",
              source="§5.3 (Hood 2003)"),
        Param("pmac.groove_length_mm", GROOVE_LENGTH_MM, "mm", 0.01, 500.0, "groove length in the catalogue programs",
              source="§5.3 (Hood 2003)"),
        Param("pmac.groove_depth_um", GROOVE_DEPTH_UM, "um", 0.0, 1000.0,
              "end depth (linear) / peak depth (sine) in the catalogue programs",
              source="§5.3.2 (Hood 2003), Fig. 24 axes"),
        Param("pmac.alpha", 0.99, "", 1e-6, 1 - 1e-9, "eq. 7 filter coefficient α (β = 1 − α)",
              source="§4.3.1 (Hood 2003)"),
        Param("pmac.daq_filter_enabled", True,
              doc="filter the DAQ's prediction with eq. 7 (α = pmac.alpha at the loop rate: τ = 0.1316 s) "
                  "before the error law; off = the §5.6.3 rerun without the first-order filter",
              source="§4.3.1, Table 4 'filtered tool deflection (PMAC)' (Hood 2003)"),
        Param("pmac.multiplication_factor", 1.0, "", 0.0, 100.0,
              "pmac-only: factor on the filtered-force deflection (the thesis measured 2.90 with 1.0)",
              source="§5.2.1 (Hood 2003)"),
        Param("pmac.depth_pmac_factor", 2.90, "", 0.0, 100.0,
              "depth-pmac: factor on the eq.-7 filtered F_z before the Fig. 2 depth model (the peak force "
              "the filtered mean stands for)", source="§5.2.1 (Hood 2003): the factor measured in the PMAC-only run"),
        Param("pmac.pmac_only_apply", False, doc="pmac-only: apply the predicted deflection (else only predict and log)",
              source="§5.2.1 (Hood 2003)"),
        Param("pmac.axial_stiffness_n_per_m", 1_421_000.0, "N/m", 1.0, 1e10, "PMAC's tool stiffness model: k_a",
              source="Table 1 (Hood 2003)"),
        Param("pmac.radial_stiffness_n_per_m", 98_930.0, "N/m", 1.0, 1e10, "PMAC's tool stiffness model: k_r",
              source="Table 1 (Hood 2003)"),
        Param("pmac.tilt_deg", 25.0, "deg", 0.0, 90.0, "PMAC's tool stiffness model: tilt φ", source="§5 (Hood 2003)"),
        Param("pmac.daq_um_per_volt", 10.0, "um/V", 0.001, 1e6,
              "scale the motion program applies to the DAQ's analog out (harness daq_out: 10 µm/V)",
              source="thesis harness: 0.1 V/µm"),
        Param("pmac.force_n_per_volt", 2.0, "N/V", 0.001, 1e6,
              "scale the motion program applies to the force channels (harness force: 2 N/V)",
              source="thesis harness: 0.5 V/N"),
        *(p for a in _AXES for p in _axis_params(a)),
    )

    def __init__(self, params: Params, harness: Harness) -> None:
        self._loaded: Program | None = None
        super().__init__(params, harness)

    @classmethod
    def default_params(cls, values: dict[str, ParamValue] | None = None) -> Params:
        """Validated :class:`Params` over :attr:`PARAMS` (defaults overridden by ``values``)."""
        return Params(cls.PARAMS, values)

    # --- set-up --------------------------------------------------------------------------

    def _check_harness(self) -> None:
        h = self.harness
        servo = h.wire("servo")  # kinds and channels: PINS
        loop_ns = round(1e9 / self.params.f("pmac.loop_hz"))
        if loop_ns != servo.period_ns:
            raise HarnessError(
                f"pmac.loop_hz = {self.params.f('pmac.loop_hz'):g} Hz but the harness's 'servo' wire runs at "
                f"{servo.rate_hz:g} Hz: the PMAC emits one servo sample per loop tick, so build the harness "
                f"with thesis_harness(pmac_loop_hz={self.params.f('pmac.loop_hz'):g}) or set pmac.loop_hz"
            )

    def reset(self) -> None:
        p = self.params
        self._check_harness()
        h = self.harness
        self.loop_period_ns = h.wire("servo").period_ns
        self.adc_period_ns = round(1e9 / p.f("pmac.adc_hz"))
        self.period_s = self.loop_period_ns * 1e-9
        self.m_per_count = h.wire("encoder").units_per_count * 1e-6
        self.dac = Converter16()
        self._dac_lsb = self.dac.volts_per_count
        self._dac_lo = self.dac.min_count
        self._dac_hi = self.dac.max_count
        self.acc28a = Acc28a()
        self.pids = [
            Pid(p.f(f"pmac.{a}.kp"), p.f(f"pmac.{a}.ki"), p.f(f"pmac.{a}.kd"), self.period_s,
                p.f(f"pmac.{a}.output_limit_v"))
            for a in _AXES
        ]
        self._ferr_um = {"ferr_warn_um": [p.f(f"pmac.{a}.ferr_warn_um") for a in _AXES],
                         "ferr_fatal_um": [p.f(f"pmac.{a}.ferr_fatal_um") for a in _AXES]}
        self.ferr_warn_m = [v * 1e-6 for v in self._ferr_um["ferr_warn_um"]]
        self.ferr_fatal_m = [v * 1e-6 for v in self._ferr_um["ferr_fatal_um"]]
        self.filter = FirstOrderFilter(p.f("pmac.alpha"))
        self.daq_filter = FirstOrderFilter(p.f("pmac.alpha")) if p.b("pmac.daq_filter_enabled") else None
        self.stiffness_n_per_m = normal_stiffness_n_per_m(
            p.f("pmac.axial_stiffness_n_per_m"), p.f("pmac.radial_stiffness_n_per_m"), p.f("pmac.tilt_deg"))
        self.multiplication_factor = p.f("pmac.multiplication_factor")
        self.depth_pmac_factor = p.f("pmac.depth_pmac_factor")
        self.pmac_only_apply = p.b("pmac.pmac_only_apply")
        self.force_n_per_volt = p.f("pmac.force_n_per_volt")
        self.daq_um_per_volt = p.f("pmac.daq_um_per_volt")
        self.mode = mode_from_text(p.s("pmac.compensation"))
        self._constants: dict[str, ParamValue] = {k: p[k] for k in LIVE_CONSTANTS if k != "pmac.compensation"}
        self.program = self._loaded or program_from_params(p)
        self.engine = MotionEngine(self.program, self.loop_period_ns, self._force_z_reading)
        self.state = DeviceState.READY
        self.fault_text = ""
        # clocks
        self._k = 0  # next loop tick
        self._j = 0  # next A/D conversion
        self._conv = (0.0, 0.0, 0.0, 0.0)  # latest conversion (volts), channels of Acc28a
        self._adc_sat_noted = [False] * 4
        # axis state
        self._fz_n = 0.0
        self.encoder_m = [0.0, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.desired = [0.0, 0.0, 0.0]
        self.ferr = [0.0, 0.0, 0.0]
        self.servo_v = [0.0, 0.0, 0.0]
        self.killed = [False, False, False]
        self._warned = [False, False, False]
        self._jog: list[tuple[float, float] | None] = [None, None, None]  # (target m, speed m/s; inf = step)
        self._initialised = False
        self.hold_after_end = p.b("pmac.hold_after_end")
        self.fatal_ferr = [False, False, False]  # motor killed by its own fatal following error
        self._quit_step: int | None = None  # Q: stop at the end of this step
        self._pending: list[str] = []
        self._stop_after_ns = round(p.f("pmac.stop_after_s") * 1e9)
        self._seq = 0
        self._conditions: tuple[int, float] | None = None
        # logs
        self._rows = self.logbook.table("loop", dict.fromkeys(LOG_COLUMNS))
        self._adc_log = self.logbook.table("adc", {"t": (), "volts": (4,)}, _adc_columns)

    # --- clocks ----------------------------------------------------------------------------

    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        period = self.loop_period_ns
        a_period = self.adc_period_ns
        # A/D conversions with time < t_end, batched
        j0 = self._j
        j1 = -(-t_end_ns // a_period)
        batch: list[list[float]] = []
        if j1 > j0:
            t_a = np.arange(j0, j1, dtype=np.int64) * a_period
            pins = np.concatenate((inputs.sample("force", t_a), inputs.sample("daq_out", t_a)), axis=1)
            volts, sat = self.acc28a.convert(pins)
            self._adc_log.append(t_a, volts)
            if sat is not None:
                for c in range(4):
                    if sat[c] and not self._adc_sat_noted[c]:
                        self._adc_sat_noted[c] = True
                        outputs.note(int(t_a[0]), f"pmac: ACC-28A channel {Acc28a.CHANNELS[c]} saturated at ±10 V")
            batch = volts.tolist()
            self._j = j1
        # loop ticks with time < t_end
        k0 = self._k
        k1 = -(-t_end_ns // period)
        if k1 <= k0:
            if batch:
                self._conv = tuple(batch[-1])  # type: ignore[assignment]
            return
        t_l = np.arange(k0, k1, dtype=np.int64) * period
        enc = (inputs.sample("encoder", t_l) * self.m_per_count).tolist()
        servo = []
        conv = self._conv
        for i in range(k1 - k0):
            t = (k0 + i) * period
            j = t // a_period
            if j >= j0:
                conv = batch[j - j0]  # type: ignore[assignment]
            servo.append(self._tick(t, conv, enc[i], outputs))
        if batch:
            self._conv = tuple(batch[-1])  # type: ignore[assignment]
        self._k = k1
        outputs.emit("servo", servo)

    def _force_z_reading(self) -> float:
        """The latest F_z the motion program read (N): what a TouchOff compares."""
        return self._fz_n

    def _tick(self, t_ns: int, conv: Any, enc: list[float], outputs: Outputs) -> list[float]:
        """One pass of the motion program's while loop."""
        # inputs
        fz = conv[2] * self.force_n_per_volt
        self._fz_n = fz
        fz_filt = self.filter.update(fz)
        pmac_defl = self.multiplication_factor * fz_filt / self.stiffness_n_per_m
        f_hat = self.depth_pmac_factor * fz_filt if fz_filt > 0.0 else 0.0
        pmac_depth = (FIG2_A_UM_PER_N2 * f_hat * f_hat + FIG2_B_UM_PER_N * f_hat) * 1e-6  # Fig. 2, m
        daq_um = conv[3] * self.daq_um_per_volt
        daq_f_um = self.daq_filter.update(daq_um) if self.daq_filter is not None else daq_um
        enc_prev = self.encoder_m
        inv_t = 1.0 / self.period_s
        self.velocity = [(enc[0] - enc_prev[0]) * inv_t, (enc[1] - enc_prev[1]) * inv_t,
                         (enc[2] - enc_prev[2]) * inv_t]
        self.encoder_m = enc
        if not self._initialised:
            self._initialised = True
            if self.state is DeviceState.RUNNING and not self.engine.started:
                # the node runtime marks every device RUNNING before its first advance; the
                # program has not started yet (no START sent): that is READY for the PMAC
                self.state = DeviceState.READY
            self.velocity = [0.0, 0.0, 0.0]
            self.desired = list(enc)
            if self.params.b("pmac.autostart"):
                self._pending.append("run")
        if self._stop_after_ns and t_ns >= self._stop_after_ns and self.state is DeviceState.RUNNING:
            self._stop_after_ns = 0
            self._pending.append("abort")
        if self._pending:
            self._do_pending(t_ns, outputs)
        # setpoints
        eng = self.engine
        des = self.desired
        in_groove = False
        depth_d = 0.0
        if self.state is DeviceState.RUNNING:
            if eng.started:
                eng.tick()
            else:
                eng.start(des)
            des[0], des[1], des[2] = eng.x_m, eng.y_m, eng.z_m
            in_groove = eng.in_groove
            depth_d = eng.depth_m
            if eng.events:
                self._engine_events(t_ns, outputs)
                if self.state is not DeviceState.RUNNING:  # ended, quit or faulted at this tick
                    in_groove = False
        elif self._jog[0] is not None or self._jog[1] is not None or self._jog[2] is not None:
            self._jog_tick()
        # errors
        fe0 = des[0] - enc[0]
        fe1 = des[1] - enc[1]
        fe2 = des[2] - enc[2]
        self.ferr = [fe0, fe1, fe2]
        ez = fe2
        ey = fe1
        comp = 0.0
        mode = self.mode
        if in_groove:
            if mode is Mode.DEFLECTION:
                comp = daq_f_um * 1e-6
                # along the commanded normal into the material (ArcSweep); (0, -1) in a Groove
                ez = fe2 + comp * eng.comp_dir_z
                ey = fe1 + comp * eng.comp_dir_y
            elif mode is Mode.DEPTH:
                ez = daq_f_um * 1e-6 - depth_d
            elif mode is Mode.PMAC_ONLY and self.pmac_only_apply:
                comp = pmac_defl
                ez = fe2 - comp
            elif mode is Mode.DEPTH_PMAC:
                ez = pmac_depth - depth_d
        self._check_following_error(t_ns, outputs)
        # PIDs and DAC
        pids = self.pids
        killed = self.killed
        lsb = self._dac_lsb
        lo = self._dac_lo
        hi = self._dac_hi
        out = [0.0, 0.0, 0.0]
        for a, e in ((0, fe0), (1, ey), (2, ez)):
            if killed[a]:
                continue
            c = round(pids[a].update(e) / lsb)  # servo DAC: Converter16.count, inlined
            out[a] = (lo if c < lo else hi if c > hi else c) * lsb
        self.servo_v = out
        px, py, pz = pids
        self._rows.append(
            t_ns * 1e-9, des[0], des[1], des[2], enc[0], enc[1], enc[2], fe0, fe1, fe2, fe0, ey, ez,
            px.p_v, px.i_v, px.d_v, py.p_v, py.i_v, py.d_v, pz.p_v, pz.i_v, pz.d_v,
            out[0], out[1], out[2], fz, fz_filt, pmac_defl, pmac_depth, daq_um, daq_f_um, depth_d, comp,
            float(mode), float(in_groove), float(eng.step_index), float(_STATE_CODE[self.state]),
        )
        return out

    # --- program and events ------------------------------------------------------------------

    def _send_control(self, t_ns: int, command: Command, outputs: Outputs) -> None:
        outputs.send("control", Control(command, self.mode, self._seq & 0xFFFF, event_stamp_us(t_ns)))
        self._seq += 1

    def _send_conditions(self, t_ns: int, rpm: int, feed: float, outputs: Outputs) -> None:
        if self._conditions == (rpm, feed):
            return
        self._conditions = (rpm, feed)
        outputs.send("conditions", Conditions(rpm, feed, event_stamp_us(t_ns)))

    def _do_pending(self, t_ns: int, outputs: Outputs) -> None:
        pending, self._pending = self._pending, []
        for action in pending:
            if action == "run" and self.state is not DeviceState.RUNNING and self.state is not DeviceState.FAULT:
                self.engine = MotionEngine(self.program, self.loop_period_ns, self._force_z_reading)
                self._jog = [None, None, None]
                rpm = self.program.first_spindle_rpm() or self.params.i("pmac.spindle_rpm")
                feed = self.program.first_feed_mm_per_min() or self.params.f("pmac.feed_mm_per_min")
                self._send_conditions(t_ns, rpm, feed, outputs)
                self._send_control(t_ns, Command.START, outputs)
                self.state = DeviceState.RUNNING
                outputs.note(t_ns, f"pmac: program {self.program.number} {self.program.name!r} started, "
                                   f"compensation {mode_to_text(self.mode)}")
                self._note_scale_mismatch(t_ns, outputs)
            elif action == "abort" and self.state is DeviceState.RUNNING:
                self._send_control(t_ns, Command.STOP, outputs)
                self.state = self._end_state()
                outputs.note(t_ns, f"pmac: program {self.program.name!r} stopped at step {self.engine.step_index} "
                                   f"(t = {t_ns * 1e-9:.4f} s)")

    def _note_scale_mismatch(self, t_ns: int, outputs: Outputs) -> None:
        """The program's scale constants are its own; say so when they differ from the wiring."""
        for key, mine, wire in (("pmac.daq_um_per_volt", self.daq_um_per_volt, "daq_out"),
                                ("pmac.force_n_per_volt", self.force_n_per_volt, "force")):
            theirs = self.harness.wire(wire).units_per_volt
            if not math.isclose(mine, theirs, rel_tol=1e-9):
                outputs.note(t_ns, f"pmac: {key} = {mine:g} but wire {wire!r} carries {theirs:g} per volt: "
                                   "the motion program scales that input wrongly")

    def _engine_events(self, t_ns: int, outputs: Outputs) -> None:
        eng = self.engine
        events, eng.events = eng.events, []
        for ev in events:
            k = ev.kind
            if k is EngineEventKind.STEP:
                if self._quit_step is not None and ev.step_index > self._quit_step:
                    self._quit_at_step_end(t_ns, outputs)
                    return
                outputs.note(t_ns, f"pmac: step {ev.step_index} ({ev.text})")
            elif k is EngineEventKind.SPINDLE:
                feed = self._conditions[1] if self._conditions else self.params.f("pmac.feed_mm_per_min")
                self._send_conditions(t_ns, int(ev.value), feed, outputs)
            elif k is EngineEventKind.FEED:
                rpm = self._conditions[0] if self._conditions else self.params.i("pmac.spindle_rpm")
                self._send_conditions(t_ns, rpm, ev.value, outputs)
            elif k is EngineEventKind.MODE:
                self.mode = Mode(int(ev.value))
                self._send_control(t_ns, Command.SET_MODE, outputs)
                outputs.note(t_ns, f"pmac: compensation {mode_to_text(self.mode)}")
            elif k is EngineEventKind.TOUCH_OFF:
                outputs.note(t_ns, f"pmac: touch-off found the surface at z = {ev.value * 1e6:.3f} um")
            elif k is EngineEventKind.ERROR:
                self._fault(t_ns, FaultCode.SOFTWARE, 0, ev.text, outputs, kill=False)
            elif k is EngineEventKind.ENDED:
                self._send_control(t_ns, Command.STOP, outputs)
                self.state = self._end_state()
                outputs.note(t_ns, f"pmac: program {self.program.name!r} ended")

    def _end_state(self) -> DeviceState:
        """State after a program ends or stops: READY (keep servoing) with pmac.hold_after_end."""
        return DeviceState.READY if self.hold_after_end else DeviceState.DONE

    def _quit_at_step_end(self, t_ns: int, outputs: Outputs) -> None:
        """``Q``: the step being run when Q arrived has ended; hold where it ended."""
        step = self._quit_step
        self._quit_step = None
        # the engine has begun the next step this tick; its position is still the boundary
        self.desired[:] = self.engine._pos
        self._send_control(t_ns, Command.STOP, outputs)
        self.state = self._end_state()
        outputs.note(t_ns, f"pmac: program {self.program.name!r} quit at the end of step {step}")

    def _check_following_error(self, t_ns: int, outputs: Outputs) -> None:
        for a in range(3):
            if self.killed[a]:
                continue
            fe = abs(self.ferr[a])
            if fe > self.ferr_fatal_m[a]:
                ax = Axis(a)
                self.fatal_ferr[a] = True
                self._fault(t_ns, FaultCode.FOLLOWING_ERROR, ax.motor,
                            f"{ax.name.lower()} following error {fe * 1e6:.1f} um > fatal limit "
                            f"{self.ferr_fatal_m[a] * 1e6:g} um: all axes killed", outputs, kill=True)
                return
            if fe > self.ferr_warn_m[a]:
                if not self._warned[a]:
                    self._warned[a] = True
                    ax = Axis(a)
                    outputs.send("fault_pmac", Fault(FaultCode.FOLLOWING_ERROR, ax.motor, SEVERITY_WARNING,
                                                     event_stamp_us(t_ns)))
                    outputs.note(t_ns, f"pmac: {ax.name.lower()} following error {fe * 1e6:.1f} um > warning "
                                       f"limit {self.ferr_warn_m[a] * 1e6:g} um")
            else:
                self._warned[a] = False

    def _fault(self, t_ns: int, code: FaultCode, detail: int, text: str, outputs: Outputs, *, kill: bool) -> None:
        if kill:
            for a in range(3):
                self.killed[a] = True
                self.pids[a].reset()
        was_running = self.state is DeviceState.RUNNING
        self.state = DeviceState.FAULT
        self.fault_text = text
        outputs.send("fault_pmac", Fault(code, detail, SEVERITY_FATAL, event_stamp_us(t_ns)))
        if was_running:
            self._send_control(t_ns, Command.ABORT, outputs)
        outputs.note(t_ns, f"pmac: FAULT: {text}")

    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        """A fatal fault frame from another node kills every axis (an E-stop chain)."""
        if isinstance(event, Fault) and event.severity >= SEVERITY_FATAL and self.state is not DeviceState.FAULT:
            for a in range(3):
                self.killed[a] = True
                self.pids[a].reset()
            self.state = DeviceState.FAULT
            self.fault_text = f"fatal fault 0x{int(event.code):04X} from another node"
            outputs.note(t_ns, f"pmac: FAULT: {self.fault_text}; all axes killed")

    # --- host-link API -------------------------------------------------------------------------

    @property
    def i_variables(self) -> IVariables:
        """The live I-variable table (``I130`` = x K_p …, see :data:`I_VARIABLE_SUFFIXES`)."""
        return IVariables(self)

    def _axis_value(self, axis: Axis, attr: str) -> float:
        if attr in self._ferr_um:
            return self._ferr_um[attr][axis]
        if attr == "output_limit_v":
            return self.pids[axis].limit_v
        return float(getattr(self.pids[axis], attr))

    def _set_axis_value(self, axis: Axis, attr: str, value: float) -> None:
        key = f"pmac.{axis.name.lower()}.{attr}"
        try:
            v = float(self.params.decls[key].validate(value))
        except ParamError as exc:
            raise PmacError(str(exc)) from None
        if attr in self._ferr_um:
            self._ferr_um[attr][axis] = v
            (self.ferr_fatal_m if attr == "ferr_fatal_um" else self.ferr_warn_m)[axis] = v * 1e-6
        elif attr == "output_limit_v":
            self.pids[axis].limit_v = v
        else:
            setattr(self.pids[axis], attr, v)

    @staticmethod
    def _axis(axis: Axis | str | int) -> Axis:
        if isinstance(axis, Axis):
            return axis
        if isinstance(axis, str) and axis.lower() in _AXES:
            return Axis[axis.upper()]
        raise PmacError(f"unknown axis {axis!r}: use 'x', 'y', 'z' or an Axis")

    def position_m(self, axis: Axis | str) -> float:
        """Encoder position at the last loop tick, m (PMAC ``#nP``)."""
        return self.encoder_m[self._axis(axis)]

    def velocity_m_per_s(self, axis: Axis | str) -> float:
        """Encoder velocity (difference over one loop period), m/s (``#nV``)."""
        return self.velocity[self._axis(axis)]

    def following_error_m(self, axis: Axis | str) -> float:
        """Programmed minus encoder position at the last loop tick, m (``#nF``)."""
        return self.ferr[self._axis(axis)]

    def desired_m(self, axis: Axis | str) -> float:
        """Programmed (desired) position at the last loop tick, m."""
        return self.desired[self._axis(axis)]

    def jog(self, axis: Axis | str, *, position_m: float | None = None, increment_m: float | None = None,
            speed_m_per_s: float | None = None) -> None:
        """Jog one axis to ``position_m`` or by ``increment_m`` (``#nJ=``, ``#nJ^``).

        ``speed_m_per_s=None`` steps the setpoint at the next tick (the thesis's 0.1 mm
        tuning steps, Fig. 11); otherwise the setpoint moves at that speed.
        """
        ax = self._axis(axis)
        if self.state is DeviceState.RUNNING:
            raise PmacError(f"cannot jog motor {ax.motor} while program {self.program.name!r} runs: abort it first")
        if self.killed[ax]:
            raise PmacError(f"motor {ax.motor} is killed: enable it first (#{ax.motor}J/)")
        if (position_m is None) == (increment_m is None):
            raise PmacError("jog needs exactly one of position_m or increment_m")
        if speed_m_per_s is not None and not (speed_m_per_s > 0 and math.isfinite(speed_m_per_s)):
            raise PmacError(f"jog speed must be a finite speed > 0 m/s, got {speed_m_per_s!r}")
        pending = self._jog[ax]
        base = pending[0] if pending is not None else self.desired[ax]
        target = float(position_m) if position_m is not None else base + float(increment_m or 0.0)
        if not math.isfinite(target):
            raise PmacError(f"jog target must be finite, got {target!r}")
        self._jog[ax] = (target, math.inf if speed_m_per_s is None else float(speed_m_per_s))

    def _jog_tick(self) -> None:
        for a in range(3):
            j = self._jog[a]
            if j is None:
                continue
            target, speed = j
            step = speed * self.period_s
            d = target - self.desired[a]
            if abs(d) <= step:
                self.desired[a] = target
                self._jog[a] = None
            else:
                self.desired[a] += math.copysign(step, d)

    def kill(self, axis: Axis | str) -> None:
        """``#nK``: zero the servo output and open the loop of one axis."""
        ax = self._axis(axis)
        self.killed[ax] = True
        self.pids[ax].reset()
        self._jog[ax] = None

    def enable(self, axis: Axis | str) -> None:
        """``#nJ/``: close the loop again, holding the current encoder position."""
        ax = self._axis(axis)
        if self.state is DeviceState.FAULT and all(self.killed):
            self.state = DeviceState.DONE if self.engine.started and not self.hold_after_end else DeviceState.READY
        self.killed[ax] = False
        self._warned[ax] = False
        self.fatal_ferr[ax] = False
        self.pids[ax].reset()
        self.desired[ax] = self.encoder_m[ax]

    def load_program(self, program: Program) -> None:
        """Store ``program`` as the one to run (replaces the ``pmac.program`` choice; kept over reset)."""
        if not isinstance(program, Program):
            raise PmacError(f"load_program needs a motion.Program, got {type(program).__name__}")
        if self.state is DeviceState.RUNNING:
            raise PmacError(f"cannot load a program while {self.program.name!r} runs: abort it first")
        self._loaded = program
        self.program = program
        self.engine = MotionEngine(program, self.loop_period_ns, self._force_z_reading)

    def run_program(self) -> None:
        """Start the stored program at the next loop tick (``B1 R``)."""
        if self.state is DeviceState.FAULT:
            raise PmacError(f"pmac is in FAULT ({self.fault_text}): enable the axes first")
        self._pending.append("run")

    def abort_program(self) -> None:
        """Stop the running program at the next loop tick; the axes hold (``A``)."""
        self._pending.append("abort")

    @property
    def run_pending(self) -> bool:
        """run_program() was called and the program starts at the next loop tick."""
        return "run" in self._pending

    def quit_program(self) -> None:
        """``Q``: stop the running program when its current step ends; the axes hold there."""
        if self.state is DeviceState.RUNNING:
            self._quit_step = self.engine.step_index

    @property
    def finished(self) -> bool:
        """DONE, or FAULT unless ``pmac.hold_after_end`` (then a fault leaves the PMAC up)."""
        return self.state is DeviceState.DONE or (self.state is DeviceState.FAULT and not self.hold_after_end)

    def jog_active(self, axis: Axis | str) -> bool:
        """True while a jog of ``axis`` has not reached its target."""
        return self._jog[self._axis(axis)] is not None

    def following_error_flags(self, axis: Axis | str) -> tuple[bool, bool]:
        """(warning, fatal): above the warning limit (latched while killed), killed by its own fatal limit."""
        ax = self._axis(axis)
        return self._warned[ax], self.fatal_ferr[ax]

    def adc_volts(self) -> tuple[float, float, float, float]:
        """The latest ACC-28A conversion (volts, quantised): fx, fy, fz, daq_out."""
        c = self._conv
        return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))

    def constant(self, key: str) -> ParamValue:
        """Live value of a motion-program constant (:data:`LIVE_CONSTANTS`)."""
        if key not in LIVE_CONSTANTS:
            raise PmacError(f"{key} is not a live motion-program constant (live: {', '.join(LIVE_CONSTANTS)})")
        if key == "pmac.compensation":
            return mode_to_text(self.mode)
        return self._constants[key]

    def set_constant(self, key: str, value: ParamValue) -> None:
        """Change a motion-program constant from the next loop tick (range-checked as its parameter).

        The compensation mode cannot change while a program runs (a ``SetMode`` step does that).
        """
        if key not in LIVE_CONSTANTS:
            raise PmacError(f"{key} is not a live motion-program constant (live: {', '.join(LIVE_CONSTANTS)})")
        try:
            v = self.params.decls[key].validate(value)
        except ParamError as exc:
            raise PmacError(str(exc)) from None
        if key == "pmac.compensation":
            if self.state is DeviceState.RUNNING:
                raise PmacError(f"cannot change the compensation mode while {self.program.name!r} runs: abort it first")
            self.mode = mode_from_text(str(v))
            return
        self._constants[key] = v
        c = self._constants
        if key == "pmac.alpha":
            for f in (self.filter, self.daq_filter):
                if f is not None:
                    f.alpha, f.beta = float(v), 1.0 - float(v)
        self.stiffness_n_per_m = normal_stiffness_n_per_m(
            float(c["pmac.axial_stiffness_n_per_m"]), float(c["pmac.radial_stiffness_n_per_m"]),
            float(c["pmac.tilt_deg"]))
        self.multiplication_factor = float(c["pmac.multiplication_factor"])
        self.pmac_only_apply = bool(c["pmac.pmac_only_apply"])
        self.force_n_per_volt = float(c["pmac.force_n_per_volt"])
        self.daq_um_per_volt = float(c["pmac.daq_um_per_volt"])

    def status(self) -> dict[str, Any]:
        return {"state": self.state.value, "program": self.program.name, "step": self.engine.step_index,
                "mode": mode_to_text(self.mode), "killed": list(self.killed), "fault": self.fault_text}

    # --- logs ------------------------------------------------------------------------------------

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Loop-rate arrays (:data:`LOG_COLUMNS`, time ``loop_t_s``) and A/D-rate arrays
        (``adc_t_s``, ``adc_fx_v``, ``adc_fy_v``, ``adc_fz_v``, ``adc_daq_v``: quantised volts)."""
        return self.logbook.result()


def _adc_columns(raw: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
    """The A/D table's columns: time in s and one column per ACC-28A channel."""
    out = {"adc_t_s": raw["t"].astype(np.float64) * 1e-9}
    for i, name in enumerate(("adc_fx_v", "adc_fy_v", "adc_fz_v", "adc_daq_v")):
        out[name] = raw["volts"][:, i].copy()
    return out
