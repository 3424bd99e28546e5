"""Tool stiffness and cutting-force models of the reference rig (Hood 2003, ch. 2).

All functions are pure and vectorised over numpy arrays. Units are in the names:
forces in N, depths, chip thicknesses and deflections in µm, stiffness in N/m,
angles in degrees unless a name says ``_rad``.

Contents
--------
* :func:`normal_stiffness_n_per_m` — eq. 3–4 / Table 1.
* :func:`compliance_matrix_m_per_n` — the tool's full 3×3 compliance (axial k_a along the
  tilted axis, radial k_r across it): eq. 3 is its z–z entry; the x–z entry couples the
  feed force into the z deflection.
* :func:`depth_um_from_force`, :func:`force_n_from_depth` — the Fig. 2 fit
  ``d[µm] = 0.7783·F_n² + 1.2398·F_n`` and its inverse (the calibration of the
  machine's force magnitude and the DAQ's depth model).
* :class:`Material`, :func:`clayton_forces_n` — eq. 1–2 (Clayton's model in the
  form published by Dow, Miller & Garrard, Precision Engineering 28 (2004)):
  ``F_c = W·A_c/3·(cot γ/√3 + 1) + μ_f·A_f·0.62·W·√(43·W/E)`` and
  ``F_t = μ·W·A_c/3·(cot γ/√3 + 1) + A_f·0.62·W·√(43·W/E)``, evaluated for a ball
  end mill in a slot with ``A_c = h·w(d)`` (feed per tooth × slot width) and
  ``A_f = VB·s(d)`` (wear land × arc length of the ball inside the slot). With the
  S-7 constants this reproduces Fig. 2 within 3 % at 50–100 µm.
* :func:`chip_share` — the part of the thrust that scales with chip thickness
  (≈ 0.41): how the peak force depends on the feed per tooth.
* :func:`flute_chip_thickness_um`, :func:`flute_reach_um` — runout geometry per flute.
* :func:`solve_coupled_force_n` — the depth/deflection coupling solved exactly.
* :class:`WaveformTable` — the time shape of one flute's force over a revolution,
  from the engagement geometry of a tilted ball in a slot.
"""

from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF
from firmware_sim.design_cache import memoised

#: Fig. 2 quadratic fit d = A·F² + B·F (d in µm, F in N).
FIG2_A_UM_PER_N2 = 0.7783
FIG2_B_UM_PER_N = 1.2398
#: Table 1 (Hood 2003): the 0.8 mm × 4 mm tool's axial and radial stiffness (N/m).
TABLE1_AXIAL_N_PER_M = 1_421_000.0
TABLE1_RADIAL_N_PER_M = 98_930.0
#: Table 1's normal stiffness measured at 25° (tool 1) and the Fig. 6 trend line, the mean
#: of tools 1 and 2 (N/m).
TABLE1_MEASURED_N_PER_M = 455_120.0
FIG6_TREND_N_PER_M = 485_800.0
#: The second tool of §5.4 / §5.7.1: its normal stiffness makes Fig. 6's mean (N/m).
TOOL2_NORMAL_N_PER_M = 2.0 * FIG6_TREND_N_PER_M - TABLE1_MEASURED_N_PER_M



def normal_stiffness_n_per_m(k_a: float, k_r: float, tilt_deg: float) -> float:
    """Tool stiffness normal to the surface for a tool tilted by ``tilt_deg`` (eq. 3–4).

    ``1/k_n = cos²φ/k_a + sin²φ/k_r`` with φ the tilt from the z axis; k_a the axial
    and k_r the radial stiffness in N/m. Table 1: 419,565 N/m at 25°.
    """
    if not (k_a > 0 and k_r > 0):
        raise ValueError(f"normal_stiffness_n_per_m: stiffnesses must be > 0 N/m, got k_a={k_a}, k_r={k_r}")
    phi = math.radians(tilt_deg)
    return 1.0 / (math.cos(phi) ** 2 / k_a + math.sin(phi) ** 2 / k_r)


def second_tool_runout(seed: int) -> tuple[float, float]:
    """(TIR µm, phase deg) of the second tool: §4.3's 8–10 µm at a phase the text does not
    give, both drawn from stream 7 of ``seed`` (the same tool in every machine)."""
    rng = np.random.default_rng([seed, 7])
    return float(rng.uniform(8.0, 10.0)), float(rng.uniform(-180.0, 180.0))


