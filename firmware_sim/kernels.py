"""Compiled per-block kernels of the emulated devices, with the numpy code as the reference.

The devices run one block of work per servo period (~1.3 ms of simulated time: 53 physics
ticks of the machine, 13 samples of the DAQ). On blocks that short numpy's per-call cost
(~1–2 µs a call, dozens of calls a block) dominates the arithmetic. The kernels here do a
block's per-sample loops in one compiled call (numba, ``cache=True``), **with the same IEEE
operations in the same order as the numpy path** of each device, so both give bit-identical
results: the numpy path stays the reference, and is what runs where numba is not installed
or not wanted. ``tests/test_kernels.py`` checks the equality on whole runs.

Kernels: :func:`machine_anchors` and :func:`machine_chunk` (the machine's hold intervals and
its ticks, passes and encoder samples), :func:`daq_block` (the DAQ chain of one block).

Which path (environment variable ``HILBRIDGE_KERNELS``, read once, when the first device
asks :func:`compiled`):

* ``auto`` (default) — compiled if numba imports, else numpy;
* ``numba`` — compiled (said on stderr, and numpy used, if numba is missing);
* ``numpy`` — the numpy reference path.

Rules the kernels keep so that they match numpy to the bit:

* no fused multiply-add and no reassociation (numba's default: ``fastmath`` off);
* sums in numpy's order (a reduction over a short, non-innermost axis adds the elements
  one after the other to +0.0, so that −0.0 + −0.0 gives +0.0 as in numpy; a contiguous
  row is summed pairwise, :func:`_row_sum`);
* Python's ``min``/``max``, ``bisect`` and ``math`` where the numpy path computes in Python
  floats (the hold intervals);
* ``np.interp`` as numpy computes it (the bracketing interval, the slope
  ``(f[j+1] − f[j])/(x[j+1] − x[j])``, then ``slope·(x − x[j]) + f[j]``);
* ``np.maximum``/``np.minimum`` with numpy's NaN and signed-zero rule (``a`` wins ties);
* scipy's ``lfilter`` (direct form II transposed) update order;
* float → int conversions truncate (``astype``), integer ``%`` is floor-modulo.

Compilation: numba caches the machine code next to this file (``__pycache__``), or in
``NUMBA_CACHE_DIR`` / the user's cache directory; a cache miss (first run, another CPU
model, a changed kernel) costs ~5–20 s of compilation, once, in the first process that builds
a machine or a DAQ; a hit costs ~0.8 s (numba's import and first dispatch). Both happen while
the device is built (:func:`_warm`), not in its first block. Where no cache can be written (a
read-only checkout and home, as in the CI's VM) the numpy path is taken, so no process
compiles without keeping the result.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF

ArrayI = npt.NDArray[np.int64]
F = TypeVar("F", bound=Callable[..., Any])

#: The values ``HILBRIDGE_KERNELS`` may take.
BACKENDS = ("auto", "numba", "numpy")


def _numba_wanted() -> bool:
    """Whether to compile, from ``HILBRIDGE_KERNELS``; a bad value or a missing numba is said in
    one line on stderr (the results do not depend on the path, only the speed)."""
    want = os.environ.get("HILBRIDGE_KERNELS", "auto").strip().lower() or "auto"
    if want not in BACKENDS:
        sys.stderr.write(f"hilbridge: HILBRIDGE_KERNELS={want!r} is not one of {', '.join(BACKENDS)}; using auto\n")
        want = "auto"
    if want == "numpy":
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        if want == "numba":
            sys.stderr.write("hilbridge: HILBRIDGE_KERNELS=numba but numba is not installed "
                             "(pip install numba); using the numpy path\n")
        return False
    return True


def _probe() -> int:
    return 0


def _cache_usable() -> bool:
    """Whether numba can keep the compiled code for this file (``__pycache__`` beside it or a
    writable user cache). Without a cache every process would compile again (seconds, or
    minutes on an emulated CPU), so the numpy path is taken instead: same results."""
    import numba

    try:
        numba.njit(cache=True)(_probe)
    except RuntimeError:  # numba: "cannot cache function …: no locator available"
        return False
    return True


#: The functions below that :func:`_load` compiles (replacing them in this module's namespace).
_KERNELS: list[str] = []
#: [whether numba is loaded and the kernels compiled (None: not decided yet), the devices' path]
_state: list[Any] = [None, None]


def _compiled(fn: F) -> F:
    """Mark ``fn`` as a kernel: plain Python (the definition of its arithmetic) until
    :func:`_load` compiles it. numba is imported only by a process that builds a device with a
    kernel (~0.8 s: its import and its first dispatch), not by every process that imports this."""
    _KERNELS.append(fn.__name__)
    return fn


#: The kernels the devices call from Python (the others are called only by kernels).
_ENTRY_POINTS = ("machine_anchors", "machine_chunk", "daq_block")


def interruptible(kernel: F) -> F:
    """``kernel`` with a KeyboardInterrupt raised as one: Ctrl-C, or the SIGTERM a recording run
    turns into one, that arrives while a compiled kernel returns leaves numba's dispatcher as a
    ``SystemError`` ("returned a result with an exception set"), caused by as many more of them
    as numba's calls inside had (``_numba_unpickle``), the first caused by the interrupt."""
    @functools.wraps(kernel)
    def call(*args: Any) -> Any:
        try:
            return kernel(*args)
        except SystemError as exc:
            cause: BaseException | None = exc.__cause__
            while isinstance(cause, SystemError):  # numba's own calls inside wrap it again, each
                cause = cause.__cause__
            if isinstance(cause, KeyboardInterrupt):
                raise cause from None
            raise

    return call  # type: ignore[return-value]  # same signature as ``kernel``


