"""Device logs on disk: one ``.npy`` file per column, appended chunk by chunk, read back by range.

A node's device hands its log tables to a :class:`DiskLogStore` in bounded chunks while it
runs (:class:`firmware_sim.base.LogBook`), so the node's memory does not grow with the run.
The directory it writes is the node's logs:

=====================  ================================================================
``<column>.npy``       one file per logged column (every table's, and the static arrays),
                       a plain ``.npy`` (``np.load(path, mmap_mode="r")`` opens it); a
                       table's column grows by one chunk at a time and its header gets
                       the row count when the logs are taken (a column of a node that
                       died keeps every complete row: :class:`StoredColumn` counts them
                       from the file's size)
``logs.json``          written when the device's logs are taken (:meth:`DiskLogStore.result`):
                       format, each table's columns and chunk sizes, the static arrays
=====================  ================================================================

:class:`StoredLogs` reads such a directory back as a mapping of name -> array (each access
reads the whole column) and, for what must not load a whole run at once, as
:class:`StoredColumn` objects read by row range or in blocks of bounded size. The analysis
goes through :func:`column`, which gives the same interface for a plain array
(:class:`ArrayColumn`), so it works alike on logs in memory, on disk and in a recording.

Reads use ``read(2)`` into fresh arrays, not memory maps: pages of a mapped file count in
the process's resident set until the kernel needs them back, read pages stay in the page
cache outside it.
"""

from __future__ import annotations

import json
import math
import os
import struct
from abc import abstractmethod
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO, Protocol

import numpy as np
import numpy.typing as npt

from bridge.runtime.traffic import TrafficLog
from firmware_sim.base import Device, DiscardLogStore, LogStore
from protocols.errors import HilbridgeError

LOGS_FORMAT = "hilbridge.logs.v1"
MANIFEST = "logs.json"
#: Every column file has a header of exactly this size (npy format 1.0, padded with spaces),
#: so that it can be rewritten in place as the column grows.
HEADER_BYTES = 128
#: Rows per block when a column is read in blocks: about this many bytes per block. The
#: analysis of a run holds a few such blocks at once (two or three columns and their
#: temporaries): its working memory, fixed whatever the run's length; small enough that a
#: run whose columns all fit in one block (seconds) and one of hours differ by a few MiB.
BLOCK_BYTES = 1 << 18


class LogStoreError(HilbridgeError, ValueError):
    """A log directory that cannot be read or written (names the directory and the problem)."""