def compliance_matrix_m_per_n(k_a: float, k_r: float, tilt_deg: float, tilt_azimuth_deg: float) -> ArrayF:
    """The tool tip's compliance C (m/N, 3×3): deflection δ = C·F for a force F on the tip.

    The tool is a beam of axial stiffness k_a along its axis
    ``u = (sin φ·cos a, sin φ·sin a, cos φ)`` (tilt φ from z, leaning toward the azimuth a
    in the x–y plane) and radial stiffness k_r across it:
    ``C = u·uᵀ/k_a + (I − u·uᵀ)/k_r``. Its z–z entry is eq. 3, ``cos²φ/k_a + sin²φ/k_r``
    (= 1/:func:`normal_stiffness_n_per_m`); its x–z entry
    ``sin φ·cos φ·cos a·(1/k_a − 1/k_r)`` is what a force along the feed adds to the z
    deflection (eq. 3 considers the normal force only). Table 1 at 25°: C_zz = 2.383 µm/N,
    C_xz = −3.602 µm/N.
    """
    if not (k_a > 0 and k_r > 0):
        raise ValueError(f"compliance_matrix_m_per_n: stiffnesses must be > 0 N/m, got k_a={k_a}, k_r={k_r}")
    phi, az = math.radians(tilt_deg), math.radians(tilt_azimuth_deg)
    u = np.array([math.sin(phi) * math.cos(az), math.sin(phi) * math.sin(az), math.cos(phi)])
    uu = np.outer(u, u)
    out: ArrayF = uu / k_a + (np.eye(3) - uu) / k_r
    return out


def depth_um_from_force(F_n: npt.ArrayLike) -> ArrayF:
    """Depth of cut in µm from the peak normal force in N (Fig. 2 fit).

    ``d = 0.7783·F² + 1.2398·F`` for F >= 0; negative forces (noise, ringing) give 0.
    """
    f = np.maximum(np.asarray(F_n, dtype=np.float64), 0.0)
    return FIG2_A_UM_PER_N2 * f * f + FIG2_B_UM_PER_N * f


def force_n_from_depth(d: npt.ArrayLike) -> ArrayF:
    """Peak normal force in N for a depth of cut ``d`` in µm: inverse of the Fig. 2 fit.

    ``F = (−B + √(B² + 4·A·d)) / (2A)`` for d >= 0, written in the cancellation-free
    form ``F = 2d / (B + √(B² + 4·A·d))``; d <= 0 (no contact) gives 0.
    """
    dd = np.maximum(np.asarray(d, dtype=np.float64), 0.0)
    return 2.0 * dd / (FIG2_B_UM_PER_N + np.sqrt(FIG2_B_UM_PER_N**2 + 4.0 * FIG2_A_UM_PER_N2 * dd))


# --------------------------------------------------------------------------------------
# Clayton / Dow model (eq. 1–2)


@dataclass(frozen=True)
class Material:
    """Constants of eq. 1–2 for S-7 tool steel (FACTS §1, Dow et al. 2004).

    ``shear_angle_deg`` None means Merchant's relation for a zero-rake tool,
    ``γ = 45° − atan(μ)/2`` (the thesis names a shear angle but its value is lost).
    """

    hardness_pa: float = 5.5e9  # W (volumetric work) ≈ H
    youngs_pa: float = 210e9
    rake_friction: float = 0.46  # μ
    flank_friction: float = 0.2  # μ_f
    shear_angle_deg: float | None = None

    @property
    def shear_angle_rad(self) -> float:
        if self.shear_angle_deg is not None:
            return math.radians(self.shear_angle_deg)
        return math.pi / 4 - math.atan(self.rake_friction) / 2

    @property
    def chip_pressure_pa(self) -> float:
        """W/3·(cot γ/√3 + 1): cutting force per unit chip area (Pa)."""
        return self.hardness_pa / 3.0 * (1.0 / math.tan(self.shear_angle_rad) / math.sqrt(3.0) + 1.0)

    @property
    def flank_pressure_pa(self) -> float:
        """0.62·W·√(43·W/E): thrust per unit flank contact area (Pa)."""
        return 0.62 * self.hardness_pa * math.sqrt(43.0 * self.hardness_pa / self.youngs_pa)


def slot_width_um(depth_um: npt.ArrayLike, radius_um: float) -> ArrayF:
    """Width of the slot a ball of radius R leaves at depth d: ``2·√(2Rd − d²)`` (d <= R)."""
    d = np.clip(np.asarray(depth_um, dtype=np.float64), 0.0, radius_um)
    return 2.0 * np.sqrt(np.maximum(2.0 * radius_um * d - d * d, 0.0))