def _load() -> bool:
    """Import numba and compile (or load from the cache) every kernel, once per process."""
    if _state[0] is None:
        ok = _numba_wanted() and _cache_usable()
        if ok:
            import numba

            g = globals()
            for name in _KERNELS:  # callees resolve these globals when their caller compiles
                g[name] = numba.njit(cache=True, nogil=True, error_model="numpy")(g[name])
            _warm()
            for name in _ENTRY_POINTS:  # after the kernels that call each other were compiled
                g[name] = interruptible(g[name])
        _state[0] = ok
    return bool(_state[0])


def _warm() -> None:
    """Call each device kernel once on empty blocks of the argument types the devices pass, so
    that its code is loaded (or compiled) now, when the device is built, and not at its first
    block: a real-time node must not stall for it after the shared epoch."""
    f1, f2, f3 = np.zeros(1), np.zeros(2), np.zeros(3)
    i0, i13 = np.zeros(0, dtype=np.int64), np.zeros((1, 3), dtype=np.int64)
    g = globals()
    g["machine_anchors"](0, np.zeros(3, dtype=np.int64), np.zeros(10), f1, i0, np.zeros((0, 3)), 0, f3, f3, f3,
                         0.0, f1, 1.0, np.zeros((1, 1), dtype=np.int64), -1, 0.0, 1.0, f2, 40.0, f2,
                         np.zeros((4, 3)), np.zeros((2, 3)), 1.0, 1.0)
    g["machine_chunk"](0, 0, 1, i0, 0, 0, 1, i13, np.zeros((1, 10)), 1, f3, f3, f2, f2, 0.0, 1.0, 40.0,
                       f2, f2, 1.0, np.zeros((4, 3)), 0.0, 0.0, 0, 1.0, f1, 1, np.zeros((1, 3)), 1.0, 0.0,
                       f2, f2, np.zeros((1, 2)), f2, f2, np.zeros((1, 1)), 1, 1.0, f3, 0, 0, np.zeros((0, 3)),
                       0.0, 1.0)
    g["daq_block"](np.zeros((0, 3)), 1.0, -1.0, 1.0, 1.0, 2, np.zeros((3, 3)), f1, np.zeros(0), 2, 0.0, 0, 0,
                   True, np.zeros((3, 3)), f1, np.zeros(0), 2, 1, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0, f1)


def available() -> bool:
    """True when the compiled kernels can be used here (numba installed, wanted, its cache usable)."""
    return _load()


def compiled() -> bool:
    """True when devices built from now on use the compiled kernels (``HILBRIDGE_KERNELS``, or
    :func:`select`)."""
    if _state[1] is None:
        _state[1] = "numba" if _load() else "numpy"
    return bool(_state[1] == "numba")


