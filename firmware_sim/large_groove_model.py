"""The §5.7 large-groove models: stiffness along a local normal, the cross-section, the forces.

Pure functions and small value classes; the device is :mod:`firmware_sim.large_groove`.
Units are in the names (µm, N, N/m, rad unless ``_deg``). Sources and choices:
docs/large-grooves.md.

Cross-section coordinates
-------------------------
The groove runs along x. Its cross-section lies in the y–z plane around the groove axis
at (y, z) = (0, z_axis). A point at radius ρ and sweep angle γ (from the −z direction,
positive toward +y) is ``(ρ·sin γ, z_axis − ρ·cos γ)``; the outward normal into the
material is ``m(γ) = (sin γ, −cos γ)``. The surface is ρ(γ) on a uniform γ grid; the
material lies at ρ > ρ(γ). The force on the tool from a cut at γ pushes it along −m.

Contents
--------
* :func:`cos_normal_angle`, :func:`normal_compliance_um_per_n` — eq. 3–4 along n(γ):
  ``1/k(θ) = cos²θ/k_a + sin²θ/k_r`` with ``cos θ = cos φ·cos γ`` (tool axis tilted φ in
  the x–z plane); at γ = 0 this is Table 1's ``k_n``.
* :func:`beam_scaled_stiffness_n_per_m` — cantilever scaling of Table 1 to another tool.
* :class:`CrossSection`, :func:`circle_radius_at` — the surface and the ball's stamp.
* :func:`rough_thrust_n`, :class:`FinishThrust`, :func:`solve_coupled_depth_um` — forces.
* :func:`rough_cross_section_um` — the rough pass's steady-state section (stock of the
  finish pass).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF
from firmware_sim.cutting import (
    TABLE1_AXIAL_N_PER_M,
    TABLE1_RADIAL_N_PER_M,
    Material,
    chip_share,
    clayton_forces_n,
    flute_chip_thickness_um,
    flute_in_contact,
    flute_radial_offsets_um,
    force_n_from_depth,
)

#: Table 1's tool: 0.8 mm × 4 mm (its stiffnesses: firmware_sim.cutting).
TABLE1_DIAMETER_MM = 0.8
TABLE1_LENGTH_MM = 4.0


def cos_normal_angle(tilt_deg: float, gamma_rad: npt.ArrayLike) -> ArrayF:
    """cos θ between the tool axis and the surface normal at sweep angle γ.

    Tool axis ``u = (sin φ, 0, cos φ)`` (tilted φ in the x–z plane), normal pointing out
    of the material ``−m = (0, −sin γ, cos γ)``: ``cos θ = u·(−m) = cos φ·cos γ``.
    """
    return math.cos(math.radians(tilt_deg)) * np.cos(np.asarray(gamma_rad, dtype=np.float64))


def normal_compliance_um_per_n(k_a: float, k_r: float, tilt_deg: float, gamma_rad: npt.ArrayLike) -> ArrayF:
    """Tool compliance along the local normal, µm/N: ``10⁶·(cos²θ/k_a + sin²θ/k_r)``.

    Eq. 3–4 with θ the angle between the tool axis and the normal at γ
    (:func:`cos_normal_angle`); at γ = 0, θ = φ and ``10⁶/k_n`` of Table 1 results.
    """
    if not (k_a > 0 and k_r > 0):
        raise ValueError(f"normal_compliance_um_per_n: stiffnesses must be > 0 N/m, got k_a={k_a}, k_r={k_r}")
    c2 = cos_normal_angle(tilt_deg, gamma_rad) ** 2
    return 1e6 * (c2 / k_a + (1.0 - c2) / k_r)


def beam_scaled_stiffness_n_per_m(diameter_mm: float, length_mm: float) -> tuple[float, float]:
    """(k_a, k_r) of a tool of another diameter and stick-out, scaled from Table 1 (N/m).

    A cylindrical cantilever: bending ``k_r = 3EI/L³ ∝ D⁴/L³``, axial ``k_a = EA/L ∝ D²/L``,
    referred to Table 1's 0.8 mm × 4 mm tool (1,421,000 and 98,930 N/m).
    """
    if not (diameter_mm > 0 and length_mm > 0):
        raise ValueError(f"beam_scaled_stiffness_n_per_m: diameter and length must be > 0 mm, got "
                         f"{diameter_mm}, {length_mm}")
    sd = diameter_mm / TABLE1_DIAMETER_MM
    sl = length_mm / TABLE1_LENGTH_MM
    return TABLE1_AXIAL_N_PER_M * sd**2 / sl, TABLE1_RADIAL_N_PER_M * sd**4 / sl**3


def circle_radius_at(gamma_rad: ArrayF, centre_rho_um: float, centre_gamma_rad: float, radius_um: float) -> ArrayF:
    """Far intersection of the ray at γ from the groove axis with a circle, µm (NaN: misses).

    Circle of ``radius_um`` centred at polar (ρ_c, γ_c): along the ray at γ the far
    crossing is ``ρ_c·cos Δ + √(r² − ρ_c²·sin²Δ)``, Δ = γ − γ_c; it exists where
    ``ρ_c·|sin Δ| <= r`` and (for a circle not around the axis, ρ_c > r) cos Δ > 0.
    """
    dlt = gamma_rad - centre_gamma_rad
    s = centre_rho_um * np.sin(dlt)
    c = centre_rho_um * np.cos(dlt)
    disc = radius_um * radius_um - s * s
    ok = disc >= 0.0
    if centre_rho_um > radius_um:
        ok &= c > 0.0
    out = np.full(gamma_rad.shape, np.nan)
    out[ok] = c[ok] + np.sqrt(disc[ok])
    return out


class CrossSection:
    """Groove cross-section ρ(γ) (µm) on a uniform γ grid over [−90°, 90°].

    ``stamp`` removes material: ρ ← max(ρ, circle) (the ball's far envelope).
    """

    def __init__(self, rho_um: ArrayF, step_deg: float) -> None:
        self.step_rad = math.radians(step_deg)
        n = rho_um.size
        self.gamma_rad: ArrayF = np.asarray((np.arange(n) - (n - 1) / 2) * self.step_rad, dtype=np.float64)
        self.rho_um = np.array(rho_um, dtype=np.float64)

    @classmethod
    def flat(cls, axis_z_um: float, step_deg: float, cap_um: float = 20_000.0) -> CrossSection:
        """The plane z = 0 seen from an axis ``axis_z_um`` above it: ρ = z_axis/cos γ (capped)."""
        n = 2 * round(90.0 / step_deg) + 1
        g = (np.arange(n) - (n - 1) / 2) * math.radians(step_deg)
        with np.errstate(divide="ignore"):
            rho = np.where(np.cos(g) > axis_z_um / cap_um, axis_z_um / np.maximum(np.cos(g), 1e-12), cap_um)
        return cls(rho, step_deg)

    def copy(self) -> CrossSection:
        return CrossSection(self.rho_um.copy(), math.degrees(self.step_rad))

    def at(self, gamma_rad: npt.ArrayLike) -> ArrayF:
        """Surface radius at γ (linear interpolation), µm."""
        return np.interp(np.asarray(gamma_rad, dtype=np.float64), self.gamma_rad, self.rho_um)

    def stamp(self, centre_rho_um: float, centre_gamma_rad: float, radius_um: float,
              half_window_rad: float | None = None) -> None:
        """Cut the circle (ρ_c, γ_c, r) into the section; only within ±half_window of γ_c if given."""
        if half_window_rad is None:
            sl = slice(None)
        else:
            i0 = max(0, math.floor((centre_gamma_rad - half_window_rad - self.gamma_rad[0]) / self.step_rad))
            i1 = min(self.rho_um.size, math.ceil((centre_gamma_rad + half_window_rad - self.gamma_rad[0])
                                                 / self.step_rad) + 1)
            if i1 <= i0:
                return
            sl = slice(i0, i1)
        r = circle_radius_at(self.gamma_rad[sl], centre_rho_um, centre_gamma_rad, radius_um)
        view = self.rho_um[sl]
        np.fmax(view, r, out=view)  # fmax: NaN (circle misses the ray) keeps the surface


def rough_thrust_n(depth_um: ArrayF, chip_um: ArrayF, radius_um: float, wear_land_um: float,
                   material: Material) -> ArrayF:
    """Eq. 1–2 thrust (N) of a ball slotting at depth d with chip h (Clayton/Dow, FACTS §1).

    ``F_t = μ·W·A_c/3·(cot γ_s/√3 + 1) + A_f·0.62·W·√(43W/E)``, ``A_c = h·w(d)``,
    ``A_f = VB·s(d)`` (:func:`firmware_sim.cutting.clayton_forces_n`); a negative chip
    (flute not touching) gives 0.
    """
    _, f_t = clayton_forces_n(depth_um, np.maximum(chip_um, 0.0), radius_um=radius_um, wear_land_um=wear_land_um,
                              material=material)
    return np.where(chip_um >= 0, f_t, 0.0)


class ChipLinearThrust:
    """A thrust linear in the chip, ``F(d, h) = a(d)·h + b(d)`` for h >= 0 (N), tabulated in d.

    Both force models are of this form: eq. 1–2 (``a = μ·q_c·w(d)``, ``b = q_f·VB·s(d)``) and
    the Fig. 2 fit with the runout chip factor (``a = w_s(d)·F_fig2(d)/h_ref``,
    ``b = (1 − w_s(d))·F_fig2(d)``). Linear interpolation on ``step_um`` rows up to
    ``max_depth_um`` (clamped beyond); a negative chip (flute not touching) gives 0.
    """

    def __init__(self, a_n_per_um: ArrayF, b_n: ArrayF, step_um: float) -> None:
        self.a, self.b = np.asarray(a_n_per_um, dtype=np.float64), np.asarray(b_n, dtype=np.float64)
        self.step_um = step_um
        self.d_tab = np.arange(self.a.size) * step_um
        self.max_depth_um = float(self.d_tab[-1])

    @classmethod
    def clayton(cls, radius_um: float, wear_land_um: float, material: Material, *, max_depth_um: float = 1200.0,
                step_um: float = 0.1) -> ChipLinearThrust:
        """Eq. 1–2 (Clayton/Dow, FACTS §1) for a ball of ``radius_um`` slotting at depth d."""
        d = np.arange(0.0, max_depth_um + step_um / 2, step_um)
        b = rough_thrust_n(d, np.zeros_like(d), radius_um, wear_land_um, material)
        a = rough_thrust_n(d, np.ones_like(d), radius_um, wear_land_um, material) - b
        return cls(a, b, step_um)

    @classmethod
    def fig2(cls, h_ref_um: float, radius_um: float, wear_land_um: float, material: Material, *,
             max_depth_um: float = 400.0, step_um: float = 0.1) -> ChipLinearThrust:
        """Fig. 2 fit times ``w·h/h_ref + 1 − w`` (w the eq. 1–2 chip share at h_ref, as in CoupledCut)."""
        d = np.arange(0.0, max_depth_um + step_um / 2, step_um)
        w = chip_share(d, h_ref_um, radius_um=radius_um, wear_land_um=wear_land_um, material=material)
        f2 = force_n_from_depth(d)
        return cls(w * f2 / h_ref_um, (1.0 - w) * f2, step_um)

    def value_and_slope(self, depth_um: ArrayF, chip_um: ArrayF) -> tuple[ArrayF, ArrayF]:
        """(F N, ∂F/∂d N/µm) on the interpolation row of each depth."""
        fi = np.minimum(np.maximum(depth_um, 0.0), self.max_depth_um) * (1.0 / self.step_um)
        i0 = np.minimum(fi.astype(np.intp), self.a.size - 2)
        w = fi - i0
        h = np.where(chip_um >= 0, np.maximum(chip_um, 0.0), 0.0)
        on = chip_um >= 0
        a0, a1, b0, b1 = self.a[i0], self.a[i0 + 1], self.b[i0], self.b[i0 + 1]
        f0 = a0 * h + b0
        df = (a1 * h + b1) - f0
        return np.where(on, f0 + df * w, 0.0), np.where(on, df * (1.0 / self.step_um), 0.0)

    def __call__(self, depth_um: ArrayF, chip_um: ArrayF) -> ArrayF:
        fi = np.minimum(np.maximum(depth_um, 0.0), self.max_depth_um) * (1.0 / self.step_um)
        i0 = np.minimum(fi.astype(np.intp), self.a.size - 2)
        w = fi - i0
        a = self.a[i0] * (1.0 - w) + self.a[i0 + 1] * w
        b = self.b[i0] * (1.0 - w) + self.b[i0 + 1] * w
        return np.where(chip_um >= 0, a * np.maximum(chip_um, 0.0) + b, 0.0)


Thrust = Callable[[ArrayF, ArrayF], ArrayF]


def solve_coupled_depth_um(d_nom_um: ArrayF, chip_um: ArrayF, compliance_um_per_n: ArrayF | float,
                           thrust: Thrust, iterations: int = 22) -> tuple[ArrayF, ArrayF]:
    """(depth cut µm, thrust N) with the deflection reducing the depth: ``d = d_nom − c·F(d, h)``.

    ``g(d) = d + c·F(d) − d_nom`` rises monotonically from −d_nom at d = 0 to c·F ≥ 0 at
    d = d_nom, so bisection on [0, d_nom] brackets the one root (d_nom <= 0: no contact);
    22 halvings of a ≤ 1.2 mm bracket leave < 3e-4 µm, and a last secant step inside the
    bracket makes it exact for a g linear there (tests: against the closed form).
    """
    dn = np.maximum(np.asarray(d_nom_um, dtype=np.float64), 0.0)
    if isinstance(thrust, ChipLinearThrust):
        return _newton_coupled(dn, chip_um, compliance_um_per_n, thrust)
    lo = np.zeros_like(dn)
    hi = dn.copy()
    g_lo = -dn
    g_hi = np.broadcast_to(compliance_um_per_n * thrust(hi, chip_um), dn.shape).copy()
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        g = mid + compliance_um_per_n * thrust(mid, chip_um) - dn
        up = g > 0
        hi = np.where(up, mid, hi)
        g_hi = np.where(up, g, g_hi)
        lo = np.where(up, lo, mid)
        g_lo = np.where(up, g_lo, g)
    span = g_hi - g_lo
    d = np.where(span > 0, lo - g_lo * (hi - lo) / np.where(span > 0, span, 1.0), lo)
    return d, thrust(d, chip_um)


def _newton_coupled(dn: ArrayF, chip_um: ArrayF, c: ArrayF | float, thrust: ChipLinearThrust,
                    iterations: int = 8) -> tuple[ArrayF, ArrayF]:
    """Newton on ``g(d) = d + c·F(d) − d_nom`` (F concave and rising: from any start the
    iterates end below the root and climb monotonically, quadratically); clamped to [0, d_nom]."""
    d = dn.copy()
    for _ in range(iterations):
        f, df = thrust.value_and_slope(d, chip_um)
        g = d + c * f - dn
        d = np.minimum(np.maximum(d - g / (1.0 + c * df), 0.0), dn)
    return d, thrust(d, chip_um)


@dataclass(frozen=True)
class Flutes:
    """Per-flute runout geometry: radial offsets along the feed and reach along the normal (µm)."""

    offsets_um: ArrayF
    reach_um: ArrayF

    def chips_um(self, feed_per_tooth_um: float) -> ArrayF:
        """Chip per flute (µm); −1 marks a flute that does not touch (runout law, cutting.py)."""
        h = flute_chip_thickness_um(feed_per_tooth_um, self.offsets_um)
        touch = flute_in_contact(feed_per_tooth_um, self.offsets_um)
        return np.where(touch, h, -1.0)


def flutes_at(flutes: int, runout_um: float, phase_deg: float, flute_offset_um: float, feed_factor: float,
              sin_normal_angle: float) -> Flutes:
    """Runout of each flute: along the feed (factor ``feed_factor``) and along the normal.

    The eccentricity e = TIR/2 lies in the plane normal to the tool axis; its component
    along the feed is ``e·cos(phase + 2πj/N)·feed_factor`` and along the surface normal
    ``e·sin θ·cos(phase + 2πj/N)`` (θ between tool axis and normal); a larger flute 0
    adds ``flute_offset·(N−1)/N`` to both (cutting.flute_reach_um at θ = φ).
    """
    offs = flute_radial_offsets_um(flutes, runout_um, phase_deg, flute_offset_um,
                                   math.degrees(math.acos(min(max(feed_factor, 0.0), 1.0))))
    j = np.arange(flutes)
    e = runout_um / 2.0
    reach = e * sin_normal_angle * np.cos(np.deg2rad(phase_deg) + 2 * np.pi * j / flutes)
    reach = reach + np.where(j == 0, flute_offset_um * (flutes - 1) / flutes, -flute_offset_um / flutes)
    return Flutes(offs, reach)


def rough_cross_section_um(section: CrossSection, *, radius_um: float, depth_um: float, axis_z_um: float,
                           compliance_um_per_n: float, flutes: Flutes, feed_per_tooth_um: float,
                           thrust: Thrust) -> tuple[CrossSection, ArrayF]:
    """Steady-state section a rough pass at constant depth leaves (quasi-static: no servo error).

    Each flute j cuts ``d_j = depth + reach_j − c·F_j`` (solved exactly), its ball centre
    sits ``c·F_j`` higher than programmed and its radius is ``R + reach_j``; the section is
    the envelope of those circles (the Δx = 0 slice of the sphere is the largest): every
    flute that cuts leaves its reach. Returns (the section, the flute thrusts in N).
    """
    chips = flutes.chips_um(feed_per_tooth_um)
    d_nom = np.full(chips.shape, depth_um) + flutes.reach_um
    _, f = solve_coupled_depth_um(d_nom, chips, compliance_um_per_n, thrust)
    out = section.copy()
    for j in range(chips.size):
        if chips[j] < 0:
            continue
        zc = -depth_um + radius_um + compliance_um_per_n * float(f[j]) - axis_z_um  # centre relative to the axis
        out.stamp(abs(zc), 0.0 if zc <= 0 else math.pi, radius_um + float(flutes.reach_um[j]))
    return out, f


def radius_error_um(section: CrossSection, nominal_radius_um: float, gamma_limit_deg: float
                    ) -> tuple[ArrayF, ArrayF]:
    """(γ rad, nominal − measured radius µm) over |γ| <= limit: > 0 where material is left."""
    sel = np.abs(section.gamma_rad) <= math.radians(gamma_limit_deg) + 1e-12
    return section.gamma_rad[sel], nominal_radius_um - section.rho_um[sel]


__all__ = [
    "ChipLinearThrust", "CrossSection", "Flutes", "beam_scaled_stiffness_n_per_m", "circle_radius_at",
    "cos_normal_angle", "flutes_at", "normal_compliance_um_per_n", "radius_error_um", "rough_cross_section_um",
    "rough_thrust_n", "solve_coupled_depth_um",
]
