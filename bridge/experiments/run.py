"""Running an experiment end to end: rig, run, summary, recording, report.

:func:`run_experiment` is what ``hilbridge run`` and ``hilbridge sweep`` call, and the Python
API (``from bridge import run_experiment``, docs/python-api.md). The summary is complete (and
written, when asked) before any report is drawn: a figure that fails costs that figure only.
"""

from __future__ import annotations

import contextlib
import enum
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.experiments.contract import Options, Summary, option_text
from bridge.experiments.registry import RigSettings, build_rig, experiment
from bridge.experiments.reports import write_report
from bridge.provenance import software
from bridge.recording.mcap_io import terminate_as_interrupt
from bridge.recording.recorder import RunRecorder
from bridge.rig.config import Rig
from bridge.rig.hardware import Hardware
from bridge.rig.orchestrate import run_rig
from bridge.runtime.realtime import RealtimeOptions, realtime_summary
from bridge.runtime.results import Logs, RunOutput, json_text
from bridge.transports.busmap import Transport
from firmware_sim.base import ParamError, ParamValue
from protocols.busload import check_harness


@dataclass(frozen=True)
class ExperimentRun:
    """What :func:`run_experiment` returns: the summary, and everything it was computed from."""

    #: the run's summary (what ``hilbridge run`` prints; keys in the experiment's docs)
    summary: Summary
    #: the rig that ran (``rig.params``: every parameter's value)
    rig: Rig
    #: every node's logs and runtime statistics
    output: RunOutput
    #: report.md, when a report was asked for
    report: Path | None = None

    @property
    def logs(self) -> dict[str, Logs]:
        """Node name -> log name -> numpy array (``logs["pmac"]["loop_t_s"]``)."""
        return self.output.logs


def _transport(value: Transport | str) -> Transport:
    if isinstance(value, Transport):
        return value
    try:
        return Transport(value)
    except ValueError:
        raise ParamError(f"transport {value!r} is not one of {', '.join(t.value for t in Transport)}") from None


