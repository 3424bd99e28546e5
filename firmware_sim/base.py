"""The device interface every emulated device implements, and its parameters.

A device is bound to the bus by the node runtime (``bridge.runtime.node``); it never sees a
frame. It reads its input pins through :class:`Inputs` and drives its output pins
through :class:`Outputs`:

* ``inputs.sample(wire, t_ns)`` is what the device's pin sees at the instants
  ``t_ns``: the producer's samples held (zero-order hold) and delayed by the link
  latency. Analog wires are in volts (already quantized by the producer's DAC: the
  device quantizes again with its own ADC if it has one), encoder wires in counts.
* ``outputs.emit(wire, values)`` appends consecutive samples of an output wire at the
  wire's own rate, first sample at t = 0.

A device reads its inputs at instants no earlier than :data:`INPUT_LOOKBACK_NS` before the
``t_end_ns`` of its previous ``advance``: the runtime drops older samples, so that its
memory does not grow with the run (a read of a dropped sample is an error, never a stale
value).

A device's logs (what the analysis reads after the run) go through its :class:`LogBook`
(``self.logbook``): one :class:`LogTable` per time axis, appended block by block while the
device runs and handed to a :class:`LogStore` in bounded chunks. The default store keeps
them in memory; the runtime gives every device a store on disk (``bridge.runtime.logstore``),
so the device's memory does not grow with the run either.

Time is integer nanoseconds. ``advance(t_end_ns, …)`` runs every own tick with
time < ``t_end_ns``; afterwards every output wire must hold all samples with time
< ``t_end_ns``. The runtime only calls it with a ``t_end_ns`` up to which all inputs
are known, so a device never waits and never reads the wall clock.
"""

from __future__ import annotations

import difflib
import enum
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from protocols.errors import HarnessError, HilbridgeError
from protocols.frames import Event
from protocols.wires import Harness, WireKind

#: A float64 array (the type of every sampled signal and log).
ArrayF = npt.NDArray[np.float64]

ParamValue = float | int | str | bool

#: How far before the ``t_end_ns`` of its previous ``advance`` a device may still read an input.
INPUT_LOOKBACK_NS = 1_000_000_000


