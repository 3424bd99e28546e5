"""The experiments ``hilbridge`` knows, and building the rig of one with the user's settings.

Each family module defines its experiments (:class:`bridge.experiments.contract.Experiment`);
this module only lists them. A rig is built from, in increasing precedence: the parameters'
defaults, the experiment's presets, the config file (``--config``), the explicit settings
(``--set``, the options ``--compensation``/``--tuning``/``--tool``, ``--duration``) and the seed.
An option and a ``--set`` of the same parameter that disagree are refused, naming both; so is an
option the experiment does not take, and an unknown key (with the nearest known ones).
"""

from __future__ import annotations

import difflib
import enum
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.experiments import feed_drive, large_groove, thesis_grooves
from bridge.experiments.contract import Compensation, Experiment, Options, Tuning, option_text
from bridge.recording.reader import Recording
from bridge.recording.reader import load_recording as read_recording
from bridge.rig.config import Rig, make_rig, read_config
from firmware_sim.base import ParamError, ParamValue

__all__ = ["EXPERIMENTS", "Compensation", "Experiment", "RigSettings", "Tuning", "build_rig", "changed_keys",
           "experiment", "experiment_rig", "load_recording"]

EXPERIMENTS: dict[str, Experiment] = {
    e.name: e for e in (*thesis_grooves.EXPERIMENTS, *large_groove.EXPERIMENTS, *feed_drive.EXPERIMENTS)
}

#: Settings with their own flag, which ``--set`` may not give a different value.
FLAG_KEYS: Mapping[str, str] = {"run.seed": "--seed", "pmac.stop_after_s": "--duration"}


def experiment(name: str) -> Experiment:
    """The experiment called ``name``; ParamError naming the nearest ones otherwise."""
    if name in EXPERIMENTS:
        return EXPERIMENTS[name]
    near = difflib.get_close_matches(name, list(EXPERIMENTS), n=2, cutoff=0.5)
    hint = f"; did you mean {' or '.join(near)}?" if near else ""
    raise ParamError(f"unknown experiment {name!r}{hint} (known: {', '.join(EXPERIMENTS)})")


def _experiments_taking(option: str) -> list[str]:
    return [n for n, e in EXPERIMENTS.items() if option in e.options]


@dataclass(frozen=True)
class RigSettings:
    """Everything a user gave to make one run's rig (what a report calls its settings)."""

    experiment: str
    options: Options = field(default_factory=Options)
    sets: Mapping[str, ParamValue] = field(default_factory=dict)
    config: Path | None = None
    seed: int | None = None
    duration_s: float | None = None


def build_rig(settings: RigSettings) -> tuple[Rig, dict[str, Any]]:
    """The validated rig of ``settings`` and a record of where each setting came from:
    ``{"options": …, "option_values": …, "presets": …, "config": {"file", "values"} | None, "set": …,
    "seed": …, "seed_from": …, "duration_s": …}`` (the ``settings`` entry of a summary): the options
    given, the parameters they set, the experiment's presets, the config file's values, the
    ``--set`` values (each as the rig holds it), the effective seed and where it came from
    (``--seed``, ``--set``, ``--config`` or ``default``), and ``--duration``. A preset overridden by the
    config file or ``--set`` appears in both; the later one is what ran."""
    exp = experiment(settings.experiment)
    given = settings.options.given()
    for opt in given:
        if opt not in exp.options:
            takers = _experiments_taking(opt)
            alt = f"; {exp.name} takes {', '.join(Options.FLAGS[o] for o in exp.options)}" if exp.options else ""
            raise ParamError(f"{Options.FLAGS[opt]} applies to {', '.join(takers)}, not {exp.name}{alt}")
    probe = make_rig(exp.spec)  # the declarations, to compare the user's values as the rig would hold them
    for key in settings.sets:
        if key not in probe.params.decls:
            elsewhere = [n for n, e in EXPERIMENTS.items() if key in {p.key for p in e.spec.declarations()}]
            if elsewhere:
                raise ParamError(f"{key} is not a parameter of {exp.name}'s rig: it belongs to "
                                 f"{', '.join(elsewhere)} (see `hilbridge params --all`)")
            probe.params.set(key, settings.sets[key])  # raises: unknown key, with the nearest ones
    conflicts = [(Options.FLAGS[opt], value, exp.options[opt]) for opt, value in given.items()]
    if settings.seed is not None:
        conflicts.append(("--seed", str(settings.seed), "run.seed"))
    if settings.duration_s is not None:
        conflicts.append(("--duration", str(settings.duration_s), "pmac.stop_after_s"))
    for flag, value, key in conflicts:
        if key in settings.sets and not _same(probe, key, settings.sets[key], value):
            raise ParamError(f"{flag} {value} and --set {key}={settings.sets[key]} disagree: give one of them")
    from_config = read_config(settings.config) if settings.config is not None else {}
    # the presets leave alone what the user set anywhere (e.g. a large groove's tool in the config)
    preset = exp.presets(settings.options, {**from_config, **settings.sets})
    explicit: dict[str, ParamValue] = {**preset.explicit, **settings.sets}
    if settings.duration_s is not None:
        if not settings.duration_s > 0:
            raise ParamError(f"--duration must be > 0 s, got {settings.duration_s}")
        explicit["pmac.stop_after_s"] = settings.duration_s
    rig = make_rig(exp.spec, presets=preset.presets, config=settings.config, values=explicit,
                   seed=settings.seed, experiment=exp.name)
    check_stop_time(rig, "--duration" if settings.duration_s is not None else "pmac.stop_after_s")
    p = rig.params
    config = None
    if settings.config is not None:
        config = {"file": str(settings.config), "values": {k: p[k] for k in from_config if k in p}}
    record: dict[str, Any] = {
        "options": dict(given),
        "option_values": {k: p[k] for k in preset.explicit if k not in settings.sets},
        "presets": {k: probe.params.decls[k].validate(v) for k, v in preset.presets.items()},
        "config": config,
        "set": {k: p[k] for k in settings.sets},
        "seed": int(p["run.seed"]),
        "seed_from": ("--seed" if settings.seed is not None else "--set" if "run.seed" in settings.sets
                      else "--config" if config is not None and "run.seed" in config["values"] else "default"),
        "duration_s": settings.duration_s,
    }
    return rig, record


