"""Motion programs as data, and the one engine that interprets them.

The thesis's custom G-code program (Appendix A, §4.2) puts the axes in dwell mode and
runs a ``while`` loop that, on every pass (752 Hz), computes the desired tool path,
reads the encoders and the force, computes the tracking error and writes the servo
voltages. Its subroutines were "x-direction groove with linearly varying depth" and
"... with sinusoidally varying depth", each without compensation, with predicted-depth
and with predicted-deflection compensation. Here a program is a tuple of plain-data
steps; :class:`MotionEngine` turns it into setpoints at every loop tick, and the
controller (:mod:`firmware_sim.pmac`) applies the error law and the PIDs.

Coordinates (project convention): SI metres inside the engine, millimetres and
micrometres in the step data (G-code style). x is the feed direction, z is the tool
axis, z positive = tool away from the workpiece; the nominal workpiece surface is
z = 0 until a :class:`TouchOff` finds the real one. Program coordinates ("work
coordinates") are machine coordinates shifted by that surface height in z:
``z_machine = z_work + surface_z``. Depth of cut d = −z_work (µm, positive into the
material).

Steps
-----
:class:`Dwell` hold position for a time.
:class:`LinearMove` straight line at a constant feed, no acceleration limit (the
custom loop existed precisely to drop the PMAC's lookahead and acceleration limits,
§4.1).
:class:`Groove` an x groove of a given length at a feed, its depth given by a
:class:`DepthProfile` (linear ramp or modified sine). Compensation laws act only
during a groove (the thesis's subroutines are groove moves).
:class:`TouchOff` the rotating tool stepped toward the part until F_z reaches the
threshold (§5.2.2, §5.4: 1 µm steps, about 0.1 N); the surface is then z_work = 0.
:class:`SetMode` change the compensation mode (:class:`protocols.frames.Mode`).
:class:`SpindleOn` spindle speed (announced to the others in a ``conditions`` frame).

Programs serialise to plain dicts/JSON (:meth:`Program.to_dict`,
:meth:`Program.from_dict`) for the PMAC terminal's ``OPEN PROG n … CLOSE``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from protocols.errors import HilbridgeError
from protocols.frames import Mode

__all__ = [
    "PROGRAM_NAMES",
    "ArcSweep",
    "DepthProfile",
    "Dwell",
    "EngineEvent",
    "EngineEventKind",
    "Groove",
    "LinearMove",
    "MotionEngine",
    "ProfileKind",
    "Program",
    "ProgramError",
    "SetMode",
    "SpindleOn",
    "Step",
    "TouchOff",
    "catalogue_program",
    "large_groove_finish",
    "large_groove_rough",
    "linear_groove",
    "mode_from_text",
    "mode_to_text",
    "sine_groove",
    "touch_off",
    "touch_off_groove",
]

# --- thesis defaults (sources in docs/pmac.md) ----------------------------------------------
#: Groove length in mm: §5.3.1/5.3.2 "grooves spanning 20 mm"; the linear slots of
#: Fig. 24 end at x = 20 mm.
GROOVE_LENGTH_MM = 20.0
#: Peak depth in µm: §5.3.2 "peak depth of 80 µm"; the linear slot's desired profile in
#: Fig. 24/26 ends near −80 µm.
GROOVE_DEPTH_UM = 80.0
#: Feed in mm/min (§5.3, Fig. 2): 20 mm at 100 mm/min = 12 s.
FEED_MM_PER_MIN = 100.0
#: Spindle speed in rpm (§4.2.1: the lowest speed with enough torque).
SPINDLE_RPM = 10_000
#: Hold at the groove start before feeding, s (modelling choice).
LEAD_IN_S = 0.1
#: Retract height after the groove, mm above the surface (modelling choice).
RETRACT_MM = 0.1
#: Touch-off: start height above the nominal surface (µm), step (µm, thesis: 1 µm),
#: threshold (N, thesis: "approximately 0.1 N"), time per step (s, modelling choice:
#: the 1 µm step settles in well under 50 ms with the Table 2 gains).
TOUCH_OFF_APPROACH_UM = 20.0
TOUCH_OFF_STEP_UM = 1.0
TOUCH_OFF_THRESHOLD_N = 0.1
TOUCH_OFF_STEP_DWELL_S = 0.05
TOUCH_OFF_MAX_TRAVEL_UM = 200.0


class ProgramError(HilbridgeError, ValueError):
    """A motion program that is malformed: the message names the step and the field."""


def mode_to_text(mode: Mode) -> str:
    """``Mode.PMAC_ONLY`` -> ``"pmac-only"`` (the spelling of ``pmac.compensation``)."""
    return mode.name.lower().replace("_", "-")


def mode_from_text(text: str) -> Mode:
    """Inverse of :func:`mode_to_text`; case-insensitive, ``_`` or ``-``."""
    key = str(text).strip().upper().replace("-", "_")
    try:
        return Mode[key]
    except KeyError:
        raise ProgramError(
            f"unknown compensation mode {text!r}: use one of {', '.join(mode_to_text(m) for m in Mode)}"
        ) from None


def _need(cond: bool, what: str) -> None:
    if not cond:
        raise ProgramError(what)


def _finite(x: float) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


# --- profiles -------------------------------------------------------------------------------


class ProfileKind(enum.Enum):
    """Depth profile shapes along a groove."""

    LINEAR_RAMP = "linear-ramp"
    MODIFIED_SINE = "modified-sine"


@dataclass(frozen=True)
class DepthProfile:
    """Depth of cut along a groove as a function of the fraction s = x/L in [0, 1].

    Parameters
    ----------
    kind : ProfileKind
    depth_um : float
        End depth (linear ramp) or peak depth (modified sine), µm, >= 0.
    periods : int
        Modified sine only: number of periods over the groove (1 or 2 in the thesis).
    start_depth_um : float
        Depth at s = 0 (and at every period boundary of the modified sine), µm.

    Shapes, with d0 = start_depth_um and d1 = depth_um::

        LINEAR_RAMP    d(s) = d0 + (d1 − d0)·s
        MODIFIED_SINE  d(s) = d0 + (d1 − d0)·(1 − cos(2π·n·s))/2

    The "modified" sine is a raised cosine: it starts and ends at d0 with zero slope
    (no step in depth at entry or exit) and peaks at d1 in the middle of every period.
    At a feed v over a length L its angular frequency is ω = 2π·n·v/L — 0.52 rad/s for
    n = 1 and 1.05 rad/s for n = 2 at 20 mm and 100 mm/min, the thesis's "0.52" and
    "1.05" (§5.3, printed as Hz but one period in 12 s is 0.524 rad/s).
    """

    kind: ProfileKind
    depth_um: float
    periods: int = 1
    start_depth_um: float = 0.0

    def __post_init__(self) -> None:
        _need(isinstance(self.kind, ProfileKind), f"profile kind must be a ProfileKind, got {self.kind!r}")
        _need(_finite(self.depth_um) and self.depth_um >= 0,
              f"profile depth_um must be a finite depth >= 0 µm, got {self.depth_um!r}")
        _need(_finite(self.start_depth_um) and self.start_depth_um >= 0,
              f"profile start_depth_um must be a finite depth >= 0 µm, got {self.start_depth_um!r}")
        _need(isinstance(self.periods, int) and not isinstance(self.periods, bool) and self.periods >= 1,
              f"profile periods must be an integer >= 1, got {self.periods!r}")

    def depth_um_at(self, fraction: float) -> float:
        """Depth in µm at the fraction ``fraction`` ∈ [0, 1] of the groove (clipped)."""
        s = 0.0 if fraction < 0.0 else 1.0 if fraction > 1.0 else fraction
        d0 = self.start_depth_um
        if self.kind is ProfileKind.LINEAR_RAMP:
            return d0 + (self.depth_um - d0) * s
        return d0 + (self.depth_um - d0) * 0.5 * (1.0 - math.cos(2.0 * math.pi * self.periods * s))

    def depth_um_array(self, fraction: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Vectorised :meth:`depth_um_at` (for reports: the desired profile)."""
        s = np.clip(np.asarray(fraction, dtype=np.float64), 0.0, 1.0)
        d0 = self.start_depth_um
        if self.kind is ProfileKind.LINEAR_RAMP:
            return d0 + (self.depth_um - d0) * s
        return d0 + (self.depth_um - d0) * 0.5 * (1.0 - np.cos(2.0 * np.pi * self.periods * s))


