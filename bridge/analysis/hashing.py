"""SHA-256 digests of run results: the profile hash and the logs hash.

Both hash the float64 bytes of arrays (C order, native little-endian on every platform this
runs on), so equal digests mean bit-identical values.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from bridge.runtime.logstore import column


def sha256_of_arrays(*arrays: npt.ArrayLike) -> str:
    """SHA-256 over the float64 bytes of ``arrays``, in order (a run's profile hash)."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def logs_hash(logs: Mapping[str, Mapping[str, npt.ArrayLike]]) -> str:
    """SHA-256 over every logged array of every node, in a fixed order (node, then key).

    Each array is read in blocks of rows (:func:`bridge.runtime.logstore.column`): the
    digest of its float64 bytes, whatever the length of the run, in bounded memory.
    """
    h = hashlib.sha256()
    for node in sorted(logs):
        for key in sorted(logs[node]):
            h.update(f"{node}/{key}".encode())
            for _, block in column(logs[node], key).blocks():
                h.update(np.ascontiguousarray(block, dtype=np.float64).tobytes())
    return h.hexdigest()
