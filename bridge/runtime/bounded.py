"""What a node keeps in memory about a session of any length, in fixed space.

* fault frames received: the first :data:`FAULTS_KEPT` (each one is a note as well);
* :class:`NoteLog`: the node's notes (program steps, mode changes, faults, host-link
  changes) — the first and the latest :data:`NOTES_KEPT` // 2 of them; the ones between
  are counted (``dropped``) and were logged (``hilbridge.node``, INFO) when they happened.
* :class:`Distribution`: a series of integer measurements (loop jitter, frame latency, ns)
  as count, sum, exact minimum and maximum and a log-linear histogram with
  :data:`SUB_BUCKETS` buckets per power of two, which gives any percentile to within
  1/:data:`SUB_BUCKETS` of its value (and exactly below :data:`SUB_BUCKETS` ns).
"""

from __future__ import annotations

import itertools
from array import array
from collections import deque
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt

#: Notes kept per node: the first half and the latest half.
NOTES_KEPT = 20_000
#: Fault frames received that a node keeps as events (every one is also a note).
FAULTS_KEPT = 1000
#: Histogram buckets per power of two of a :class:`Distribution` (relative resolution 1/128).
SUB_BUCKETS = 128
_SHIFT = SUB_BUCKETS.bit_length() - 1


class NoteLog:
    """A node's notes, ``(t_ns, text)`` in the order noted, bounded (module docstring)."""

    def __init__(self, kept: int = NOTES_KEPT) -> None:
        self._head: list[tuple[int, str]] = []
        self._head_max = kept - kept // 2
        self._tail: deque[tuple[int, str]] = deque(maxlen=kept // 2)
        self.dropped = 0

    def append(self, note: tuple[int, str]) -> None:
        if len(self._head) < self._head_max:
            self._head.append(note)
            return
        if self._tail.maxlen is not None and len(self._tail) == self._tail.maxlen:
            self.dropped += 1
        self._tail.append(note)

    def __iter__(self) -> Iterator[tuple[int, str]]:
        return itertools.chain(self._head, self._tail)

    def __len__(self) -> int:
        return len(self._head) + len(self._tail)


def _buckets(v: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Bucket index of each value >= 0: the value itself below SUB_BUCKETS, then SUB_BUCKETS
    per power of two (``bit_length`` from the float exponent: exact below 2**53 ns, 104 days)."""
    bits = np.frexp(v.astype(np.float64))[1].astype(np.int64)
    shift = np.maximum(bits - 1 - _SHIFT, 0)
    return np.where(v < SUB_BUCKETS, v, (shift + 1) * SUB_BUCKETS + (v >> shift) - SUB_BUCKETS)


def _bucket_low(i: int) -> int:
    """Smallest value of bucket ``i`` (inverse of :func:`_buckets`)."""
    if i < SUB_BUCKETS:
        return i
    shift = i // SUB_BUCKETS - 1
    return (i % SUB_BUCKETS + SUB_BUCKETS) << shift


_TOP = (1 << 53) - 1
_N_BUCKETS = int(_buckets(np.array([_TOP]))[0]) + 1
_FOLD = 4096  # values appended before they are sorted into the histogram (one numpy pass)


class Distribution:
    """A series of integer measurements in fixed space (module docstring).

    Negative values (a wake-up before its deadline, a frame stamped after it arrived) have
    their own histogram. ``percentile(q)`` returns the midpoint of the bucket holding the
    q-th percentile sample (numpy's ``"lower"`` rank), clamped to [min, max]. Appending
    is one ``array.append``; every :data:`_FOLD` values go into the histogram at once.
    """

    def __init__(self) -> None:
        self.count = 0
        self.min: int | None = None
        self.max: int | None = None
        self._new: array[int] = array("q")
        self._pos = np.zeros(_N_BUCKETS, dtype=np.int64)
        self._neg = np.zeros(_N_BUCKETS, dtype=np.int64)

    def append(self, v: int) -> None:
        self._new.append(v)
        if len(self._new) >= _FOLD:
            self._fold()

    def _fold(self) -> None:
        if not self._new:
            return
        v = np.frombuffer(self._new, dtype=np.int64)
        self.count += v.size
        lo, hi = int(v.min()), int(v.max())
        self.min = lo if self.min is None else min(self.min, lo)
        self.max = hi if self.max is None else max(self.max, hi)
        pos = np.minimum(v[v >= 0], _TOP)
        neg = np.minimum(-v[v < 0], _TOP)
        self._pos += np.bincount(_buckets(pos), minlength=_N_BUCKETS)
        self._neg += np.bincount(_buckets(neg), minlength=_N_BUCKETS)
        self._new = array("q")

    def __len__(self) -> int:
        return self.count + len(self._new)

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) to within 1/SUB_BUCKETS; None if empty."""
        self._fold()
        if not self.count or self.min is None or self.max is None:
            return None
        rank = int(q / 100.0 * (self.count - 1))  # 0-based rank of the sample
        neg = self._neg[::-1]  # most negative first
        n_neg = int(neg.sum())
        if rank < n_neg:
            j = _N_BUCKETS - 1 - int(np.searchsorted(np.cumsum(neg), rank, side="right"))
            v = -(_bucket_low(j) + _bucket_low(j + 1) - 1) / 2.0
        else:
            i = int(np.searchsorted(np.cumsum(self._pos), rank - n_neg, side="right"))
            v = (_bucket_low(i) + _bucket_low(i + 1) - 1) / 2.0
        return float(min(max(v, self.min), self.max))

    def percentiles_us(self) -> dict[str, float | None]:
        """p50, p99 and max in µs (values in ns), rounded to 0.1 µs; None for an empty series."""
        p50, p99 = self.percentile(50), self.percentile(99)
        if p50 is None or p99 is None or self.max is None:
            return {"p50": None, "p99": None, "max": None}
        return {"p50": round(p50 / 1e3, 1), "p99": round(p99 / 1e3, 1), "max": round(self.max / 1e3, 1)}
