"""Running an experiment end to end: its rig, the run, the recording, the summary and the report.

An experiment is a rig (devices + harness) plus parameter values (the motion program,
the compensation mode). Everything else is an ordinary rig parameter (``--set``).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bridge.analysis import feed_drive
from bridge.experiments.registry import EXPERIMENTS, Experiment, experiment_rig
from bridge.rig.config import Rig
from bridge.rig.orchestrate import run_rig
from bridge.rig.specs import FEED_DRIVE_RIG
from bridge.runtime.results import RunOutput
from bridge.transports.busmap import Transport
from firmware_sim.base import ParamValue


def run_experiment(
    name: str,
    *,
    compensation: str | None = None,
    tuning: str | None = None,
    tool: str | None = None,
    transport: Transport = Transport.AUTO,
    duration_s: float | None = None,
    config: Path | str | None = None,
    values: Mapping[str, ParamValue] | None = None,
    seed: int | None = None,
    report_dir: Path | None = None,
    record: Path | None = None,
    hub_address: tuple[str, int] | None = None,
    show_progress: bool = True,
    realtime: Any = False,
    hardware: Any = None,
) -> dict[str, Any]:
    """Run an experiment end to end and return its summary.

    ``realtime``: every node in its own process on the wall clock (True or a
    :class:`bridge.runtime.realtime.RealtimeOptions`, bridge/runtime/realtime.py);
    ``hardware``: a :class:`bridge.rig.hardware.Hardware` mapping devices to interfaces or
    ``external``; the summary then has a ``realtime`` entry per node.
    """
    vals = dict(values or {})
    if tuning is not None:
        vals["pmac.tuning"] = tuning
    rig = experiment_rig(name, compensation=compensation, config=config, values=vals, seed=seed,
                         duration_s=duration_s, tool=tool)
    from protocols.busload import check_harness

    check_harness(rig.harness)
    bar = _progress_bar(rig, name, show_progress)
    recorder = None
    stop_signals: contextlib.AbstractContextManager[None] = contextlib.nullcontext()
    if record is not None:
        from bridge.recording.mcap_io import terminate_as_interrupt
        from bridge.recording.recorder import RunRecorder

        recorder = RunRecorder(record, rig, experiment=name)
        stop_signals = terminate_as_interrupt()  # SIGTERM unwinds like Ctrl-C: the file gets closed
    with stop_signals:
        try:
            out = run_rig(rig, transport, progress=bar.update_to if bar else None,
                          on_frame=recorder.on_frame if recorder else None, hub_address=hub_address,
                          realtime=realtime, hardware=hardware if realtime else None)
            if bar is not None:
                bar.close()
                bar = None
            external = [n for n in rig.spec.devices if n not in out.logs]
            from bridge.analysis.groove import NoGroove

            try:
                summary = summarize_any(EXPERIMENTS[name], rig, out)
            except NoGroove:
                # e.g. pmac.program=touch-off: the run is fine, there is just no profile to judge
                summary = {"experiment": name, "program": str(rig.params["pmac.program"]),
                           "compensation": str(rig.params["pmac.compensation"]), "transport": out.transport.value,
                           "seed": int(rig.params["run.seed"]), "sim_time_s": out.sim_time_s,
                           "wall_time_s": out.wall_time_s,
                           "note": "the program cut no groove: no profile summary (and no --report)",
                           "events": [f"{t:.4f} s {text}" for t, text in out.stats["pmac"].get("notes", [])]}
                report_dir = None
            except KeyError:
                if not external:
                    raise
                summary = {"experiment": name, "transport": out.transport.value, "sim_time_s": out.sim_time_s,
                           "wall_time_s": out.wall_time_s, "note": "no groove summary: it needs the logs of "
                           f"{', '.join(external)}, played by a real device"}
            if external:
                summary["external"] = external
            summary["faults"] = out.faults()
            if realtime:
                from bridge.runtime.realtime import realtime_summary

                summary["realtime"] = realtime_summary(out.stats)
                if "hub_os" in out.info:
                    summary["realtime"]["hub"] = {"os": out.info["hub_os"]}
            if recorder is not None:
                recorder.finish(out, summary)
                summary["recording"] = str(record)
        except BaseException as exc:
            if recorder is not None:  # an interrupted or failed run: close the file validly
                recorder.abort(f"{type(exc).__name__}: {exc}")
            raise
        finally:
            if bar is not None:
                bar.close()
    if report_dir is not None and EXPERIMENTS[name].kind == "large-groove":
        from bridge.experiments.large_groove import write_report as write_large_groove_report

        write_large_groove_report(report_dir, EXPERIMENTS[name], rig, out, summary)
        summary["report"] = str(report_dir / "report.md")
    elif report_dir is not None:
        from bridge.analysis.report import write_report

        write_report(report_dir, EXPERIMENTS[name], rig, out, summary)
        summary["report"] = str(report_dir / "report.md")
    return summary


def summarize_any(exp: Experiment, rig: Rig, out: RunOutput) -> dict[str, Any]:
    """The summary of a run of any experiment."""
    if exp.kind == "groove":
        from bridge.analysis.groove import summarize

        return summarize(exp, rig, out)
    if exp.kind == "large-groove":
        from bridge.experiments.large_groove import summarize as summarize_large_groove

        return summarize_large_groove(exp, rig, out)
    fn = feed_drive.feed_drive_summary if exp.kind == "feed-drive-step" else feed_drive.hemisphere_summary
    summary: dict[str, Any] = {"experiment": exp.name, "tuning": str(rig.params["pmac.tuning"]),
                               "transport": out.transport.value, "seed": int(rig.params["run.seed"])}
    summary.update(fn(out.logs["pmac"], out.logs["feed_drive"], rig.params))
    summary.update({"sim_time_s": out.sim_time_s, "wall_time_s": out.wall_time_s,
                    "frames": {n: s.get("frames_by_bus", {}) for n, s in out.stats.items()}})
    return summary


class _Bar:
    def __init__(self, total: float, desc: str) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=round(total, 3), desc=desc, unit="sim s", file=sys.stderr,
                         bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}<{remaining}]")

    def update_to(self, t_s: float) -> None:
        self._bar.n = min(round(t_s, 3), self._bar.total)
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


def _progress_bar(rig: Rig, name: str, show: bool) -> _Bar | None:
    if not show:
        return None
    total = expected_duration_s(rig)
    return _Bar(total, name)


def expected_duration_s(rig: Rig) -> float:
    """Simulated length of the run (for the progress bar)."""
    if rig.spec is FEED_DRIVE_RIG:
        from firmware_sim.cascade import run_duration_s

        d = run_duration_s(rig.params)
    else:
        from firmware_sim.pmac import program_duration_s

        d = program_duration_s(rig.params)
    stop = rig.params.get("pmac.stop_after_s")
    if isinstance(stop, int | float) and stop > 0:
        d = min(d, float(stop))
    return d