def slot_arc_um(depth_um: npt.ArrayLike, radius_um: float) -> ArrayF:
    """Arc length of the ball's cross-section inside the slot: ``2R·acos(1 − d/R)``."""
    d = np.clip(np.asarray(depth_um, dtype=np.float64), 0.0, radius_um)
    return 2.0 * radius_um * np.arccos(1.0 - d / radius_um)


def clayton_forces_n(
    depth_um: npt.ArrayLike,
    feed_per_tooth_um: npt.ArrayLike,
    *,
    radius_um: float = 400.0,
    wear_land_um: float = 3.0,
    material: Material = Material(),
) -> tuple[ArrayF, ArrayF]:
    """(F_c, F_t) in N of eq. 1–2 for a ball end mill slotting at depth d.

    ``A_c = h·w(d)`` m² (chip cross-section: feed per tooth h times slot width) and
    ``A_f = VB·s(d)`` m² (wear land times the arc of the ball in the slot). The thrust
    F_t acts along the surface normal: it is the normal force F_n of Fig. 2.
    """
    h = np.maximum(np.asarray(feed_per_tooth_um, dtype=np.float64), 0.0) * 1e-6
    a_c = h * slot_width_um(depth_um, radius_um) * 1e-6
    a_f = wear_land_um * 1e-6 * slot_arc_um(depth_um, radius_um) * 1e-6
    chip = material.chip_pressure_pa * a_c
    flank = material.flank_pressure_pa * a_f
    return chip + material.flank_friction * flank, material.rake_friction * chip + flank


def chip_share(
    depth_um: npt.ArrayLike,
    feed_per_tooth_um: float,
    *,
    radius_um: float = 400.0,
    wear_land_um: float = 3.0,
    material: Material = Material(),
) -> ArrayF:
    """Fraction of the thrust proportional to chip thickness, ``μ·W·A_c/3·(…)/F_t``.

    The peak normal force of a flute cutting a chip ``h`` instead of the reference
    ``h_ref`` is ``F(d)·(w·h/h_ref + 1 − w)`` with ``w`` = this share at ``h_ref``.
    """
    _, f_t = clayton_forces_n(depth_um, feed_per_tooth_um, radius_um=radius_um,
                                wear_land_um=wear_land_um, material=material)
    _, flank_only = clayton_forces_n(depth_um, 0.0, radius_um=radius_um, wear_land_um=wear_land_um,
                                     material=material)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(f_t > 0, (f_t - flank_only) / np.where(f_t > 0, f_t, 1.0), 0.0)
    return share


# --------------------------------------------------------------------------------------
# Runout and per-flute chip thickness


def flute_radial_offsets_um(
    flutes: int, runout_um: float, runout_phase_deg: float, flute_offset_um: float, tilt_deg: float
) -> ArrayF:
    """Extra reach of each flute along the feed direction when it cuts (µm).

    The spindle runout (total indicator reading ``runout_um``, eccentricity e = TIR/2)
    displaces the tool axis by e in the direction ``runout_phase_deg`` from flute 0;
    at the moment flute j sweeps the leading face (its edge in the tilt plane, whose
    feed component is cos φ) it reaches ``e·cos(phase + 360°·j/N)·cos φ`` further.
    ``flute_offset_um`` is a manufacturing difference of flute 0 over the others.
    """
    j = np.arange(flutes)
    e = runout_um / 2.0
    r = e * np.cos(np.deg2rad(runout_phase_deg) + 2 * np.pi * j / flutes) * math.cos(math.radians(tilt_deg))
    r = r + np.where(j == 0, flute_offset_um * (flutes - 1) / flutes, -flute_offset_um / flutes)
    return r


def flute_chip_thickness_um(feed_per_tooth_um: float, offsets_um: ArrayF) -> ArrayF:
    """Chip thickness each flute cuts with unequal reach (the usual runout law).

    ``h_j = max(0, min_{m=1..N} (m·f_t + r_j − r_{j−m}))``: flute j removes what the
    flute m places before it left, the closest preceding surface wins; a flute that
    reaches less than the previous one by more than f_t cuts nothing.
    """
    n = offsets_um.size
    r = offsets_um
    h = np.full(n, np.inf)
    for m in range(1, n + 1):
        h = np.minimum(h, m * feed_per_tooth_um + r - np.roll(r, m))
    return np.maximum(h, 0.0)