def select(backend: str) -> None:
    """Choose the path of devices built from now on: ``"numba"`` or ``"numpy"`` (benchmarks and
    tests compare the two in one process; a run takes ``HILBRIDGE_KERNELS``)."""
    if backend not in ("numba", "numpy"):
        raise ValueError(f"kernels.select: {backend!r} is not 'numba' or 'numpy'")
    if backend == "numba" and not _load():
        raise RuntimeError("kernels.select('numba'): numba is not installed, its cache is not writable, "
                           "or HILBRIDGE_KERNELS=numpy")
    _state[1] = backend


# --------------------------------------------------------------------------------------
# scalar helpers, numpy's semantics


@_compiled
def _max(a: float, b: float) -> float:
    """``np.maximum(a, b)``: NaN propagates, ``a`` on ties (so −0.0 vs 0.0 gives ``a``)."""
    return a if (a >= b or a != a) else b


@_compiled
def _min(a: float, b: float) -> float:
    """``np.minimum(a, b)``."""
    return a if (a <= b or a != a) else b


@_compiled
def _interval(xp: ArrayF, x: float, guess: int) -> int:
    """``j`` with ``xp[j] <= x < xp[j+1]`` (−1 below, ``n`` above, ``n − 1`` at the last
    point): numpy's ``binary_search_with_guess``; ``guess`` only speeds the search."""
    n = xp.shape[0]
    if x < xp[0]:
        return -1
    if x > xp[n - 1]:
        return n
    if x == xp[n - 1]:
        return n - 1
    j = min(max(guess, 0), n - 2)
    if xp[j] <= x < xp[j + 1]:
        return j
    lo, hi = 0, n - 1  # xp[lo] <= x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    return lo


@_compiled
def _interp(x: float, xp: ArrayF, fp: ArrayF, left: float, right: float, guess: int) -> float:
    """``np.interp(x, xp, fp, left, right)`` for one x, the same operations."""
    if x != x:
        return x
    n = xp.shape[0]
    j = _interval(xp, x, guess)
    if j == -1:
        return left
    if j == n:
        return right
    if j == n - 1:
        return fp[j]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    r = slope * (x - xp[j]) + fp[j]
    if r != r:
        r = slope * (x - xp[j + 1]) + fp[j + 1]
        if r != r and fp[j] == fp[j + 1]:
            r = fp[j]
    return r


@_compiled
def _df2t_step(b: ArrayF, a: ArrayF, z: ArrayF, c: int, x: float) -> float:
    """One sample of scipy's ``lfilter`` (direct form II transposed, ``a[0] = 1``) on
    channel ``c`` of the state ``z`` (shape (len(b) − 1, channels)), updated in place."""
    nb = b.shape[0]
    y = z[0, c] + b[0] * x
    for i in range(nb - 2):
        z[i, c] = z[i + 1, c] + x * b[i + 1] - y * a[i + 1]
    z[nb - 2, c] = x * b[nb - 1] - y * a[nb - 1]
    return y


# --------------------------------------------------------------------------------------
# the machine (firmware_sim.machine.Machine._chunk)


