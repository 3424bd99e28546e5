"""The dSPACE DS1102-like DAQ: force in at 10 kHz, peak-force prediction out (Hood 2003, §4.3).

Interface
---------
inputs
    ``force`` (3 ch, V): load-cell charge-amplifier outputs, sampled on the DAQ's own
    converter clock (tick k at t = k·T, T = the ``daq_out`` wire's period) and quantized
    again by the DAQ's 16-bit ±10 V A/D; scaled by ``daq.force_n_per_volt``.
outputs
    ``daq_out`` (1 ch, V): the selected prediction in µm times ``daq.out_volts_per_um``
    through the 16-bit ±10 V D/A (saturation is logged and noted, not hidden).
events
    ``control``: SET_MODE and START set the switch from their ``Mode``; RESET_PEAK restarts
    the maximum-value capture; STOP and ABORT end the run (state DONE, output 0 V).
    ``conditions``: the spindle speed sets the capture window/period (the DAQ has no
    spindle encoder). Every event takes effect at the first tick at or after its time.

The chain of Fig. 13, per tick k (all blocks in :mod:`firmware_sim.dsp`)::

    F(k) = A/D(force)·N/V  ->  Butterworth low-pass (order 5)  ->  |·|
         ->  maximum-value capture ("old": peak hold with a free-running reset timer;
             "improved": maximum over the last spindle revolution)
         ->  first-order filter δ(k+1) = α·δ(k) + β·x(k+1)   (optional)
         ->  switch: DEFLECTION  δ̂ = F/k_n  (tool stiffness model, µm)
                     DEPTH       x̂ = 0.7783·F² + 1.2398·F  (Fig. 2 force model, µm)
                     NONE, PMAC_ONLY  0 (both predictions still computed and logged)
         ->  D/A, written ``daq.output_delay_samples`` ticks later (default 1: the value
             computed from sample k is on the pin from tick k+1 on).

See docs/daq.md for the choices (cut-off, capture variants, filter rate, delay).
"""

from __future__ import annotations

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
    pin_in,
    pin_out,
)
from firmware_sim.cutting import (
    FIG2_A_UM_PER_N2,
    FIG2_B_UM_PER_N,
    depth_um_from_force,
    normal_stiffness_n_per_m,
)
from firmware_sim.dsp import (
    AdcDac16,
    FirstOrderLowPass,
    PeakHold,
    SlidingMax,
    SosFilter,
    alpha_from_tau_s,
    butter_lowpass_sos,
    tau_s_from_alpha,
)
from protocols.frames import Command, Conditions, Control, Event, Mode
from protocols.wires import WireKind

#: Highest Butterworth cut-off used, as a fraction of the sample rate (0.9 × Nyquist):
#: a cut-off above it (e.g. the 10 kHz default when the DAQ runs at 752 Hz) is clamped.
MAX_CUTOFF_FRACTION_OF_RATE = 0.45


class CaptureKind:
    """Names of the two maximum-capture variants (the ``daq.capture`` choices)."""

    OLD = "old"
    IMPROVED = "improved"


_SRC_T1 = "thesis Table 1"