def flute_in_contact(feed_per_tooth_um: float, offsets_um: ArrayF) -> npt.NDArray[np.bool_]:
    """Which flutes touch the material: those that cut a chip (``h_j > 0`` before clipping).

    A flute that reaches less than the surface the others leave never touches it
    (no chip, no rubbing). Without feed (a dwelling or plunging tool) no flute cuts a
    feed chip, but the one(s) with the largest reach still rub the surface they made.
    """
    n = offsets_um.size
    r = offsets_um
    h = np.full(n, np.inf)
    for m in range(1, n + 1):
        h = np.minimum(h, m * feed_per_tooth_um + r - np.roll(r, m))
    if feed_per_tooth_um <= 0:
        return np.asarray(r >= r.max() - 1e-12)
    return np.asarray(h > 0)


def flute_reach_um(
    flutes: int, runout_um: float, runout_phase_deg: float, flute_offset_um: float, tilt_deg: float
) -> ArrayF:
    """How much deeper (µm, along −z) each flute reaches when it passes the slot bottom.

    At the bottom the ball normal is −z; the runout displacement there has the
    z component ``e·sin φ·cos(phase + 360°·j/N)``; a larger flute radius adds fully.
    """
    j = np.arange(flutes)
    e = runout_um / 2.0
    reach = e * math.sin(math.radians(tilt_deg)) * np.cos(np.deg2rad(runout_phase_deg) + 2 * np.pi * j / flutes)
    return reach + np.where(j == 0, flute_offset_um * (flutes - 1) / flutes, -flute_offset_um / flutes)


# --------------------------------------------------------------------------------------
# Coupled deflection and depth


def solve_coupled_force_n(
    nominal_depth_um: npt.ArrayLike, force_factor: npt.ArrayLike, compliance_um_per_n: npt.ArrayLike
) -> ArrayF:
    """Normal force F (N) when the deflection it causes reduces the depth it cuts.

    Unknown F with ``d_actual = d_nominal − c·F`` (c = 10⁶/k, µm/N) and
    ``F = ρ·F_fig2(d_actual)`` ⇔ ``d_actual = A·(F/ρ)² + B·(F/ρ)``: the quadratic

        (A/ρ²)·F² + (B/ρ + c)·F − d_nominal = 0,

    solved as ``F = 2·d_n / (b + √(b² + 4·a·d_n))`` (no cancellation). ``ρ`` is the
    flute's force factor (chip thickness, runout, time shape); d_n <= 0 or ρ <= 0 → 0.
    """
    dn = np.asarray(nominal_depth_um, dtype=np.float64)
    rho = np.asarray(force_factor, dtype=np.float64)
    ok = (dn > 0) & (rho > 0)
    r = np.where(ok, rho, 1.0)
    a = FIG2_A_UM_PER_N2 / (r * r)
    b = FIG2_B_UM_PER_N / r + np.asarray(compliance_um_per_n, dtype=np.float64)
    d = np.where(ok, dn, 0.0)
    return np.where(ok, 2.0 * d / (b + np.sqrt(b * b + 4.0 * a * d)), 0.0)


