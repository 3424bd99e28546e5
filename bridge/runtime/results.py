"""What a run of a rig produces: every node's logs and statistics, how it failed, and its summary as JSON."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.transports.busmap import Transport
from firmware_sim.base import ArrayF
from protocols.errors import HilbridgeError

#: One node's logs: signal name -> samples (a dict in memory, or read from disk as used:
#: bridge.runtime.logstore.StoredLogs).
Logs = Mapping[str, ArrayF]

#: Exit code of ``hilbridge run`` and ``hilbridge node`` when the run went to its end but ended
#: in a fault (heartbeat lost, following error, failsafe trip): outputs and the summary are
#: written, the fault is printed on stderr. (1: the run failed; 2: bad input.)
EXIT_FAULT = 3


class RunError(HilbridgeError, RuntimeError):
    """A run failed; the message names the node and what it said."""


@dataclass
class RunOutput:
    """What a run leaves: each node's logs and runtime statistics.

    ``logs`` and ``traffic`` are read from disk as they are used (a run of hours costs the
    memory of one of seconds); the run's temporary directory goes when the last of them does.
    """

    transport: Transport
    logs: dict[str, Logs]
    stats: dict[str, dict[str, Any]]
    wall_time_s: float
    sim_time_s: float
    #: Frames each node put on the run's bus (a co-located member: those that left its process).
    frames: dict[str, int] = field(default_factory=dict)
    #: About the run rather than a node (e.g. ``hub_os``: what the hub got of SCHED_FIFO in real time).
    info: dict[str, Any] = field(default_factory=dict)
    #: The frames each node sent, per bus and 10 ms window (bridge.runtime.traffic), read as used.
    traffic: dict[str, Logs] = field(default_factory=dict)

    def faults(self) -> list[str]:
        """Every fault the run ended in, in words (empty if none): see :func:`run_faults`."""
        return run_faults(self.stats)


def run_faults(stats: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The faults of a run from its nodes' statistics (``faults`` of each node's ``stats()``), as lines.

    Each node reports what it saw: its own device's FAULT, a peer whose heartbeat it lost,
    fatal fault frames it received. A fault frame received from a node of this run that
    reports its own fault is left out (the same fault, told by its origin).
    """
    own = {n for n, s in stats.items() for f in s.get("faults", ()) if f.get("source") == n}
    lines: list[str] = []
    for node, s in stats.items():
        for f in s.get("faults", ()):
            src = f.get("source", node)
            if src != node and src in own and f.get("kind") == "frame":
                continue
            line = f"{node}: {f.get('text', '?')}"
            if line not in lines:
                lines.append(line)
    return lines


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by None and numpy values made plain.

    JSON has no NaN: a summary holds ``null`` where a figure could not be computed.
    """
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, Mapping):
        return {str(k): finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    return obj


def json_text(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON of a summary or statistics: no NaN (null instead), numpy values as numbers."""
    return json.dumps(finite(obj), indent=indent, allow_nan=False, default=str)
