"""SHA-256 digests of run results: the profile hash and the logs hash.

Both hash the float64 bytes of arrays (C order, native little-endian on every platform this
runs on), so equal digests mean bit-identical values.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt


def sha256_of_arrays(*arrays: npt.ArrayLike) -> str:
    """SHA-256 over the float64 bytes of ``arrays``, in order (a run's profile hash)."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def logs_hash(logs: Mapping[str, Mapping[str, npt.ArrayLike]]) -> str:
    """SHA-256 over every logged array of every node, in a fixed order (node, then key)."""
    h = hashlib.sha256()
    for node in sorted(logs):
        for key in sorted(logs[node]):
            h.update(f"{node}/{key}".encode())
            h.update(np.ascontiguousarray(logs[node][key], dtype=np.float64).tobytes())
    return h.hexdigest()
