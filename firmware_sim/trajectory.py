"""Trapezoidal velocity profiles and the paths the feed-drive controller follows.

Tera et al. (2014) drive their feed-drive model with a "kinematic generator" that
issues position, velocity and acceleration from a trapezoidal velocity profile
(their Fig. 5): x = 2 mm at F = 240 mm/min with a = 2.68 m/s². This module is that
generator, vectorised over time, plus the contour paths of their experiments
(circles in the XY plane at equal Z steps, forming a hemisphere).

Trapezoidal profile (distance d, feed v = F/60, acceleration a, all along the path)::

    t_a = v / a,  d_a = v² / (2a)           if d >= 2·d_a (trapezoid)
    t_a = √(d / a), v_peak = a·t_a           otherwise      (triangle: no cruise)
    t_c = (d − a·t_a²) / v_peak              cruise time
    T   = 2·t_a + t_c                        duration

    s(t) = a t²/2                            0 <= t < t_a        (ACCEL)
         = a t_a²/2 + v_peak (t − t_a)       t_a <= t < t_a+t_c  (CRUISE)
         = d − a (T − t)²/2                  t_a+t_c <= t < T    (DECEL)
         = d                                 t >= T              (DONE)

Units are in the names: mm, mm/s, mm/s², s. A :class:`PathProgram` is a list of
moves (a straight line or an XY arc), each with its own trapezoid and an exact stop
at its end, so the path velocity is zero between moves.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF
from protocols.errors import HilbridgeError

__all__ = [
    "Arc",
    "Line",
    "Move",
    "PathProgram",
    "PathSample",
    "Phase",
    "TrajectoryError",
    "TrapezoidalProfile",
    "hemisphere_program",
    "step_program",
]


class TrajectoryError(HilbridgeError, ValueError):
    """A profile or path that cannot be generated; the message names the value and why."""


class Phase(enum.IntEnum):
    """Where on its profile a move is."""

    IDLE = 0  # before the move (or between moves)
    ACCEL = 1
    CRUISE = 2
    DECEL = 3
    DONE = 4  # after the last move


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise TrajectoryError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class TrapezoidalProfile:
    """Path length s(t) of a rest-to-rest move with a trapezoidal velocity profile.

    Parameters
    ----------
    distance_mm : path length in mm (>= 0; 0 gives a move of zero duration)
    feed_mm_per_min : programmed feed F in mm/min (the cruise velocity)
    accel_m_per_s2 : acceleration and deceleration in m/s²
    """

    distance_mm: float
    feed_mm_per_min: float
    accel_m_per_s2: float

    def __post_init__(self) -> None:
        d = self.distance_mm
        if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
            raise TrajectoryError(f"distance_mm must be a finite number >= 0, got {d!r}")
        _positive("feed_mm_per_min", self.feed_mm_per_min)
        _positive("accel_m_per_s2", self.accel_m_per_s2)

    @property
    def v_mm_per_s(self) -> float:
        """Programmed cruise velocity in mm/s."""
        return self.feed_mm_per_min / 60.0

    @property
    def a_mm_per_s2(self) -> float:
        return self.accel_m_per_s2 * 1000.0

    @property
    def triangular(self) -> bool:
        """True when the move is too short to reach the feed (no cruise phase)."""
        v, a = self.v_mm_per_s, self.a_mm_per_s2
        return self.distance_mm < v * v / a

    @property
    def t_accel_s(self) -> float:
        if self.triangular:
            return math.sqrt(self.distance_mm / self.a_mm_per_s2)
        return self.v_mm_per_s / self.a_mm_per_s2

    @property
    def v_peak_mm_per_s(self) -> float:
        return self.a_mm_per_s2 * self.t_accel_s

    @property
    def t_cruise_s(self) -> float:
        if self.triangular or self.distance_mm == 0:
            return 0.0
        ta = self.t_accel_s
        return (self.distance_mm - self.a_mm_per_s2 * ta * ta) / self.v_peak_mm_per_s

    @property
    def duration_s(self) -> float:
        return 2.0 * self.t_accel_s + self.t_cruise_s

    def sample(self, t_s: npt.ArrayLike) -> tuple[ArrayF, ArrayF, ArrayF]:
        """(s in mm, ds/dt in mm/s, d²s/dt² in mm/s²) at times ``t_s`` (s from the move start)."""
        t = np.asarray(t_s, dtype=np.float64)
        a, ta, tc, d = self.a_mm_per_s2, self.t_accel_s, self.t_cruise_s, self.distance_mm
        vp, T = self.v_peak_mm_per_s, self.duration_s
        s = np.zeros_like(t)
        v = np.zeros_like(t)
        acc = np.zeros_like(t)
        m1 = (t >= 0) & (t < ta)
        m2 = (t >= ta) & (t < ta + tc)
        m3 = (t >= ta + tc) & (t < T)
        m4 = t >= T
        s[m1] = 0.5 * a * t[m1] ** 2
        v[m1] = a * t[m1]
        acc[m1] = a
        s[m2] = 0.5 * a * ta * ta + vp * (t[m2] - ta)
        v[m2] = vp
        r = T - t[m3]
        s[m3] = d - 0.5 * a * r * r
        v[m3] = a * r
        acc[m3] = -a
        s[m4] = d
        return s, v, acc

    def phase(self, t_s: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """:class:`Phase` codes at times ``t_s`` (IDLE before 0, DONE from the duration on)."""
        t = np.asarray(t_s, dtype=np.float64)
        ta, tc, T = self.t_accel_s, self.t_cruise_s, self.duration_s
        out = np.full(t.shape, int(Phase.IDLE), dtype=np.int64)
        out[(t >= 0) & (t < ta)] = Phase.ACCEL
        out[(t >= ta) & (t < ta + tc)] = Phase.CRUISE
        out[(t >= ta + tc) & (t < T)] = Phase.DECEL
        out[t >= T] = Phase.DONE
        return out


def _vec3(name: str, v: Sequence[float]) -> tuple[float, float, float]:
    arr = tuple(float(x) for x in v)
    if len(arr) != 3 or not all(math.isfinite(x) for x in arr):
        raise TrajectoryError(f"{name} must be three finite numbers (x, y, z in mm), got {v!r}")
    return arr


@dataclass(frozen=True)
class Line:
    """Straight segment from ``start_mm`` to ``end_mm`` (x, y, z in mm)."""

    start_mm: tuple[float, float, float]
    end_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_mm", _vec3("Line.start_mm", self.start_mm))
        object.__setattr__(self, "end_mm", _vec3("Line.end_mm", self.end_mm))

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.subtract(self.end_mm, self.start_mm)))

    def geometry(self, s: ArrayF) -> tuple[ArrayF, ArrayF, ArrayF]:
        """(point (n,3), unit tangent (n,3), curvature vector (n,3) in 1/mm) at path length s."""
        p0 = np.asarray(self.start_mm)
        L = self.length_mm
        u = (np.asarray(self.end_mm) - p0) / L if L > 0 else np.zeros(3)
        pts = p0 + s[:, None] * u
        return pts, np.broadcast_to(u, pts.shape).copy(), np.zeros_like(pts)


@dataclass(frozen=True)
class Arc:
    """Arc in the plane z = ``center_mm[2]``: radius, start angle and signed sweep (rad, +CCW)."""

    center_mm: tuple[float, float, float]
    radius_mm: float
    start_angle_rad: float
    sweep_rad: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_mm", _vec3("Arc.center_mm", self.center_mm))
        _positive("Arc.radius_mm", self.radius_mm)
        for name in ("start_angle_rad", "sweep_rad"):
            if not math.isfinite(getattr(self, name)):
                raise TrajectoryError(f"Arc.{name} must be finite, got {getattr(self, name)!r}")

    @property
    def length_mm(self) -> float:
        return abs(self.sweep_rad) * self.radius_mm

    @property
    def start_point_mm(self) -> tuple[float, float, float]:
        c, r, a = self.center_mm, self.radius_mm, self.start_angle_rad
        return (c[0] + r * math.cos(a), c[1] + r * math.sin(a), c[2])

    def geometry(self, s: ArrayF) -> tuple[ArrayF, ArrayF, ArrayF]:
        """(point, unit tangent, curvature vector) at path length s; curvature points to the centre."""
        c, r = np.asarray(self.center_mm), self.radius_mm
        sign = 1.0 if self.sweep_rad >= 0 else -1.0
        ang = self.start_angle_rad + sign * s / r
        ca, sa = np.cos(ang), np.sin(ang)
        zeros = np.zeros_like(ang)
        pts = np.stack((c[0] + r * ca, c[1] + r * sa, np.full_like(ang, c[2])), axis=1)
        tan = np.stack((-sign * sa, sign * ca, zeros), axis=1)
        curv = np.stack((-ca / r, -sa / r, zeros), axis=1)
        return pts, tan, curv


Segment = Line | Arc


@dataclass(frozen=True)
class Move:
    """One segment travelled with one trapezoidal profile, starting at ``start_s``."""

    segment: Segment
    profile: TrapezoidalProfile
    start_s: float


@dataclass(frozen=True)
class PathSample:
    """Reference of a path at a set of instants (arrays over time; xyz columns in mm)."""

    pos_mm: ArrayF  # (n, 3)
    vel_mm_per_s: ArrayF  # (n, 3)
    acc_mm_per_s2: ArrayF  # (n, 3)
    move: npt.NDArray[np.int64]  # (n,) index of the move in force (-1 before the first)
    phase: npt.NDArray[np.int64]  # (n,) Phase of that move
    speed_mm_per_s: ArrayF  # (n,) path speed |ds/dt|


@dataclass(frozen=True)
class PathProgram:
    """A sequence of moves with exact stops, optionally separated by dwells.

    Build it with :meth:`build`; sample it with :meth:`sample`. Before the first move the
    reference is the first segment's start; after the last, the last segment's end.
    """

    moves: tuple[Move, ...]
    start_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ends_s: tuple[float, ...] = field(default=(), repr=False)

    @classmethod
    def build(
        cls,
        segments: Sequence[Segment],
        *,
        feed_mm_per_min: float,
        accel_m_per_s2: float,
        start_s: float = 0.0,
        dwell_s: float = 0.0,
    ) -> PathProgram:
        """Moves for ``segments`` back to back, each a trapezoid at the same feed and acceleration."""
        if not segments:
            raise TrajectoryError("a path needs at least one segment")
        if not (math.isfinite(start_s) and start_s >= 0):
            raise TrajectoryError(f"start_s must be >= 0 s, got {start_s!r}")
        if not (math.isfinite(dwell_s) and dwell_s >= 0):
            raise TrajectoryError(f"dwell_s must be >= 0 s, got {dwell_s!r}")
        moves: list[Move] = []
        t = float(start_s)
        ends: list[float] = []
        prev_end: tuple[float, float, float] | None = None
        for i, seg in enumerate(segments):
            p0 = seg.start_mm if isinstance(seg, Line) else seg.start_point_mm
            if prev_end is not None and not np.allclose(p0, prev_end, atol=1e-9):
                raise TrajectoryError(
                    f"segment {i} starts at {p0} mm but segment {i - 1} ended at {prev_end} mm: "
                    "a path must be continuous (insert a Line between them)"
                )
            prof = TrapezoidalProfile(seg.length_mm, feed_mm_per_min, accel_m_per_s2)
            moves.append(Move(seg, prof, t))
            t += prof.duration_s
            ends.append(t)
            t += dwell_s
            pts, _, _ = seg.geometry(np.array([seg.length_mm]))
            prev_end = (float(pts[0, 0]), float(pts[0, 1]), float(pts[0, 2]))
        first = segments[0]
        start = first.start_mm if isinstance(first, Line) else first.start_point_mm
        return cls(tuple(moves), start, tuple(ends))

    @property
    def duration_s(self) -> float:
        """Time at which the last move ends (from t = 0)."""
        return self.ends_s[-1]

    def sample(self, t_s: npt.ArrayLike) -> PathSample:
        """Reference position, velocity and acceleration at ``t_s`` (s, absolute time)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        n = t.size
        pos = np.tile(np.asarray(self.start_mm), (n, 1))
        vel = np.zeros((n, 3))
        acc = np.zeros((n, 3))
        move = np.full(n, -1, dtype=np.int64)
        phase = np.full(n, int(Phase.IDLE), dtype=np.int64)
        speed = np.zeros(n)
        for i, mv in enumerate(self.moves):
            m = t >= mv.start_s
            if not m.any():
                break
            tau = t[m] - mv.start_s
            s, ds, dds = mv.profile.sample(tau)
            pts, tan, curv = mv.segment.geometry(s)
            pos[m] = pts
            vel[m] = tan * ds[:, None]
            acc[m] = tan * dds[:, None] + curv * (ds * ds)[:, None]
            move[m] = i
            ph = mv.profile.phase(tau)
            last = i == len(self.moves) - 1
            ph[(ph == Phase.DONE)] = Phase.DONE if last else Phase.IDLE
            phase[m] = ph
            speed[m] = ds
        return PathSample(pos, vel, acc, move, phase, speed)


