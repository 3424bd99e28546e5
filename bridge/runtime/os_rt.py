"""What Linux offers a real-time node: SCHED_FIFO, CPU affinity, mlockall, timer slack, a quiet collector.

A real-time node process asks for each of these where the OS permits it (root, or
CAP_SYS_NICE / CAP_IPC_LOCK) and reports which took effect (:class:`RtSetup`, in the run's
summary under ``realtime.<node>.os``); a refusal is reported, never fatal, unless the
priority was asked for explicitly (``--rt-priority``).

* **SCHED_FIFO** at a fixed priority: the node preempts every ordinary process the moment
  its deadline comes (a busy lab PC), and is never time-sliced against them.
* **CPU affinity**: the node stays on the cores it is given (no migration costs mid-cycle).
* **mlockall** (``MCL_CURRENT | MCL_FUTURE``): no page of the process is ever paged out, so a
  cycle never waits for the disk.
* **timer slack** 1 µs: ``sleep`` wakes within ~50 µs of its timeout instead of 50 µs + slack.
* **the garbage collector**: start-up objects frozen, automatic collections off in the loop;
  the young generations are collected between cycles (:func:`collect_young`), never a full pass.
"""

from __future__ import annotations

import copy
import ctypes
import gc
import logging
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bridge.runtime.node import NodeError
from firmware_sim.base import ArrayF, Device, DeviceState, DiscardLogStore, Inputs, Outputs
from protocols.frames import Event

log = logging.getLogger("hilbridge.realtime")

#: ``mlockall`` flags (``sys/mman.h``).
MCL_CURRENT, MCL_FUTURE = 1, 2
#: SCHED_FIFO priorities a real-time run gives its processes unless told otherwise: the hub
#: forwards everyone's frames, the PMAC closes the servo loop, the DAQ feeds it, the machine
#: (the heaviest) yields to both. Any SCHED_FIFO priority preempts every ordinary process.
DEFAULT_PRIORITIES = {"hub": 60, "pmac": 50, "daq": 45, "machine": 40, "feed_drive": 45}
#: Young-generation objects above which :func:`collect_young` runs a collection.
YOUNG_THRESHOLD = 700


def _libc() -> Any:
    return ctypes.CDLL(None, use_errno=True)


def set_timer_slack(ns: int = 1000) -> bool:
    """Linux: let ``select``/``sleep`` wake within ``ns`` of the timeout (default slack is 50 µs)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        return int(_libc().prctl(29, ctypes.c_ulong(ns), 0, 0, 0)) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


class _NullPins(Inputs, Outputs):
    """Inputs that read zero and outputs that go nowhere: for a throwaway copy of a device."""

    def __init__(self, device: Device) -> None:
        self._channels = {w.name: len(w.channels) for w in device.harness.inputs_of(device.name)}

    def sample(self, wire: str, t_ns: npt.ArrayLike) -> ArrayF:
        return np.zeros((np.asarray(t_ns).size, self._channels[wire]))

    def emit(self, wire: str, values: npt.ArrayLike) -> None:
        pass

    def send(self, frame: str, event: Event) -> None:
        pass


def warm_up(device: Device, warm_ns: int = 5_000_000) -> None:
    """Make the device's first real-time cycles cost what the others do.

    Calls ``device.warm_up()`` if the device has one (the machine builds its cutting-solution
    columns, ~1.5 ms each on first use), then runs a throwaway copy of the device for
    ``warm_ns`` of simulated time on zero inputs, in 1 ms steps: whatever a device compiles,
    loads or builds at its first blocks happens here, before the epoch, not in the first cycles
    (since the numba kernels load when a device is built, ``firmware_sim.kernels``, what is left
    is 0.1–0.5 ms of first-call costs per device here). The device itself is not touched (the
    copy logs nowhere); a copy that cannot run on zero inputs is simply dropped.
    """
    fn = getattr(device, "warm_up", None)
    if callable(fn):
        fn()
    try:
        # the twin's logs go nowhere: its log book gets a store that drops them (not a copy of
        # the device's, which may be files on disk)
        twin = copy.deepcopy(device, {id(device.logbook.store): DiscardLogStore()})
        twin.state = DeviceState.RUNNING  # the path of a running device
        pins = _NullPins(twin)
        for t in range(1_000_000, warm_ns + 1, 1_000_000):
            twin.advance(t, pins, pins)
    except Exception:  # a warm-up must never fail a run: the real device runs regardless
        log.debug("warm-up copy of %s did not run", device.name, exc_info=True)


def process_age_s() -> float:
    """Wall time since this process started, s (Linux /proc; 0 where that is not known).

    What a node took to start (interpreter, imports, building its device): the boot
    barrier scales with it (:meth:`bridge.runtime.node.NodeRuntime.boot_barrier`).
    """
    try:
        stat = Path("/proc/self/stat").read_text()
        start_ticks = int(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime, in clock ticks
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


def set_rt_priority(priority: int, tid: int = 0) -> None:
    """Run this process (or thread ``tid``) under SCHED_FIFO at ``priority`` (1..99): it preempts every ordinary one.

    Raises :class:`NodeError` saying why if the OS refuses (needs root or CAP_SYS_NICE, or an
    ``rtprio`` limit in /etc/security/limits.conf).
    """
    if not 1 <= priority <= 99:
        raise NodeError(f"real-time priority must be 1..99 (SCHED_FIFO), got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise NodeError("this OS has no SCHED_FIFO (os.sched_setscheduler)")
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise NodeError(f"SCHED_FIFO priority {priority} refused: run as root, give python CAP_SYS_NICE "
                        "(setcap cap_sys_nice+ep), or allow rtprio in /etc/security/limits.conf") from None


@dataclass
class RtSetup:
    """Which of Linux's real-time facilities a process asked for and which took effect."""

    sched_fifo: int | None = None  # the priority in effect, None: ordinary scheduling
    cpus: list[int] = field(default_factory=list)  # the CPUs it may run on
    mlockall: bool = False
    timer_slack_1us: bool = False
    gc: str = "automatic"
    refused: dict[str, str] = field(default_factory=dict)  # facility -> why it did not take effect

    def as_dict(self) -> dict[str, Any]:
        return {"sched_fifo_priority": self.sched_fifo, "cpus": list(self.cpus), "mlockall": self.mlockall,
                "timer_slack_1us": self.timer_slack_1us, "gc": self.gc, "refused": dict(self.refused)}

    def describe(self) -> str:
        """One line for a terminal."""
        parts = [f"SCHED_FIFO {self.sched_fifo}" if self.sched_fifo else "ordinary scheduling",
                 f"CPUs {','.join(map(str, self.cpus)) or '?'}",
                 "memory locked" if self.mlockall else "memory not locked",
                 f"gc {self.gc}"]
        refused = "; ".join(f"{k} refused ({v})" for k, v in self.refused.items())
        return ", ".join(parts) + (f"; {refused}" if refused else "")