def check_stop_time(rig: Rig, setting: str) -> None:
    """Refuse a stop time shorter than one servo period (it would end before the first tick).

    The servo period is the controller's output wire period (the 752 Hz servo wire of the
    thesis rig, the torque command of the feed-drive rig). ``pmac.stop_after_s`` = 0 means
    no stop; anything in (0, T) used to round to 0 ns and silently ran the whole program.
    """
    stop_s = rig.params.f("pmac.stop_after_s")
    periods = [w.period_ns for w in rig.harness.outputs_of("pmac")]
    if not periods or stop_s == 0:
        return
    period_s = min(periods) / 1e9
    if stop_s < period_s:
        raise ParamError(f"{setting} {stop_s:g} s is shorter than one servo period ({period_s * 1e3:.4g} ms): "
                         f"give at least {period_s:.6f} s (or leave it out for the whole program)")


def changed_keys(rig: Rig) -> list[str]:
    """The fewest parameters a config file needs to rebuild ``rig`` with its experiment
    (:meth:`bridge.rig.config.Rig.config_toml` of them reads back to the same rig): those that
    differ from their defaults, plus those the experiment's presets would otherwise set differently."""
    values = rig.params.as_dict()
    keys = {k for k, v in values.items() if v != rig.params.decls[k].default}
    with tempfile.TemporaryDirectory(prefix="hilbridge-config-") as tmp:
        path = Path(tmp) / "rig.toml"
        for _ in values:  # each round pins at least one more key: at most one per parameter
            path.write_text(rig.config_toml(keys=keys))
            back = build_rig(RigSettings(rig.experiment, config=path))[0].params.as_dict()
            differ = {k for k, v in values.items() if back[k] != v} - keys
            if not differ:
                break
            keys |= differ
    return sorted(keys)


def _same(probe: Rig, key: str, a: ParamValue, b: ParamValue) -> bool:
    decl = probe.params.decls[key]
    return decl.validate(a) == decl.validate(b)


def experiment_rig(
    name: str,
    *,
    compensation: str | enum.Enum | None = None,
    tuning: str | enum.Enum | None = None,
    tool: str | None = None,
    config: Path | str | None = None,
    values: Mapping[str, ParamValue] | None = None,
    seed: int | None = None,
    duration_s: float | None = None,
) -> Rig:
    """The validated rig of experiment ``name`` with the user's settings applied (:func:`build_rig`)."""
    options = Options(option_text(compensation), option_text(tuning), tool)
    settings = RigSettings(name, options, dict(values or {}), Path(config) if config is not None else None, seed,
                           duration_s)
    return build_rig(settings)[0]


def load_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a run recording of any experiment back: rig, node logs (bit-identical), statistics, summary.

    See :func:`bridge.recording.reader.load_recording` for what a damaged file gives.
    """
    return read_recording(path, {name: exp.spec for name, exp in EXPERIMENTS.items()})
