"""The shared start of a real-time run: every node's 'ready', then one epoch for all."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import IO

from bridge.runtime.node import NodeError

#: The orchestrator sets the epoch this long after the last node said it is ready (ns).
EPOCH_LEAD_NS = 300_000_000


# -- the shared epoch ---------------------------------------------------------------------------
def read_epoch(stdin: IO[str] | None = None, stdout: IO[str] | None = None) -> int:
    """Node side of ``--epoch-ns -``: print ``ready``, read ``epoch N`` from stdin; return N."""
    out = stdout if stdout is not None else sys.stdout
    inp = stdin if stdin is not None else sys.stdin
    print("ready", file=out, flush=True)
    line = inp.readline()
    parts = line.split()
    if len(parts) != 2 or parts[0] != "epoch":
        raise NodeError(f"expected 'epoch N' on stdin from the orchestrator, got {line!r}"
                        + (" (end of input: the orchestrator went away)" if not line else ""))
    try:
        return int(parts[1])
    except ValueError:
        raise NodeError(f"epoch {parts[1]!r} is not an integer number of ns") from None


class EpochGate:
    """Orchestrator side: wait for every node's ``ready`` line, then give all the same epoch.

    Also forwards the leader's ``progress T`` lines to ``progress`` (the stdout reader of
    every node runs in its own thread).
    """

    def __init__(self, procs: Mapping[str, subprocess.Popen[str]], leader: str,
                 progress: Callable[[float], None] | None) -> None:
        self.procs = dict(procs)
        self._ready = {n: threading.Event() for n in procs}
        self._progress = progress
        self._threads = [threading.Thread(target=self._follow, args=(n, p, n == leader), daemon=True)
                         for n, p in procs.items()]
        for t in self._threads:
            t.start()
        self.epoch_ns: int | None = None

    def _follow(self, name: str, proc: subprocess.Popen[str], leader: bool) -> None:
        assert proc.stdout is not None  # internal: started with stdout=PIPE
        for line in proc.stdout:
            if line.strip() == "ready":
                self._ready[name].set()
            elif leader and line.startswith("progress ") and self._progress is not None:
                with contextlib.suppress(IndexError, ValueError):
                    self._progress(float(line.split()[1]))

    def release(self, timeout_s: float = 120.0, lead_ns: int = EPOCH_LEAD_NS) -> int | None:
        """Epoch given to every node, or None if one exited first (its exit code tells why)."""
        deadline = time.monotonic() + timeout_s
        while not all(e.is_set() for e in self._ready.values()):
            if any(p.poll() is not None for p in self.procs.values()):
                return None
            if time.monotonic() > deadline:
                waiting = ", ".join(n for n, e in self._ready.items() if not e.is_set())
                raise NodeError(f"nodes {waiting} did not get ready within {timeout_s:g} s")
            for e in self._ready.values():
                e.wait(0.05)  # polling the children, not synchronising devices
        self.epoch_ns = time.monotonic_ns() + lead_ns
        for p in self.procs.values():
            assert p.stdin is not None  # internal: started with stdin=PIPE
            with contextlib.suppress(BrokenPipeError, OSError):
                p.stdin.write(f"epoch {self.epoch_ns}\n")
                p.stdin.flush()
        return self.epoch_ns

    def join(self, timeout_s: float = 5.0) -> None:
        for t in self._threads:
            t.join(timeout_s)