def _npy_header(dtype: np.dtype[Any], shape: tuple[int, ...]) -> bytes:
    """The npy 1.0 header of a C-order array, padded to :data:`HEADER_BYTES`."""
    text = repr({"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape})
    body = text.encode("latin1")
    pad = HEADER_BYTES - 10 - len(body) - 1
    if pad < 0:
        raise LogStoreError(f"array header too long for a log column: {text}")
    body += b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(body)) + body


class _ColumnWriter:
    """One column file: rows appended at the end; the header's row count written by :meth:`close`.

    The file stays open (unbuffered) until :meth:`close`, and a chunk is one ``write``: opening
    the file and rewriting the header for every chunk cost more than writing the chunk (a
    real-time loop writes a chunk in the slack between two cycles). Every write reaches the
    file at once, so a reader sees every chunk appended so far.
    """

    def __init__(self, path: Path, first: npt.NDArray[Any]) -> None:
        self.path = path
        self.dtype = first.dtype
        self.tail = tuple(first.shape[1:])
        self.rows = 0
        self._file: BinaryIO | None = path.open("w+b", buffering=0)
        self._file.write(_npy_header(self.dtype, (0, *self.tail)))

    def append(self, a: npt.NDArray[Any]) -> None:
        if a.dtype != self.dtype or tuple(a.shape[1:]) != self.tail:
            raise LogStoreError(f"{self.path}: a chunk of dtype {a.dtype} and rows {a.shape[1:]} does not extend "
                                f"a column of dtype {self.dtype} and rows {self.tail}")
        if not len(a):
            return
        f = self._file
        if f is None:  # appended to after the logs were taken: reopened, and closed by the next result
            f = self._file = self.path.open("r+b", buffering=0)
            f.seek(0, os.SEEK_END)
        f.write(np.ascontiguousarray(a).data)
        self.rows += len(a)

    def close(self) -> None:
        """Write the row count into the header and close the file."""
        if self._file is not None:
            self._file.seek(0)
            self._file.write(_npy_header(self.dtype, (self.rows, *self.tail)))
            self._file.close()
            self._file = None


class DiskLogStore(LogStore):
    """A device's logs written to ``directory`` (module docstring), a chunk at a time.

    ``owner`` is kept alive with the store and every :class:`StoredLogs` read from it
    (e.g. the :class:`tempfile.TemporaryDirectory` the directory lives in: it is removed
    when the last of them goes).
    """

    def __init__(self, directory: str | os.PathLike[str], owner: object | None = None) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.owner = owner
        self._tables: dict[str, dict[str, _ColumnWriter]] = {}
        self._chunk_rows: dict[str, list[int]] = {}

    def append(self, table: str, columns: Mapping[str, npt.NDArray[Any]]) -> None:
        writers = self._tables.get(table)
        if writers is None:
            writers = self._tables[table] = {}
            self._chunk_rows[table] = []
        rows = {len(a) for a in columns.values()}
        if len(rows) > 1:
            raise LogStoreError(f"{self.directory}: a chunk of table {table!r} has columns of different lengths {rows}")
        for key, arr in columns.items():
            a = np.asarray(arr)
            w = writers.get(key)
            if w is None:
                if any(key in t for t in self._tables.values() if t is not writers):
                    raise LogStoreError(f"{self.directory}: column {key!r} of table {table!r} is already another "
                                        "table's")
                w = writers[key] = _ColumnWriter(self.directory / f"{key}.npy", a)
            w.append(a)
        if rows and rows != {0}:
            self._chunk_rows[table].append(rows.pop())

    def clear(self, table: str) -> None:
        for w in self._tables.pop(table, {}).values():
            w.close()
            w.path.unlink(missing_ok=True)
        self._chunk_rows.pop(table, None)

    def result(self, static: Mapping[str, npt.NDArray[Any]]) -> StoredLogs:
        for writers in self._tables.values():
            for w in writers.values():
                w.close()
        tabled = {k for t in self._tables.values() for k in t}
        for key, arr in static.items():
            if key in tabled:
                raise LogStoreError(f"{self.directory}: static array {key!r} has the name of a table column")
            np.save(self.directory / f"{key}.npy", np.asarray(arr), allow_pickle=False)
        manifest = {
            "format": LOGS_FORMAT,
            "tables": {name: {"columns": list(ws), "chunk_rows": self._chunk_rows[name]}
                       for name, ws in self._tables.items()},
            "static": list(static),
        }
        tmp = self.directory / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(self.directory / MANIFEST)
        return StoredLogs(self.directory, self.owner)


class StoredColumn:
    """One column of a log directory: its shape and dtype, read by row range or in blocks."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with path.open("rb") as f:
                version = np.lib.format.read_magic(f)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
                self._offset = f.tell()
                size = os.fstat(f.fileno()).st_size
        except (OSError, ValueError) as exc:
            raise LogStoreError(f"{path}: not a readable log column ({exc})") from exc
        if fortran:
            raise LogStoreError(f"{path}: a Fortran-order array is not a log column")
        self.shape: tuple[int, ...] = tuple(shape)
        self.dtype: np.dtype[Any] = np.dtype(dtype)
        self._row_items = math.prod(self.shape[1:])
        row_bytes = self._row_items * self.dtype.itemsize
        if self.shape and row_bytes and (size - self._offset) // row_bytes > self.shape[0]:
            # a column its writer never closed (the node died): every complete row counts
            self.shape = ((size - self._offset) // row_bytes, *self.shape[1:])

    def __len__(self) -> int:
        return self.shape[0] if self.shape else 1

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def read(self, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
        """Rows ``start`` to ``stop`` (clamped to the column, as slicing does) into a new array."""
        if not self.shape:
            return np.load(self.path, allow_pickle=False)
        n = self.shape[0]
        start, stop, _ = slice(start, stop).indices(n)
        count = max(0, stop - start)
        with self.path.open("rb") as f:
            f.seek(self._offset + start * self._row_items * self.dtype.itemsize)
            a = np.fromfile(f, dtype=self.dtype, count=count * self._row_items)
        if a.size != count * self._row_items:
            raise LogStoreError(f"{self.path}: {a.size // max(1, self._row_items)} rows where {count} were expected "
                                "(the file is cut off)")
        return a.reshape(count, *self.shape[1:])

    def blocks(self, rows: int | None = None) -> Iterator[tuple[int, npt.NDArray[Any]]]:
        """(first row, rows) of the column in consecutive blocks of at most ``rows`` rows."""
        if not self.shape:
            yield 0, self.read()
            return
        step = rows or block_rows(self)
        for start in range(0, len(self), step):
            yield start, self.read(start, start + step)

    def __array__(self, dtype: npt.DTypeLike | None = None, copy: bool | None = None) -> npt.NDArray[Any]:
        a = self.read()
        return a if dtype is None else a.astype(dtype, copy=False)


class ArrayColumn:
    """An array in memory with the interface of :class:`StoredColumn`."""

    def __init__(self, array: npt.ArrayLike) -> None:
        self.array = np.asarray(array)
        self.shape: tuple[int, ...] = self.array.shape
        self.dtype: np.dtype[Any] = self.array.dtype

    def __len__(self) -> int:
        return len(self.array) if self.array.ndim else 1

    @property
    def ndim(self) -> int:
        return self.array.ndim

    def read(self, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]:
        return self.array if self.array.ndim == 0 else self.array[start:stop]

    def blocks(self, rows: int | None = None) -> Iterator[tuple[int, npt.NDArray[Any]]]:
        if not self.array.ndim:
            yield 0, self.array
            return
        step = rows or block_rows(self)
        for start in range(0, len(self), step):
            yield start, self.array[start:start + step]

    def __array__(self, dtype: npt.DTypeLike | None = None, copy: bool | None = None) -> npt.NDArray[Any]:
        return self.array if dtype is None else self.array.astype(dtype, copy=False)


class LogColumn(Protocol):
    """What the analysis needs of a logged column (:class:`StoredColumn`, :class:`ArrayColumn`)."""

    shape: tuple[int, ...]
    dtype: np.dtype[Any]

    def __len__(self) -> int: ...

    def read(self, start: int = 0, stop: int | None = None) -> npt.NDArray[Any]: ...

    def blocks(self, rows: int | None = None) -> Iterator[tuple[int, npt.NDArray[Any]]]: ...


def row_blocks(col: LogColumn, start: int = 0, stop: int | None = None,
               rows: int | None = None) -> Iterator[tuple[int, int]]:
    """(first, end) row ranges covering rows ``start`` to ``stop`` in blocks of at most ``rows``."""
    start, stop, _ = slice(start, stop).indices(len(col))
    step = rows or block_rows(col)
    for a in range(start, stop, step):
        yield a, min(a + step, stop)


def block_rows(col: LogColumn) -> int:
    """Rows per block of about :data:`BLOCK_BYTES`."""
    row_bytes = max(1, math.prod(col.shape[1:]) * col.dtype.itemsize)
    return max(1, BLOCK_BYTES // row_bytes)


class ColumnLogs(Mapping[str, npt.NDArray[Any]]):
    """A node's logs held outside memory: ``logs[key]`` reads a whole column, ``column(key)``
    gives a :class:`LogColumn` read by range (a log directory; a recording's column blocks)."""

    @abstractmethod
    def column(self, key: str) -> LogColumn:
        """Column ``key``, to read by range or in blocks (KeyError if there is none)."""

    def __getitem__(self, key: str) -> npt.NDArray[Any]:
        return self.column(key).read()


class StoredLogs(ColumnLogs):
    """A log directory (module docstring) as name -> array; :meth:`column` reads by range.

    ``logs[key]`` reads the whole column (fine for short runs and static arrays); code that
    must stay bounded over a long run uses ``logs.column(key)`` (or :func:`column`).
    """

    def __init__(self, directory: str | os.PathLike[str], owner: object | None = None) -> None:
        self.directory = Path(directory)
        self.owner = owner
        path = self.directory / MANIFEST
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise LogStoreError(f"{self.directory}: no {MANIFEST}: not a log directory, or its node did not "
                                "finish") from None
        except (OSError, ValueError) as exc:
            raise LogStoreError(f"{path}: unreadable ({exc})") from exc
        if manifest.get("format") != LOGS_FORMAT:
            raise LogStoreError(f"{path}: format {manifest.get('format')!r}, this software reads {LOGS_FORMAT!r}")
        self.tables: dict[str, list[str]] = {t: list(v["columns"]) for t, v in manifest["tables"].items()}
        self.chunk_rows: dict[str, list[int]] = {t: list(v["chunk_rows"]) for t, v in manifest["tables"].items()}
        self._keys = [k for cols in self.tables.values() for k in cols] + list(manifest["static"])
        self._columns: dict[str, StoredColumn] = {}

    def column(self, key: str) -> StoredColumn:
        col = self._columns.get(key)
        if col is None:
            if key not in self._keys:
                raise KeyError(key)
            col = self._columns[key] = StoredColumn(self.directory / f"{key}.npy")
        return col

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._keys

    def nbytes(self) -> int:
        """Bytes of every column's data."""
        return sum(math.prod(c.shape) * c.dtype.itemsize for c in (self.column(k) for k in self._keys))


def column(logs: Mapping[str, Any], key: str) -> LogColumn:
    """Column ``key`` of a node's logs, read by range whatever holds it (module docstring)."""
    if isinstance(logs, ColumnLogs):
        return logs.column(key)
    value = logs[key]
    if isinstance(value, StoredColumn | ArrayColumn):
        return value
    return ArrayColumn(value)


def searchsorted(col: LogColumn, value: float, side: str = "left") -> int:
    """``np.searchsorted`` on a sorted 1-D column, reading O(log n) rows of it."""
    if isinstance(col, ArrayColumn):
        return int(np.searchsorted(col.array, value, side=side))  # type: ignore[call-overload]
    lo, hi = 0, len(col)
    while hi - lo > 4096:  # bisect on single rows until the rest is one small read
        mid = (lo + hi) // 2
        v = float(col.read(mid, mid + 1)[0])
        if v < value or (side == "right" and v == value):
            lo = mid + 1
        else:
            hi = mid
    return lo + int(np.searchsorted(col.read(lo, hi), value, side=side))  # type: ignore[call-overload]


def rows_between(time: LogColumn, t_from: float, t_to: float) -> tuple[int, int]:
    """Row range [i0, i1) of a sorted time column with ``t_from <= t <= t_to``."""
    return searchsorted(time, t_from, "left"), searchsorted(time, t_to, "right")


def node_log_dirs(directory: str | os.PathLike[str], node: str) -> tuple[Path, Path]:
    """Where a node's logs go under ``directory``: ``<node>.logs`` (the device's) and
    ``<node>.traffic`` (the frames it sent, :mod:`bridge.runtime.traffic`)."""
    d = Path(directory)
    return d / f"{node}.logs", d / f"{node}.traffic"


def keep_node_logs(device: Device, traffic: TrafficLog, directory: str | os.PathLike[str] | None,
                   owner: object | None = None) -> None:
    """Send a node's logs to disk under ``directory`` (:func:`node_log_dirs`) as it runs, or
    nowhere (``directory`` None: a node whose logs nobody keeps)."""
    if directory is None:
        device.logbook.attach(DiscardLogStore())
        traffic.attach(DiscardLogStore())
        return
    logs, frames = node_log_dirs(directory, device.name)
    device.logbook.attach(DiskLogStore(logs, owner))
    traffic.attach(DiskLogStore(frames, owner))


def read_node_logs(directory: str | os.PathLike[str], node: str,
                   owner: object | None = None) -> tuple[StoredLogs, StoredLogs]:
    """(device logs, traffic) a node left under ``directory`` (:func:`keep_node_logs`)."""
    logs, frames = node_log_dirs(directory, node)
    return StoredLogs(logs, owner), StoredLogs(frames, owner)