@_compiled
def machine_chunk(
    k0: int, k1: int, tick_ns: int, pass_t: ArrayI, j0: int, j1: int, enc_ns: int,
    seg_i: ArrayI, seg_f: ArrayF, flutes: int,
    neg_p: ArrayF, inv_p: ArrayF,
    x_grid: ArrayF, surface: ArrayF, x0_um: float, grid_um: float, read_offset_um: float,
    cut_grid: ArrayF, cut_index: ArrayF, cut_last: float, store: ArrayF,
    spin_rad: float, omega: float, spin_ns: int, turn_scale: float, phase_index: ArrayF, n_angle: int,
    uniform_flat: ArrayF, uniform_inv_step: float, uniform_last: float,
    bxy: ArrayF, axy: ArrayF, zxy: ArrayF, bz: ArrayF, az: ArrayF, zz: ArrayF,
    oversample: int, volts_per_n: float, drift: ArrayF, drop_lo: int, drop_hi: int,
    noise: ArrayF, noise_rms: float, counts_per_um: float,
) -> tuple[ArrayI, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, bool]:
    """One chunk of the machine: slides, cut, force waveform, load cell, encoder.

    The instants are the ticks ``k0 … k1−1`` (× ``tick_ns``), the tooth passes ``pass_t``
    and the encoder samples ``j0 … j1−1`` (× ``enc_ns``), in that order. ``seg_i`` rows are
    the hold intervals ``[start ns, low columns (N), high columns (N)]``, ``seg_f`` rows
    ``[x (3), v (3), a (3), chip weights (N)]``. Load-cell states ``zxy``, ``zz`` are
    updated in place. Returns ``(all_t, pos_um, d_nom, sol, force_n, turns, volts,
    counts, saturated)``: ``pos_um`` (n, 3) for every instant, ``d_nom`` and ``sol``
    (n_cut, N, 3) for ticks and passes, ``force_n`` and ``turns`` per tick, ``volts``
    (n_out, 3) at every ``oversample``-th tick, ``counts`` (n_enc, 3), and whether any
    volt is beyond ±10 V. The arithmetic is that of the numpy path, step for step.
    """
    nt = max(k1 - k0, 0)
    npass = pass_t.shape[0]
    ne = max(j1 - j0, 0)
    nc = nt + npass
    n = nc + ne
    all_t = np.empty(n, dtype=np.int64)
    for i in range(nt):
        all_t[i] = (k0 + i) * tick_ns
    for i in range(npass):
        all_t[nt + i] = pass_t[i]
    for i in range(ne):
        all_t[nc + i] = (j0 + i) * enc_ns
    # slide positions (µm): exact ZOH from each instant's hold interval
    n_seg = seg_i.shape[0]
    seg = np.empty(n, dtype=np.int64)
    pos = np.empty((n, 3))
    for i in range(n):
        t = all_t[i]
        s = n_seg - 1  # searchsorted(start, t, "right") − 1
        while s > 0 and seg_i[s, 0] > t:
            s -= 1
        if seg_i[s, 0] > t:
            s = n_seg - 1  # (numpy's index −1)
        seg[i] = s
        h = (t - seg_i[s, 0]) * 1e-9
        for c in range(3):
            e1 = math.expm1(h * neg_p[c]) * (-inv_p[c])
            e2 = (h - e1) * inv_p[c]
            pos[i, c] = (seg_f[s, c] + seg_f[s, 3 + c] * e1 + seg_f[s, 6 + c] * e2) * 1e6
    # nominal depth under the tool, and the coupled cut (interpolated in depth and chip)
    d_nom = np.empty(nc)
    sol = np.empty((nc, flutes, 3))
    n_grid = x_grid.shape[0]
    g_guess = 0
    for i in range(nc):
        xb = pos[i, 0] - read_offset_um
        xf = pos[i, 0] + read_offset_um
        gb = int((xb - x0_um) / grid_um) if n_grid > 1 and xb == xb and abs(xb - x0_um) < 1e15 else 0
        gf = int((xf - x0_um) / grid_um) if n_grid > 1 and xf == xf and abs(xf - x0_um) < 1e15 else 0
        sb = _interp(xb, x_grid, surface, -1e9, -1e9, gb)
        sf = _interp(xf, x_grid, surface, -1e9, -1e9, gf)
        dn = _max(sb, sf) - pos[i, 2]
        d_nom[i] = dn
        fi = _min(_interp(dn, cut_grid, cut_index, cut_index[0], cut_index[cut_index.shape[0] - 1], g_guess),
                  cut_last)
        i0 = int(fi)
        g_guess = i0
        wd = fi - i0
        s = seg[i]
        for j in range(flutes):
            lo = seg_i[s, 1 + j] + i0
            hi = seg_i[s, 1 + flutes + j] + i0
            wc = seg_f[s, 9 + j]
            for q in range(3):
                a0 = store[lo, q]
                a0 += (store[lo + 1, q] - a0) * wd
                b0 = store[hi, q]
                b0 += (store[hi + 1, q] - b0) * wd
                a0 += (b0 - a0) * wc
                sol[i, j, q] = a0
    # force waveform at the ticks -> load cell (every tick) -> volts (every oversample-th)
    force = np.empty((nt, 3))
    turns = np.empty(nt)
    first = (-k0) % oversample
    n_out = len(range(first, nt, oversample))
    volts = np.empty((n_out, 3))
    saturated = False
    for i in range(nt):
        tu = (spin_rad + omega * (all_t[i] - spin_ns) * 1e-9) * turn_scale
        turns[i] = tu
        for q in range(3):
            force[i, q] = 0.0  # numpy's sum starts from +0.0: −0.0 + −0.0 sums to +0.0
        for j in range(flutes):
            ia = int(tu - phase_index[j] + 0.5) % n_angle
            row = _min(_max(sol[i, j, 2] * uniform_inv_step + 0.5, 0.0), uniform_last)
            k = int(row) * n_angle + ia
            fp = sol[i, j, 1]
            for q in range(3):
                force[i, q] += fp * uniform_flat[k, q]
        y0 = _df2t_step(bxy, axy, zxy, 0, force[i, 0])
        y1 = _df2t_step(bxy, axy, zxy, 1, force[i, 1])
        y2 = _df2t_step(bz, az, zz, 0, force[i, 2])
        if i >= first and (i - first) % oversample == 0:
            o = (i - first) // oversample
            t = all_t[i]
            tt = t * 1e-9
            dropped = drop_hi > drop_lo and drop_lo <= t < drop_hi
            for c in range(3):
                y = y0 if c == 0 else (y1 if c == 1 else y2)
                v = y * volts_per_n
                v += tt * drift[c]
                if dropped:
                    v = 0.0
                if noise_rms > 0:
                    v += noise[o, c] * noise_rms
                volts[o, c] = v
                if abs(v) > 10.0:
                    saturated = True
    counts = np.empty((ne, 3))
    for i in range(ne):
        for c in range(3):
            counts[i, c] = np.rint(pos[nc + i, c] * counts_per_um)
    return all_t, pos, d_nom, sol, force, turns, volts, counts, saturated


