"""The experiment contract: one object per experiment, and every command goes through it.

An experiment is a rig (devices + harness, :class:`bridge.rig.specs.RigSpec`) plus the
parameter values that make it that experiment, and everything that turns a run of it into
numbers and figures. Each family of experiments (the thesis's grooves, the large groove,
the feed drive) implements :class:`Experiment` once, in its own module;
:mod:`bridge.experiments.registry` lists the objects. ``hilbridge run`` (with ``--report``),
``report``, ``compare``, ``sweep``, ``params``, ``config`` and the Python API
(:func:`bridge.experiments.run.run_experiment`) call only these methods:

==========================  ===================================================================
``presets(options, sets)``  the values the experiment sets, and those its options set
                            (``--compensation``, ``--tuning``, ``--tool``; :attr:`options` says
                            which it takes and which parameter each one sets)
``duration_s(params)``      simulated length of a run (the progress bar)
``summarize(rig, out)``     the run's summary (a JSON object; keys in the family's docs)
``metrics``                 the summary's numbers with label, unit and rounding (report.md,
                            ``compare``, the sweep's ``--metric`` names)
``references(summary)``     the values the source (thesis or paper) gives for those numbers
``figures(rig, out, s)``    the paper-style figures of one run
``series(rig, out)``        what ``compare`` overlays (columns; saved as :attr:`series_file`)
``overlay(runs, title)``    the comparison figures of several runs' series
``report_sections(…)``      extra sections of report.md (and the files they cite)
==========================  ===================================================================

A figure is drawn by :meth:`Figure.draw`; the report writer calls each one on its own, so a
figure that fails is named in the report instead of losing the run or the other figures.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from bridge.recording.reader import Recording
from bridge.rig.config import Rig
from bridge.rig.specs import RigSpec
from bridge.runtime.results import RunOutput
from firmware_sim.base import ArrayF, Params, ParamValue

#: Named columns of equal length: what ``compare`` overlays and a report directory keeps.
Series = dict[str, ArrayF]
Summary = dict[str, Any]


class Compensation(enum.Enum):
    """``--compensation`` of the thesis's experiments (``pmac.compensation``)."""

    NONE = "none"
    DEPTH = "depth"
    DEFLECTION = "deflection"
    PMAC_ONLY = "pmac-only"
    DEPTH_PMAC = "depth-pmac"  # the predicted-depth law on the PMAC alone (§5.2.1)


class Tuning(enum.Enum):
    """``--tuning`` of the feed-drive experiments (``pmac.tuning``): the paper's two settings."""

    MILLING = "milling"
    FORMING = "forming"


def option_text(value: str | enum.Enum | None) -> str | None:
    """An option given as a string or as one of this module's enums, as its text."""
    if value is None:
        return None
    return str(value.value) if isinstance(value, enum.Enum) else str(value)


@dataclass(frozen=True)
class Options:
    """The experiment-level options of ``hilbridge run``; each experiment takes some of them."""

    compensation: str | None = None
    tuning: str | None = None
    tool: str | None = None

    #: Option name -> its command-line flag.
    FLAGS: ClassVar[Mapping[str, str]] = {"compensation": "--compensation", "tuning": "--tuning", "tool": "--tool"}

    def given(self) -> dict[str, str]:
        """The options that were given, by name."""
        return {k: v for k in self.FLAGS if (v := getattr(self, k)) is not None}


@dataclass(frozen=True)
class Presets:
    """What an experiment sets: ``presets`` (a config file and ``--set`` override them) and
    ``explicit`` (set by an option given by the user: as binding as ``--set``)."""

    presets: dict[str, ParamValue] = field(default_factory=dict)
    explicit: dict[str, ParamValue] = field(default_factory=dict)