def apply_rt_setup(priority: int | None, cpus: set[int] | None = None, *, lock_memory: bool = True,
                   required: bool = False) -> RtSetup:
    """Ask for SCHED_FIFO at ``priority`` (None: leave the scheduling alone), the CPUs ``cpus`` (None:
    leave the affinity), ``mlockall`` and 1 µs timer slack; report what took effect.

    With ``required`` a refused priority raises :class:`NodeError` (an explicit ``--rt-priority``);
    otherwise every refusal is reported in :attr:`RtSetup.refused` and the node runs without it.
    """
    out = RtSetup()
    # Memory first, at the ordinary priority: locking faults in every mapped page (~250 ms and
    # ~330 MB for a node with numba loaded, measured), time that under SCHED_FIFO would count
    # against the kernel's real-time budget (sched_rt_runtime_us, 95 % of each second) shared
    # by every real-time node starting at the same moment.
    if lock_memory and sys.platform.startswith("linux"):
        try:
            if int(_libc().mlockall(MCL_CURRENT | MCL_FUTURE)) == 0:
                out.mlockall = True
            else:
                out.refused["mlockall"] = os.strerror(ctypes.get_errno()) + " (needs root or CAP_IPC_LOCK)"
        except (OSError, AttributeError) as exc:
            out.refused["mlockall"] = str(exc)
    if priority is not None:
        try:
            set_rt_priority(priority)
            out.sched_fifo = priority
        except NodeError as exc:
            if required:
                raise
            out.refused["sched_fifo"] = str(exc)
    if cpus is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            out.refused["affinity"] = f"CPUs {sorted(cpus)}: {exc.strerror or exc}"
    if hasattr(os, "sched_getaffinity"):
        out.cpus = sorted(os.sched_getaffinity(0))
    out.timer_slack_1us = set_timer_slack()
    return out


def quiet_gc() -> str:
    """Freeze the start-up objects and switch automatic collection off (for the real-time loop)."""
    gc.collect()
    gc.freeze()  # keep the collector's passes off the start-up objects
    gc.disable()
    return "young generations between cycles"


def collect_young() -> None:
    """Collect the young generations if enough objects accumulated (cheap: tens of µs)."""
    if gc.get_count()[0] > YOUNG_THRESHOLD:
        gc.collect(1)


def restore_gc() -> None:
    gc.unfreeze()
    gc.enable()


def spread_cpus(index: int) -> set[int] | None:
    """The CPU for the ``index``-th real-time process of a run: one each, round robin (None: one CPU)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    return {cpus[index % len(cpus)]}