@_compiled
def _py_max(a: float, b: float) -> float:
    """Python's ``max(a, b)`` for two floats: ``b`` only if ``b > a``."""
    return b if b > a else a


@_compiled
def _py_min(a: float, b: float) -> float:
    """Python's ``min(a, b)`` for two floats: ``b`` only if ``b < a``."""
    return b if b < a else a


@_compiled
def _surface_one(x_um: float, x0_um: float, grid_um: float, surface: ArrayF) -> float:
    """:meth:`firmware_sim.machine.Machine._surface_one`: height at one x, −1e9 off the work."""
    fi = (x_um - x0_um) / grid_um
    n = surface.shape[0]
    if fi < 0.0 or fi > n - 1:
        return -1e9
    i0 = min(int(fi), n - 2)
    w = fi - i0
    return surface[i0] * (1.0 - w) + surface[i0 + 1] * w


@_compiled
def machine_anchors(
    t_prev: int, row_i: ArrayI, row_f: ArrayF, row_chips: ArrayF, change_t: ArrayI, servo_v: ArrayF, t_now: int,
    p_axis: ArrayF, k_axis: ArrayF, m_axis: ArrayF, rpm: float, offsets: ArrayF, chip_step: float,
    column_table: ArrayI, zero_column: int,
    x0_um: float, grid_um: float, surface: ArrayF, read_offset_um: float, cut_grid: ArrayF, store: ArrayF,
    wave_mean: ArrayF, sqrt_step: float, max_depth_um: float,
) -> tuple[ArrayI, ArrayF, ArrayF, int, int, int]:
    """The hold intervals of a chunk: :meth:`firmware_sim.machine.Machine._new_anchors` (slide
    state propagated to each servo change, the chips of its feed, their coupling plan, the
    revolution-mean force, the acceleration), the same operations in Python's order.

    Row 0 is the current anchor (``row_i``: start ns, low and high columns; ``row_f``: x, v, a,
    chip weights; ``row_chips``), one more row per change at ``change_t`` with the servo volts
    ``servo_v``. Rows that end before ``t_now`` are dropped (as ``_chunk`` does). Returns
    ``(seg_i, seg_f, chips, missing_change, missing_flute, missing_chip)``: a change whose plan
    needs a solution column not built yet stops the call with its index (and the flute, −1
    for the zero column, and the chip grid index) for the caller to build it and call again;
    ``missing_change`` is −1 when every row is done.
    """
    n_new = change_t.shape[0]
    nf = offsets.shape[0]
    seg_i = np.empty((n_new + 1, 1 + 2 * nf), dtype=np.int64)
    seg_f = np.empty((n_new + 1, 9 + nf))
    chips = np.empty((n_new + 1, nf))
    seg_i[0] = row_i
    seg_f[0] = row_f
    chips[0] = row_chips
    seg_i[0, 0] = t_prev
    n_grid = cut_grid.shape[0]
    n_depth = wave_mean.shape[0]
    for m in range(n_new):
        t_c = change_t[m]
        h_s = (t_c - seg_i[m, 0]) * 1e-9
        s = m + 1
        seg_i[s, 0] = t_c
        for c in range(3):  # _propagate
            p = p_axis[c]
            ph = p * h_s
            if ph < 1e-4:
                e1 = h_s * (1.0 - ph / 2.0 + ph * ph / 6.0)
                e2 = h_s * h_s * (0.5 - ph / 6.0 + ph * ph / 24.0 - math.pow(ph, 3.0) / 120.0)
            else:
                e1 = -math.expm1(-ph) / p
                e2 = (h_s - e1) / p
            xi, vi, ai = seg_f[m, c], seg_f[m, 3 + c], seg_f[m, 6 + c]
            seg_f[s, c] = xi + vi * e1 + ai * e2
            seg_f[s, 3 + c] = vi * math.exp(-ph) + ai * e1
        # _chips
        rev_per_s = rpm / 60.0
        if rev_per_s <= 0:
            for j in range(nf):
                chips[s, j] = -1.0
        else:
            ft = abs(seg_f[s, 3]) * 1e6 / (nf * rev_per_s)
            if ft <= 0.0:
                top = offsets[0]
                for j in range(1, nf):
                    top = _py_max(top, offsets[j])
                for j in range(nf):
                    chips[s, j] = 0.0 if offsets[j] >= top - 1e-12 else -1.0
            else:
                for j in range(nf):
                    hj = 0.0
                    for mm in range(1, nf + 1):
                        v = mm * ft + (offsets[j] - offsets[(j - mm) % nf])
                        hj = v if mm == 1 else _py_min(hj, v)
                    chips[s, j] = hj if hj > 0.0 else -1.0
        # CoupledCut.segment, from the built columns
        for j in range(nf):
            hj = chips[s, j]
            if hj < 0:
                if zero_column < 0:
                    return seg_i, seg_f, chips, m, -1, -1
                seg_i[s, 1 + j] = zero_column
                seg_i[s, 1 + nf + j] = zero_column
                seg_f[s, 9 + j] = 0.0
                continue
            fi = hj / chip_step
            i0 = int(fi)
            for ci in (i0, i0 + 1):
                if ci >= column_table.shape[1] or column_table[j, ci] < 0:
                    return seg_i, seg_f, chips, m, j, ci
            seg_i[s, 1 + j] = column_table[j, i0]
            seg_i[s, 1 + nf + j] = column_table[j, i0 + 1]
            seg_f[s, 9 + j] = fi - i0
        # _mean_force at the new position, with CoupledCut.lookup_one
        x_um, z_um = seg_f[s, 0] * 1e6, seg_f[s, 2] * 1e6
        d = _py_max(_surface_one(x_um - read_offset_um, x0_um, grid_um, surface),
                    _surface_one(x_um + read_offset_um, x0_um, grid_um, surface)) - z_um
        lo_i, hi_i = 0, n_grid  # bisect_right(grid, d) - 1
        while lo_i < hi_i:
            mid = (lo_i + hi_i) // 2
            if d < cut_grid[mid]:
                hi_i = mid
            else:
                lo_i = mid + 1
        i = min(max(lo_i - 1, 0), n_grid - 2)
        g0 = cut_grid[i]
        wd = _py_min(_py_max((d - g0) / (cut_grid[i + 1] - g0), 0.0), 1.0)
        tx = 0.0
        ty = 0.0
        tz = 0.0
        for j in range(nf):
            lo, hi, wc = seg_i[s, 1 + j], seg_i[s, 1 + nf + j], seg_f[s, 9 + j]
            a = store[lo + i, 1] + (store[lo + i + 1, 1] - store[lo + i, 1]) * wd
            b = store[hi + i, 1] + (store[hi + i + 1, 1] - store[hi + i, 1]) * wd
            f_peak = a + (b - a) * wc
            a = store[lo + i, 2] + (store[lo + i + 1, 2] - store[lo + i, 2]) * wd
            b = store[hi + i, 2] + (store[hi + i + 1, 2] - store[hi + i, 2]) * wd
            depth = a + (b - a) * wc
            if f_peak <= 0.0:
                continue
            fd = math.sqrt(_py_min(_py_max(depth, 0.0), max_depth_um)) / sqrt_step
            k = min(int(fd), n_depth - 2)
            w = fd - k
            tx += f_peak * (wave_mean[k, 0] * (1.0 - w) + wave_mean[k + 1, 0] * w)
            ty += f_peak * (wave_mean[k, 1] * (1.0 - w) + wave_mean[k + 1, 1] * w)
            tz += f_peak * (wave_mean[k, 2] * (1.0 - w) + wave_mean[k + 1, 2] * w)
        seg_f[s, 6] = k_axis[0] * servo_v[m, 0] + tx / m_axis[0]
        seg_f[s, 7] = k_axis[1] * servo_v[m, 1] + ty / m_axis[1]
        seg_f[s, 8] = k_axis[2] * servo_v[m, 2] + tz / m_axis[2]
    first = 0
    while first < n_new and seg_i[first + 1, 0] <= t_now:
        first += 1
    return seg_i[first:].copy(), seg_f[first:].copy(), chips[first:].copy(), -1, 0, 0


