"""hilbridge: the Hood (2003) PMAC + dSPACE milling rig (and a CNC feed drive), emulated as CAN devices.

The Python API (docs/python-api.md)::

    from bridge import run_experiment, load_recording

    run = run_experiment("linear-groove", compensation="deflection", transport="virtual",
                         duration_s=2.0, seed=1, settings={"daq.sample_hz": 752})
    run.summary["max_abs_error_um"], run.logs["pmac"]["loop_t_s"]

The names below are imported on first use: python-can imports this package for its plugins
(``interface="hilbridge"``, the ``.mcap`` reader and writer), which need none of the experiments.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from bridge.provenance import __version__

#: Public name -> the module that defines it.
_API: dict[str, str] = {
    "run_experiment": "bridge.experiments.run",
    "ExperimentRun": "bridge.experiments.run",
    "load_recording": "bridge.experiments.registry",
    "EXPERIMENTS": "bridge.experiments.registry",
    "Compensation": "bridge.experiments.contract",
    "Tuning": "bridge.experiments.contract",
    "Transport": "bridge.transports.busmap",
    "Recording": "bridge.recording.reader",
}

__all__ = ["EXPERIMENTS", "Compensation", "ExperimentRun", "Recording", "Transport", "Tuning", "__version__",
           "load_recording", "run_experiment"]

if TYPE_CHECKING:
    from bridge.experiments.contract import Compensation, Tuning
    from bridge.experiments.registry import EXPERIMENTS, load_recording
    from bridge.experiments.run import ExperimentRun, run_experiment
    from bridge.recording.reader import Recording
    from bridge.transports.busmap import Transport


def __getattr__(name: str) -> Any:
    """The API's names, imported when first used (PEP 562)."""
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'bridge' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