def run_experiment(
    name: str,
    *,
    compensation: str | enum.Enum | None = None,
    tuning: str | enum.Enum | None = None,
    tool: str | None = None,
    transport: Transport | str = Transport.AUTO,
    duration_s: float | None = None,
    config: Path | str | None = None,
    settings: Mapping[str, ParamValue] | None = None,
    seed: int | None = None,
    report_dir: Path | str | None = None,
    summary_path: Path | str | None = None,
    record: Path | str | None = None,
    hub_address: tuple[str, int] | None = None,
    show_progress: bool = False,
    realtime: bool | RealtimeOptions = False,
    hardware: Hardware | None = None,
    time_origin: str = "wall",
    live_port: int | None = None,
    on_live: Callable[[str], None] | None = None,
) -> ExperimentRun:
    """Run experiment ``name`` end to end; return its summary and logs.

    ``compensation`` / ``tuning`` / ``tool``: the experiment's options (strings, or
    :class:`~bridge.experiments.contract.Compensation` / :class:`~bridge.experiments.contract.Tuning`);
    ``transport``: ``"auto"`` (vcan0 if present, else a hub started here), ``"virtual"`` (one
    process), ``"hub"``, ``"socketcan"``, ``"direct"``, or a :class:`~bridge.transports.busmap.Transport`;
    ``duration_s``: stop after this much simulated time; ``config``: a rig TOML; ``settings``:
    parameter values by key (``{"daq.sample_hz": 752}``, as ``--set``); ``report_dir``: write
    figures and report.md there; ``summary_path``: write the summary JSON there (before the
    report); ``record``: an MCAP recording of every frame, signal and log; ``realtime``: every
    node in its own process on the wall clock (True or a
    :class:`~bridge.runtime.realtime.RealtimeOptions`); ``hardware``: which devices run on which
    interfaces or are external (real time only). ``time_origin``: what the recording's log times
    count from ("wall" or "zero", :class:`bridge.recording.recorder.RunRecorder`); ``live_port``:
    serve the run to Foxglove on this port (0: any free one) as it goes, with or without
    ``record``; ``on_live(url)`` is called once it serves, before the nodes start.

    Raises ParamError for bad settings (one line naming the setting) and RunError for a run
    that failed (naming the node and what it said).
    """
    rig, record_of_settings = build_rig(RigSettings(
        name, Options(option_text(compensation), option_text(tuning), tool), dict(settings or {}),
        Path(config) if config is not None else None, seed, duration_s))
    exp = experiment(rig.experiment)
    check_harness(rig.harness)
    bar = _RunProgress(rig.experiment, exp.duration_s(rig.params), len(rig.spec.devices)) if show_progress else None
    recorder = None
    stop_signals: contextlib.AbstractContextManager[None] = contextlib.nullcontext()
    record_path = Path(record) if record is not None else None
    if record_path is not None or live_port is not None:
        if record_path is not None:
            record_path.parent.mkdir(parents=True, exist_ok=True)
        recorder = RunRecorder(record_path, rig, experiment=exp.name, time_origin=time_origin, live_port=live_port)
        stop_signals = terminate_as_interrupt()  # SIGTERM unwinds like Ctrl-C: the file gets closed
        if recorder.live_url is not None and on_live is not None:
            on_live(recorder.live_url)
    with stop_signals:
        try:
            out = run_rig(rig, _transport(transport), progress=bar.update_to if bar else None,
                          on_node_ready=bar.node_ready if bar else None,
                          on_frame=recorder.on_frame if recorder else None, hub_address=hub_address,
                          realtime=realtime, hardware=hardware if realtime else None)
            if bar is not None:
                bar.close()
            summary = exp.summary_of(rig, out)
            summary["settings"] = record_of_settings
            summary["software"] = software()
            # frames a node received but could not use: IDs not in the harness, data that does not decode
            summary["frame_errors"] = {n: int(s.get("frame_errors", 0)) for n, s in out.stats.items()}
            summary["faults"] = out.faults()
            if realtime:
                summary["realtime"] = realtime_summary(out.stats)
                if "hub_os" in out.info:
                    summary["realtime"]["hub"] = {"os": out.info["hub_os"]}
            if recorder is not None:
                if record_path is not None:
                    summary["recording"] = str(record_path)
                if recorder.live_url is not None:
                    summary["live"] = recorder.live_url
                recorder.finish(out, summary)
        except BaseException as exc:
            if recorder is not None:  # an interrupted or failed run: close the file validly
                recorder.abort(f"{type(exc).__name__}: {exc}")
            raise
        finally:
            if bar is not None:
                bar.close()
    if summary_path is not None:
        write_summary(Path(summary_path), summary)
    report = None
    if report_dir is not None:
        report = write_report(exp, Path(report_dir), rig, out, summary)
        summary["report"] = str(report)
        if summary_path is not None:
            write_summary(Path(summary_path), summary)
    return ExperimentRun(summary, rig, out, report)


def write_summary(path: Path, summary: Mapping[str, Any]) -> None:
    """The summary as JSON (what ``hilbridge run`` prints)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json_text(summary) + "\n")  # NaN and inf as null: strict JSON


class _RunProgress:
    """Progress of one run on stderr: the nodes starting, then the simulated time.

    The simulation's bar starts at its first progress report, so its rate and ETA count only
    the simulation, not the node processes' start-up.
    """

    def __init__(self, name: str, total_s: float, nodes: int) -> None:
        self.name = name
        self.total_s = round(total_s, 3)
        self.nodes = nodes
        self._start: Any = None
        self._bar: Any = None
        self._ready = 0

    def node_ready(self, node: str) -> None:
        from tqdm import tqdm

        if self._bar is not None:
            return
        if self._start is None:
            self._start = tqdm(total=self.nodes, desc=f"{self.name}: starting nodes", unit="node", file=sys.stderr,
                               bar_format="{desc} {n_fmt}/{total_fmt} [{elapsed}]{postfix}")
        self._ready += 1
        self._start.set_postfix_str(node, refresh=False)
        self._start.update(1)

    def update_to(self, t_s: float) -> None:
        from tqdm import tqdm

        if self._bar is None:
            if self._start is not None:
                self._start.close()
                self._start = None
            self._bar = tqdm(total=self.total_s, desc=self.name, unit="sim s", file=sys.stderr,
                             bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}<{remaining}]")
        self._bar.n = min(round(t_s, 3), self.total_s)
        self._bar.refresh()

    def close(self) -> None:
        for b in (self._start, self._bar):
            if b is not None:
                b.close()
        self._start = self._bar = None