# --------------------------------------------------------------------------------------
# the DAQ (firmware_sim.daq.Daq._run with the "old" capture on one normal channel)


@_compiled
def _row_sum(g: ArrayF, i: int, v: ArrayF) -> float:
    """``(g * v).sum(axis=1)[i]`` as numpy sums a contiguous row: pairwise (eight partial sums
    over blocks of eight, combined as a tree, the rest added in order; a row shorter than
    eight from −0.0), then added to the reduction's +0.0."""
    k = v.shape[0]
    if k < 8:
        res = -0.0
        for j in range(k):
            res += g[i, j] * v[j]
        return 0.0 + res
    r0, r1, r2, r3 = g[i, 0] * v[0], g[i, 1] * v[1], g[i, 2] * v[2], g[i, 3] * v[3]
    r4, r5, r6, r7 = g[i, 4] * v[4], g[i, 5] * v[5], g[i, 6] * v[6], g[i, 7] * v[7]
    j = 8
    while j < k - (k % 8):
        r0 += g[i, j] * v[j]
        r1 += g[i, j + 1] * v[j + 1]
        r2 += g[i, j + 2] * v[j + 2]
        r3 += g[i, j + 3] * v[j + 3]
        r4 += g[i, j + 4] * v[j + 4]
        r5 += g[i, j + 5] * v[j + 5]
        r6 += g[i, j + 6] * v[j + 6]
        r7 += g[i, j + 7] * v[j + 7]
        j += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while j < k:
        res += g[i, j] * v[j]
        j += 1
    return 0.0 + res