def step_program(
    axis: int,
    distance_mm: float = 2.0,
    *,
    feed_mm_per_min: float = 240.0,
    accel_m_per_s2: float = 2.68,
    start_s: float = 0.0,
) -> PathProgram:
    """The paper's linear displacement (§3, Fig. 5): ``distance_mm`` along axis 0/1/2 (x/y/z).

    Defaults: x = 2 mm, F = 240 mm/min, a = 2.68 m/s² (Tera et al. 2014).
    """
    if axis not in (0, 1, 2):
        raise TrajectoryError(f"axis must be 0, 1 or 2 (x, y, z), got {axis!r}")
    if not (math.isfinite(distance_mm) and distance_mm != 0):
        raise TrajectoryError(f"distance_mm must be finite and non-zero, got {distance_mm!r}")
    end = [0.0, 0.0, 0.0]
    end[axis] = float(distance_mm)
    return PathProgram.build([Line((0.0, 0.0, 0.0), tuple(end))],  # type: ignore[arg-type]
                             feed_mm_per_min=feed_mm_per_min, accel_m_per_s2=accel_m_per_s2, start_s=start_s)


def hemisphere_program(
    radius_mm: float = 5.0,
    z_step_mm: float = 0.5,
    contours: int = 3,
    *,
    feed_mm_per_min: float = 240.0,
    accel_m_per_s2: float = 2.68,
    start_s: float = 0.0,
    dwell_s: float = 0.0,
) -> PathProgram:
    """Contours of a hemisphere of radius R: full circles in XY at equal Z steps (§4).

    The tool starts at the origin (the hemisphere's axis, on the sheet z = 0), moves to
    the rim (R, 0, 0), then for k = 1..contours steps diagonally to
    (r_k, 0, −k·Δz) with r_k = √(R² − (k·Δz)²) and runs one counter-clockwise circle of
    radius r_k about the z axis. Every move has its own trapezoid (exact stops).
    """
    _positive("radius_mm", radius_mm)
    _positive("z_step_mm", z_step_mm)
    if not (isinstance(contours, int) and contours >= 1):
        raise TrajectoryError(f"contours must be an integer >= 1, got {contours!r}")
    if contours * z_step_mm >= radius_mm:
        raise TrajectoryError(
            f"{contours} contours of {z_step_mm} mm reach {contours * z_step_mm} mm, at or below the pole of a "
            f"{radius_mm} mm hemisphere: use fewer contours or a smaller z step"
        )
    segs: list[Segment] = [Line((0.0, 0.0, 0.0), (radius_mm, 0.0, 0.0))]
    here = (radius_mm, 0.0, 0.0)
    for k in range(1, contours + 1):
        z = -k * z_step_mm
        r = math.sqrt(radius_mm**2 - z * z)
        segs.append(Line(here, (r, 0.0, z)))
        segs.append(Arc((0.0, 0.0, z), r, 0.0, 2.0 * math.pi))
        here = (r, 0.0, z)
    return PathProgram.build(segs, feed_mm_per_min=feed_mm_per_min, accel_m_per_s2=accel_m_per_s2,
                             start_s=start_s, dwell_s=dwell_s)
