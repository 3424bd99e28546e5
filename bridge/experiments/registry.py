"""The experiments ``hilbridge run`` knows, and the rig each one runs on.

An experiment is a rig (devices + harness) plus parameter values (the motion program,
the compensation mode). Everything else is an ordinary rig parameter (``--set``).
"""

from __future__ import annotations

import enum
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from bridge.recording.reader import Recording
from bridge.recording.reader import load_recording as read_recording
from bridge.rig.config import Rig, make_rig
from bridge.rig.specs import FEED_DRIVE_RIG, LARGE_GROOVE_RIG, THESIS_RIG, RigSpec
from firmware_sim.base import ParamError, ParamValue


class Compensation(enum.Enum):
    NONE = "none"
    DEPTH = "depth"
    DEFLECTION = "deflection"
    PMAC_ONLY = "pmac-only"
    DEPTH_PMAC = "depth-pmac"


@dataclass(frozen=True)
class Experiment:
    name: str
    spec: RigSpec
    values: Mapping[str, ParamValue] = field(default_factory=dict)
    description: str = ""
    kind: str = "groove"  # which summary applies


def _feed_values(name: str) -> dict[str, ParamValue]:
    from firmware_sim.cascade import EXPERIMENT_VALUES

    return dict(EXPERIMENT_VALUES[name])

EXPERIMENTS: dict[str, Experiment] = {
    "linear-groove": Experiment("linear-groove", THESIS_RIG, {"pmac.program": "linear-groove"},
                                "linear slotting cut, depth ramp (§5.2)"),
    "sine-groove-1": Experiment("sine-groove-1", THESIS_RIG, {"pmac.program": "sine-groove-1"},
                                "one-period modified sine groove (§5.3.1)"),
    "sine-groove-2": Experiment("sine-groove-2", THESIS_RIG, {"pmac.program": "sine-groove-2"},
                                "two-period modified sine groove (§5.3.2)"),
    "feed-drive-step": Experiment("feed-drive-step", FEED_DRIVE_RIG, {}, "2 mm step of a Haas feed axis "
                                  "(Tera et al. 2014)", kind="feed-drive-step"),
    "forming-hemisphere": Experiment("forming-hemisphere", FEED_DRIVE_RIG, {}, "circular XY contours at "
                                     "equal Z steps (incremental forming)", kind="forming-hemisphere"),
    "large-groove": Experiment("large-groove", LARGE_GROOVE_RIG, {}, "large groove (§5.7): --tool 3.0mm rough "
                               "pass along x, --tool 0.8mm finish sweep of γ", kind="large-groove"),
}


def experiment_rig(
    name: str,
    *,
    compensation: str | None = None,
    config: Path | str | None = None,
    values: Mapping[str, ParamValue] | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
    tool: str | None = None,
) -> Rig:
    """The validated rig of experiment ``name`` with the user's settings applied."""
    if name not in EXPERIMENTS:
        raise ParamError(f"unknown experiment {name!r} (known: {', '.join(sorted(EXPERIMENTS))})")
    exp = EXPERIMENTS[name]
    # precedence: defaults < the experiment's presets < the config file < explicit settings
    # (so a node process started from a whole-rig config runs exactly that rig)
    presets: dict[str, ParamValue] = dict(exp.values)
    merged: dict[str, ParamValue] = {}
    if exp.spec is FEED_DRIVE_RIG:
        presets.update(_feed_values(name))
        if compensation is not None:
            raise ParamError(f"{name} has no --compensation (it is the feed-drive rig); use --tuning milling|forming")
    elif compensation is not None:
        merged["pmac.compensation"] = Compensation(compensation).value
    if exp.spec is LARGE_GROOVE_RIG:
        from bridge.experiments.large_groove import check_compensation, large_groove_values

        check_compensation(compensation)
        (presets if tool is None else merged).update(large_groove_values(tool, values or {}))
    elif tool is not None:
        raise ParamError(f"--tool applies to the large-groove experiment only, not {name}")
    merged.update(values or {})
    if duration_s is not None:
        if not duration_s > 0:
            raise ParamError(f"--duration must be > 0 s, got {duration_s}")
        merged["pmac.stop_after_s"] = duration_s
    return make_rig(exp.spec, presets=presets, config=config, values=merged, seed=seed, experiment=name)


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a run recording of any experiment back: rig, node logs (bit-identical), statistics, summary.

    See :func:`bridge.recording.reader.load_recording` for what a damaged file gives.
    """
    return read_recording(path, {name: exp.spec for name, exp in EXPERIMENTS.items()})