class CoupledCut:
    """The exact depth/deflection coupling of every flute, tabulated for fast lookup.

    Flute j at nominal slot depth ``d_n`` (surface − slide z, µm) cuts the depth
    ``d_j = d_n + reach_j − F_j·c(d_j)`` (c in µm/N: the tip's z deflection per newton of
    z force at the slot bottom, a constant 10⁶/k or, given per depth on the
    ``share_depth_um`` grid, the deflection of the whole force vector of the bottom pass
    per newton of its z component) with the force ``F_j = ρ_j(d_j)·F_fig2(d_j)``, where
    ``ρ_j(d) = c_j(d)·g_b(d)``: the chip factor ``c_j = w(d)·h_j/h_ref + 1 − w(d)``
    (w the eq. 1–2 chip share) times the bottom-pass value of the time shape. For ρ
    frozen this is the quadratic of :func:`solve_coupled_force_n`; :meth:`solve`
    re-evaluates ρ (and c) at the solved depth until the depth changes by < 1e-9 µm.

    :meth:`lookup` interpolates the solution, tabulated on a grid of nominal depths
    (fine near first contact), linearly in d and in each flute's chip between cached
    columns on a chip grid of :attr:`chip_step_um` (a flute's solution depends only on
    its own chip).
    """

    def __init__(self, share_depth_um: ArrayF, share: ArrayF, bottom: ArrayF, reach_um: ArrayF,
                 compliance_um_per_n: float | ArrayF, h_ref_um: float, *, fine_step_um: float = 0.05,
                 fine_to_um: float = 10.0, coarse_step_um: float = 0.5, max_depth_um: float = 250.0,
                 chip_step_um: float = 0.25, max_columns: int = 64) -> None:
        self.d_tab, self.share, self.bottom = share_depth_um, share, bottom
        self.reach_um = np.asarray(reach_um, dtype=np.float64)
        #: z deflection per newton of bottom z force (µm/N), on the ``d_tab`` grid
        self.compliance = np.broadcast_to(np.asarray(compliance_um_per_n, dtype=np.float64), self.d_tab.shape)
        self.h_ref_um = h_ref_um
        # nominal-depth grid: fine where F(d) is curved (near first contact), coarse beyond
        self.lo_um = -(float(np.max(np.abs(self.reach_um))) + 1.0)
        fine = np.arange(self.lo_um, fine_to_um, fine_step_um)
        coarse = np.arange(fine_to_um, max_depth_um + 1e-9, coarse_step_um)
        self.grid_um = np.concatenate((fine, coarse))
        self.grid_index = np.arange(self.grid_um.size, dtype=np.float64)
        self.last = self.grid_um.size - 1 - 1e-9
        self.chip_step_um = chip_step_um
        self.n_grid = self.grid_um.size
        self._grid_list: list[float] = self.grid_um.tolist()
        self._columns: dict[tuple[int, int], int] = {}
        #: row offsets of the built columns by [flute, chip grid index], −1 where not built yet,
        #: and the all-zero column's (−1 until built): the same facts as the column dict, as
        #: arrays for :func:`firmware_sim.kernels.machine_anchors`
        self.column_table = np.full((self.reach_um.size, 64), -1, dtype=np.int64)
        self.zero_column_offset = -1
        #: solution columns (F_b, F_peak, depth) for (flute, chip) pairs, one below the other
        self.store = np.zeros((max_columns * self.n_grid, 3))

    def solve(self, d_nom_um: npt.ArrayLike, chips_um: npt.ArrayLike, flutes: npt.ArrayLike | None = None,
              ) -> tuple[ArrayF, ArrayF, ArrayF]:
        """(F at the slot bottom N, peak F over the pass N, depth cut µm), broadcast shape.

        ``flutes`` selects the reach per element (default: the last axis is the flute); a
        negative chip marks a flute that does not touch the material (no force).
        """
        dn = np.asarray(d_nom_um, dtype=np.float64)
        reach = self.reach_um if flutes is None else self.reach_um[np.asarray(flutes)]
        d = dn + reach
        chips = np.asarray(chips_um, dtype=np.float64) / self.h_ref_um
        touching = chips >= 0
        d_act = np.maximum(d, 0.0)
        for _ in range(100):
            w = np.interp(d_act, self.d_tab, self.share)
            c = np.where(touching, w * chips + (1.0 - w), 0.0)
            rho = c * np.interp(d_act, self.d_tab, self.bottom)
            comp = np.interp(d_act, self.d_tab, self.compliance)
            f_b = solve_coupled_force_n(d, rho, comp)
            new = np.where(f_b > 0, d - comp * f_b, np.minimum(d, 0.0))
            done = bool(np.all(np.abs(new - d_act) < 1e-9))
            d_act = new
            if done:
                break
        with np.errstate(invalid="ignore", divide="ignore"):
            f_peak = np.where(rho > 0, f_b / np.where(rho > 0, rho, 1.0) * c, 0.0)
        return f_b, f_peak, d_act

    def _column(self, flute: int, chip_index: int) -> int:
        """Row offset in :attr:`store` of the solution column for (flute, chip grid index)."""
        key = (flute, chip_index)
        col = self._columns.get(key)
        if col is None:
            col = len(self._columns) * self.n_grid
            if col + self.n_grid > self.store.shape[0]:  # full: grow (offsets stay valid)
                self.store = np.concatenate((self.store, np.zeros_like(self.store)))
            f_b, f_pk, d_act = self.solve(self.grid_um, chip_index * self.chip_step_um,
                                          np.full(self.n_grid, flute))
            self.store[col:col + self.n_grid] = np.stack((f_b, f_pk, d_act), axis=-1)
            self._columns[key] = col
            while chip_index >= self.column_table.shape[1]:
                self.column_table = np.concatenate((self.column_table, np.full_like(self.column_table, -1)), axis=1)
            self.column_table[flute, chip_index] = col
        return col

    def _zero_column(self) -> int:
        key = (-1, -1)
        col = self._columns.get(key)
        if col is None:
            col = len(self._columns) * self.n_grid
            if col + self.n_grid > self.store.shape[0]:
                self.store = np.concatenate((self.store, np.zeros_like(self.store)))
            self.store[col:col + self.n_grid] = 0.0
            self._columns[key] = col
            self.zero_column_offset = col
        return col

    def build_column(self, flute: int, chip_index: int) -> int:
        """Row offset of the solution column for (flute, chip grid index), built now if needed
        (``flute`` −1: the all-zero column of a flute that does not touch)."""
        return self._zero_column() if flute < 0 else self._column(flute, chip_index)

    def segment(self, chips_um: tuple[float, ...]) -> tuple[tuple[int, ...], tuple[int, ...], tuple[float, ...]]:
        """Interpolation plan for one set of flute chips: (low column offsets, high ones, weights).

        Each flute's solution is linear in its chip between the columns at the chip grid
        points below and above it.
        """
        lo, hi, w = [], [], []
        for j, h in enumerate(chips_um):
            if h < 0:  # not touching: the all-zero column
                lo.append(self._zero_column())
                hi.append(lo[-1])
                w.append(0.0)
                continue
            fi = h / self.chip_step_um
            i0 = int(fi)
            lo.append(self._column(j, i0))
            hi.append(self._column(j, i0 + 1))
            w.append(fi - i0)
        return tuple(lo), tuple(hi), tuple(w)

    def lookup_one(self, d_nom_um: float, plan: tuple[tuple[int, ...], tuple[int, ...], tuple[float, ...]]
                   ) -> list[tuple[float, float, float]]:
        """The interpolated solution (F_b, F_peak, depth) per flute at one depth (scalar path)."""
        g = self._grid_list  # bisect_right on the floats is searchsorted(side="right"), NaN included
        i = bisect.bisect_right(g, d_nom_um) - 1
        i = min(max(i, 0), self.n_grid - 2)
        g0 = g[i]
        wd = min(max((d_nom_um - g0) / (g[i + 1] - g0), 0.0), 1.0)
        out = []
        for lo, hi, wc in zip(*plan, strict=True):
            a0, a1 = self.store[lo + i: lo + i + 2].tolist()
            b0, b1 = self.store[hi + i: hi + i + 2].tolist()
            r = []
            for q in range(3):
                a = a0[q] + (a1[q] - a0[q]) * wd
                b = b0[q] + (b1[q] - b0[q]) * wd
                r.append(a + (b - a) * wc)
            out.append((r[0], r[1], r[2]))
        return out

    def lookup(self, d_nom_um: ArrayF, plans: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], ArrayF],
               seg: npt.NDArray[np.intp] | None) -> ArrayF:
        """(F_b, F_peak, depth) per sample and flute, shape (n, N, 3), linear in d and in chip.

        ``plans`` are stacked :meth:`segment` results as arrays of shape (S, N); ``seg``
        gives each sample's segment (None: one segment, S = 1).
        """
        fi = np.minimum(np.interp(d_nom_um, self.grid_um, self.grid_index), self.last)
        i0 = fi.astype(np.intp)
        wd = (fi - i0)[:, None, None]
        lo_c, hi_c, wc = plans
        if seg is None:
            wc = wc[:, :, None]
        else:
            lo_c, hi_c, wc = lo_c[seg], hi_c[seg], wc[seg][:, :, None]
        k_lo = lo_c + i0[:, None]
        k_hi = hi_c + i0[:, None]
        s = self.store
        a0, a1 = s.take(k_lo, axis=0), s.take(k_lo + 1, axis=0)
        b0, b1 = s.take(k_hi, axis=0), s.take(k_hi + 1, axis=0)
        a0 += (a1 - a0) * wd
        b0 += (b1 - b0) * wd
        a0 += (b0 - a0) * wc
        return a0