# --- steps ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dwell:
    """Hold every axis for ``seconds`` (>= 0)."""

    seconds: float

    def __post_init__(self) -> None:
        _need(_finite(self.seconds) and self.seconds >= 0, f"seconds must be a finite time >= 0 s, got {self.seconds!r}")


@dataclass(frozen=True)
class LinearMove:
    """Straight move to work coordinates (mm) at ``feed_mm_per_min`` along the path.

    An axis given as ``None`` keeps its position. ``relative=True`` makes the targets
    increments (G91). Velocity is constant over the move (no acceleration limit).
    """

    feed_mm_per_min: float
    x_mm: float | None = None
    y_mm: float | None = None
    z_mm: float | None = None
    relative: bool = False

    def __post_init__(self) -> None:
        _need(_finite(self.feed_mm_per_min) and self.feed_mm_per_min > 0,
              f"feed_mm_per_min must be a finite feed > 0 mm/min, got {self.feed_mm_per_min!r}")
        for name in ("x_mm", "y_mm", "z_mm"):
            v = getattr(self, name)
            _need(v is None or _finite(v), f"{name} must be a finite position in mm or None, got {v!r}")
        _need(isinstance(self.relative, bool), f"relative must be true or false, got {self.relative!r}")


@dataclass(frozen=True)
class Groove:
    """An x-direction groove: x advances ``length_mm`` at ``feed_mm_per_min`` while the
    depth follows ``profile`` (z_work = −d). ``direction`` is +1 (along +x) or −1."""

    length_mm: float
    feed_mm_per_min: float
    profile: DepthProfile
    direction: int = 1

    def __post_init__(self) -> None:
        _need(_finite(self.length_mm) and self.length_mm > 0, f"length_mm must be a finite length > 0 mm, got {self.length_mm!r}")
        _need(_finite(self.feed_mm_per_min) and self.feed_mm_per_min > 0,
              f"feed_mm_per_min must be a finite feed > 0 mm/min, got {self.feed_mm_per_min!r}")
        _need(isinstance(self.profile, DepthProfile), f"profile must be a DepthProfile, got {self.profile!r}")
        _need(self.direction in (1, -1) and not isinstance(self.direction, bool),
              f"direction must be +1 or -1, got {self.direction!r}")

    @property
    def duration_s(self) -> float:
        """Time to cut the groove: length / feed (12 s for 20 mm at 100 mm/min)."""
        return self.length_mm / (self.feed_mm_per_min / 60.0)

    @property
    def angular_frequency_rad_s(self) -> float:
        """Profile angular frequency 2π·periods/duration (modified sine), rad/s; 0 for a ramp."""
        if self.profile.kind is ProfileKind.MODIFIED_SINE:
            return 2.0 * math.pi * self.profile.periods / self.duration_s
        return 0.0

    def desired_depth_um(self, x_from_start_mm: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Desired depth (µm) at distances from the groove start along its direction (mm)."""
        return self.profile.depth_um_array(np.asarray(x_from_start_mm, dtype=np.float64) / self.length_mm)


@dataclass(frozen=True)
class TouchOff:
    """Find the workpiece surface: step the rotating tool toward the part (−z).

    At every loop tick the PMAC's latest F_z reading (N, its own A/D) is compared with
    ``threshold_n``; once reached, the commanded z becomes the work surface
    (z_work = 0) and the step ends. Otherwise z is lowered by ``step_um`` every
    ``step_dwell_s``. More than ``max_travel_um`` of travel without contact is a
    program error.
    """

    step_um: float = TOUCH_OFF_STEP_UM
    threshold_n: float = TOUCH_OFF_THRESHOLD_N
    step_dwell_s: float = TOUCH_OFF_STEP_DWELL_S
    max_travel_um: float = TOUCH_OFF_MAX_TRAVEL_UM

    def __post_init__(self) -> None:
        _need(_finite(self.step_um) and self.step_um > 0, f"step_um must be a finite step > 0 µm, got {self.step_um!r}")
        _need(_finite(self.threshold_n) and self.threshold_n > 0,
              f"threshold_n must be a finite force > 0 N, got {self.threshold_n!r}")
        _need(_finite(self.step_dwell_s) and self.step_dwell_s > 0,
              f"step_dwell_s must be a finite time > 0 s, got {self.step_dwell_s!r}")
        _need(_finite(self.max_travel_um) and self.max_travel_um >= self.step_um,
              f"max_travel_um must be finite and >= step_um, got {self.max_travel_um!r}")


@dataclass(frozen=True)
class SetMode:
    """Switch the compensation mode (the PMAC announces it in a ``control`` SET_MODE frame)."""

    mode: Mode

    def __post_init__(self) -> None:
        _need(isinstance(self.mode, Mode), f"mode must be a protocols.frames.Mode, got {self.mode!r}")


@dataclass(frozen=True)
class SpindleOn:
    """Spindle speed in rpm (announced in a ``conditions`` frame)."""

    rpm: int

    def __post_init__(self) -> None:
        _need(isinstance(self.rpm, int) and not isinstance(self.rpm, bool) and 0 < self.rpm <= 65535,
              f"rpm must be an integer speed in 1..65535 rpm, got {self.rpm!r}")


@dataclass(frozen=True)
class ArcSweep:
    """Sweep the ball centre along an arc of the y–z cross-section of a groove along x (§5.7, Fig. 54).

    The groove axis is at work (y, z) = (``centre_y_mm``, ``centre_z_mm``); γ is the sweep
    angle from the −z direction (γ = 0: groove bottom), positive toward +y. The ball
    centre runs at ``path_radius_mm`` ρ_c: ``(y_c + ρ_c·sin γ, z_c − ρ_c·cos γ)``; the
    programmed (slide) point is the ball's lowest point, ``tool_radius_mm`` below it.
    γ goes linearly from ``start_deg`` to ``end_deg`` at ``feed_mm_per_min`` along the
    centre path; x holds. Compensation acts along the local normal into the material,
    ``n(γ) = (sin γ, −cos γ)`` (``MotionEngine.comp_dir_y``, ``comp_dir_z``).
    """

    path_radius_mm: float
    tool_radius_mm: float
    start_deg: float
    end_deg: float
    feed_mm_per_min: float
    centre_y_mm: float = 0.0
    centre_z_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("path_radius_mm", "feed_mm_per_min"):
            v = getattr(self, name)
            _need(_finite(v) and v > 0, f"{name} must be finite and > 0, got {v!r}")
        for name in ("tool_radius_mm", "start_deg", "end_deg", "centre_y_mm", "centre_z_mm"):
            v = getattr(self, name)
            _need(_finite(v), f"{name} must be a finite number, got {v!r}")
        _need(self.tool_radius_mm >= 0, f"tool_radius_mm must be >= 0 mm, got {self.tool_radius_mm!r}")
        _need(self.start_deg != self.end_deg, "start_deg and end_deg must differ (an arc of zero length)")

    @property
    def duration_s(self) -> float:
        """Arc length of the centre path over the feed: ρ_c·|Δγ| / v."""
        return self.path_radius_mm * abs(math.radians(self.end_deg - self.start_deg)) / (self.feed_mm_per_min / 60.0)

    def point_m(self, gamma_rad: float, surface_z_m: float = 0.0) -> tuple[float, float]:
        """Programmed (y, z) machine position in m at sweep angle ``gamma_rad``."""
        rc = self.path_radius_mm * 1e-3
        y = self.centre_y_mm * 1e-3 + rc * math.sin(gamma_rad)
        z = surface_z_m + self.centre_z_mm * 1e-3 - rc * math.cos(gamma_rad) - self.tool_radius_mm * 1e-3
        return y, z


Step = Dwell | LinearMove | Groove | TouchOff | SetMode | SpindleOn | ArcSweep
_STEP_TYPES: dict[str, type] = {t.__name__: t for t in (Dwell, LinearMove, Groove, TouchOff, SetMode, SpindleOn,
                                                        ArcSweep)}


def _step_to_dict(step: Step) -> dict[str, Any]:
    out: dict[str, Any] = {"type": type(step).__name__}
    for f in dataclasses.fields(step):
        v = getattr(step, f.name)
        if isinstance(v, DepthProfile):
            v = {"kind": v.kind.value, "depth_um": v.depth_um, "periods": v.periods,
                 "start_depth_um": v.start_depth_um}
        elif isinstance(v, Mode):
            v = mode_to_text(v)
        out[f.name] = v
    return out


def _step_from_dict(d: Mapping[str, Any]) -> Step:
    if not isinstance(d, Mapping):
        raise ProgramError(f"a step must be a mapping with a 'type' key, got {d!r}")
    kind = d.get("type")
    cls = _STEP_TYPES.get(str(kind))
    if cls is None:
        raise ProgramError(f"unknown step type {kind!r}: use one of {', '.join(_STEP_TYPES)}")
    names = {f.name for f in dataclasses.fields(cls)}
    extra = set(d) - names - {"type"}
    if extra:
        raise ProgramError(f"{kind}: unknown field(s) {', '.join(sorted(extra))} (fields: {', '.join(sorted(names))})")
    kw = {k: v for k, v in d.items() if k != "type"}
    if "profile" in kw:
        p = kw["profile"]
        if not isinstance(p, Mapping):
            raise ProgramError(f"{kind}: profile must be a mapping, got {p!r}")
        try:
            pk = ProfileKind(p.get("kind"))
        except ValueError:
            raise ProgramError(
                f"{kind}: profile kind {p.get('kind')!r} unknown: use one of {', '.join(k.value for k in ProfileKind)}"
            ) from None
        pextra = set(p) - {"kind", "depth_um", "periods", "start_depth_um"}
        if pextra:
            raise ProgramError(f"{kind}: profile has unknown field(s) {', '.join(sorted(pextra))}")
        try:
            kw["profile"] = DepthProfile(pk, **{k: v for k, v in p.items() if k != "kind"})
        except TypeError as exc:
            raise ProgramError(f"{kind}: profile: {exc}") from None
    if "mode" in kw:
        kw["mode"] = mode_from_text(kw["mode"])
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ProgramError(f"{kind}: {exc}") from None
    except ProgramError as exc:
        raise ProgramError(f"{kind}: {exc}") from None


@dataclass(frozen=True)
class Program:
    """A named motion program: a tuple of steps. ``number`` is its PMAC ``PROG n``."""

    name: str
    steps: tuple[Step, ...]
    number: int = 1
    description: str = ""

    def __post_init__(self) -> None:
        _need(isinstance(self.name, str) and self.name != "", f"program name must be a non-empty string, got {self.name!r}")
        _need(isinstance(self.number, int) and not isinstance(self.number, bool) and 1 <= self.number <= 32767,
              f"program {self.name!r}: number must be an integer in 1..32767, got {self.number!r}")
        _need(isinstance(self.steps, tuple), f"program {self.name!r}: steps must be a tuple")
        for i, s in enumerate(self.steps):
            _need(isinstance(s, tuple(_STEP_TYPES.values())),
                  f"program {self.name!r} step {i}: {s!r} is not a step ({', '.join(_STEP_TYPES)})")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (JSON-ready)."""
        return {"name": self.name, "number": self.number, "description": self.description,
                "steps": [_step_to_dict(s) for s in self.steps]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Program:
        """Inverse of :meth:`to_dict`; errors name the step index and the field."""
        if not isinstance(d, Mapping):
            raise ProgramError(f"a program must be a mapping with 'name' and 'steps', got {type(d).__name__}")
        extra = set(d) - {"name", "number", "description", "steps"}
        if extra:
            raise ProgramError(f"program: unknown field(s) {', '.join(sorted(extra))}")
        if "name" not in d or "steps" not in d:
            raise ProgramError("program: needs 'name' and 'steps'")
        raw = d["steps"]
        if not isinstance(raw, Sequence) or isinstance(raw, str):
            raise ProgramError(f"program {d['name']!r}: steps must be a list, got {type(raw).__name__}")
        steps = []
        for i, s in enumerate(raw):
            try:
                steps.append(_step_from_dict(s))
            except ProgramError as exc:
                raise ProgramError(f"program {d['name']!r} step {i}: {exc}") from None
        return cls(str(d["name"]), tuple(steps), d.get("number", 1), str(d.get("description", "")))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Program:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ProgramError(f"program JSON is not valid JSON: {exc}") from None
        return cls.from_dict(d)

    def nominal_duration_s(self, start_m: Sequence[float] = (0.0, 0.0, 0.0)) -> float:
        """Program length in s if it starts at machine position ``start_m`` (m).

        Exact for Dwell, LinearMove, Groove; a TouchOff is assumed to make contact one
        step below the nominal surface z = 0 (the real time depends on where the part is).
        """
        pos = [float(v) for v in start_m]
        surface = 0.0
        total = 0.0
        for st in self.steps:
            if isinstance(st, Dwell):
                total += st.seconds
            elif isinstance(st, LinearMove):
                tgt = list(pos)
                for a, v in enumerate((st.x_mm, st.y_mm, st.z_mm)):
                    if v is not None:
                        tgt[a] = pos[a] + v * 1e-3 if st.relative else v * 1e-3 + (surface if a == 2 else 0.0)
                total += math.dist(pos, tgt) / (st.feed_mm_per_min * 1e-3 / 60.0)
                pos = tgt
            elif isinstance(st, Groove):
                total += st.duration_s
                pos[0] += st.direction * st.length_mm * 1e-3
                pos[2] = surface - st.profile.depth_um_at(1.0) * 1e-6
            elif isinstance(st, ArcSweep):
                total += st.duration_s
                pos[1], pos[2] = st.point_m(math.radians(st.end_deg), surface)
            elif isinstance(st, TouchOff):
                n = max(0, math.floor(pos[2] * 1e6 / st.step_um)) + 1
                total += n * st.step_dwell_s
                surface = pos[2] = pos[2] - n * st.step_um * 1e-6
        return total

    def grooves(self) -> list[Groove]:
        return [s for s in self.steps if isinstance(s, Groove)]

    def first_spindle_rpm(self) -> int | None:
        return next((s.rpm for s in self.steps if isinstance(s, SpindleOn)), None)

    def first_feed_mm_per_min(self) -> float | None:
        """Feed of the first groove (the cutting feed), else of the first move."""
        g = self.grooves()
        if g:
            return g[0].feed_mm_per_min
        return next((s.feed_mm_per_min for s in self.steps if isinstance(s, LinearMove)), None)


# --- the thesis's programs --------------------------------------------------------------------


def _groove_program(name: str, number: int, profile: DepthProfile, *, length_mm: float, feed_mm_per_min: float,
                    spindle_rpm: int, lead_in_s: float, retract_mm: float, description: str,
                    touch_off_first: bool = False, touch_off_threshold_n: float = TOUCH_OFF_THRESHOLD_N) -> Program:
    steps: list[Step] = [SpindleOn(spindle_rpm)]
    if touch_off_first:
        steps += [LinearMove(feed_mm_per_min, z_mm=TOUCH_OFF_APPROACH_UM / 1000.0),
                  TouchOff(threshold_n=touch_off_threshold_n)]
    steps += [
        LinearMove(feed_mm_per_min, z_mm=0.0),
        Dwell(lead_in_s),
        Groove(length_mm, feed_mm_per_min, profile),
        LinearMove(feed_mm_per_min, z_mm=retract_mm),
    ]
    return Program(name, tuple(steps), number, description)


def linear_groove(*, length_mm: float = GROOVE_LENGTH_MM, depth_um: float = GROOVE_DEPTH_UM,
                  feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                  lead_in_s: float = LEAD_IN_S, retract_mm: float = RETRACT_MM) -> Program:
    """§5.2 linear slotting cut: 20 mm at 100 mm/min (12 s), depth 0 -> 80 µm linearly.

    Steps: spindle on; move to the surface (z_work = 0; zero-length if already there);
    hold ``lead_in_s``; the groove; retract to ``retract_mm`` above the surface.
    """
    return _groove_program("linear-groove", 1, DepthProfile(ProfileKind.LINEAR_RAMP, depth_um),
                           length_mm=length_mm, feed_mm_per_min=feed_mm_per_min, spindle_rpm=spindle_rpm,
                           lead_in_s=lead_in_s, retract_mm=retract_mm,
                           description=f"linear slot {length_mm:g} mm, 0-{depth_um:g} um, {feed_mm_per_min:g} mm/min")


def sine_groove(periods: int = 1, *, length_mm: float = GROOVE_LENGTH_MM, depth_um: float = GROOVE_DEPTH_UM,
                feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                lead_in_s: float = LEAD_IN_S, retract_mm: float = RETRACT_MM) -> Program:
    """§5.3 modified-sine groove: 20 mm, peak 80 µm, 100 mm/min, ``periods`` 1 or 2."""
    return _groove_program(f"sine-groove-{periods}", 1 + periods,
                           DepthProfile(ProfileKind.MODIFIED_SINE, depth_um, periods=periods),
                           length_mm=length_mm, feed_mm_per_min=feed_mm_per_min, spindle_rpm=spindle_rpm,
                           lead_in_s=lead_in_s, retract_mm=retract_mm,
                           description=f"{periods}-period modified sine {length_mm:g} mm, peak {depth_um:g} um")


def touch_off(*, spindle_rpm: int = SPINDLE_RPM, feed_mm_per_min: float = FEED_MM_PER_MIN,
              approach_um: float = TOUCH_OFF_APPROACH_UM, step: TouchOff | None = None) -> Program:
    """§5.2.2/§5.4 touch-off alone: rise to ``approach_um`` above z = 0, then step down."""
    return Program("touch-off", (SpindleOn(spindle_rpm), LinearMove(feed_mm_per_min, z_mm=approach_um / 1000.0),
                                 step or TouchOff()), 4, "find the workpiece surface")


def touch_off_groove(*, length_mm: float = GROOVE_LENGTH_MM, depth_um: float = GROOVE_DEPTH_UM,
                     feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                     lead_in_s: float = LEAD_IN_S, retract_mm: float = RETRACT_MM,
                     touch_off_threshold_n: float = TOUCH_OFF_THRESHOLD_N) -> Program:
    """Touch off, then the linear groove from the surface found (the tool starts in contact)."""
    return _groove_program("touch-off-groove", 5, DepthProfile(ProfileKind.LINEAR_RAMP, depth_um),
                           length_mm=length_mm, feed_mm_per_min=feed_mm_per_min, spindle_rpm=spindle_rpm,
                           lead_in_s=lead_in_s, retract_mm=retract_mm, touch_off_first=True,
                           touch_off_threshold_n=touch_off_threshold_n,
                           description="touch off, then the linear slot")


# --- §5.7 large grooves (geometry: docs/large-grooves.md) --------------------------------------
#: Rough pass: 3.0 mm ball (radius 1.5 mm) at constant depth; the groove axis is then
#: LARGE_GROOVE_AXIS_Z_MM = radius − depth above the surface.
LARGE_GROOVE_ROUGH_RADIUS_MM = 1.5
LARGE_GROOVE_DEPTH_MM = 0.5
LARGE_GROOVE_AXIS_Z_MM = LARGE_GROOVE_ROUGH_RADIUS_MM - LARGE_GROOVE_DEPTH_MM
#: Rough pass path: ramp in over LARGE_GROOVE_RAMP_MM, then full depth for
#: LARGE_GROOVE_FULL_MM; the cross-section is measured at LARGE_GROOVE_STATION_X_MM.
LARGE_GROOVE_RAMP_MM = 1.5
LARGE_GROOVE_FULL_MM = 2.5
LARGE_GROOVE_STATION_X_MM = LARGE_GROOVE_RAMP_MM + LARGE_GROOVE_FULL_MM / 2
#: Finish pass: 0.8 mm ball (radius 0.4 mm) sweeping γ on a 1.6 mm groove radius.
LARGE_GROOVE_FINISH_RADIUS_MM = 1.6
LARGE_GROOVE_FINISH_TOOL_RADIUS_MM = 0.4
LARGE_GROOVE_SWEEP_DEG = 62.0
#: Approach feed for the moves in air (modelling choice).
LARGE_GROOVE_APPROACH_FEED_MM_PER_MIN = 200.0


def large_groove_rough(*, feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                       lead_in_s: float = LEAD_IN_S) -> Program:
    """§5.7 rough pass: the 3.0 mm ball ramps to LARGE_GROOVE_DEPTH_MM and cuts along x at full depth."""
    d_um = LARGE_GROOVE_DEPTH_MM * 1000.0
    return Program("large-groove-rough", (
        SpindleOn(spindle_rpm),
        Dwell(lead_in_s),
        Groove(LARGE_GROOVE_RAMP_MM, feed_mm_per_min, DepthProfile(ProfileKind.LINEAR_RAMP, d_um)),
        Groove(LARGE_GROOVE_FULL_MM, feed_mm_per_min, DepthProfile(ProfileKind.LINEAR_RAMP, d_um, start_depth_um=d_um)),
        LinearMove(feed_mm_per_min, z_mm=RETRACT_MM),
    ), 57, f"large groove rough pass: 3.0 mm ball, {d_um:g} um deep, {feed_mm_per_min:g} mm/min")


def large_groove_finish(*, feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                        lead_in_s: float = LEAD_IN_S) -> Program:
    """§5.7 finish pass: the 0.8 mm ball sweeps γ = −62° … +62° across the roughed groove (Fig. 54)."""
    sweep = ArcSweep(LARGE_GROOVE_FINISH_RADIUS_MM - LARGE_GROOVE_FINISH_TOOL_RADIUS_MM,
                     LARGE_GROOVE_FINISH_TOOL_RADIUS_MM, -LARGE_GROOVE_SWEEP_DEG, LARGE_GROOVE_SWEEP_DEG,
                     feed_mm_per_min, 0.0, LARGE_GROOVE_AXIS_Z_MM)
    y0, z0 = sweep.point_m(math.radians(sweep.start_deg))
    return Program("large-groove-finish", (
        SpindleOn(spindle_rpm),
        LinearMove(LARGE_GROOVE_APPROACH_FEED_MM_PER_MIN, y_mm=y0 * 1e3, z_mm=z0 * 1e3),
        Dwell(lead_in_s),
        sweep,
        LinearMove(LARGE_GROOVE_APPROACH_FEED_MM_PER_MIN, z_mm=RETRACT_MM),
    ), 58, f"large groove finish pass: 0.8 mm ball sweeping +-{LARGE_GROOVE_SWEEP_DEG:g} deg on "
          f"{LARGE_GROOVE_FINISH_RADIUS_MM:g} mm")


#: Names accepted by ``pmac.program`` / :func:`catalogue_program`.
PROGRAM_NAMES = ("linear-groove", "sine-groove-1", "sine-groove-2", "touch-off", "touch-off-groove",
                 "large-groove-rough", "large-groove-finish")


def catalogue_program(name: str, *, length_mm: float = GROOVE_LENGTH_MM, depth_um: float = GROOVE_DEPTH_UM,
                      feed_mm_per_min: float = FEED_MM_PER_MIN, spindle_rpm: int = SPINDLE_RPM,
                      touch_off_threshold_n: float = TOUCH_OFF_THRESHOLD_N) -> Program:
    """One of the thesis's programs by name (see :data:`PROGRAM_NAMES`)."""
    kw = {"length_mm": length_mm, "depth_um": depth_um, "feed_mm_per_min": feed_mm_per_min,
          "spindle_rpm": spindle_rpm}
    if name == "linear-groove":
        return linear_groove(**kw)  # type: ignore[arg-type]
    if name == "sine-groove-1":
        return sine_groove(1, **kw)  # type: ignore[arg-type]
    if name == "sine-groove-2":
        return sine_groove(2, **kw)  # type: ignore[arg-type]
    if name == "touch-off":
        return touch_off(spindle_rpm=spindle_rpm, feed_mm_per_min=feed_mm_per_min,
                         step=TouchOff(threshold_n=touch_off_threshold_n))
    if name == "touch-off-groove":
        return touch_off_groove(**kw, touch_off_threshold_n=touch_off_threshold_n)  # type: ignore[arg-type]
    if name == "large-groove-rough":
        return large_groove_rough(feed_mm_per_min=feed_mm_per_min, spindle_rpm=spindle_rpm)
    if name == "large-groove-finish":
        return large_groove_finish(feed_mm_per_min=feed_mm_per_min, spindle_rpm=spindle_rpm)
    raise ProgramError(f"unknown program {name!r}: use one of {', '.join(PROGRAM_NAMES)}")


# --- the engine -----------------------------------------------------------------------------


class EngineEventKind(enum.Enum):
    STEP = "step"  # a step began (value = step index)
    SPINDLE = "spindle"  # SpindleOn executed (value = rpm)
    MODE = "mode"  # SetMode executed (value = Mode)
    FEED = "feed"  # a groove began at a feed (value = mm/min)
    TOUCH_OFF = "touch-off"  # surface found (value = machine z in m)
    ERROR = "error"  # program error (text says what); the program stops
    ENDED = "ended"  # the last step finished


@dataclass(frozen=True)
class EngineEvent:
    kind: EngineEventKind
    step_index: int
    value: float = 0.0
    text: str = ""


class MotionEngine:
    """Interprets a :class:`Program` one loop tick at a time.

    Interface
    ---------
    input
        ``force_reader()`` -> the controller's latest F_z reading in N (only a
        :class:`TouchOff` asks for it).
    outputs (attributes, valid after :meth:`start` and every :meth:`tick`)
        ``x_m, y_m, z_m`` desired machine positions [m]; ``depth_m`` desired depth of
        cut [m] (groove only, else 0); ``in_groove`` (compensation active);
        ``step_index``; ``ended``; ``failed``; ``surface_z_m`` (work surface, machine
        z [m]); ``events`` (list of :class:`EngineEvent`, the caller drains it).
    parameters
        ``period_ns`` loop period [ns].

    Timing: step time is integer ns. A step that finishes within a tick hands the
    remaining time to the next step in the same tick, so step boundaries cost no
    stall and zero-length steps (SpindleOn, SetMode, a zero-length move) take no time.
    """

    def __init__(self, program: Program, period_ns: int, force_reader: Callable[[], float]) -> None:
        if not isinstance(program, Program):
            raise ProgramError(f"MotionEngine needs a Program, got {type(program).__name__}")
        if period_ns <= 0:
            raise ProgramError(f"MotionEngine: period_ns must be > 0 ns, got {period_ns}")
        self.program = program
        self.period_ns = int(period_ns)
        self.force_reader = force_reader
        self.reset()

    def reset(self) -> None:
        self.x_m = self.y_m = self.z_m = 0.0
        self.depth_m = 0.0
        self.in_groove = False
        self.comp_dir_y, self.comp_dir_z = 0.0, -1.0  # compensation direction into the material
        self.step_index = 0
        self.started = False
        self.ended = False
        self.failed = False
        self.surface_z_m = 0.0
        self.events: list[EngineEvent] = []
        self._pos = [0.0, 0.0, 0.0]
        self._t_ns = 0
        self._run: Callable[[int], int | None] | None = None

    # public

    def start(self, position_m: Sequence[float]) -> None:
        """Begin the program at machine position ``position_m`` (x, y, z in m); tick 0."""
        self.reset()
        self._pos = [float(position_m[0]), float(position_m[1]), float(position_m[2])]
        self.x_m, self.y_m, self.z_m = self._pos
        self.started = True
        self._evaluate()

    def tick(self) -> None:
        """Advance one loop period and update the outputs."""
        if self.ended:
            return
        self._t_ns += self.period_ns
        self._evaluate()

    # interpreter

    def _evaluate(self) -> None:
        steps = self.program.steps
        while True:
            if self.step_index >= len(steps):
                self._finish(EngineEventKind.ENDED, "")
                return
            if self._run is None:
                self._begin(steps[self.step_index])
            run = self._run
            assert run is not None  # set by _begin
            carry = run(self._t_ns)
            if carry is None or self.ended:
                return
            self.step_index += 1
            self._run = None
            self._t_ns = carry

    def _finish(self, kind: EngineEventKind, text: str) -> None:
        self.x_m, self.y_m, self.z_m = self._pos
        self.in_groove = False
        self.depth_m = 0.0
        self.ended = True
        self.failed = kind is EngineEventKind.ERROR
        self.events.append(EngineEvent(kind, self.step_index, 0.0, text))

    def _begin(self, step: Step) -> None:
        i = self.step_index
        self.events.append(EngineEvent(EngineEventKind.STEP, i, float(i), type(step).__name__))
        self._p0 = tuple(self._pos)
        if isinstance(step, Dwell):
            self._dur_ns = round(step.seconds * 1e9)
            self._run = self._run_dwell
        elif isinstance(step, LinearMove):
            tgt = list(self._pos)
            offs = (0.0, 0.0, self.surface_z_m)
            for a, v in enumerate((step.x_mm, step.y_mm, step.z_mm)):
                if v is not None:
                    tgt[a] = (self._pos[a] + v * 1e-3) if step.relative else (v * 1e-3 + offs[a])
            self._p1 = tuple(tgt)
            dist = math.dist(self._p0, self._p1)
            self._dur_ns = round(dist / (step.feed_mm_per_min * 1e-3 / 60.0) * 1e9)
            self._run = self._run_move
        elif isinstance(step, Groove):
            self._groove = step
            self._dur_ns = round(step.duration_s * 1e9)
            self._len_m = step.direction * step.length_mm * 1e-3
            self._prof = step.profile
            self.events.append(EngineEvent(EngineEventKind.FEED, i, step.feed_mm_per_min))
            self._run = self._run_groove
        elif isinstance(step, ArcSweep):
            self._arc = step
            self._dur_ns = round(step.duration_s * 1e9)
            self.events.append(EngineEvent(EngineEventKind.FEED, i, step.feed_mm_per_min))
            self._run = self._run_arc
        elif isinstance(step, TouchOff):
            self._touch = step
            self._touch_step_ns = round(step.step_dwell_s * 1e9)
            self._run = self._run_touch_off
        elif isinstance(step, SetMode):
            self.events.append(EngineEvent(EngineEventKind.MODE, i, float(step.mode)))
            self._run = self._run_instant
        elif isinstance(step, SpindleOn):
            self.events.append(EngineEvent(EngineEventKind.SPINDLE, i, float(step.rpm)))
            self._run = self._run_instant
        else:  # pragma: no cover - Program validates its steps
            raise ProgramError(f"step {i}: cannot run {step!r}")

    def _hold(self) -> None:
        self.x_m, self.y_m, self.z_m = self._pos
        self.in_groove = False
        self.depth_m = 0.0

    def _run_instant(self, t_ns: int) -> int | None:
        self._hold()
        return t_ns

    def _run_dwell(self, t_ns: int) -> int | None:
        self._hold()
        return t_ns - self._dur_ns if t_ns >= self._dur_ns else None

    def _run_move(self, t_ns: int) -> int | None:
        self.in_groove = False
        self.depth_m = 0.0
        if t_ns >= self._dur_ns:
            self._pos = list(self._p1)
            self.x_m, self.y_m, self.z_m = self._pos
            return t_ns - self._dur_ns
        s = t_ns / self._dur_ns
        p0, p1 = self._p0, self._p1
        self.x_m = p0[0] + (p1[0] - p0[0]) * s
        self.y_m = p0[1] + (p1[1] - p0[1]) * s
        self.z_m = p0[2] + (p1[2] - p0[2]) * s
        return None

    def _run_groove(self, t_ns: int) -> int | None:
        done = t_ns >= self._dur_ns
        s = 1.0 if done else t_ns / self._dur_ns
        depth_m = self._prof.depth_um_at(s) * 1e-6
        self.x_m = self._p0[0] + self._len_m * s
        self.y_m = self._p0[1]
        self.z_m = self.surface_z_m - depth_m
        self.depth_m = depth_m
        self.in_groove = True
        self.comp_dir_y, self.comp_dir_z = 0.0, -1.0
        if done:
            self._pos = [self.x_m, self.y_m, self.z_m]
            return t_ns - self._dur_ns
        return None

    def _run_arc(self, t_ns: int) -> int | None:
        st = self._arc
        done = t_ns >= self._dur_ns
        s = 1.0 if done else t_ns / self._dur_ns
        g = math.radians(st.start_deg + (st.end_deg - st.start_deg) * s)
        self.x_m = self._p0[0]
        self.y_m, self.z_m = st.point_m(g, self.surface_z_m)
        self.comp_dir_y, self.comp_dir_z = math.sin(g), -math.cos(g)
        self.depth_m = 0.0
        self.in_groove = True
        if done:
            self._pos = [self.x_m, self.y_m, self.z_m]
            return t_ns - self._dur_ns
        return None

    def _run_touch_off(self, t_ns: int) -> int | None:
        st = self._touch
        n = t_ns // self._touch_step_ns
        z_cmd = self._p0[2] - n * st.step_um * 1e-6
        self.in_groove = False
        self.depth_m = 0.0
        if self.force_reader() >= st.threshold_n:
            # contact: the commanded z of the step that produced it is the surface
            z_found = self.z_m
            self.surface_z_m = z_found
            self._pos = [self._p0[0], self._p0[1], z_found]
            self.x_m, self.y_m, self.z_m = self._pos
            self.events.append(EngineEvent(EngineEventKind.TOUCH_OFF, self.step_index, z_found))
            return 0
        if n * st.step_um > st.max_travel_um:
            self._pos = [self._p0[0], self._p0[1], self.z_m]
            self._finish(EngineEventKind.ERROR,
                         f"touch-off: no contact (F_z < {st.threshold_n:g} N) within {st.max_travel_um:g} um "
                         f"below z = {self._p0[2] * 1e6:.1f} um")
            return None
        self.x_m, self.y_m, self.z_m = self._p0[0], self._p0[1], z_cmd
        return None