class Daq(Device):
    """The DAQ node. See the module docstring for the interface and the chain."""

    name = "daq"
    PINS = (
        pin_in("force", WireKind.ANALOG, 3, "load cell F_x, F_y, F_z"),
        pin_out("daq_out", WireKind.ANALOG, 1, "predicted deflection or depth (D/A volts)"),
    )
    PARAMS: ClassVar[tuple[Param, ...]] = (
        Param("daq.sample_hz", 10_000.0, "Hz", 100.0, 100_000.0,
              "A/D, DSP and D/A sample rate; must equal the harness's daq_out wire rate",
              source="thesis §4.3: 10,000 Hz (the validation sweeps 752 Hz .. 10 kHz)"),
        Param("daq.butter_order", 5, "", 1, 10, "order of the Butterworth low-pass",
              source="thesis Fig. 13-14: 5th order"),
        Param("daq.butter_cutoff_hz", 1_300.0, "Hz", 10.0, 50_000.0,
              "Butterworth cut-off; clamped to 0.45 x sample rate (0.9 x Nyquist) when above it",
              source="modelling choice (not in the thesis): 3.9 x the 333 Hz tooth pass, the smallest "
                     "worst-case captured-peak error in docs/daq.md (tools/daq_capture_demo.py)"),
        Param("daq.normal_channel", "fz", "", doc="force channel taken as the normal force F_n; 'yz' = the "
              "resultant of (F_y, F_z) with the tool stiffness k(θ) along its measured direction (large grooves, "
              "docs/large-grooves.md)",
              choices=("fx", "fy", "fz", "yz"), source="thesis Fig. 12: z force at 25° tilt (groove bottom)"),
        Param("daq.capture", "old", "", doc="maximum-capture variant",
              choices=(CaptureKind.OLD, CaptureKind.IMPROVED),
              source="thesis §5.5.4, Fig. 43-44 (details not in the text; see docs/daq.md)"),
        Param("daq.capture.old_reset_period_s", 0.010, "s", 0.0, 10.0,
              "old capture: period of the free-running reset timer (0 = reset only on RESET_PEAK)",
              source="modelling choice: a round 100 Hz timer, not synchronised to the 6 ms revolution"),
        Param("daq.capture.window_revs", 1.0, "rev", 0.01, 100.0,
              "improved capture: sliding-window length in spindle revolutions",
              source="modelling choice: one revolution holds both flutes' peaks"),
        Param("daq.capture.spindle_rpm", 10_000.0, "rpm", 1.0, 200_000.0,
              "spindle speed assumed for the window until a conditions frame gives it",
              source="thesis §4.2.1: 10,000 rpm"),
        Param("daq.filter_enabled", True, "", doc="first-order filter after the capture on/off",
              source="thesis §5.6.3 reruns without the first-order filter (Fig. 52)"),
        Param("daq.alpha", 0.99, "", 0.0, 0.999999,
              "first-order filter pole α at the DAQ's own rate (β = 1 − α); used when daq.filter_tau_s = 0",
              source="thesis eq. 7 value (α = 0.99, there at the PMAC's 752 Hz); see docs/daq.md"),
        Param("daq.filter_tau_s", 0.0, "s", 0.0, 100.0,
              "if > 0: first-order filter time constant τ, α = τ/(τ + T_s) at the DAQ rate (overrides daq.alpha)",
              source="modelling choice: constant τ for sample-rate sweeps"),
        Param("daq.force_n_per_volt", 0.0, "N/V", 0.0, 1e6,
              "input scaling of the force A/D; 0 = the harness force wire's scaling (2 N/V)",
              source="harness wire 'force' (0.5 V/N charge amplifier)"),
        Param("daq.out_volts_per_um", 0.0, "V/um", 0.0, 1e3,
              "output scaling of the D/A; 0 = the harness daq_out wire's scaling (0.1 V/um)",
              source="harness wire 'daq_out'"),
        Param("daq.model.axial_stiffness_n_per_m", 1_421_000.0, "N/m", 1.0, 1e12,
              "tool axial stiffness k_a of the stiffness model", source=_SRC_T1),
        Param("daq.model.radial_stiffness_n_per_m", 98_930.0, "N/m", 1.0, 1e12,
              "tool radial stiffness k_r of the stiffness model", source=_SRC_T1),
        Param("daq.model.tilt_deg", 25.0, "deg", -90.0, 90.0,
              "tool tilt φ from the z axis; 1/k_n = cos²φ/k_a + sin²φ/k_r (419,565 N/m at 25°)",
              source="thesis Table 1, eq. 3-4"),
        Param("daq.output_delay_samples", 1, "samples", 0, 100,
              "processing delay: the prediction from input sample k is written to the D/A at tick k + delay",
              source="modelling choice: one DSP interrupt period (compute, then write at the next tick)"),
        Param("daq.log_every", 1, "samples", 1, 100_000,
              "log every n-th tick (ticks with k mod n = 0)", source="modelling choice"),
    )

    # ------------------------------------------------------------------ set-up
    def reset(self) -> None:
        p = self.params
        h = self.harness
        out_wire = h.wire("daq_out")
        in_wire = h.wire("force")
        fs = p.f("daq.sample_hz")
        if out_wire.period_ns != round(1e9 / fs):
            raise ParamError(
                f"daq.sample_hz = {fs:g} Hz but the harness's daq_out wire runs at {out_wire.rate_hz:g} Hz: "
                f"build the harness with thesis_harness(daq_sample_hz={fs:g}) or set daq.sample_hz = "
                f"{out_wire.rate_hz:g}"
            )
        self.period_ns = out_wire.period_ns
        self._offsets_ns = np.arange(256, dtype=np.int64) * self.period_ns
        self.sample_period_s = self.period_ns * 1e-9
        self.sample_hz = 1.0 / self.sample_period_s
        ch = p.s("daq.normal_channel")
        self.yz_resultant = ch == "yz"
        if self.yz_resultant:
            self._yz_setup(p, in_wire.channels)
            ch = "fz"
        if ch not in in_wire.channels:
            raise ParamError(
                f"daq.normal_channel = {ch!r} is not a channel of the harness's force wire "
                f"(channels: {', '.join(in_wire.channels)})"
            )
        self.normal_index = in_wire.channels.index(ch)
        self.force_n_per_volt = p.f("daq.force_n_per_volt") or in_wire.units_per_volt
        self.out_volts_per_um = p.f("daq.out_volts_per_um") or 1.0 / out_wire.units_per_volt

        # Butterworth
        self.cutoff_hz_requested = p.f("daq.butter_cutoff_hz")
        self.cutoff_hz = min(self.cutoff_hz_requested, MAX_CUTOFF_FRACTION_OF_RATE * self.sample_hz)
        self.butter = SosFilter(butter_lowpass_sos(p.i("daq.butter_order"), self.cutoff_hz, self.sample_hz),
                                channels=2 if self.yz_resultant else None)

        # capture
        self.capture_kind = p.s("daq.capture")
        self.spindle_rpm = p.f("daq.capture.spindle_rpm")
        reset_s = p.f("daq.capture.old_reset_period_s")
        self.old_reset_period_samples = max(1, round(reset_s * self.sample_hz)) if reset_s > 0 else 0
        self.window_revs = p.f("daq.capture.window_revs")
        self.capture: PeakHold | SlidingMax
        if self.capture_kind == CaptureKind.OLD:
            self.capture = PeakHold(self.old_reset_period_samples)
        else:
            self.capture = SlidingMax(self._window_samples(self.spindle_rpm))

        # first-order filter
        self.filter_enabled = p.b("daq.filter_enabled")
        tau = p.f("daq.filter_tau_s")
        self.alpha = alpha_from_tau_s(tau, self.sample_period_s) if tau > 0 else p.f("daq.alpha")
        self.tau_s = tau_s_from_alpha(self.alpha, self.sample_period_s)
        self.first_order = FirstOrderLowPass(self.alpha)

        # models
        self.k_n_n_per_m = normal_stiffness_n_per_m(
            p.f("daq.model.axial_stiffness_n_per_m"), p.f("daq.model.radial_stiffness_n_per_m"),
            p.f("daq.model.tilt_deg"),
        )
        self._um_per_n = 1e6 / self.k_n_n_per_m

        # converters and timing
        self.adc = AdcDac16()
        self.dac = AdcDac16()
        self._in_scale = self.adc.lsb_v * self.force_n_per_volt  # N per count
        self.delay = p.i("daq.output_delay_samples")
        self._fifo: ArrayF = np.zeros(self.delay)
        self.log_every = p.i("daq.log_every")
        # the compiled chain (firmware_sim.kernels) covers one normal channel with the "old" capture
        self.use_kernel = (kernels.compiled() and not self.yz_resultant
                           and self.capture_kind == CaptureKind.OLD)

        # run state
        self.state = DeviceState.READY
        self.mode = Mode.NONE
        self._k = 0  # next tick to run
        self._pending: list[tuple[int, int, int, Event]] = []  # (tick, arrival order, t_ns, event)
        self._seq = 0
        self._noted_setup = False
        self._in_sat = False
        self._out_sat = False
        self.input_saturated_samples = 0
        self.output_saturated_samples = 0
        self.late_events = 0
        self._log = self.logbook.table("daq", _LOG_FIELDS, self._log_columns)

    def _window_samples(self, rpm: float) -> int:
        rev_s = 60.0 / rpm
        return max(1, math.ceil(self.window_revs * rev_s * self.sample_hz - 1e-9))

    # ------------------------------------------------------------------ events
    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        """Queue ``event`` for the first tick at or after ``t_ns`` (at once if that is the next tick)."""
        tick = -(-int(t_ns) // self.period_ns)
        if tick <= self._k:
            if tick < self._k:
                self.late_events += 1
                outputs.note(t_ns, f"daq: event {event!r} arrived after tick {self._k - 1}; applied late")
            self._apply(t_ns, event, outputs)
            return
        self._seq += 1
        self._pending.append((tick, self._seq, int(t_ns), event))
        self._pending.sort(key=lambda e: (e[0], e[1]))

    def _apply(self, t_ns: int, event: Event, outputs: Outputs) -> None:
        if isinstance(event, Control):
            cmd = event.command
            if cmd in (Command.SET_MODE, Command.START):
                if event.mode != self.mode:
                    outputs.note(t_ns, f"daq: mode {self.mode.name} -> {event.mode.name}")
                self.mode = event.mode
                if cmd is Command.START:
                    self.state = DeviceState.RUNNING
            elif cmd is Command.RESET_PEAK:
                self.capture.reset_peak()
            elif cmd in (Command.STOP, Command.ABORT):
                self.mode = Mode.NONE
                self.state = DeviceState.DONE
                outputs.note(t_ns, f"daq: {cmd.name} -> done")
        elif isinstance(event, Conditions):
            if event.spindle_rpm > 0:
                self.spindle_rpm = float(event.spindle_rpm)
                if isinstance(self.capture, SlidingMax):
                    self.capture.set_window(self._window_samples(self.spindle_rpm))
            else:
                outputs.note(t_ns, "daq: conditions with spindle 0 rpm; capture window kept")

    # ------------------------------------------------------------------ ticks
    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        """Run ticks k with k·T < ``t_end_ns``, splitting the block at queued events."""
        if not self._noted_setup:
            self._noted_setup = True
            if self.cutoff_hz != self.cutoff_hz_requested:
                outputs.note(0, f"daq: Butterworth cut-off {self.cutoff_hz_requested:g} Hz clamped to "
                                f"{self.cutoff_hz:g} Hz (0.45 x the {self.sample_hz:g} Hz sample rate)")
        k_end = -(-int(t_end_ns) // self.period_ns)
        while self._k < k_end:
            while self._pending and self._pending[0][0] <= self._k:
                _, _, t_ev, ev = self._pending.pop(0)
                self._apply(t_ev, ev, outputs)
            stop = min(k_end, self._pending[0][0]) if self._pending else k_end
            self._run(self._k, stop, inputs, outputs)
            self._k = stop

    def _run(self, k0: int, k1: int, inputs: Inputs, outputs: Outputs) -> None:
        m = k1 - k0
        if m <= self._offsets_ns.size:
            t_ns = self._offsets_ns[:m] + k0 * self.period_ns
        else:
            t_ns = np.arange(k0, k1, dtype=np.int64) * self.period_ns
        v_in = inputs.sample("force", t_ns)
        mode = self.mode
        um_per_n: ArrayF | float
        if self.use_kernel:
            force_n, butter, captured, filtered, pin, in_sat, out_sat = self._chain_compiled(v_in, mode)
            um_per_n = self._um_per_n
            if out_sat:  # (the rare path: the same numbers, for the saturation note)
                prediction_um = self._predict(filtered, mode, um_per_n)
                v_out = prediction_um * self.out_volts_per_um
        else:
            counts, in_sat = self.adc.counts(v_in)
            force_n = counts * self._in_scale  # (m, 3) in N
            if self.yz_resultant:
                butter, um_per_n = self._yz_resultant(force_n)
            else:
                butter, um_per_n = self.butter.process(force_n[:, self.normal_index]), self._um_per_n
            captured = self.capture.process(np.abs(butter))
            filtered = self.first_order.process(captured) if self.filter_enabled else captured
            if mode is Mode.DEFLECTION or mode is Mode.DEPTH:
                prediction_um = self._predict(filtered, mode, um_per_n)
                v_out = prediction_um * self.out_volts_per_um
                volts, out_sat = self.dac.quantize(v_out)
            else:
                volts, out_sat = _ZEROS[:m] if m <= _ZEROS.size else np.zeros(m), False
            if self.delay:
                line = np.concatenate((self._fifo, volts))
                pin = line[:m]
                self._fifo = line[m:]
            else:
                pin = volts
        outputs.emit("daq_out", pin[:, None])
        if in_sat or self._in_sat:
            mask = np.asarray(self.adc.saturated_mask(v_in).any(axis=1))
            self.input_saturated_samples += int(mask.sum())
            self._in_sat = self._edge(
                k0, mask, self._in_sat, outputs,
                lambda i: f"force A/D saturated: |F| >= {10.0 * self.force_n_per_volt:g} N "
                          f"(±10 V at {self.force_n_per_volt:g} N/V)", "force A/D back inside ±10 V")
        if out_sat or self._out_sat:
            mask = self.dac.saturated_mask(v_out) if out_sat else np.zeros(m, dtype=bool)
            self.output_saturated_samples += int(mask.sum())
            self._out_sat = self._edge(
                k0, mask, self._out_sat, outputs,
                lambda i: f"daq_out D/A saturated: prediction {prediction_um[i]:.2f} um exceeds "
                          f"±{10.0 / self.out_volts_per_um:g} um (±10 V at {self.out_volts_per_um:g} V/um)",
                "daq_out D/A back inside ±10 V")
        # logs (the model outputs are pure functions of `filtered` and the mode: derived in logs())
        step = self.log_every
        if step == 1:
            sel: slice | None = None
            first, n_log = 0, m
        else:
            first = (-k0) % step
            if first >= m:
                return
            sel = slice(first, m, step)
            n_log = len(range(first, m, step))
        if sel is None:
            self._log.append(k0 + first, n_log, int(mode), force_n, butter, captured, filtered, pin,
                             um_per_n if self.yz_resultant else None)
        else:
            self._log.append(k0 + first, n_log, int(mode), force_n[sel], butter[sel], captured[sel], filtered[sel],
                             pin[sel], um_per_n[sel] if self.yz_resultant else None)  # type: ignore[index]

    def _chain_compiled(self, v_in: ArrayF, mode: Mode) -> tuple[ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, bool, bool]:
        """The chain of one block in one call of :func:`firmware_sim.kernels.daq_block` (the same
        arithmetic as the numpy path, bit for bit): (force N, Butterworth, captured, filtered,
        D/A pin volts, input saturated, output saturated); the blocks' states move on."""
        bw, fo, cap = self.butter, self.first_order, self.capture
        assert isinstance(cap, PeakHold)  # use_kernel is set for the "old" capture only
        bstate, bpend = bw.block_state
        fstate, fpend = fo.block_state
        sel = 1 if mode is Mode.DEFLECTION else (2 if mode is Mode.DEPTH else 0)
        adc, dac = self.adc, self.dac
        (force_n, butter, captured, filtered, pin, bstate, bpend, fstate, fpend, self._fifo, held, in_sat,
         out_sat) = kernels.daq_block(
            v_in, adc.inv_lsb, adc.min_count, adc.max_count, self._in_scale, self.normal_index,
            bw.chunk_matrix, bstate, bpend, bw.chunk, cap.held, cap.counter, cap.reset_period_samples,
            self.filter_enabled, fo.chunk_matrix, fstate, fpend, fo.chunk,
            sel, self._um_per_n, FIG2_A_UM_PER_N2, FIG2_B_UM_PER_N, self.out_volts_per_um,
            dac.inv_lsb, dac.min_count, dac.max_count, dac.lsb_v, self._fifo)
        bw.set_block_state(bstate, bpend)
        fo.set_block_state(fstate, fpend)
        cap.set_after_block(held, v_in.shape[0])
        return force_n, butter, captured, filtered, pin, in_sat, out_sat

    def _yz_setup(self, p: Any, channels: tuple[str, ...]) -> None:
        """'yz' mode: Butterworth on F_y and F_z, direction smoothed by eq. 7 at the DAQ rate."""
        if "fy" not in channels or "fz" not in channels:
            raise ParamError(f"daq.normal_channel = 'yz' needs force channels fy and fz (wire has {channels})")
        self.yz_index = (channels.index("fy"), channels.index("fz"))
        self.yz_k_a = p.f("daq.model.axial_stiffness_n_per_m")
        self.yz_k_r = p.f("daq.model.radial_stiffness_n_per_m")
        self.yz_cos_tilt = math.cos(math.radians(p.f("daq.model.tilt_deg")))
        self.yz_direction = FirstOrderLowPass(p.f("daq.alpha"), channels=2)

    def _yz_resultant(self, force_n: ArrayF) -> tuple[ArrayF, ArrayF]:
        """(|(F_y, F_z)| after the Butterworth N, compliance µm/N along its measured direction).

        Direction γ̂ = atan2(−F̄_y, F̄_z) of the eq.-7-smoothed, |F|²-weighted Butterworth
        outputs (the force on the tool is F_n·(−sin γ, cos γ) for a surface normal at γ from
        −z; the weight favours the force peaks, where the thrust dominates the cutting
        force: the plain mean leans 4–6° toward the feed force, docs/large-grooves.md); the angle θ
        between the tool axis (tilt φ in the x–z plane) and that normal has
        cos θ = cos φ·cos γ̂, and ``1/k(θ) = cos²θ/k_a + sin²θ/k_r`` (eq. 3–4 at γ̂ = 0).
        """
        yz = self.butter.process(force_n[:, list(self.yz_index)])
        smooth = self.yz_direction.process(yz * (yz[:, :1] ** 2 + yz[:, 1:] ** 2))
        gamma = np.arctan2(-smooth[:, 0], smooth[:, 1])
        c2 = (self.yz_cos_tilt * np.cos(gamma)) ** 2
        return np.hypot(yz[:, 0], yz[:, 1]), 1e6 * (c2 / self.yz_k_a + (1.0 - c2) / self.yz_k_r)

    def _predict(self, filtered_n: ArrayF, mode: Mode, um_per_n: ArrayF | float | None = None) -> ArrayF:
        """The switch of Fig. 13: µm from the filtered captured force (0 for NONE/PMAC_ONLY)."""
        if mode is Mode.DEFLECTION:
            return filtered_n * (self._um_per_n if um_per_n is None else um_per_n)
        if mode is Mode.DEPTH:
            return depth_um_from_force(filtered_n)
        return np.zeros_like(filtered_n)

    def _edge(self, k0: int, mask: npt.NDArray[np.bool_], was: bool, outputs: Outputs,
              on_text: Callable[[int], str], off_text: str) -> bool:
        """Note every onset (``on_text(i)`` for the block's sample i) and every end of a saturation
        episode in the block, at its own sample, so the notes do not depend on how time is cut into
        blocks; returns the state after the block."""
        edges = np.flatnonzero(mask != np.concatenate(([was], mask[:-1])))
        for i in edges.tolist():
            outputs.note((k0 + i) * self.period_ns, "daq: " + (on_text(i) if mask[i] else off_text))
        return bool(mask[-1])

    # ------------------------------------------------------------------ logs
    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Per logged tick (every ``daq.log_every``-th tick, k mod n = 0; all ticks by default).

        ``daq_t_s`` time of the tick; ``daq_force_n`` (n, 3) force after the A/D in N;
        ``daq_butter_n`` Butterworth output of the normal channel; ``daq_captured_n``
        captured maximum; ``daq_filtered_n`` after the first-order filter (= captured if
        disabled); ``daq_deflection_um`` and ``daq_depth_um`` both model outputs (computed
        in every mode); ``daq_prediction_um`` the switch output (0 in NONE/PMAC_ONLY);
        ``daq_out_v`` the D/A pin voltage at that tick (the prediction of
        ``daq.output_delay_samples`` ticks before, quantized); ``daq_out_saturated`` 1
        where the computed output hit a rail; ``daq_mode`` the
        :class:`~protocols.frames.Mode` value in force at the tick.
        """
        return self.logbook.result()

    def _log_columns(self, lg: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        """The logged columns of a chunk of blocks (the model outputs are pure functions of
        ``filtered`` and the mode, so they are derived here, row by row)."""
        step = self.log_every
        ticks = (np.concatenate([np.arange(k, k + n * step, step) for k, n in zip(lg["k"], lg["n"], strict=True)])
                 if lg["k"].size else np.zeros(0, dtype=np.int64))
        modes = (np.concatenate([np.full(n, md, dtype=np.int64) for n, md in zip(lg["n"], lg["mode"], strict=True)])
                 if lg["k"].size else np.zeros(0, dtype=np.int64))
        filtered = lg["filtered_n"]
        deflection = filtered * (lg["um_per_n"] if self.yz_resultant else self._um_per_n)
        depth = depth_um_from_force(filtered)
        prediction = np.where(modes == int(Mode.DEFLECTION), deflection,
                              np.where(modes == int(Mode.DEPTH), depth, 0.0))
        saturated = self.dac.saturated_mask(prediction * self.out_volts_per_um)
        return {
            "daq_t_s": ticks * self.sample_period_s,
            "daq_force_n": lg["force_n"],
            "daq_butter_n": lg["butter_n"],
            "daq_captured_n": lg["captured_n"],
            "daq_filtered_n": filtered,
            "daq_deflection_um": deflection,
            "daq_depth_um": depth,
            "daq_prediction_um": prediction,
            "daq_out_v": lg["out_v"],
            "daq_out_saturated": saturated.astype(np.float64),
            "daq_mode": modes.astype(np.float64),
        }


#: Read-only zeros for the per-block fast path (sliced to the block length).
_ZEROS = np.zeros(256)
_ZEROS.flags.writeable = False

#: What one DAQ block logs: its first logged tick, how many, the mode, then per logged tick.
_LOG_FIELDS: dict[str, tuple[int, ...] | None] = {
    "k": None, "n": None, "mode": None, "force_n": (3,), "butter_n": (), "captured_n": (), "filtered_n": (),
    "out_v": (), "um_per_n": (),
}
