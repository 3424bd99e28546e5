"""What a feed-drive run shows: positioning error, velocity oscillation, contour error, the profile hash."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from bridge.analysis.hashing import sha256_of_arrays
from firmware_sim.base import (
    ParamValue,
)
from firmware_sim.cascade import param_value
from firmware_sim.feed_drive import AXES
from firmware_sim.trajectory import Phase

#: High-pass corner of the "oscillation" metrics: 200 Hz, above 3x the stiffer velocity loop's
#: 60 Hz, so loop transients (load steps, start) stay out and encoder-quantisation chatter stays in;
#: at 240 mm/min it keeps spatial wavelengths below 20 um (the roughness scale).
OSCILLATION_HIGHPASS_HZ = 200.0


def highpass(x: npt.NDArray[np.float64], dt_s: float, corner_hz: float) -> npt.NDArray[np.float64]:
    """Zero-phase 2nd-order Butterworth high-pass (applied forward and backward)."""
    from scipy import signal

    fs = 1.0 / dt_s
    if not 0 < corner_hz < fs / 2:
        raise ValueError(f"oscillation high-pass corner {corner_hz} Hz must lie in (0, {fs / 2:g}) Hz (log rate {fs:g} Hz)")
    if x.size < 16:
        return x - np.mean(x)
    sos = signal.butter(2, corner_hz, "high", fs=fs, output="sos")
    return np.asarray(signal.sosfiltfilt(sos, x), dtype=np.float64)


def profile_hash_input(logs_controller: Mapping[str, npt.NDArray[np.float64]],
                       logs_drive: Mapping[str, npt.NDArray[np.float64]]) -> tuple[npt.NDArray[np.float64], ...]:
    """Arrays whose float64 bytes identify a feed-drive run, at the instants both logs share
    (so a runtime that lets the drive run a sample longer hashes the same): time, true x/y/z
    slide position, controller torque commands. ``bridge.analysis.hashing.sha256_of_arrays(*these)``
    is the same hash as the summaries' ``profile_sha256``."""
    ic, idr = aligned_indices(logs_controller, logs_drive)
    return (logs_controller["t_s"][ic], *(logs_drive[f"{a}_pos_mm"][idr] for a in AXES),
            *(logs_controller[f"{a}_torque_cmd_nm"][ic] for a in AXES))



