"""What a run of a rig produces: every node's logs and statistics, and how it failed."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from bridge.transports.busmap import Transport
from firmware_sim.base import ArrayF
from protocols.errors import HilbridgeError

#: One node's logs: signal name -> samples.
Logs = dict[str, ArrayF]


class RunError(HilbridgeError, RuntimeError):
    """A run failed; the message names the node and what it said."""


@dataclass
class RunOutput:
    """What a run leaves: each node's logs and runtime statistics."""

    transport: Transport
    logs: dict[str, Logs]
    stats: dict[str, dict[str, Any]]
    wall_time_s: float
    sim_time_s: float
    frames: dict[str, int] = field(default_factory=dict)
