"""Seeded fault injection on a link: a python-can bus wrapper that drops, duplicates and reorders.

    bus = FaultyBus(can.Bus(interface="virtual", channel="sensor"),
                    FaultSpec(drop=0.01, duplicate=0.01, reorder=0.01, seed=3), ids={0x200})

Every frame this bus *sends* (and whose ID is in ``ids``, default: every ID) meets one draw
``r`` of ``numpy.random.default_rng(seed)``, in send order, so a run is reproducible:

=================================  =====================================================
``r < drop``                       not sent (lost on the link)
``r < drop + duplicate``           sent twice, back to back
``r < drop + duplicate + reorder`` held back and sent right after the next frame (the
                                   two arrive swapped); the next frame meets no fault
otherwise                          sent
=================================  =====================================================

``error_frames`` is the probability that an error frame (``is_error_frame``, class
``CAN_ERR_PROT``) goes out before a frame, as a disturbed real bus would report it.

Receiving is passed through untouched; the receivers' sample counters see the faults.
What the wrapper did is in :attr:`FaultyBus.counts` (a :class:`FaultCounts`), and the first
:data:`LOG_LIMIT` faults in :attr:`FaultyBus.log` as ``(fault, arbitration_id, data)``.

Interface
---------
parameters
    :class:`FaultSpec`: ``drop``, ``duplicate``, ``reorder``, ``error_frames`` (probabilities
    per frame, each in [0, 1], summing to at most 1 for the first three) and ``seed``.
    ``ids``: the arbitration IDs exposed to faults (None: all).
outputs
    :attr:`FaultyBus.counts`, :attr:`FaultyBus.log`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import can
import numpy as np

from protocols.errors import HilbridgeError

#: Linux ``CAN_ERR_PROT``: protocol violation (the class of the injected error frames).
CAN_ERR_PROT = 0x008
#: Faults kept in :attr:`FaultyBus.log`.
LOG_LIMIT = 1000


class FaultSpecError(HilbridgeError, ValueError):
    """A fault specification that cannot be used; the message says which field and why."""


@dataclass(frozen=True)
class FaultSpec:
    """Probabilities per frame of each fault, and the seed of their draws."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    error_frames: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder", "error_frames"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise FaultSpecError(f"fault rate {name} must be a probability in [0, 1], got {v!r}")
        total = self.drop + self.duplicate + self.reorder
        if total > 1.0:
            raise FaultSpecError(
                f"drop + duplicate + reorder = {total:g} > 1: each frame meets at most one of them"
            )
        if not isinstance(self.seed, int) or self.seed < 0:
            raise FaultSpecError(f"fault seed must be an integer >= 0, got {self.seed!r}")

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``"drop=0.01,duplicate=0.01,reorder=0.01,error_frames=0,seed=3"`` (any subset)."""
        values: dict[str, Any] = {}
        for item in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or key not in {"drop", "duplicate", "dup", "reorder", "error_frames", "seed"}:
                raise FaultSpecError(
                    f"fault spec item {item!r}: expected KEY=VALUE with KEY one of drop, duplicate, "
                    "reorder, error_frames, seed (e.g. 'drop=0.01,seed=3')"
                )
            key = "duplicate" if key == "dup" else key
            try:
                values[key] = int(value) if key == "seed" else float(value)
            except ValueError:
                raise FaultSpecError(f"fault spec item {item!r}: {value!r} is not a number") from None
        return cls(**values)


@dataclass
class FaultCounts:
    """What a :class:`FaultyBus` did, in frames."""

    frames: int = 0  # frames given to send() that were exposed to faults
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0  # frames held back and sent after their successor
    error_frames: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class FaultyBus(can.BusABC):
    """A python-can bus whose sends suffer seeded faults (module docstring).

    Parameters
    ----------
    inner : the bus the frames really go to (closed by :meth:`shutdown`)
    spec : fault rates and seed
    ids : arbitration IDs exposed to faults; None = every frame
    """

    def __init__(self, inner: can.BusABC, spec: FaultSpec | None = None, ids: Iterable[int] | None = None,
                 **kwargs: Any) -> None:
        self.inner = inner
        self.spec = spec if spec is not None else FaultSpec()
        self._ids = None if ids is None else frozenset(ids)
        self._rng = np.random.default_rng(self.spec.seed)
        self._held: can.Message | None = None
        self.counts = FaultCounts()
        self.log: list[tuple[str, int, bytes]] = []
        self.channel_info = f"faulty({inner.channel_info})"
        self._drop = self.spec.drop
        self._dup = self.spec.drop + self.spec.duplicate
        self._reorder = self._dup + self.spec.reorder
        self._can_protocol = getattr(inner, "_can_protocol", can.CanProtocol.CAN_20)
        super().__init__(channel=getattr(inner, "channel", "faulty"), **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._ids is not None and msg.arbitration_id not in self._ids:
            self.inner.send(msg, timeout)
            return
        self.counts.frames += 1
        if self.spec.error_frames and self._rng.random() < self.spec.error_frames:
            self.counts.error_frames += 1
            self.inner.send(can.Message(arbitration_id=CAN_ERR_PROT, is_error_frame=True,
                                        data=bytes(8), is_extended_id=False), timeout)
        held = self._held
        if held is not None:  # the frame after a held one goes first and meets no fault
            self._held = None
            self.inner.send(msg, timeout)
            self.inner.send(held, timeout)
            return
        r = self._rng.random()
        if r < self._drop:
            self.counts.dropped += 1
            self._log("drop", msg)
        elif r < self._dup:
            self.counts.duplicated += 1
            self._log("duplicate", msg)
            self.inner.send(msg, timeout)
            self.inner.send(msg, timeout)
        elif r < self._reorder:
            self.counts.reordered += 1
            self._log("reorder", msg)
            self._held = msg
        else:
            self.inner.send(msg, timeout)

    def _log(self, fault: str, msg: can.Message) -> None:
        if len(self.log) < LOG_LIMIT:
            self.log.append((fault, msg.arbitration_id, bytes(msg.data)))

    def flush_held(self) -> None:
        """Send a frame still held back for reordering (done by :meth:`shutdown`)."""
        held, self._held = self._held, None
        if held is not None:
            self.inner.send(held)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        # the link is going away anyway: a held frame that cannot go counts as reordered, then lost
        with contextlib.suppress(can.CanError):
            self.flush_held()
        super().shutdown()
        self.inner.shutdown()