def aligned_indices(logs_controller: Mapping[str, npt.NDArray[np.float64]],
             logs_drive: Mapping[str, npt.NDArray[np.float64]]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Indices of the common instants of the controller (servo) and drive (encoder) logs."""
    tc = np.round(logs_controller["t_s"] * 1e9).astype(np.int64)
    td = np.round(logs_drive["t_s"] * 1e9).astype(np.int64)
    _, ic, idr = np.intersect1d(tc, td, assume_unique=True, return_indices=True)
    return ic, idr


def max_following_error_um(error_um: npt.NDArray[np.float64], phase: npt.NDArray[np.float64]) -> float:
    """max |x_ref − x| (µm) from the move's start (the first instant not IDLE) to the end."""
    moving = np.nonzero(phase != Phase.IDLE)[0]
    start = int(moving[0]) if moving.size else 0
    return float(np.max(np.abs(error_um[start:])))


def oscillation_rms(v: npt.NDArray[np.float64], t_s: npt.NDArray[np.float64], select: npt.NDArray[np.bool_],
                    corner_hz: float = OSCILLATION_HIGHPASS_HZ) -> float:
    """RMS over ``select`` of ``v`` high-passed at ``corner_hz`` (zero-phase, :func:`highpass`);
    NaN if nothing is selected."""
    if not select.any():
        return float("nan")
    osc = highpass(v, float(np.median(np.diff(t_s))), corner_hz)
    return float(np.sqrt(np.mean(osc[select] ** 2)))


def feed_drive_summary(logs_controller: Mapping[str, npt.NDArray[np.float64]],
                       logs_drive: Mapping[str, npt.NDArray[np.float64]],
                       params: Mapping[str, ParamValue], *, oscillation_hz: float = OSCILLATION_HIGHPASS_HZ,
                       final_window_s: float = 0.1) -> dict[str, Any]:
    """Numbers of one step run (``pmac.program = step``) on ``pmac.move_axis``.

    * ``max_following_error_um``: max |x_ref − x| from the move start to the end of the run,
      x the true slide position (the paper's "positioning error", Fig. 9);
    * ``error_at_move_end_um``: x_ref − x at the first servo instant the reference is at its
      target (phase DONE): the other reading of Fig. 9's "positioning error";
    * ``velocity_ripple_mm_per_min``: RMS of (v − v_ref) over the constant-velocity phase
      (CRUISE), v the true slide velocity — everything the feed deviates by, slow lag included;
    * ``velocity_oscillation_mm_per_min``: RMS over CRUISE of v high-passed at ``oscillation_hz``
      (:data:`OSCILLATION_HIGHPASS_HZ`, zero-phase Butterworth): the feed-rate chatter a surface
      records, Fig. 10's "oscillations", without the loops' slow transients;
    * ``overshoot_um``: max travel beyond the target after the reference stopped (>= 0);
    * ``steady_state_error_um``: mean x − target over the last ``final_window_s``;
    * ``stopped_by_failsafe``, ``halt_t_s``, ``fault_t_s``: the overload halt;
    * ``profile_sha256``: sha256 of :func:`profile_hash_input` (``bridge.analysis.hashing.sha256_of_arrays``).
    """
    a = str(param_value(params, "pmac.move_axis"))
    target = float(param_value(params, "pmac.move_mm"))
    ic, idr = aligned_indices(logs_controller, logs_drive)
    if ic.size < 3:
        raise ValueError("feed_drive_summary: the controller and drive logs share fewer than 3 instants")
    t = logs_drive["t_s"][idr]
    ref = logs_controller[f"{a}_ref_mm"][ic]
    vref = logs_controller[f"{a}_ref_vel_mm_per_min"][ic]
    phase = logs_controller["phase"][ic]
    x = logs_drive[f"{a}_pos_mm"][idr]
    v = logs_drive[f"{a}_vel_mm_per_min"][idr]
    halt = logs_controller["halt_t_s"]
    err_um = (ref - x) * 1e3
    cruise = phase == Phase.CRUISE
    done = np.nonzero(phase == Phase.DONE)[0]
    sign = 1.0 if target >= 0 else -1.0
    over = float(max(0.0, np.max(sign * (x[done] - target)) * 1e3)) if done.size else float("nan")
    final = t >= t[-1] - final_window_s
    mst = logs_drive[f"{a}_static_torque_nm"][idr]
    return {
        "axis": a,
        "tuning": str(param_value(params, "pmac.tuning")),
        "max_following_error_um": max_following_error_um(err_um, phase),
        "error_at_move_end_um": float(err_um[done[0]]) if done.size else float("nan"),
        "velocity_ripple_mm_per_min": float(np.sqrt(np.mean((v - vref)[cruise] ** 2))) if cruise.any() else float("nan"),
        "velocity_oscillation_mm_per_min": oscillation_rms(v, t, cruise, oscillation_hz),
        "overshoot_um": over,
        "steady_state_error_um": float(np.mean(x[final] - target) * 1e3),
        "stopped_by_failsafe": bool(halt.size),
        "halt_t_s": float(halt[0]) if halt.size else None,
        "fault_t_s": float(logs_drive["fault_t_s"][0]) if logs_drive["fault_t_s"].size else None,
        "max_static_torque_nm": float(np.max(mst)),
        "end_t_s": float(t[-1]),
        "profile_sha256": sha256_of_arrays(*profile_hash_input(logs_controller, logs_drive)),
    }


def velocity_step_summary(logs_controller: Mapping[str, npt.NDArray[np.float64]],
                          logs_drive: Mapping[str, npt.NDArray[np.float64]],
                          params: Mapping[str, ParamValue], *, final_window_s: float = 0.05) -> dict[str, Any]:
    """Step response of the velocity loop alone (``pmac.program = velocity-step``, Fig. 8).

    ``overshoot_pct`` (peak above the final value, % of the step), ``rise_time_s`` (10→90 %),
    ``steady_state_error_pct`` (final mean vs the step, %), on the true slide velocity with its
    encoder-quantisation chatter above :data:`OSCILLATION_HIGHPASS_HZ` removed (zero-phase), and
    ``oscillation_mm_per_min``: the RMS of that chatter after the rise.
    """
    a = str(param_value(params, "pmac.move_axis"))
    step = float(param_value(params, "pmac.velocity_step_mm_per_min"))
    t0 = float(param_value(params, "pmac.move_start_s"))
    t = logs_drive["t_s"]
    raw = logs_drive[f"{a}_vel_mm_per_min"]
    chatter = highpass(raw, float(np.median(np.diff(t))), OSCILLATION_HIGHPASS_HZ)
    v = (raw - chatter) / step
    after = t >= t0
    final = t >= t[-1] - final_window_s
    vf = float(np.mean(v[final]))
    t10 = t[after][np.argmax(v[after] >= 0.1)]
    t90 = t[after][np.argmax(v[after] >= 0.9)]
    return {
        "axis": a,
        "tuning": str(param_value(params, "pmac.tuning")),
        "overshoot_pct": float(max(0.0, (np.max(v[after]) - vf) * 100.0)),
        "rise_time_s": float(t90 - t10),
        "steady_state_error_pct": float((1.0 - vf) * 100.0),
        "oscillation_mm_per_min": float(np.sqrt(np.mean(chatter[t >= t90] ** 2))),
    }


def hemisphere_summary(logs_controller: Mapping[str, npt.NDArray[np.float64]],
                       logs_drive: Mapping[str, npt.NDArray[np.float64]],
                       params: Mapping[str, ParamValue], *,
                       oscillation_hz: float = OSCILLATION_HIGHPASS_HZ) -> dict[str, Any]:
    """Contour numbers of a hemisphere run (``pmac.program = hemisphere``), per circle.

    For each circle (the moves 2, 4, …), over its CRUISE phase: ``speed_ripple_mm_per_min``
    (RMS of the true path speed |v_xy| minus the programmed speed), ``speed_oscillation_mm_per_min``
    (|v_xy| high-passed at ``oscillation_hz``, RMS: the surface-quality proxy)
    and ``radial_error_um`` (RMS and max of r − r_ref, r = √(x² + y²)); their means over the circles.
    """
    ic, idr = aligned_indices(logs_controller, logs_drive)
    t = logs_drive["t_s"][idr]
    move = logs_controller["move"][ic]
    phase = logs_controller["phase"][ic]
    x, y = logs_drive["x_pos_mm"][idr], logs_drive["y_pos_mm"][idr]
    vx, vy = logs_drive["x_vel_mm_per_min"][idr], logs_drive["y_vel_mm_per_min"][idr]
    rx, ry = logs_controller["x_ref_mm"][ic], logs_controller["y_ref_mm"][ic]
    speed = np.hypot(vx, vy)
    speed_ref = np.hypot(logs_controller["x_ref_vel_mm_per_min"][ic], logs_controller["y_ref_vel_mm_per_min"][ic])
    r_err_um = (np.hypot(x, y) - np.hypot(rx, ry)) * 1e3
    circles = circle_stats(t, move, phase, speed, speed_ref, r_err_um, oscillation_hz)
    halt = logs_controller["halt_t_s"]
    return {
        "tuning": str(param_value(params, "pmac.tuning")),
        "circles": circles,
        **circle_means(circles),
        "stopped_by_failsafe": bool(halt.size),
        "profile_sha256": sha256_of_arrays(*profile_hash_input(logs_controller, logs_drive)),
    }


#: The per-circle numbers of :func:`hemisphere_summary` (each also as ``mean_<key>`` over the circles).
CIRCLE_KEYS = ("speed_ripple_mm_per_min", "speed_oscillation_mm_per_min", "radial_error_rms_um",
               "radial_error_max_um")


def circle_stats(t_s: npt.NDArray[np.float64], move: npt.NDArray[np.float64], phase: npt.NDArray[np.float64],
                 speed: npt.NDArray[np.float64], speed_ref: npt.NDArray[np.float64],
                 radial_error_um: npt.NDArray[np.float64],
                 oscillation_hz: float = OSCILLATION_HIGHPASS_HZ) -> list[dict[str, Any]]:
    """The numbers of each circle (moves 2, 4, …) over its CRUISE phase (:func:`hemisphere_summary`),
    from the aligned time, move, phase, path speed (mm/min) and radial error (µm)."""
    osc = highpass(speed, float(np.median(np.diff(t_s))), oscillation_hz)
    circles = []
    for m in sorted({int(v) for v in move if v >= 2 and int(v) % 2 == 0}):
        sel = (move == m) & (phase == Phase.CRUISE)
        if not sel.any():
            continue
        circles.append({
            "move": m,
            "speed_ripple_mm_per_min": float(np.sqrt(np.mean((speed - speed_ref)[sel] ** 2))),
            "speed_oscillation_mm_per_min": float(np.sqrt(np.mean(osc[sel] ** 2))),
            "radial_error_rms_um": float(np.sqrt(np.mean(radial_error_um[sel] ** 2))),
            "radial_error_max_um": float(np.max(np.abs(radial_error_um[sel]))),
        })
    return circles


def circle_means(circles: list[dict[str, Any]]) -> dict[str, float]:
    """``mean_<key>`` of :data:`CIRCLE_KEYS` over the circles (NaN without any)."""
    return {f"mean_{k}": (float(np.mean([c[k] for c in circles])) if circles else float("nan")) for k in CIRCLE_KEYS}