@dataclass(frozen=True)
class Param:
    """One documented rig parameter: key, default, unit, valid range, meaning.

    ``choices`` (for strings/enums) replaces the numeric range. ``source`` says where
    the value comes from (a thesis table, a figure, or a modelling choice).
    """

    key: str
    default: ParamValue
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    doc: str = ""
    choices: tuple[str, ...] = ()
    source: str = ""

    def validate(self, value: ParamValue) -> ParamValue:
        """Coerce ``value`` to the default's type and check the range; raise naming the key.

        Any value, however large or malformed (``1e308`` for an integer, a 400-digit
        integer, ``inf``, a table), is refused with a :class:`ParamError` before a number
        reaches numpy.
        """
        d = self.default
        try:
            if isinstance(d, bool):
                if isinstance(value, str):
                    if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                        raise ValueError(value)
                    v: ParamValue = value.lower() in ("1", "true", "yes", "on")
                elif isinstance(value, bool | int | float):
                    v = bool(value)
                else:
                    raise TypeError(value)
            elif isinstance(d, int):
                v = _as_int(value)
            elif isinstance(d, float):
                if not isinstance(value, str | int | float):
                    raise TypeError(value)
                v = float(value)
            else:
                if not isinstance(value, str | int | float):
                    raise TypeError(value)
                v = str(value)
        except (TypeError, ValueError, OverflowError):
            raise ParamError(
                f"{self.key}: {_shown(value)} is not a valid {type(d).__name__}"
                + (f" (one of: {', '.join(self.choices)})" if self.choices else f" ({self.range_text()})")
            ) from None
        if self.choices and str(v) not in self.choices:
            raise ParamError(f"{self.key}: {_shown(v)} is not one of {', '.join(self.choices)}")
        if isinstance(v, int | float) and not isinstance(v, bool):
            if isinstance(v, float) and not math.isfinite(v):
                raise ParamError(f"{self.key}: {v!r} is not finite ({self.range_text()})")
            # Python compares ints and floats exactly, whatever their size
            if (self.minimum is not None and v < self.minimum) or (self.maximum is not None and v > self.maximum):
                unit = f" {self.unit}" if self.unit else ""
                raise ParamError(f"{self.key}: {_shown(v)}{unit} is out of range ({self.range_text()})")
        return v

    @property
    def type_name(self) -> str:
        """``bool``, ``int``, ``float`` or ``str``: the type a value is coerced to."""
        return type(self.default).__name__

    def range_text(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if isinstance(self.default, bool):
            return "true or false"
        if isinstance(self.default, str):
            return "text"

        def bound(v: float) -> str:
            return str(int(v)) if isinstance(self.default, int) and float(v).is_integer() else f"{v:g}"

        lo = "-inf" if self.minimum is None else bound(self.minimum)
        hi = "inf" if self.maximum is None else bound(self.maximum)
        return f"range {lo} .. {hi} {self.unit}".rstrip()


class ParamError(HilbridgeError, ValueError):
    """An unknown key or an out-of-range value."""


def _shown(value: object, limit: int = 40) -> str:
    """``repr(value)`` cut to ``limit`` characters (an int of 5,000 digits has no repr at all)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _as_int(value: object) -> int:
    """An integer parameter value: an int, an integral finite float, or text of either.

    Raises ValueError/TypeError/OverflowError for anything else (``1.5``, ``inf``, ``1e999``).
    """
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise TypeError(value)
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        text = value.strip()
        try:
            return int(text)  # exact for long digit strings (up to Python's 4300-digit limit)
        except ValueError:
            value = float(text)
    if not value.is_integer():  # also false for inf and nan
        raise ValueError(value)
    return int(value)


class Params(Mapping[str, ParamValue]):
    """Validated parameter values over a set of :class:`Param` declarations."""

    def __init__(self, decls: tuple[Param, ...], values: Mapping[str, ParamValue] | None = None) -> None:
        self.decls = {p.key: p for p in decls}
        self._values: dict[str, ParamValue] = {k: p.default for k, p in self.decls.items()}
        for k, v in (values or {}).items():
            self.set(k, v)

    def set(self, key: str, value: ParamValue) -> None:
        if key not in self.decls:
            near = difflib.get_close_matches(key, list(self.decls), n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(repr(k) for k in near)}?" if near else ""
            raise ParamError(f"unknown parameter {key!r}{hint} (see `hilbridge params`)")
        self._values[key] = self.decls[key].validate(value)

    def __getitem__(self, key: str) -> ParamValue:
        return self._values[key]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def f(self, key: str) -> float:
        return float(self._values[key])

    def i(self, key: str) -> int:
        return int(self._values[key])

    def s(self, key: str) -> str:
        return str(self._values[key])

    def b(self, key: str) -> bool:
        return bool(self._values[key])

    def as_dict(self) -> dict[str, ParamValue]:
        return dict(self._values)


class Inputs(ABC):
    """A device's view of its input pins (implemented by the runtime)."""

    @abstractmethod
    def sample(self, wire: str, t_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Values of ``wire`` at instants ``t_ns`` (int ns), shape (len(t_ns), channels)."""

    def at(self, wire: str, t_ns: int) -> npt.NDArray[np.float64]:
        """Values of ``wire`` at one instant, shape (channels,)."""
        return self.sample(wire, np.array([t_ns], dtype=np.int64))[0]


class Outputs(ABC):
    """A device's output pins and its event frames (implemented by the runtime)."""

    @abstractmethod
    def emit(self, wire: str, values: npt.ArrayLike) -> None:
        """Append consecutive samples, shape (n, channels), of output ``wire``."""

    @abstractmethod
    def send(self, frame: str, event: Event) -> None:
        """Send an event frame (control, conditions, fault) by its harness name."""

    def note(self, t_ns: int, text: str) -> None:  # noqa: B027 - optional hook
        """Record a node event (mode change, fault, watchdog) for the run's log."""



class PinDirection(enum.Enum):
    IN = "in"
    OUT = "out"


@dataclass(frozen=True)
class Pin:
    """One stream pin of a device, declared next to its ``PARAMS`` (like a HAL component's pins).

    ``wire`` is the harness wire on that pin; ``kind`` and ``channels`` are what the device's code
    assumes (e.g. three analog channels F_x, F_y, F_z). :func:`check_pins` holds them against the
    harness once, when the device is built.
    """

    wire: str
    direction: PinDirection
    kind: WireKind
    channels: int
    doc: str = ""


def pin_in(wire: str, kind: WireKind, channels: int, doc: str = "") -> Pin:
    return Pin(wire, PinDirection.IN, kind, channels, doc)


def pin_out(wire: str, kind: WireKind, channels: int, doc: str = "") -> Pin:
    return Pin(wire, PinDirection.OUT, kind, channels, doc)


def check_pins(node: str, pins: tuple[Pin, ...], harness: Harness) -> None:
    """Raise HarnessError unless the harness routes exactly ``pins`` to ``node``.

    Every declared pin must be a wire of the harness with the declared kind and channel count,
    produced by ``node`` (OUT) or consumed by it (IN); and every stream wire the harness routes
    to or from ``node`` must be declared.
    """
    declared = {p.wire for p in pins}
    for p in pins:
        w = harness.wire(p.wire)
        if p.direction is PinDirection.OUT and w.producer != node:
            raise HarnessError(f"{node}: output pin {p.wire!r} is produced by {w.producer!r} in this harness")
        if p.direction is PinDirection.IN and node not in w.consumers:
            raise HarnessError(f"{node}: input pin {p.wire!r} is not routed to {node} (consumers: "
                               f"{', '.join(w.consumers)})")
        if w.kind is not p.kind or len(w.channels) != p.channels:
            raise HarnessError(f"{node}: wire {p.wire!r} must be {p.kind.value} with {p.channels} channel(s), "
                               f"got {w.kind.value} with {len(w.channels)}")
    routed = {w.name for w in (*harness.inputs_of(node), *harness.outputs_of(node))}
    if routed - declared:
        raise HarnessError(f"{node}: the harness routes {', '.join(sorted(routed - declared))} to this device, "
                           "which has no pin for it")


class DeviceState(enum.Enum):
    READY = "ready"
    RUNNING = "running"
    DONE = "done"
    FAULT = "fault"


class Device(ABC):
    """Base class of the emulated devices.

    Subclasses declare ``name`` (their node name in the harness), ``PARAMS`` and ``PINS``, keep
    all state in attributes set by :meth:`reset`, and implement :meth:`advance`.
    """

    name: ClassVar[str]
    PARAMS: ClassVar[tuple[Param, ...]] = ()
    #: the device's stream pins (checked against the harness once, in ``__init__``)
    PINS: ClassVar[tuple[Pin, ...]] = ()
    #: Why the device latched FAULT, in words ("" while it has not): set where a device faults,
    #: reported by the runtime when the run ends (``hilbridge run`` then exits non-zero).
    fault_text: str = ""

    def __init__(self, params: Params, harness: Harness) -> None:
        check_pins(self.name, self.PINS, harness)
        self.params = params
        self.harness = harness
        self.state = DeviceState.READY
        #: the device's logs (tables declared in :meth:`reset`; the runtime attaches a store)
        self.logbook = LogBook()
        self.reset()

    @abstractmethod
    def reset(self) -> None:
        """Return every state variable to its power-on value."""

    @abstractmethod
    def advance(self, t_end_ns: int, inputs: Inputs, outputs: Outputs) -> None:
        """Run every own tick with time < ``t_end_ns``."""

    def on_event(self, t_ns: int, event: Event, outputs: Outputs) -> None:  # noqa: B027
        """An event frame from another node takes effect at ``t_ns`` (before ticks at >= t_ns)."""

    @property
    def finished(self) -> bool:
        """True once the device has nothing more to do (the PMAC's program ended, a stop took effect)."""
        return self.state in (DeviceState.DONE, DeviceState.FAULT)

    def logs(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Logged arrays for analysis (name -> array); each includes its own time axis ``*_t_s``.

        Devices with logs return ``self.logbook.result(static)``: every table's columns
        (from the store: in memory, or read from disk on access) and the ``static`` arrays.
        """
        return {}


# --- logs -------------------------------------------------------------------------------------

#: A table's pending blocks are handed to the store once they hold about this many bytes …
LOG_CHUNK_BYTES = 1 << 20
#: … or this many blocks (each pending block also costs ~100 B of Python objects per field).
LOG_CHUNK_BLOCKS = 2048
#: A real-time loop's chunks (:meth:`LogBook.defer_flushes`): a chunk is concatenated and
#: written in the slack after a cycle, and one of 1 MiB takes 20-40 ms, 20-40 cycles of the
#: machine; one of 16 KiB takes a few hundred µs.
LOG_CHUNK_BYTES_REALTIME = 1 << 14
#: A deferred table flushes at once when it holds this many chunks' rows or blocks (the
#: bound when the loop never has slack).
LOG_DEFERRED_CHUNKS_MAX = 8
#: With a time budget (:meth:`LogBook.flush_due`), a due table is written only where its chunk is
#: expected to fit: the decaying maximum of its own chunk writes, which lose this share (1/16)
#: per write …
LOG_FLUSH_COST_DECAY = 16
#: … and a table passed over this many times is written in the next slack anyway (so it never
#: reaches the bound above, where its chunks would be written at once inside a device step).
LOG_FLUSH_PASSES_MAX = 32
#: What one pending row of a table of Python floats costs, per field (a float object and
#: its tuple slot); tables of arrays count 8 bytes per element.
_ROW_FIELD_BYTES = 40

Columns = dict[str, npt.NDArray[Any]]
#: One field of a :class:`LogTable`: None for one scalar per appended block, else the
#: trailing shape of a per-row array (``()`` for one value per row, ``(3,)`` for three).
FieldShape = tuple[int, ...] | None


class LogStore(ABC):
    """Where a device's log tables go, chunk by chunk, and where its logs are read back from.

    Each chunk holds every column of one table for consecutive rows; the logs of the device
    are the chunks of each table concatenated in order (column names are unique across
    the device's tables), plus static arrays given at the end.
    """

    @abstractmethod
    def append(self, table: str, columns: Mapping[str, npt.NDArray[Any]]) -> None:
        """Append a chunk (every column the same number of rows) to ``table``."""

    @abstractmethod
    def clear(self, table: str) -> None:
        """Forget every chunk of ``table`` (the device was reset)."""

    @abstractmethod
    def result(self, static: Mapping[str, npt.NDArray[Any]]) -> Mapping[str, npt.NDArray[Any]]:
        """The device's logs so far: every table's columns, then ``static`` (name -> array)."""


class MemoryLogStore(LogStore):
    """Chunks kept in memory (a device used on its own, as in the unit tests)."""

    def __init__(self) -> None:
        self.chunks: dict[str, list[Mapping[str, npt.NDArray[Any]]]] = {}

    def append(self, table: str, columns: Mapping[str, npt.NDArray[Any]]) -> None:
        self.chunks.setdefault(table, []).append(columns)

    def clear(self, table: str) -> None:
        self.chunks.pop(table, None)

    def result(self, static: Mapping[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        out: dict[str, npt.NDArray[Any]] = {}
        for chunks in self.chunks.values():
            for key in chunks[0]:
                out[key] = np.concatenate([c[key] for c in chunks])
        out.update(static)
        return out


class DiscardLogStore(LogStore):
    """Chunks dropped at once: a node whose logs nobody keeps (``hilbridge node`` without ``--out``)."""

    def append(self, table: str, columns: Mapping[str, npt.NDArray[Any]]) -> None:
        pass

    def clear(self, table: str) -> None:
        pass

    def result(self, static: Mapping[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
        return {}


class LogTable:
    """One time axis of a device's log: blocks appended as the device runs, kept in chunks.

    ``fields`` name what each :meth:`append` gives, in order, with their :data:`FieldShape`:
    a per-row array (rows along axis 0; the first per-row field sets the block's row
    count, and it must not be None) or one scalar per block; a per-row field may be None
    in every block (it is then an empty array). A table of scalars only is a table of
    rows (one row per :meth:`append`).

    Once the pending blocks hold about :data:`LOG_CHUNK_BYTES` (or :data:`LOG_CHUNK_BLOCKS`
    blocks), they are concatenated field by field (scalars into one array per field) and
    ``derive`` turns those raw columns into the logged columns, which go to the store.
    ``derive`` must work chunk by chunk: row i of its output may depend only on row i of
    its input and on the device's state at that moment (then chunking cannot change a
    logged value), and it must accept zero rows (the table's empty columns).
    """

    def __init__(self, book: LogBook, name: str, fields: Mapping[str, FieldShape],
                 derive: Callable[[Columns], Columns] | None = None) -> None:
        self.book = book
        self.name = name
        self.fields = dict(fields)
        self.derive = derive if derive is not None else dict
        self._pending: list[tuple[Any, ...]] = []
        self._rows = 0
        self.rows_stored = 0
        self.chunks_stored = 0
        per_row = [i for i, shape in enumerate(self.fields.values()) if shape is not None]
        self._row_field = per_row[0] if per_row else None
        if self._row_field is None:
            row_bytes = _ROW_FIELD_BYTES * len(self.fields)
        else:
            row_bytes = sum(8 * math.prod(shape) for shape in self.fields.values() if shape is not None)
        self.row_bytes = row_bytes
        self.chunk_rows = max(1, book.chunk_bytes // max(1, row_bytes))
        self.chunk_blocks = LOG_CHUNK_BLOCKS
        self.due = False
        #: expected duration of one chunk write (ns; decaying maximum of the timed ones) and the
        #: times the table was passed over for want of slack (:meth:`LogBook.flush_due`)
        self.flush_cost_ns = 0
        self.passed_over = 0

    def append(self, *block: Any) -> None:
        """Append one block: one value per field, in the order of ``fields``."""
        self._pending.append(block)
        self._rows += 1 if self._row_field is None else len(block[self._row_field])
        if self._rows >= self.chunk_rows or len(self._pending) >= self.chunk_blocks:
            book = self.book
            if not book.deferred or (self._rows >= LOG_DEFERRED_CHUNKS_MAX * self.chunk_rows
                                     or len(self._pending) >= LOG_DEFERRED_CHUNKS_MAX * self.chunk_blocks):
                self.flush()
            elif not self.due:
                self.due = True
                book.due.append(self)

    def flush(self) -> None:
        """Hand the pending blocks to the store now (at the end of the run, or before a reset)."""
        if self.due:
            self.due = False
            self.book.due.remove(self)
        if not self._pending:
            return
        cols = self.derive(self._raw(self._pending))
        self._pending = []
        self._rows = 0
        self.book.store.append(self.name, cols)
        self.rows_stored += len(next(iter(cols.values()))) if cols else 0
        self.chunks_stored += 1

    def empty_columns(self) -> Columns:
        """The table's columns with zero rows (what ``derive`` makes of no blocks)."""
        return self.derive(self._raw([]))

    def _raw(self, blocks: list[tuple[Any, ...]]) -> Columns:
        if self._row_field is None:
            rows = np.array(blocks, dtype=np.float64).reshape(-1, len(self.fields))
            return {name: rows[:, i] for i, name in enumerate(self.fields)}
        out: Columns = {}
        for i, (name, shape) in enumerate(self.fields.items()):
            if shape is None:
                out[name] = np.array([b[i] for b in blocks])
            else:
                parts = [b[i] for b in blocks if b[i] is not None]
                out[name] = (parts[0] if len(parts) == 1 else np.concatenate(parts)) if parts else np.zeros((0, *shape))
        return out


class LogBook:
    """A device's log tables and the store they go to (module docstring).

    By default a table hands a chunk to the store as soon as it is full, inside the
    device's :meth:`Device.advance`. A real-time loop calls :meth:`defer_flushes` before
    the run: chunks are then small and a full table waits in :attr:`due` until the loop
    calls :meth:`flush_due` in the slack after a cycle. Chunk boundaries do not change a
    logged value (:class:`LogTable`).
    """

    def __init__(self) -> None:
        self.store: LogStore = MemoryLogStore()
        self.tables: dict[str, LogTable] = {}
        self.chunk_bytes = LOG_CHUNK_BYTES
        self.deferred = False
        #: full tables waiting for :meth:`flush_due`, oldest first
        self.due: list[LogTable] = []

    def defer_flushes(self, chunk_bytes: int = LOG_CHUNK_BYTES_REALTIME) -> None:
        """From now on, chunks of about ``chunk_bytes`` and written only by :meth:`flush_due`
        (or at once past :data:`LOG_DEFERRED_CHUNKS_MAX` chunks)."""
        self.deferred = True
        self.chunk_bytes = chunk_bytes
        for t in self.tables.values():
            t.chunk_rows = max(1, chunk_bytes // max(1, t.row_bytes))
            if t.chunks_stored == 0 and not t._pending:
                # the store makes each column now (a file per column on disk: ~0.1-0.3 ms each,
                # 4-10 ms for a table in its first flush), not in the loop's first chunk
                self.store.append(t.name, t.empty_columns())

    def flush_due(self, budget_ns: int | None = None) -> bool:
        """Write the oldest full table's chunk; False when none was due.

        With ``budget_ns`` (the time left before the loop's next cycle), the oldest due table
        whose chunk is expected to take at most that long (``flush_cost_ns``, timed here), or
        that was passed over :data:`LOG_FLUSH_PASSES_MAX` times; False when there is none.
        """
        if not self.due:
            return False
        if budget_ns is None:
            self.due[0].flush()
            return True
        for t in self.due:
            if t.flush_cost_ns <= budget_ns or t.passed_over >= LOG_FLUSH_PASSES_MAX:
                t0 = time.perf_counter_ns()
                t.flush()
                took = time.perf_counter_ns() - t0
                t.flush_cost_ns = max(took, t.flush_cost_ns - t.flush_cost_ns // LOG_FLUSH_COST_DECAY)
                t.passed_over = 0
                return True
            t.passed_over += 1
        return False

    def table(self, name: str, fields: Mapping[str, FieldShape],
              derive: Callable[[Columns], Columns] | None = None) -> LogTable:
        """Declare table ``name`` (in :meth:`Device.reset`; a table declared again starts empty)."""
        if name in self.tables:
            old = self.tables[name]
            if old.due:
                old.due = False
                self.due.remove(old)
            self.store.clear(name)
        t = LogTable(self, name, fields, derive)
        self.tables[name] = t
        return t

    def attach(self, store: LogStore) -> None:
        """Send every chunk from now on to ``store`` (the runtime's, before the run); chunks
        already kept in memory move there."""
        old, self.store = self.store, store
        if isinstance(old, MemoryLogStore):
            for name, chunks in old.chunks.items():
                for chunk in chunks:
                    store.append(name, chunk)

    def result(self, static: Mapping[str, npt.NDArray[Any]] | None = None) -> Mapping[str, npt.NDArray[Any]]:
        """Flush every table and return the logs: every table's columns, then ``static``."""
        for t in self.tables.values():
            t.flush()
            if t.chunks_stored == 0:  # never logged a row: its columns exist, empty
                self.store.append(t.name, t.empty_columns())
                t.chunks_stored = 1
        return self.store.result(dict(static or {}))