@dataclass(frozen=True)
class Metric:
    """One number of a summary: its key, what it is, its unit, the decimals a report shows."""

    key: str
    label: str
    unit: str = ""
    digits: int = 2

    def format(self, value: Any) -> str:
        """``value`` rounded to :attr:`digits` with the unit ("2.04 µm"); "—" if absent."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "—"
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, int | float):
            text = f"{float(value):.{self.digits}f}"
            return f"{text} {self.unit}".strip()
        return str(value)


@dataclass(frozen=True)
class Reference:
    """What the source says of one summary key: ``value`` as the source states it (a number,
    a range or words: the texts are partly lost) and ``where`` (section, figure, table)."""

    key: str
    value: str
    where: str


@dataclass(frozen=True)
class Figure:
    """One figure: file name in the report directory, caption, and how to draw it there."""

    file: str
    caption: str
    draw: Callable[[Path], None]


@dataclass(frozen=True)
class CompareSource:
    """Where ``compare`` found a run: a recording (logs and rig) and/or a report directory."""

    directory: Path | None = None
    recording: Recording | None = None


class Experiment(ABC):
    """One experiment (see the module docstring for the contract)."""

    #: the ``hilbridge run`` argument
    name: str
    #: one line: what is cut or moved
    description: str
    #: the rig the experiment runs on
    spec: RigSpec
    #: the source it reproduces, as cited in reports ("Hood 2003")
    source: str
    #: what report.md calls the source's column ("thesis", "paper")
    source_kind: str
    #: option name (:class:`Options`) -> the parameter it sets
    options: Mapping[str, str]
    #: the summary's numbers, in report order
    metrics: tuple[Metric, ...]
    #: the metrics a sweep plots when ``--metric`` is not given
    default_metrics: tuple[str, ...]
    #: nodes whose logs the summary needs (a run where one is played by real hardware gets none)
    needs_logs: tuple[str, ...]
    #: file of :meth:`series` in a report directory
    series_file: str = "series.csv"
    #: columns :meth:`overlay` needs in a series
    series_columns: tuple[str, ...] = ()

    # -- settings ----------------------------------------------------------------------------
    @abstractmethod
    def presets(self, options: Options, sets: Mapping[str, ParamValue]) -> Presets:
        """The experiment's values for these options (``sets``: the values the user gave, in a
        config file or with ``--set``, which the presets leave alone). Raises ParamError for an
        option value it refuses."""

    @abstractmethod
    def duration_s(self, params: Params) -> float:
        """Simulated length of a run with these parameters, s (``pmac.stop_after_s`` included)."""

    # -- results -------------------------------------------------------------------------------
    @abstractmethod
    def summarize(self, rig: Rig, out: RunOutput) -> Summary:
        """The summary of a run (keys documented with the family)."""

    def summary_of(self, rig: Rig, out: RunOutput) -> Summary:
        """:meth:`summarize`, or for a run where a device the summary needs was played by real
        hardware (its logs are not here), the run's facts and a note saying so; ``external``
        lists such devices."""
        external = [n for n in rig.spec.devices if n not in out.logs]
        if any(n in external for n in self.needs_logs):
            summary: Summary = {"experiment": self.name, "transport": out.transport.value,
                                "seed": int(rig.params["run.seed"]), "sim_time_s": out.sim_time_s,
                                "wall_time_s": out.wall_time_s,
                                "note": f"no {self.name} summary: it needs the logs of {', '.join(external)}, "
                                        "played by a real device"}
        else:
            summary = self.summarize(rig, out)
        if external:
            summary["external"] = external
        return summary

    def references(self, summary: Mapping[str, Any]) -> tuple[Reference, ...]:
        """The source's values for the metrics of a run with this summary's settings."""
        return ()

    def label(self, summary: Mapping[str, Any]) -> str:
        """What distinguishes a run in a title or legend: ``compensation: deflection``."""
        parts = [f"{opt}: {summary[opt]}" for opt in self.options if summary.get(opt) is not None]
        return ", ".join(parts) or self.name

    def title(self, summary: Mapping[str, Any]) -> str:
        return f"{self.name} — {self.label(summary)}"

    def metric(self, key: str) -> Metric | None:
        return next((m for m in self.metrics if m.key == key), None)

    # -- figures -------------------------------------------------------------------------------
    @abstractmethod
    def figures(self, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[Figure]:
        """The paper-style figures of one run (drawn by the report writer, each on its own)."""

    @abstractmethod
    def series(self, rig: Rig, out: RunOutput) -> Series | None:
        """What ``compare`` overlays of this run (None: the run has none, e.g. no groove was cut)."""

    @abstractmethod
    def overlay(self, runs: Sequence[tuple[str, Series]], title: str) -> list[Figure]:
        """The figures of several runs of this experiment's family, one line per (label, series)."""

    def report_sections(self, out_dir: Path, rig: Rig, out: RunOutput, summary: Mapping[str, Any]) -> list[str]:
        """Extra Markdown sections of report.md (files they cite are written into ``out_dir``)."""
        return []

    def compare_sections(self, runs: Sequence[tuple[str, CompareSource]]) -> list[str]:
        """Extra Markdown sections of compare.md."""
        return []

    def same_family(self, other: Experiment) -> bool:
        """Whether the two experiments' series overlay in one figure."""
        return type(self) is type(other)
