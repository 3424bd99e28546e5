"""Every figure and number of docs/large-grooves.md: ``python -m bridge.experiments.large_groove_figures --out DIR``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bridge.experiments.large_groove import (
    COMPENSATIONS,
    ArrayF,
    plot_normal_force,
    plot_section_errors,
    section_error,
    stock_error,
    summarize,
)
from firmware_sim.base import ParamValue
from firmware_sim.large_groove import TOOLS
from firmware_sim.motion import (
    LARGE_GROOVE_FINISH_RADIUS_MM,
    LARGE_GROOVE_ROUGH_RADIUS_MM,
)

# --- the documentation's figures -------------------------------------------------------------


def run_large_groove(tool: str, compensation: str, *, values: Mapping[str, ParamValue] | None = None,
                     seed: int | None = None, transport: Any = None) -> tuple[dict[str, Any], Mapping[str, ArrayF]]:
    """One pass over the bus (virtual transport by default): (summary, the machine's logs)."""
    from bridge.experiments.registry import EXPERIMENTS, experiment_rig
    from bridge.rig.orchestrate import run_rig
    from bridge.transports.busmap import Transport
    from protocols.busload import check_harness

    rig = experiment_rig("large-groove", compensation=compensation, tool=tool, values=values, seed=seed)
    check_harness(rig.harness)
    out = run_rig(rig, transport or Transport.VIRTUAL)
    return summarize(EXPERIMENTS["large-groove"], rig, out), out.logs["machine"]


def _run(tool: str, compensation: str, instance: int, seed: int, pmac_filter: bool = True
         ) -> tuple[dict[str, Any], Mapping[str, ArrayF]]:
    vals: dict[str, ParamValue] = {"machine.tool_instance": instance}
    if not pmac_filter:
        vals["pmac.daq_filter_enabled"] = False
    return run_large_groove(tool, compensation, values=vals, seed=seed)


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate docs/large-grooves.md's table and figures (virtual transport)."""
    ap = argparse.ArgumentParser(prog="python -m bridge.experiments.large_groove_figures", description=main.__doc__)
    ap.add_argument("--out", type=Path, required=True, help="directory for the PNGs and large-groove-table.json")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    res: dict[str, tuple[dict[str, Any], Mapping[str, ArrayF]]] = {}
    for tool in TOOLS:
        for comp in COMPENSATIONS:
            for inst in (1, 2):
                res[f"{tool} {comp} tool{inst}"] = _run(tool, comp, inst, a.seed)
        res[f"{tool} deflection tool1 no-pmac-filter"] = _run(tool, "deflection", 1, a.seed, pmac_filter=False)

    def err(key: str) -> tuple[ArrayF, ArrayF]:
        return section_error(res[key][1], key.split()[0])

    plot_section_errors(a.out / "large-groove-rough.png",
                        [(f"tool {i}, {c}", *err(f"3.0mm {c} tool{i}")) for i in (1, 2) for c in COMPENSATIONS],
                        "rough pass, 3.0 mm ball, error from 1.5 mm (Fig. 55)", LARGE_GROOVE_ROUGH_RADIUS_MM)
    plot_section_errors(a.out / "large-groove-finish-none.png",
                        [("finish, none", *err("0.8mm none tool1")),
                         ("stock (rough pass)", *stock_error(res["0.8mm none tool1"][1]))],
                        "finish pass, 0.8 mm ball, uncompensated, error from 1.6 mm (Fig. 57)",
                        LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_section_errors(a.out / "large-groove-finish-deflection.png",
                        [("none", *err("0.8mm none tool1")), ("deflection", *err("0.8mm deflection tool1")),
                         ("deflection, no PMAC eq. 7 filter", *err("0.8mm deflection tool1 no-pmac-filter"))],
                        "finish pass, 0.8 mm ball: compensated vs none", LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_section_errors(a.out / "large-groove-tools.png",
                        [(f"tool {i}, {c}", *err(f"0.8mm {c} tool{i}")) for c in COMPENSATIONS for i in (1, 2)],
                        "finish pass: tool 1 vs tool 2 (§5.7.1)", LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_normal_force(a.out / "large-groove-force.png",
                      [(c, res[f"0.8mm {c} tool1"][1]) for c in COMPENSATIONS],
                      "finish pass: thrust and deflection along n(γ)")
    table = {key: {k: v for k, v in s.items() if k != "frames"} for key, (s, _) in res.items()}
    (a.out / "large-groove-table.json").write_text(json.dumps(table, indent=2, default=float) + "\n")
    for key, s in table.items():
        print(f"| {key} | {s['max_radius_error_um']:.1f} | {s['max_radius_error_central_um']:.1f} | "
              f"{s['rms_radius_error_um']:.1f} | {s['mean_radius_error_um']:.1f} | {s['max_normal_force_n']:.1f} | "
              f"{s['max_deflection_um']:.1f} | `{s['profile_sha256'][:12]}` |")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
