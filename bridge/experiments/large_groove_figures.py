"""Every figure and number of docs/large-grooves.md.

``python -m bridge.experiments.large_groove_figures`` runs the ten passes of the page (both
tools, both compensations, both tool instances, and the finish and rough passes without the
PMAC's eq. 7 filter) on the virtual bus, each through :func:`bridge.experiments.run.run_experiment`
(the path of ``hilbridge run``), and writes the figures and ``large-groove-table.json`` into
``out/large-grooves/`` (``--out DIR``; ``--write-docs``: into docs/img), printing the table rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from bridge.experiments.doc_tools import DocToolError, add_output_args, output_dir, progress
from bridge.experiments.large_groove import (
    COMPENSATIONS,
    ArrayF,
    plot_normal_force,
    plot_section_errors,
    section_error,
    stock_error,
)
from bridge.experiments.run import run_experiment
from bridge.transports.busmap import Transport
from firmware_sim.base import ParamValue
from firmware_sim.large_groove import TOOLS
from firmware_sim.motion import (
    LARGE_GROOVE_FINISH_RADIUS_MM,
    LARGE_GROOVE_ROUGH_RADIUS_MM,
)


def run_large_groove(tool: str, compensation: str, *, values: Mapping[str, ParamValue] | None = None,
                     seed: int | None = None, transport: Transport = Transport.VIRTUAL
                     ) -> tuple[dict[str, Any], Mapping[str, ArrayF]]:
    """One pass over the bus (virtual transport by default): (summary, the machine's logs)."""
    run = run_experiment("large-groove", compensation=compensation, tool=tool, settings=values, seed=seed,
                         transport=transport)
    return run.summary, run.logs["machine"]


def _cases() -> list[tuple[str, str, str, int, bool]]:
    """(key, tool, compensation, tool instance, PMAC filter) of every pass of the page."""
    cases = []
    for tool in TOOLS:
        for comp in COMPENSATIONS:
            for inst in (1, 2):
                cases.append((f"{tool} {comp} tool{inst}", tool, comp, inst, True))
        cases.append((f"{tool} deflection tool1 no-pmac-filter", tool, "deflection", 1, False))
    return cases


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate docs/large-grooves.md's table and figures (virtual transport)."""
    ap = argparse.ArgumentParser(prog="python -m bridge.experiments.large_groove_figures",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_output_args(ap, "large-grooves")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    try:
        out = output_dir(a)
    except DocToolError as exc:
        print(f"large_groove_figures: error: {exc}", file=sys.stderr)
        return 2
    res: dict[str, tuple[dict[str, Any], Mapping[str, ArrayF]]] = {}
    cases = _cases()
    for key, tool, comp, inst, pmac_filter in progress(cases, "large-groove passes", len(cases), quiet=a.quiet):
        vals: dict[str, ParamValue] = {"machine.tool_instance": inst}
        if not pmac_filter:
            vals["pmac.daq_filter_enabled"] = False
        res[key] = run_large_groove(tool, comp, values=vals, seed=a.seed)

    def err(key: str) -> tuple[ArrayF, ArrayF]:
        return section_error(res[key][1], key.split()[0])

    plot_section_errors(out / "large-groove-rough.png",
                        [(f"tool {i}, {c}", *err(f"3.0mm {c} tool{i}")) for i in (1, 2) for c in COMPENSATIONS],
                        "rough pass, 3.0 mm ball, error from 1.5 mm (Fig. 55)", LARGE_GROOVE_ROUGH_RADIUS_MM)
    plot_section_errors(out / "large-groove-finish-none.png",
                        [("finish, none", *err("0.8mm none tool1")),
                         ("stock (rough pass)", *stock_error(res["0.8mm none tool1"][1]))],
                        "finish pass, 0.8 mm ball — compensation: none, error from 1.6 mm (Fig. 57)",
                        LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_section_errors(out / "large-groove-finish-deflection.png",
                        [("none", *err("0.8mm none tool1")), ("deflection", *err("0.8mm deflection tool1")),
                         ("deflection, no PMAC eq. 7 filter", *err("0.8mm deflection tool1 no-pmac-filter"))],
                        "finish pass, 0.8 mm ball — compensation: deflection vs none", LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_section_errors(out / "large-groove-tools.png",
                        [(f"tool {i}, {c}", *err(f"0.8mm {c} tool{i}")) for c in COMPENSATIONS for i in (1, 2)],
                        "finish pass: tool 1 vs tool 2 (§5.7.1)", LARGE_GROOVE_FINISH_RADIUS_MM)
    plot_normal_force(out / "large-groove-force.png",
                      [(c, res[f"0.8mm {c} tool1"][1]) for c in COMPENSATIONS],
                      "finish pass: thrust and deflection along n(γ)")
    table = {key: {k: v for k, v in s.items() if k not in ("frames", "settings", "software")}
             for key, (s, _) in res.items()}
    (out / "large-groove-table.json").write_text(json.dumps(table, indent=2, default=float) + "\n")
    for key, s in table.items():
        print(f"| {key} | {s['max_radius_error_um']:.1f} | {s['max_radius_error_central_um']:.1f} | "
              f"{s['rms_radius_error_um']:.1f} | {s['mean_radius_error_um']:.1f} | {s['max_normal_force_n']:.1f} | "
              f"{s['max_deflection_um']:.1f} | `{s['profile_sha256'][:12]}` |")
    print(f"figures and large-groove-table.json in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
