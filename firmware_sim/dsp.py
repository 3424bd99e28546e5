"""Vectorised, stateful, block-wise signal-processing blocks of the DAQ (Hood 2003, Fig. 13).

Every block processes one *block* of consecutive samples per call and carries its
state to the next call, so that processing a signal in arbitrary pieces gives the same
result as processing it whole (to rounding, see each class). They are the 10 kHz,
numpy versions of the scalar blocks in :mod:`firmware_sim.blocks`, and independent of
them.

Blocks
------
:class:`SosFilter`
    Any IIR filter in second-order sections (scipy's ``sos`` layout), with
    :func:`butter_lowpass_sos` for the 5th-order Butterworth low-pass of Fig. 13.
:class:`FirstOrderLowPass`
    Eq. 7 of the thesis, ``δ(k+1) = α·δ(k) + β·x(k+1)``, β = 1 − α.
:class:`PeakHold`
    The "old" maximum-value capture: peak and hold, restarted by a free-running
    timer (not synchronised to the spindle) and by explicit resets.
:class:`SlidingMax`
    The "improved" maximum-value capture: the maximum over a sliding window of the
    last N samples (one spindle revolution), restarted by explicit resets.
:class:`AdcDac16`
    A fast round trip through a 16-bit ±10 V converter (the protocol's
    :class:`~protocols.converter.Converter16`), with saturation flags.

The absolute-value block of Fig. 13 is ``numpy.abs``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from firmware_sim.base import ArrayF
from firmware_sim.design_cache import memoised
from protocols.converter import Converter16

__all__ = [
    "AdcDac16",
    "FirstOrderLowPass",
    "PeakHold",
    "SlidingMax",
    "SosFilter",
    "alpha_from_tau_s",
    "butter_lowpass_sos",
    "step_response_time_s",
    "synthetic_pulse_train_n",
    "tau_s_from_alpha",
]


# --- linear filters -------------------------------------------------------------------------


def butter_lowpass_sos(order: int, cutoff_hz: float, sample_hz: float) -> ArrayF:
    """Digital Butterworth low-pass in second-order sections (``scipy.signal.butter``).

    ``|H(e^{jωT})|² = 1 / (1 + (tan(ωT/2) / tan(ω_c T/2))^{2n})`` (bilinear transform with
    pre-warping), ``n`` = ``order``, ``ω_c = 2π·cutoff_hz``, ``T = 1/sample_hz``.

    Raises
    ------
    ValueError
        If the order is not in 1..20 or the cut-off is not inside (0, Nyquist).
    """
    if not (1 <= int(order) <= 20) or int(order) != order:
        raise ValueError(f"butter_lowpass_sos: order must be an integer in 1..20, got {order!r}")
    nyq = sample_hz / 2.0
    if not (0.0 < cutoff_hz < nyq):
        raise ValueError(
            f"butter_lowpass_sos: cut-off {cutoff_hz!r} Hz must be in (0, {nyq:g}) Hz, the "
            f"Nyquist frequency of {sample_hz:g} Hz sampling; lower the cut-off or raise the rate"
        )

    def design() -> tuple[ArrayF, ...]:
        from scipy import signal  # at first use: importing it costs ~1 s

        return (np.asarray(signal.butter(int(order), cutoff_hz, btype="low", fs=sample_hz, output="sos")),)

    return memoised("butter_lowpass_sos", (int(order), float(cutoff_hz), float(sample_hz)), design)[0]


class SosFilter:
    """Stateful block-wise IIR filter in second-order sections.

    Equal to one :func:`scipy.signal.sosfilt` over the whole signal (to ~1e-15 relative
    rounding) for any split of the signal into blocks, and **bit-for-bit independent of
    the split**, so a device's result cannot depend on how its runtime happens to cut
    time into ``advance`` calls.

    How: the filter is linear, so for a chunk of C samples the outputs and the next
    state are one matrix product ``[y; s'] = G_C · [s; x]`` (``s`` in ``sosfilt``'s
    ``zi`` layout, two values per section). ``G_C`` is built once *from sosfilt itself*
    (its responses to unit states and unit impulses). Chunks are canonical: samples
    n·C … n·C + C − 1 counted from the last :meth:`reset`, whatever the blocks. A block
    that ends inside a chunk is computed from the chunk's start state with the chunk's
    missing future samples set to zero; they meet exact zeros in ``G_C`` (causality), so
    those outputs are bit-identical to the ones the completed chunk gives later. The
    state advances only at chunk ends. Cost: one small matrix-vector product per chunk
    touched (~2 µs for C = 10), against ~30 µs per ``sosfilt`` call. The products are
    summed in a fixed order (:func:`_matvec`, not BLAS), so the compiled DAQ kernel
    reproduces them exactly.

    Parameters
    ----------
    sos : array (n_sections, 6)
        Second-order sections ``[b0, b1, b2, a0, a1, a2]`` (``a0`` = 1).
    channels : int or None
        None for 1-D blocks of shape (M,); an int C for blocks of shape (M, C).
    chunk : int
        Canonical chunk length in samples (10 = the DAQ's 1 ms at 10 kHz).
    """

    def __init__(self, sos: npt.ArrayLike, channels: int | None = None, chunk: int = 10) -> None:
        s = np.array(sos, dtype=np.float64, ndmin=2)
        if s.ndim != 2 or s.shape[1] != 6:
            raise ValueError(f"SosFilter: sos must have shape (n_sections, 6), got {s.shape}")
        if not np.allclose(s[:, 3], 1.0):
            raise ValueError("SosFilter: every section must be normalised (a0 = 1)")
        if channels is not None and channels < 1:
            raise ValueError(f"SosFilter: channels must be None or >= 1, got {channels}")
        if int(chunk) != chunk or chunk < 1:
            raise ValueError(f"SosFilter: chunk must be an integer >= 1 sample, got {chunk!r}")
        self.sos = s
        self.channels = channels
        self.chunk = int(chunk)
        self.n_state = 2 * s.shape[0]
        self._tail: tuple[int, ...] = () if channels is None else (channels,)
        self._g = self._chunk_matrix(self.chunk)
        self._zeros = np.zeros((self.chunk, *self._tail))
        self.reset()

    def reset(self) -> None:
        """Zero state (the filter at rest, as before any signal); chunk count restarts."""
        self._state: ArrayF = np.zeros((self.n_state, *self._tail))  # at the last chunk start
        self._pend: ArrayF = np.zeros((0, *self._tail))  # samples of the current chunk so far

    @property
    def chunk_matrix(self) -> ArrayF:
        """``G_C``: rows 0 … C−1 the chunk's outputs, then the state at its end, from [state; x]."""
        return self._g

    @property
    def block_state(self) -> tuple[ArrayF, ArrayF]:
        """(state at the current chunk's start, the chunk's samples so far): what a compiled
        block (:func:`firmware_sim.kernels.daq_block`) continues from."""
        return self._state, self._pend

    def set_block_state(self, state: ArrayF, pending: ArrayF) -> None:
        """Continue from the state a compiled block left (the inverse of :attr:`block_state`)."""
        self._state, self._pend = state, pending

    @property
    def zi(self) -> ArrayF:
        """The state after the last sample, in ``sosfilt``'s layout (n_sections, 2[, C])."""
        st = self._state
        if self._pend.shape[0]:
            zi = st.reshape(self.sos.shape[0], 2, *self._tail)
            from scipy import signal  # at first use: importing it costs ~0.5 s

            _, zf = signal.sosfilt(self.sos, self._pend, axis=0, zi=zi)
            return np.asarray(zf)
        return st.reshape(self.sos.shape[0], 2, *self._tail).copy()

    def _chunk_matrix(self, m: int) -> ArrayF:
        """``G_m``: the responses of sosfilt (:func:`sosfilt_exact`) to each unit state and unit impulse."""
        k = self.n_state + m
        basis = np.eye(k)
        zi = basis[:, : self.n_state].reshape(k, self.sos.shape[0], 2).transpose(1, 0, 2)
        y, zf = sosfilt_exact(self.sos, basis[:, self.n_state :], np.ascontiguousarray(zi))
        top = y.T  # (m, k): output i for unit state / unit impulse j
        bottom = zf.transpose(0, 2, 1).reshape(self.n_state, k)
        return np.ascontiguousarray(np.vstack((top, bottom)))

    def process(self, x: npt.ArrayLike) -> ArrayF:
        """Filter one block (shape (M,) or (M, C)); returns the outputs, same shape."""
        xa = np.asarray(x, dtype=np.float64)
        if xa.shape[1:] != self._tail:
            raise ValueError(
                f"SosFilter: block of shape {xa.shape} does not match the filter's channels "
                f"(expected (M{', ' + str(self.channels) if self.channels else ''}))"
            )
        m = xa.shape[0]
        c = self.chunk
        g = self._g
        p = self._pend.shape[0]
        if p == 0 and m == c:  # the usual case: one whole aligned chunk
            r = _matvec(g, np.concatenate((self._state, xa)))
            self._state = r[c:]
            return r[:c]
        if m == 0:
            return xa.copy()
        if p + m < c:  # still inside the current chunk
            pend = np.concatenate((self._pend, xa))
            r = _matvec(g, np.concatenate((self._state, pend, self._zeros[: c - p - m])))
            self._pend = pend
            return r[p : p + m]
        parts: list[ArrayF] = []
        i = c - p
        r = _matvec(g, np.concatenate((self._state, self._pend, xa[:i])))
        parts.append(r[p:c])
        state = r[c:]
        while m - i >= c:
            r = _matvec(g, np.concatenate((state, xa[i : i + c])))
            parts.append(r[:c])
            state = r[c:]
            i += c
        self._state = state
        self._pend = xa[i:].copy()
        q = m - i
        if q:
            r = _matvec(g, np.concatenate((state, self._pend, self._zeros[: c - q])))
            parts.append(r[:q])
        return np.concatenate(parts)


def sosfilt_exact(sos: ArrayF, x: ArrayF, zi: ArrayF) -> tuple[ArrayF, ArrayF]:
    """``scipy.signal.sosfilt(sos, x, axis=-1, zi=zi)`` for x of shape (rows, n) and zi of shape
    (sections, rows, 2), in plain Python with sosfilt's own update order, per sample and section::

        y = b0·x + z0;   z0 = b1·x − a1·y + z1;   z1 = b2·x − a2·y

    (bit-identical to scipy's; for the few samples of a chunk matrix, without importing
    scipy.signal).
    """
    rows, n = x.shape
    coef = [tuple(float(v) for v in sec) for sec in sos]
    y = np.empty((rows, n))
    zf = np.array(zi, dtype=np.float64)
    for r in range(rows):
        z = [[float(zf[s, r, 0]), float(zf[s, r, 1])] for s in range(len(coef))]
        for i, xv in enumerate(x[r].tolist()):
            for s, (b0, b1, b2, _, a1, a2) in enumerate(coef):
                xn = b0 * xv + z[s][0]
                z[s][0] = b1 * xv - a1 * xn + z[s][1]
                z[s][1] = b2 * xv - a2 * xn
                xv = xn
            y[r, i] = xv
        for s in range(len(coef)):
            zf[s, r, 0], zf[s, r, 1] = z[s]
    return y, zf


def _matvec(g: ArrayF, v: ArrayF) -> ArrayF:
    """``g @ v`` in a fixed order of operations: each output is numpy's sum of the products
    ``g[i, j]·v[j]`` (pairwise summation, from +0.0), not a BLAS kernel's, whose order and
    fused multiply-adds depend on the library build and the CPU.

    :func:`firmware_sim.kernels.daq_block` computes the same sums in the same order, so the
    compiled DAQ and this path agree to the bit. For blocks of C channels (v of shape (k, C))
    each output is the plain left-to-right sum.
    """
    if v.ndim == 1:
        return (g * v).sum(axis=1)
    return (g[:, :, None] * v[None, :, :]).sum(axis=1)


def tau_s_from_alpha(alpha: float, sample_period_s: float) -> float:
    """Time constant of eq. 7, ``τ = T_s·(1 − β)/β = T_s·α/(1 − α)`` (thesis eq. after Fig. 17).

    At α = 0.99 and T_s = 1/752 s (the PMAC loop) this is 0.1316 s.
    """
    if not (0.0 <= alpha < 1.0):
        raise ValueError(f"tau_s_from_alpha: alpha must be in [0, 1), got {alpha!r}")
    return sample_period_s * alpha / (1.0 - alpha)


def alpha_from_tau_s(tau_s: float, sample_period_s: float) -> float:
    """Inverse of :func:`tau_s_from_alpha`: ``α = τ/(τ + T_s)``."""
    if tau_s < 0 or sample_period_s <= 0:
        raise ValueError(f"alpha_from_tau_s: need tau_s >= 0 and T_s > 0, got {tau_s!r}, {sample_period_s!r}")
    return tau_s / (tau_s + sample_period_s)


class FirstOrderLowPass(SosFilter):
    """Eq. 7: ``δ(k+1) = α·δ(k) + β·x(k+1)``, β = 1 − α (DC gain 1).

    Transfer function ``Δ(z)/X(z) = β / (1 − α·z⁻¹)``, pole at z = α, identical to
    ``scipy.signal.lfilter([β], [1, −α], x)``. Time constant ``τ = T_s·α/β`` (see
    :func:`tau_s_from_alpha`); attenuation ``1/√(1 + (ωτ)²)`` well below the Nyquist rate.
    """

    def __init__(self, alpha: float, channels: int | None = None, chunk: int = 10) -> None:
        if not (0.0 <= alpha < 1.0):
            raise ValueError(f"FirstOrderLowPass: alpha must be in [0, 1), got {alpha!r}")
        self.alpha = float(alpha)
        self.beta = 1.0 - self.alpha
        super().__init__([[self.beta, 0.0, 0.0, 1.0, -self.alpha, 0.0]], channels, chunk)


def step_response_time_s(y: npt.ArrayLike, sample_period_s: float, fraction: float = 1.0 - math.exp(-1.0)) -> float:
    """First time (s) the response ``y`` to a unit step at sample 0 reaches ``fraction`` (63.2 %).

    Sample k is at time k·T_s; linear interpolation between the two samples around the
    crossing. Raises ValueError if it never gets there.
    """
    ya = np.asarray(y, dtype=np.float64)
    above = np.nonzero(ya >= fraction)[0]
    if above.size == 0:
        raise ValueError(f"step_response_time_s: response never reaches {fraction:.3f} in {ya.size} samples")
    k = int(above[0])
    if k == 0:
        return 0.0
    frac = (fraction - ya[k - 1]) / (ya[k] - ya[k - 1])
    return (k - 1 + frac) * sample_period_s


# --- maximum-value capture ------------------------------------------------------------------


class PeakHold:
    """Peak and hold with a free-running reset timer: the thesis's "old" capture (assumed).

    ``y(k) = max(y(k−1), x(k))`` (the ``z⁻¹`` feedback of Fig. 13), except at a *restart*
    where ``y(k) = x(k)``: the held value is forgotten and a new hold begins with the
    current sample. Restarts happen

    * every ``reset_period_samples`` samples of the device's own sample counter
      (samples n with n mod P = 0; P = 0 disables the timer). The timer is not
      synchronised to the spindle, so a hold can begin between two teeth and read the
      low force there, or see only the weaker flute before the next restart;
    * at the first sample after :meth:`reset_peak` (the RESET_PEAK command).

    State: the held value and the sample counter. Block-wise = whole (exactly: only
    maxima are taken).
    """

    def __init__(self, reset_period_samples: int = 0) -> None:
        if reset_period_samples < 0:
            raise ValueError(f"PeakHold: reset_period_samples must be >= 0, got {reset_period_samples}")
        self.reset_period_samples = int(reset_period_samples)
        self.reset()

    def reset(self) -> None:
        """Power-on state: nothing held, counter at 0."""
        self._held = -math.inf
        self._n = 0

    def reset_peak(self) -> None:
        """Restart the hold at the next sample."""
        self._held = -math.inf

    @property
    def held(self) -> float:
        return self._held

    @property
    def counter(self) -> int:
        """Samples processed since :meth:`reset` (the reset timer's count)."""
        return self._n

    def set_after_block(self, held: float, m: int) -> None:
        """The state after a block of ``m`` samples a compiled block processed, whose last
        output was ``held``."""
        self._held = held
        self._n += m

    def process(self, x: npt.ArrayLike) -> ArrayF:
        """Held maximum after each sample of the block (shape (M,))."""
        xa = np.asarray(x, dtype=np.float64)
        m = xa.shape[0]
        if m == 0:
            return xa.copy()
        p = self.reset_period_samples
        first = (-self._n) % p if p else m
        if first >= m:  # the usual case: no restart inside this block
            y = np.maximum.accumulate(xa)
            np.maximum(y, self._held, out=y)
        else:
            y = np.empty(m)
            if first:
                y[:first] = np.maximum(np.maximum.accumulate(xa[:first]), self._held)
            for s in range(first, m, p):
                e = min(s + p, m)
                y[s:e] = np.maximum.accumulate(xa[s:e])
        self._held = float(y[-1])
        self._n += m
        return y


class SlidingMax:
    """Maximum over the last ``window`` samples: the thesis's "improved" capture (assumed).

    ``y(k) = max(x(k−N+1), …, x(k))`` with N = ``window``: with N = one spindle revolution
    of samples every output covers both flutes' peaks, so it never sags between teeth
    and it follows a falling force within one revolution. :meth:`reset_peak` forgets the
    history (samples before it count as −∞). State: the last N−1 samples. Block-wise =
    whole (exactly).
    """

    def __init__(self, window: int) -> None:
        self._check(window)
        self.window = int(window)
        self.reset()

    @staticmethod
    def _check(window: int) -> None:
        if int(window) != window or window < 1:
            raise ValueError(f"SlidingMax: window must be an integer >= 1 sample, got {window!r}")

    def reset(self) -> None:
        self._hist: ArrayF = np.full(self.window - 1, -math.inf)

    def reset_peak(self) -> None:
        """Forget every sample so far (the RESET_PEAK command)."""
        self._hist[:] = -math.inf

    def set_window(self, window: int) -> None:
        """Change N, keeping the newest history samples (older, unknown ones count as −∞)."""
        self._check(window)
        n = int(window)
        if n == self.window:
            return
        keep = self._hist[max(0, self._hist.size - (n - 1)) :]
        self._hist = np.concatenate((np.full(n - 1 - keep.size, -math.inf), keep))
        self.window = n

    def process(self, x: npt.ArrayLike) -> ArrayF:
        """Sliding maximum at each sample of the block (shape (M,))."""
        xa = np.asarray(x, dtype=np.float64)
        m = xa.shape[0]
        n = self.window
        if m == 0:
            return xa.copy()
        if n == 1:
            return xa.copy()
        h = self._hist
        if m < n:
            # window i covers h[i:] and x[:i+1]
            suffix = np.maximum.accumulate(h[::-1])[::-1]
            y = np.maximum(suffix[:m], np.maximum.accumulate(xa))
            self._hist = np.concatenate((h[m:], xa))
        else:
            buf = np.concatenate((h, xa))
            y = sliding_window_view(buf, n).max(axis=1)
            self._hist = buf[-(n - 1) :].copy()
        return y


# --- converters -----------------------------------------------------------------------------


class NormalStream:
    """Standard normal draws from one seeded generator, taken in blocks.

    ``take(shape)`` returns exactly what ``rng.standard_normal(shape)`` would have at this point
    of the stream (numpy's generator fills arrays sequentially in C order), but draws
    ``block`` values at a time: a device asking for a few values per step saves the call.
    """

    def __init__(self, rng: np.random.Generator, block: int = 8192) -> None:
        self.rng = rng
        self.block = int(block)
        self._buf: ArrayF = np.zeros(0)
        self._i = 0

    def take(self, shape: tuple[int, ...]) -> ArrayF:
        n = math.prod(shape)
        if self._i + n > self._buf.size:
            rest = self._buf[self._i:]
            self._buf = np.concatenate((rest, self.rng.standard_normal(max(self.block, n - rest.size))))
            self._i = 0
        out = self._buf[self._i:self._i + n].reshape(shape)
        self._i += n
        return out


class AdcDac16:
    """A round trip through a bipolar converter, vectorised for blocks.

    ``counts = clip(rint(v/LSB), −2^(n−1), 2^(n−1)−1)``, ``v_q = counts·LSB``, exactly the
    arithmetic of :meth:`protocols.converter.Converter16.quantize` (LSB = 10 V/32768 =
    305.18 µV), without its per-call overhead. Non-finite inputs are not allowed (wire
    values are always finite).
    """

    def __init__(self, converter: Converter16 | None = None) -> None:
        self.converter = converter or Converter16()
        self.lsb_v = self.converter.volts_per_count
        self.inv_lsb = 1.0 / self.lsb_v
        self.min_count = float(self.converter.min_count)
        self.max_count = float(self.converter.max_count)

    def counts(self, volts: ArrayF) -> tuple[ArrayF, bool]:
        """Counts (as floats) and whether any sample hit a rail."""
        raw = np.rint(volts * self.inv_lsb)
        q = np.minimum(raw, self.max_count)
        np.maximum(q, self.min_count, out=q)
        # a rail was hit iff clipping changed a value; comparing the bytes is exact and ~20x
        # faster than (q != raw).any() on a 10-sample block
        return q, q.tobytes() != raw.tobytes()

    def saturated_mask(self, volts: ArrayF) -> npt.NDArray[np.bool_]:
        """Which samples would hit a rail."""
        raw = np.rint(volts * self.inv_lsb)
        return (raw > self.max_count) | (raw < self.min_count)

    def quantize(self, volts: ArrayF) -> tuple[ArrayF, bool]:
        """Volts after the converter and whether any sample saturated."""
        q, sat = self.counts(volts)
        return q * self.lsb_v, sat


# --- a synthetic test signal ----------------------------------------------------------------


def synthetic_pulse_train_n(
    t_s: npt.ArrayLike,
    spindle_rpm: float,
    peaks_n: tuple[float, ...] = (7.0, 5.0),
    duty: float = 0.5,
    phase_rev: float = 0.0,
) -> ArrayF:
    """A synthetic milling-force pulse train in N, for verification (not a cutting model).

    Each of the ``len(peaks_n)`` flutes produces, once per revolution, a half-sine
    pulse ``F_j·sin(π·u/D)`` for tooth phase u ∈ [0, D) (u ∈ [0, 1) across one tooth
    period) and zero for the rest of its tooth period. ``D`` = ``duty``, the engaged
    fraction of the tooth period. The peak of flute j is exactly ``peaks_n[j]``; the
    tooth-pass frequency is ``len(peaks_n)·rpm/60`` (333 Hz for two flutes at 10,000 rpm).
    ``phase_rev`` shifts the train by that fraction of a revolution.
    """
    if not (0.0 < duty <= 1.0):
        raise ValueError(f"synthetic_pulse_train_n: duty must be in (0, 1], got {duty!r}")
    if spindle_rpm <= 0:
        raise ValueError(f"synthetic_pulse_train_n: spindle_rpm must be > 0, got {spindle_rpm!r}")
    z = len(peaks_n)
    t = np.asarray(t_s, dtype=np.float64)
    teeth = (t * spindle_rpm / 60.0 + phase_rev) * z
    tooth = np.floor(teeth)
    u = teeth - tooth
    amp = np.asarray(peaks_n, dtype=np.float64)[(tooth.astype(np.int64) % z)]
    return np.where(u < duty, amp * np.sin(np.pi * np.minimum(u / duty, 1.0)), 0.0)