# --------------------------------------------------------------------------------------
# Force waveform over a revolution


@dataclass(frozen=True)
class ToolGeometry:
    """Ball end mill and its setup for :class:`WaveformTable`.

    ``tilt_azimuth_deg`` is the direction the shank leans, in the x–y plane from +x
    (0 = shank leaning along the feed, so the zero-speed tool centre trails the cut).
    """

    radius_um: float = 400.0
    tilt_deg: float = 25.0
    tilt_azimuth_deg: float = 0.0
    wear_land_um: float = 3.0


class WaveformTable:
    """Normalised force of one flute over a revolution, per depth, from the geometry.

    The ball (radius R) sits with its lowest point at depth d below the surface z = 0
    and feeds along +x. Its flute edge is a meridian from the tool tip (on the tilted
    axis u) to the equator, at edge azimuth −ϑ as the tool turns clockwise (seen from
    the shank). An edge element R·dψ cuts where it is below the surface and on the
    leading half (outward normal n with nₓ > 0); it cuts the local chip thickness
    ``h·nₓ`` and pushes the work with ``(μ·q_c·h·nₓ + q_e·VB)·n`` (thrust) plus
    ``(q_c·h·nₓ + μ_f·q_e·VB)·v̂`` (cutting, along the edge velocity) — eq. 1–2 per
    unit edge length. The force on the *tool* (the load cell's sign convention:
    F_z > 0 when the tool pushes into the work) is the negated sum.

    ``shape[i_d, i_ϑ, k]`` is that force (k = x, y, z) at the reference chip thickness,
    divided by its peak z value over the revolution: the peak of ``shape[..., 2]`` is 1
    at every depth, so ``F(ϑ) = F_peak·shape``. ϑ = 0 is the instant the edge passes
    the lowest point of the ball (the slot bottom). Depth rows are uniform in √d.
    """

    def __init__(
        self, geometry: ToolGeometry = ToolGeometry(), material: Material = Material(),
        *, reference_chip_um: float = 5.0, max_depth_um: float = 200.0, n_depth: int = 64,
        n_angle: int = 720, n_edge: int = 120,
    ) -> None:
        self.geometry, self.material = geometry, material
        self.n_angle = n_angle
        self.max_depth_um = max_depth_um
        self.sqrt_step = math.sqrt(max_depth_um) / (n_depth - 1)
        self.depth_um = (np.arange(n_depth) * self.sqrt_step) ** 2
        self.shape = _waveform_shape(geometry, material, reference_chip_um, max_depth_um, n_depth, n_angle, n_edge)
        self.flat = self.shape.reshape(n_depth * n_angle, 3)
        #: shape at the bottom pass (ϑ = 0) and its revolution mean, per depth row
        self.bottom = self.shape[:, 0, :].copy()
        self.mean = self.shape.mean(axis=1)
        #: the shape resampled on uniform depth rows (:attr:`uniform_step_um`) for
        #: :meth:`lookup_nearest`, the fast path of the machine's inner loop
        self.uniform_step_um = 0.5
        du = np.arange(0.0, max_depth_um + 1e-9, self.uniform_step_um)
        i0, w = self._rows(du)
        self.uniform = (self.shape[i0] * (1 - w)[:, None, None] + self.shape[i0 + 1] * w[:, None, None])
        self.uniform_flat = self.uniform.reshape(-1, 3)
        self.uniform_last = du.size - 1

    def _rows(self, depth_um: ArrayF) -> tuple[npt.NDArray[np.intp], ArrayF]:
        fi = np.sqrt(np.clip(depth_um, 0.0, self.max_depth_um)) / self.sqrt_step
        i0 = np.minimum(fi.astype(np.intp), self.depth_um.size - 2)
        return i0, fi - i0

    def lookup(self, depth_um: npt.ArrayLike, angle_rad: npt.ArrayLike) -> ArrayF:
        """Shape (…, 3) at depths and rotation angles (linear in √d, nearest angle)."""
        d = np.asarray(depth_um, dtype=np.float64)
        i0, w = self._rows(d)
        ia = np.rint(np.asarray(angle_rad) * (self.n_angle / (2 * np.pi))).astype(np.intp) % self.n_angle
        k = i0 * self.n_angle + ia
        lo, hi = self.flat[k], self.flat[k + self.n_angle]
        return lo + (hi - lo) * w[..., None]

    def lookup_nearest(self, depth_um: ArrayF, angle_rad: ArrayF) -> ArrayF:
        """Shape (…, 3) from the uniform rows: nearest 0.5 µm depth row, nearest angle."""
        row = np.minimum(np.maximum(depth_um * (1.0 / self.uniform_step_um) + 0.5, 0.0), self.uniform_last)
        ia = (angle_rad * (self.n_angle / (2 * np.pi)) + 0.5).astype(np.intp) % self.n_angle
        return self.uniform_flat.take(row.astype(np.intp) * self.n_angle + ia, axis=0)

    def lookup_index(self, depth_um: ArrayF, angle_index: npt.NDArray[np.intp]) -> ArrayF:
        """:meth:`lookup_nearest` with the angle already as a table index (0 … n_angle−1)."""
        row = np.minimum(np.maximum(depth_um * (1.0 / self.uniform_step_um) + 0.5, 0.0), self.uniform_last)
        k = row.astype(np.intp)
        k *= self.n_angle
        k += angle_index
        return self.uniform_flat.take(k, axis=0)

    def per_depth(self, table: ArrayF, depth_um: npt.ArrayLike) -> ArrayF:
        """Interpolate a per-depth-row table (``bottom`` or ``mean``) at ``depth_um``."""
        d = np.asarray(depth_um, dtype=np.float64)
        i0, w = self._rows(d)
        lo, hi = table[i0], table[i0 + 1]
        return lo + (hi - lo) * (w if table.ndim == 1 else w[..., None])


