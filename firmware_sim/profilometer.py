"""Talysurf profilometer: measuring a machined groove along its bottom (Hood 2003 §5.1, §5.6.1).

The stylus traverses x at a fixed sampling interval along the groove's centreline.
What it reads is the part's height plus

* a mounting tilt and offset (the part never sits exactly level on the Talysurf):
  ``z_raw = z(x) + a + b·x`` with a seeded slope ``b`` (§5.6.1, Fig. 49);
* a lateral misalignment of the traverse with the groove (offset ``y0`` and yaw
  ``ψ``: ``y(x) = y0 + ψ·x``), which lifts the stylus up the groove's ball-shaped
  cross-section by ``R − √(R² − y²)`` but never above the uncut surface (§5.1);
* white stylus/electronics noise.

:func:`level` removes the tilt the way the thesis does: a straight line fitted by
least squares to the *uncut reference regions* either side of the groove is
subtracted, so whatever form the surface has there stays in the result as an error
source. :func:`profile_error_um` compares a levelled profile with the desired one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF


@dataclass(frozen=True)
class Talysurf:
    """A Talysurf measurement set-up.

    Parameters
    ----------
    interval_um : sampling interval along x (µm), > 0
    noise_rms_um : white measurement noise (µm rms)
    tilt_max_um_per_mm : the mounting slope is uniform in ±this (µm per mm of travel)
    offset_max_um : the mounting height offset is uniform in ±this (µm)
    lateral_offset_um : stylus offset from the groove centreline at x = 0 (µm)
    yaw_um_per_mm : change of that offset per mm of travel (misalignment, µm/mm)
    tool_radius_um : radius of the ball that cut the groove (its cross-section), µm
    seed : seed of the tilt, offset and noise
    """

    interval_um: float = 2.0
    noise_rms_um: float = 0.02
    tilt_max_um_per_mm: float = 0.5
    offset_max_um: float = 5.0
    lateral_offset_um: float = 0.0
    yaw_um_per_mm: float = 0.0
    tool_radius_um: float = 400.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.interval_um > 0:
            raise ValueError(f"Talysurf.interval_um must be > 0 µm, got {self.interval_um!r}")
        for name in ("noise_rms_um", "tilt_max_um_per_mm", "offset_max_um", "tool_radius_um"):
            if getattr(self, name) < 0:
                raise ValueError(f"Talysurf.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Profile:
    """A measured trace: x (mm), height (µm) and what the mounting added."""

    x_mm: ArrayF
    z_um: ArrayF
    tilt_um_per_mm: float = 0.0
    offset_um: float = 0.0


def measure(
    talysurf: Talysurf,
    x_mm: npt.ArrayLike,
    bottom_um: npt.ArrayLike,
    top_um: npt.ArrayLike | None = None,
    *,
    x_start_mm: float | None = None,
    x_end_mm: float | None = None,
) -> Profile:
    """Trace the groove whose centreline height is ``bottom_um`` on the grid ``x_mm``.

    ``top_um`` is the uncut surface (for the lateral-misalignment model; default: the
    trace never rises above ``bottom_um`` + the cross-section lift). The traverse runs
    from ``x_start_mm`` to ``x_end_mm`` (default: the whole grid). Returns the raw
    (tilted, noisy) profile; the applied tilt and offset are recorded in it.
    """
    x = np.asarray(x_mm, dtype=np.float64)
    zb = np.asarray(bottom_um, dtype=np.float64)
    if x.ndim != 1 or x.shape != zb.shape or x.size < 2:
        raise ValueError(f"measure: x_mm and bottom_um must be 1-D of the same length >= 2, got {x.shape}, {zb.shape}")
    if np.any(np.diff(x) <= 0):
        raise ValueError("measure: x_mm must increase strictly")
    top = zb if top_um is None else np.asarray(top_um, dtype=np.float64)
    a = float(x[0]) if x_start_mm is None else x_start_mm
    b = float(x[-1]) if x_end_mm is None else x_end_mm
    if not (x[0] <= a < b <= x[-1]):
        raise ValueError(f"measure: traverse {a}..{b} mm is not inside the part {x[0]}..{x[-1]} mm")
    xs = np.arange(a, b + 1e-12, talysurf.interval_um / 1000.0)
    bottom = np.interp(xs, x, zb)
    r = talysurf.tool_radius_um
    y = talysurf.lateral_offset_um + talysurf.yaw_um_per_mm * xs
    lift = r - np.sqrt(np.maximum(r * r - y * y, 0.0))
    lift = np.where(np.abs(y) < r, lift, np.inf)
    z = np.minimum(bottom + lift, np.maximum(np.interp(xs, x, top), bottom))
    rng = np.random.default_rng([talysurf.seed, 7])
    tilt = rng.uniform(-1, 1) * talysurf.tilt_max_um_per_mm
    offset = rng.uniform(-1, 1) * talysurf.offset_max_um
    z = z + offset + tilt * xs + rng.standard_normal(xs.size) * talysurf.noise_rms_um
    return Profile(xs, z, tilt, offset)


def level(profile: Profile, reference_mm: Sequence[tuple[float, float]]) -> tuple[Profile, float, float]:
    """Remove the mounting tilt: fit ``z = a + b·x`` over the reference regions and subtract.

    ``reference_mm`` lists (start, end) x ranges of uncut surface (e.g. before and after
    the groove). Returns (levelled profile, fitted offset a µm, fitted slope b µm/mm).
    """
    x, z = profile.x_mm, profile.z_um
    mask = np.zeros(x.size, dtype=bool)
    for lo, hi in reference_mm:
        if not lo < hi:
            raise ValueError(f"level: reference region ({lo}, {hi}) mm is empty (start must be < end)")
        mask |= (x >= lo) & (x <= hi)
    if mask.sum() < 2 or np.ptp(x[mask]) <= 0:
        raise ValueError(
            f"level: the reference regions {list(reference_mm)} mm hold {int(mask.sum())} samples of the "
            f"trace {x[0]:.3f}..{x[-1]:.3f} mm; give uncut regions inside the trace"
        )
    slope, intercept = np.polyfit(x[mask], z[mask], 1)
    return Profile(x, z - (intercept + slope * x), profile.tilt_um_per_mm, profile.offset_um), float(intercept), float(slope)


def profile_error_um(
    profile: Profile, desired_z_um: Callable[[ArrayF], ArrayF] | tuple[npt.ArrayLike, npt.ArrayLike],
    *, x_range_mm: tuple[float, float] | None = None,
) -> tuple[ArrayF, ArrayF]:
    """(x mm, error µm) with ``error = z_measured − z_desired`` (the thesis's sign, Fig. 25:
    positive where the groove is shallower than desired).

    ``desired_z_um`` is a function of x (mm) or a pair of arrays (x_mm, z_um) to
    interpolate; ``x_range_mm`` limits the comparison (default: the whole trace).
    """
    x = profile.x_mm
    if callable(desired_z_um):
        zd = np.asarray(desired_z_um(x), dtype=np.float64)
    else:
        xd, zd0 = (np.asarray(v, dtype=np.float64) for v in desired_z_um)
        zd = np.interp(x, xd, zd0)
    err = profile.z_um - zd
    if x_range_mm is not None:
        sel = (x >= x_range_mm[0]) & (x <= x_range_mm[1])
        return x[sel], err[sel]
    return x, err


def measure_groove(
    logs: dict[str, ArrayF],
    talysurf: Talysurf = Talysurf(),
    *,
    groove_mm: tuple[float, float],
    margin_mm: float = 0.5,
    reference_mm: float = 2.0,
) -> Profile:
    """Measure and level the groove in a machine's logs (``surface_x_mm``, ``surface_um``,
    ``surface_before_um``): trace from ``reference_mm`` before the groove to ``reference_mm``
    after it; the reference regions are the uncut parts beyond ``margin_mm`` of its ends.
    """
    x0, x1 = groove_mm
    xg = logs["surface_x_mm"]
    a, b = max(x0 - margin_mm - reference_mm, float(xg[0])), min(x1 + margin_mm + reference_mm, float(xg[-1]))
    raw = measure(talysurf, xg, logs["surface_um"], logs["surface_before_um"], x_start_mm=a, x_end_mm=b)
    regions = [(a, x0 - margin_mm), (x1 + margin_mm, b)]
    regions = [r for r in regions if r[1] > r[0]]
    levelled, _, _ = level(raw, regions)
    return levelled
