"""Axis plant of the Nanoform 600 slides and a reference model of the PMAC axis loop.

Plant (one slide, current-mode amplifier, hydrostatic slideway)::

    m·ẍ + b·ẋ = K_a·V − F_load        ⇔        ẍ = K·V − p·ẋ − F_load/m

with ``K = K_a/m`` in m/s²/V (the *identified* gain), ``p = b/m`` in 1/s (the
identified viscous pole) and ``m`` the moving mass in kg (only needed to turn a
load force into an acceleration). State ``[x, ẋ]`` in m and m/s, input V in volts.

The exact zero-order-hold solution over an interval ``h`` with constant input is::

    x(h) = x0 + ẋ0·E1(h) + a·E2(h)          ẋ(h) = ẋ0·e^(−p·h) + a·E1(h)
    E1(h) = (1 − e^(−p·h))/p                E2(h) = (h − E1(h))/p

with ``a = K·V − F_load/m`` (E1 → h, E2 → h²/2 as p → 0). This is what
:func:`zoh_terms` evaluates, vectorised over ``h``; :func:`discretize` packs it into
the matrices ``Φ = e^(A·T)``, ``Γ = ∫₀ᵀ e^(A·σ) dσ · B`` that
``scipy.signal.cont2discrete(..., method="zoh")`` returns.

The loop model (:func:`closed_loop_response`, :func:`simulate_loop`) reproduces the
rig's timing: the PMAC's custom PID (Hood 2003 §4.1) at the motion-program rate,
reading the encoder wire (sampled by the machine at its own rate, held, delayed by
the link latency) and writing the servo wire (held by the DAC, delayed by the link
latency). It is a plain reference written from the thesis, independent of the
emulated PMAC in :mod:`firmware_sim.blocks`, and is what ``tools/identify_axes.py``
uses to identify ``K`` and ``p`` from Table 3 and Fig. 11.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF
from protocols.wires import Harness

ArrayC = npt.NDArray[np.complex128]

#: Below this value of p·h the series form of E2 is used (relative error < 1e-13).
_SERIES_PH = 1e-4


@dataclass(frozen=True)
class SlidePlant:
    """One slide: ``ẍ = K·V − p·ẋ − F/m``.

    Parameters
    ----------
    gain_m_per_s2_per_v : K = K_a/m, acceleration per servo volt (m/s²/V), > 0
    pole_per_s : p = b/m, viscous pole (1/s), >= 0
    mass_kg : moving mass m (kg), > 0; a load force F (N) adds −F/m to the acceleration
    """

    gain_m_per_s2_per_v: float
    pole_per_s: float
    mass_kg: float = 100.0

    def __post_init__(self) -> None:
        if not (self.gain_m_per_s2_per_v > 0 and math.isfinite(self.gain_m_per_s2_per_v)):
            raise ValueError(f"SlidePlant.gain_m_per_s2_per_v must be > 0, got {self.gain_m_per_s2_per_v!r}")
        if not (self.pole_per_s >= 0 and math.isfinite(self.pole_per_s)):
            raise ValueError(f"SlidePlant.pole_per_s must be >= 0 1/s, got {self.pole_per_s!r}")
        if not (self.mass_kg > 0):
            raise ValueError(f"SlidePlant.mass_kg must be > 0 kg, got {self.mass_kg!r}")

    @property
    def force_constant_n_per_v(self) -> float:
        """Amplifier + motor force constant K_a = K·m in N/V."""
        return self.gain_m_per_s2_per_v * self.mass_kg

    def state_space(self) -> tuple[ArrayF, ArrayF, ArrayF, ArrayF]:
        """(A, B, C, D) with state [x, ẋ], input V, output x."""
        a = np.array([[0.0, 1.0], [0.0, -self.pole_per_s]])
        b = np.array([[0.0], [self.gain_m_per_s2_per_v]])
        return a, b, np.array([[1.0, 0.0]]), np.array([[0.0]])


_EXPM1_LIBM = np.frompyfunc(math.expm1, 1, 1)


def expm1_libm(x: ArrayF) -> ArrayF:
    """e^x − 1 elementwise by the C library's ``expm1``, the one the compiled kernels call
    (numba lowers ``math.expm1`` to it). numpy's own ``np.expm1`` is vectorised since numpy 2.3
    and differs from it in the last bit for some arguments, which would part the numpy path
    from the kernels (firmware_sim/kernels.py: both paths give bit-identical logs)."""
    return np.asarray(_EXPM1_LIBM(x), dtype=np.float64)


def zoh_terms(pole_per_s: float | ArrayF, h_s: npt.ArrayLike) -> tuple[ArrayF, ArrayF, ArrayF]:
    """(e^(−p·h), E1(h), E2(h)) of the exact ZOH solution, elementwise, for h >= 0 s.

    ``E1 = (1 − e^(−p·h))/p`` (s) and ``E2 = (h − E1)/p`` (s²); for small p·h the
    Taylor series ``E2 = h²/2 − p·h³/6 + p²·h⁴/24 − p³·h⁵/120`` avoids cancellation.
    ``pole_per_s`` may be an array broadcasting against ``h_s`` (one pole per axis).
    """
    h = np.asarray(h_s, dtype=np.float64)
    p = np.asarray(pole_per_s, dtype=np.float64)
    ph = p * h
    decay = np.exp(-ph)
    small = ph < _SERIES_PH
    p_safe = np.where(p > 0, p, 1.0)
    e1 = np.where(small, h * (1.0 - ph / 2.0 + ph * ph / 6.0), -np.expm1(-ph) / p_safe)
    e2_series = h * h * (0.5 - ph / 6.0 + ph * ph / 24.0 - ph**3 / 120.0)
    e2 = np.where(small, e2_series, (h - e1) / p_safe)
    return decay, e1, e2


def discretize(plant: SlidePlant, period_s: float) -> tuple[ArrayF, ArrayF]:
    """Exact ZOH discretization ``x[k+1] = Φ·x[k] + Γ·V[k]`` over ``period_s``.

    Returns Φ (2×2) and Γ (2×1); equal to ``scipy.signal.cont2discrete`` with
    ``method="zoh"`` (tests check 1e-12).
    """
    if not period_s > 0:
        raise ValueError(f"discretize: period_s must be > 0 s, got {period_s!r}")
    decay, e1, e2 = (float(v) for v in zoh_terms(plant.pole_per_s, period_s))
    k = plant.gain_m_per_s2_per_v
    phi = np.array([[1.0, e1], [0.0, decay]])
    gam = np.array([[k * e2], [k * e1]])
    return phi, gam


@dataclass(frozen=True)
class PidGains:
    """PMAC custom PID gains (Table 2); error in metres, output in volts.

    ``u = Kp·e + Ki·Σe·T + Kd·(e − e_prev)/T``, clamped to ±``limit_v``.
    """

    kp_v_per_m: float
    ki_v_per_m_s: float
    kd_v_s_per_m: float
    limit_v: float = 10.0


#: Table 2 of Hood (2003): the tuned gains per axis.
TABLE2_GAINS = {
    "x": PidGains(39_000.0, 190_000.0, 373.0),
    "y": PidGains(45_000.0, 1_400_000.0, 15.0),
    "z": PidGains(48_000.0, 200_000.0, 422.0),
}

#: Table 3 of Hood (2003): closed-loop axis bandwidths in Hz.
TABLE3_BANDWIDTH_HZ = {"x": 13.1, "y": 37.7, "z": 14.2}


class ReferencePid:
    """The PMAC's axis PID as the thesis states it, with clamping anti-windup.

    ``u[k] = Kp·e[k] + Ki·I[k] + Kd·(e[k] − e[k−1])/T`` with ``I[k] = I[k−1] + e[k]·T``;
    the integral is not advanced on a step where the output is saturated and the
    error would drive it further into saturation (conditional integration).
    """

    def __init__(self, gains: PidGains, period_s: float) -> None:
        self.gains = gains
        self.period_s = period_s
        self.integral = 0.0
        self.e_prev = 0.0

    def step(self, error_m: float) -> float:
        g, t = self.gains, self.period_s
        integral = self.integral + error_m * t
        u = g.kp_v_per_m * error_m + g.ki_v_per_m_s * integral + g.kd_v_s_per_m * (error_m - self.e_prev) / t
        self.e_prev = error_m
        if u > g.limit_v or u < -g.limit_v:
            if (u > 0) != (error_m > 0):
                self.integral = integral
            return g.limit_v if u > 0 else -g.limit_v
        self.integral = integral
        return u


@dataclass(frozen=True)
class LoopTiming:
    """Integer-ns timing of the axis loop: PMAC tick, encoder sampling, link latencies."""

    servo_period_ns: int = round(1e9 / 752.0)
    encoder_period_ns: int = round(1e9 / 2500.0)
    servo_latency_ns: int = 100_000
    encoder_latency_ns: int = 100_000

    @classmethod
    def from_harness(cls, harness: Harness) -> LoopTiming:
        s, e = harness.wire("servo"), harness.wire("encoder")
        return cls(s.period_ns, e.period_ns, s.latency_ns, e.latency_ns)

    @property
    def servo_period_s(self) -> float:
        return self.servo_period_ns * 1e-9

    @property
    def mean_loop_delay_s(self) -> float:
        """Servo latency + encoder latency + mean age of a held encoder sample (half a period).

        The PMAC tick and the encoder clock are not commensurate (752 vs 2500 Hz), so
        the age of the held sample sweeps uniformly over one encoder period.
        """
        return (self.servo_latency_ns + self.encoder_latency_ns + self.encoder_period_ns / 2) * 1e-9


def _plant_with_delay(plant: SlidePlant, period_s: float, delay_s: float, z: ArrayC) -> ArrayC:
    """G(z) of the sampled plant with an input delay ``delay_s`` (modified z-transform).

    With ``delay = n·T + τ'`` (0 <= τ' < T) the input u[k] acts on
    [kT + delay, (k+1)T + delay), so ``x[k+1] = Φx[k] + Γa·u[k−n−1] + Γb·u[k−n]``,
    ``Γb = Γ(T − τ')`` and ``Γa = Φ(T − τ')·Γ(τ')``.
    """
    n = int(delay_s // period_s)
    tau = delay_s - n * period_s
    p, k = plant.pole_per_s, plant.gain_m_per_s2_per_v

    def phi_gam(h: float) -> tuple[ArrayF, ArrayF]:
        d, e1, e2 = (float(v) for v in zoh_terms(p, h))
        return np.array([[1.0, e1], [0.0, d]]), np.array([k * e2, k * e1])

    phi, _ = phi_gam(period_s)
    phi_b, gam_b = phi_gam(period_s - tau)
    _, gam_tau = phi_gam(tau)
    gam_a = phi_b @ gam_tau
    out = np.empty(z.shape, dtype=np.complex128)
    eye = np.eye(2)
    for i, zi in enumerate(z):
        x = np.linalg.solve(zi * eye - phi, gam_a * zi ** (-n - 1) + gam_b * zi ** (-n))
        out[i] = x[0]
    return out


def pid_transfer(gains: PidGains, period_s: float, z: ArrayC) -> ArrayC:
    """C(z) = Kp + Ki·T·z/(z − 1) + Kd·(1 − z⁻¹)/T (unsaturated)."""
    return gains.kp_v_per_m + gains.ki_v_per_m_s * period_s * z / (z - 1.0) + gains.kd_v_s_per_m * (
        1.0 - 1.0 / z
    ) / period_s


def closed_loop_response(
    plant: SlidePlant, gains: PidGains, timing: LoopTiming, freq_hz: npt.ArrayLike
) -> ArrayC:
    """Complex closed-loop response position/reference of the sampled loop at ``freq_hz``.

    LTI model: the PID at the servo period, the exact ZOH plant and a pure loop
    delay :attr:`LoopTiming.mean_loop_delay_s` (the time-varying age of the held
    encoder sample replaced by its mean). ``T = C·G/(1 + C·G)``.
    """
    f = np.atleast_1d(np.asarray(freq_hz, dtype=np.float64))
    t = timing.servo_period_s
    z = np.exp(1j * 2 * np.pi * f * t)
    loop = pid_transfer(gains, t, z) * _plant_with_delay(plant, t, timing.mean_loop_delay_s, z)
    return loop / (1.0 + loop)


def closed_loop_poles(plant: SlidePlant, gains: PidGains, timing: LoopTiming) -> ArrayC:
    """Eigenvalues (z-plane) of the LTI loop model of :func:`closed_loop_response`.

    State ``[x, ẋ, I[k−1], e[k−1], u[k−1], …, u[k−n−1]]``; the map is built column by
    column by applying one loop step to unit vectors.
    """
    t = timing.servo_period_s
    delay = timing.mean_loop_delay_s
    n = int(delay // t)
    tau = delay - n * t
    p, k = plant.pole_per_s, plant.gain_m_per_s2_per_v
    d, e1, _ = (float(v) for v in zoh_terms(p, t))
    db, e1b, e2b = (float(v) for v in zoh_terms(p, t - tau))
    _, e1t, e2t = (float(v) for v in zoh_terms(p, tau))
    phi = np.array([[1.0, e1], [0.0, d]])
    phi_b = np.array([[1.0, e1b], [0.0, db]])
    gam_b = np.array([k * e2b, k * e1b])
    gam_a = phi_b @ np.array([k * e2t, k * e1t])
    kp, ki, kd = gains.kp_v_per_m, gains.ki_v_per_m_s, gains.kd_v_s_per_m
    size = 4 + n + 1

    def step(s: ArrayF) -> ArrayF:
        x, integ, e_prev, past = s[:2], s[2], s[3], s[4:]
        e = -x[0]
        u = (kp + ki * t + kd / t) * e + ki * integ - kd / t * e_prev
        u_now = u if n == 0 else past[n - 1]
        nxt = np.empty(size)
        nxt[:2] = phi @ x + gam_a * past[n] + gam_b * u_now
        nxt[2] = integ + e * t
        nxt[3] = e
        nxt[4] = u
        nxt[5:] = past[:-1]
        return nxt

    m = np.column_stack([step(col) for col in np.eye(size)])
    return np.asarray(np.linalg.eigvals(m), dtype=np.complex128)


def bandwidth_hz(plant: SlidePlant, gains: PidGains, timing: LoopTiming) -> float:
    """−3 dB bandwidth: the lowest frequency where |T| falls through 1/√2 (Hz).

    Scans a log grid up to 0.98 × Nyquist and refines the crossing by bisection.
    Returns ``nan`` if the loop is unstable or never falls below −3 dB.
    """
    if np.any(np.abs(closed_loop_poles(plant, gains, timing)) >= 1.0):
        return float("nan")
    nyq = 0.5 / timing.servo_period_s
    f = np.geomspace(0.01, 0.98 * nyq, 1500)
    mag = np.abs(closed_loop_response(plant, gains, timing, f))
    below = np.nonzero(mag < 1 / math.sqrt(2))[0]
    if below.size == 0:
        return float("nan")
    i = int(below[0])
    if i == 0:
        return float(f[0])
    lo, hi = f[i - 1], f[i]
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if abs(closed_loop_response(plant, gains, timing, mid)[0]) < 1 / math.sqrt(2):
            hi = mid
        else:
            lo = mid
    return float(math.sqrt(lo * hi))


@dataclass(frozen=True)
class LoopRun:
    """Result of :func:`simulate_loop`: per PMAC tick and per encoder sample."""

    tick_t_s: ArrayF  # PMAC tick times
    reference_m: ArrayF  # reference at each tick
    reading_m: ArrayF  # encoder value the PMAC read at each tick
    servo_v: ArrayF  # servo output at each tick
    enc_t_s: ArrayF  # encoder sample times
    position_m: ArrayF  # true slide position at each encoder sample time


def simulate_loop(
    plant: SlidePlant,
    gains: PidGains,
    timing: LoopTiming,
    reference_m: npt.ArrayLike,
    *,
    encoder_m_per_count: float = 1e-9,
    dac_v_per_count: float = 10.0 / 32768,
) -> LoopRun:
    """Event-exact simulation of the time-varying sampled loop.

    The PMAC tick k at ``k·servo_period_ns`` reads the encoder wire (the sample
    ``j = ⌊(t_k − encoder_latency)/encoder_period⌋``, quantized to counts), computes
    the :class:`ReferencePid` output for ``reference_m[k]``, quantizes it to the
    16-bit DAC and the machine applies it from ``t_k + servo_latency`` on. The slide
    is propagated exactly between events with :func:`zoh_terms`. No load force.
    """
    ref = np.asarray(reference_m, dtype=np.float64)
    n_ticks = ref.size
    ps, pe = timing.servo_period_ns, timing.encoder_period_ns
    t_end = n_ticks * ps
    n_enc = t_end // pe + 1
    pid = ReferencePid(gains, timing.servo_period_s)
    p, k = plant.pole_per_s, plant.gain_m_per_s2_per_v

    # events: (time, kind, index); kinds: 0 encoder sample, 1 servo change, 2 PMAC tick
    ev: list[tuple[int, int, int]] = [(j * pe, 0, j) for j in range(n_enc)]
    ev += [(i * ps + timing.servo_latency_ns, 1, i) for i in range(n_ticks)]
    ev += [(i * ps, 2, i) for i in range(n_ticks)]
    ev.sort()
    x = v = 0.0
    t_now = 0
    u_applied = 0.0
    enc = np.zeros(n_enc)
    reading = np.zeros(n_ticks)
    servo = np.zeros(n_ticks)
    for t_ev, kind, idx in ev:
        if t_ev > t_now:
            d, e1, e2 = (float(q) for q in zoh_terms(p, (t_ev - t_now) * 1e-9))
            a = k * u_applied
            x, v = x + v * e1 + a * e2, v * d + a * e1
            t_now = t_ev
        if kind == 0:
            enc[idx] = x
        elif kind == 1:
            u_applied = servo[idx]
        else:
            j = (t_ev - timing.encoder_latency_ns) // pe
            y = enc[j] if j >= 0 else 0.0
            y = round(y / encoder_m_per_count) * encoder_m_per_count
            reading[idx] = y
            u = pid.step(float(ref[idx]) - y)
            servo[idx] = max(-32768, min(32767, round(u / dac_v_per_count))) * dac_v_per_count
    return LoopRun(
        np.arange(n_ticks, dtype=np.float64) * (ps * 1e-9), ref, reading, servo,
        np.arange(n_enc, dtype=np.float64) * (pe * 1e-9), enc
    )


def settling_time_s(t_s: npt.ArrayLike, y: npt.ArrayLike, final: float, band: float = 0.02) -> float:
    """Time after which ``|y − final|`` stays within ``band·|final|`` (s)."""
    t = np.asarray(t_s, dtype=np.float64)
    yy = np.asarray(y, dtype=np.float64)
    out = np.nonzero(np.abs(yy - final) > band * abs(final))[0]
    if out.size == 0:
        return float(t[0])
    if out[-1] + 1 >= t.size:
        return float("inf")
    return float(t[out[-1] + 1])