@_compiled
def _sos_block(g: ArrayF, state: ArrayF, pend: ArrayF, x: ArrayF, chunk: int) -> tuple[ArrayF, ArrayF, ArrayF]:
    """:meth:`firmware_sim.dsp.SosFilter.process` for a 1-D block: (y, state, pending samples)
    after it, from the chunk matrix ``g`` (rows: the chunk's outputs, then the next state)."""
    m = x.shape[0]
    ns = state.shape[0]
    c = chunk
    st = state.copy()
    buf = np.zeros(c)
    p = pend.shape[0]
    for j in range(p):
        buf[j] = pend[j]
    y = np.empty(m)
    v = np.empty(ns + c)
    nxt = np.empty(ns)
    i = 0
    while i < m:
        take = min(c - p, m - i)
        for j in range(ns):
            v[j] = st[j]
        for j in range(p):
            v[ns + j] = buf[j]
        for j in range(take):
            v[ns + p + j] = x[i + j]
        for j in range(p + take, c):
            v[ns + j] = 0.0  # the chunk's future samples (exact zeros in g meet them)
        for r in range(take):
            y[i + r] = _row_sum(g, p + r, v)
        if p + take == c:  # the chunk is complete: the state moves to its end
            for r in range(ns):
                nxt[r] = _row_sum(g, c + r, v)
            for r in range(ns):
                st[r] = nxt[r]
            p = 0
        else:
            for j in range(take):
                buf[p + j] = x[i + j]
            p += take
        i += take
    return y, st, buf[:p].copy()


