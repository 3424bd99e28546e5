"""Filter designs memoised on disk, so that a process does not import scipy.signal to repeat one.

The machine's load-cell filter (``tf2ss`` → ``cont2discrete`` → ``ss2tf``) and the DAQ's
Butterworth (``butter(..., output="sos")``) are designed with :mod:`scipy.signal`, whose
import costs ~1.2 CPU s per process (most of a run's start-up, and paid again by every node
process on the hub). A design is a pure function of its parameters and of the numpy and
scipy versions; :func:`memoised` stores its arrays (bit for bit, ``.npz``) under a key made
of all of them and returns them from the file next time. It is a cache, not a table of
results: a miss (first run, another parameter, another scipy) computes the design with
scipy and stores it; a file that does not load, or holds another key, is computed again.

Where: ``HILBRIDGE_CACHE_DIR``, else ``$XDG_CACHE_HOME/hilbridge`` (``~/.cache/hilbridge``),
``designs/`` inside. Where it cannot be written, every design is simply computed.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from firmware_sim.base import ArrayF

__all__ = ["cache_dir", "memoised"]


def cache_dir() -> Path:
    """The directory the designs are kept in (not created here)."""
    root = os.environ.get("HILBRIDGE_CACHE_DIR")
    if root:
        return Path(root) / "designs"
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "hilbridge" / "designs"


def _versions() -> tuple[str, str]:
    import scipy  # the package's top level only (~20 ms); scipy.signal is what is avoided

    return np.__version__, str(scipy.__version__)


def memoised(name: str, args: tuple[float | int | str, ...],
             compute: Callable[[], tuple[ArrayF, ...]]) -> tuple[ArrayF, ...]:
    """``compute()`` for the design ``name`` with parameters ``args`` (floats compared exactly),
    from the disk cache when it holds this design for these numpy and scipy versions."""
    key = repr((name, args, *_versions()))
    path = cache_dir() / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:24]}.npz"
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) == key:
                n = int(f["n"])
                return tuple(np.array(f[f"a{i}"], dtype=np.float64) for i in range(n))
    except (OSError, KeyError, ValueError):
        pass  # absent, unreadable or another key: compute it
    out = tuple(np.asarray(a, dtype=np.float64) for a in compute())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        arrays: dict[str, npt.NDArray[np.generic]] = {f"a{i}": a for i, a in enumerate(out)}
        arrays.update(key=np.array(key), n=np.array(len(out)))
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)  # whole or not at all, also with several processes at once
    except OSError:
        pass  # a read-only home: the design is computed each time
    return out