@functools.lru_cache(maxsize=8)
def _waveform_shape(
    geometry: ToolGeometry, material: Material, h_ref_um: float, max_depth_um: float,
    n_depth: int, n_angle: int, n_edge: int,
) -> ArrayF:
    """The normalised force waveform table (n_depth, n_angle, 3), from the disk cache when it
    holds one for these inputs (~0.2 s of every machine's start-up otherwise)."""
    args = (geometry.radius_um, geometry.tilt_deg, geometry.tilt_azimuth_deg, geometry.wear_land_um,
            material.chip_pressure_pa, material.flank_pressure_pa, material.rake_friction,
            material.flank_friction, float(h_ref_um), float(max_depth_um), int(n_depth), int(n_angle), int(n_edge))
    (out,) = memoised("waveform_shape", args, lambda: (_compute_waveform_shape(
        geometry, material, h_ref_um, max_depth_um, n_depth, n_angle, n_edge),))
    out.setflags(write=False)
    return out


def _compute_waveform_shape(
    geometry: ToolGeometry, material: Material, h_ref_um: float, max_depth_um: float,
    n_depth: int, n_angle: int, n_edge: int,
) -> ArrayF:
    r = geometry.radius_um * 1e-6
    phi = math.radians(geometry.tilt_deg)
    az = math.radians(geometry.tilt_azimuth_deg)
    u = np.array([math.sin(phi) * math.cos(az), math.sin(phi) * math.sin(az), math.cos(phi)])
    e1 = np.array([math.cos(phi) * math.cos(az), math.cos(phi) * math.sin(az), -math.sin(phi)])
    e2 = np.cross(u, e1)
    h = h_ref_um * 1e-6
    qc, qe = material.chip_pressure_pa, material.flank_pressure_pa * geometry.wear_land_um * 1e-6
    mu, muf = material.rake_friction, material.flank_friction
    theta = np.arange(n_angle) * (2 * np.pi / n_angle)
    edge_dir = np.cos(-theta)[:, None] * e1 + np.sin(-theta)[:, None] * e2  # (n_angle, 3)
    # velocity direction of an edge point: −u × p / |…| = −u × edge_dir (independent of ψ)
    v_hat = -np.cross(u, edge_dir)
    depths = (np.arange(n_depth) * (math.sqrt(max_depth_um) / (n_depth - 1))) ** 2
    out = np.zeros((n_depth, n_angle, 3))
    for i, d_um in enumerate(depths):
        d = max(d_um, 0.05) * 1e-6  # the d → 0 limit of the shape
        kappa = math.acos(max(-1.0, 1.0 - d / r))
        psi = np.linspace(max(0.0, phi - kappa), min(math.pi / 2, phi + kappa), n_edge)
        ds = r * (psi[1] - psi[0])
        s, c = np.sin(psi), np.cos(psi)
        n = [np.outer(edge_dir[:, k], s) - c * u[k] for k in range(3)]  # outward normal, (n_angle, n_edge)
        # fraction of each edge element in the cut (below the surface, on the leading half),
        # resolved within the element by linear interpolation so the integrals vary smoothly
        height = (r - d) + r * n[2]
        below = np.clip(0.5 - height / np.maximum(np.abs(np.gradient(height, axis=1)), 1e-30), 0.0, 1.0)
        lead = np.clip(0.5 + n[0] / np.maximum(np.abs(np.gradient(n[0], axis=1)), 1e-30), 0.0, 1.0)
        cut = below * lead
        t = cut * h * np.maximum(n[0], 0.0)  # local chip thickness where the edge cuts
        length = cut.sum(axis=1) * ds
        chip = t.sum(axis=1) * ds  # ∫ h·nₓ ds
        thrust = [((mu * qc * t + qe * cut) * n[k]).sum(axis=1) * ds for k in range(3)]
        cutting = qc * chip + muf * qe * length
        f_tool = -np.stack([cutting * v_hat[:, k] + thrust[k] for k in range(3)], axis=1)
        peak = f_tool[:, 2].max()
        out[i] = f_tool / peak if peak > 0 else 0.0
    return out