@_compiled
def _quantize(v: float, inv_lsb: float, lo: float, hi: float) -> tuple[float, bool]:
    """:meth:`firmware_sim.dsp.AdcDac16.counts` for one value: (counts, hit a rail)."""
    raw = np.rint(v * inv_lsb)
    q = _max(_min(raw, hi), lo)
    return q, (raw > hi or raw < lo)


@_compiled
def daq_block(
    v_in: ArrayF, adc_inv: float, adc_lo: float, adc_hi: float, in_scale: float, normal: int,
    bg: ArrayF, bstate: ArrayF, bpend: ArrayF, bchunk: int,
    held: float, counter: int, reset_period: int,
    filter_on: bool, fg: ArrayF, fstate: ArrayF, fpend: ArrayF, fchunk: int,
    mode: int, um_per_n: float, depth_a: float, depth_b: float, out_v_per_um: float,
    dac_inv: float, dac_lo: float, dac_hi: float, dac_lsb: float, fifo: ArrayF,
) -> tuple[ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, ArrayF, float, bool, bool]:
    """One block of the DAQ chain of Fig. 13 (A/D, Butterworth, |·|, peak hold with its reset
    timer, first-order filter, model, D/A, output delay), the numpy path's operations in order.

    ``mode`` 1 = deflection (F·µm/N), 2 = depth (Fig. 2 fit), 0 = 0 V. The filter states and
    pending samples, the held peak and the delay line come back new: ``(force_n, butter,
    captured, filtered, pin, bstate, bpend, fstate, fpend, fifo, held, in_sat, out_sat)``.
    """
    m = v_in.shape[0]
    force = np.empty((m, 3))
    in_sat = False
    for i in range(m):
        for c in range(3):
            q, hit = _quantize(v_in[i, c], adc_inv, adc_lo, adc_hi)
            in_sat = in_sat or hit
            force[i, c] = q * in_scale
    x = np.empty(m)
    for i in range(m):
        x[i] = force[i, normal]
    butter, bstate, bpend = _sos_block(bg, bstate, bpend, x, bchunk)
    ab = np.abs(butter)
    # peak hold: restarts at samples n with n mod P = 0 of the device's own counter
    captured = np.empty(m)
    first = (-counter) % reset_period if reset_period else m
    if m:
        if first >= m:
            acc = ab[0]
            for i in range(m):
                acc = _max(acc, ab[i])
                captured[i] = acc
            for i in range(m):
                captured[i] = _max(captured[i], held)
        else:
            if first:
                acc = ab[0]
                for i in range(first):
                    acc = _max(acc, ab[i])
                    captured[i] = _max(acc, held)
            for s in range(first, m, reset_period):
                acc = ab[s]
                for i in range(s, min(s + reset_period, m)):
                    acc = _max(acc, ab[i])
                    captured[i] = acc
        held = captured[m - 1]
    if filter_on:
        filtered, fstate, fpend = _sos_block(fg, fstate, fpend, captured, fchunk)
    else:
        filtered = captured
    volts = np.zeros(m)
    out_sat = False
    if mode == 1 or mode == 2:
        for i in range(m):
            f = filtered[i]
            if mode == 1:
                pred = f * um_per_n
            else:
                f = _max(f, 0.0)
                pred = depth_a * f * f + depth_b * f
            q, hit = _quantize(pred * out_v_per_um, dac_inv, dac_lo, dac_hi)
            out_sat = out_sat or hit
            volts[i] = q * dac_lsb
    d = fifo.shape[0]
    if d:
        line = np.concatenate((fifo, volts))
        pin = line[:m].copy()
        fifo = line[m:].copy()
    else:
        pin = volts
    return force, butter, captured, filtered, pin, bstate, bpend, fstate, fpend, fifo, held, in_sat, out_sat
