"""What Linux offers a real-time node: timer slack, SCHED_FIFO priority, warming a device up."""

from __future__ import annotations

import ctypes
import os
import sys

from bridge.runtime.node import NodeError
from firmware_sim.base import Device


def set_timer_slack(ns: int = 1000) -> bool:
    """Linux: let ``select``/``sleep`` wake within ``ns`` of the timeout (default slack is 50 µs)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0)) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def warm_up(device: Device) -> None:
    """Build a device's lazily computed tables now, so its first real-time cycles cost what the others do.

    Calls ``device.warm_up()`` if the device has one (the machine builds its cutting-solution
    columns, ~1.5 ms each on first use, for feeds up to 6x the calibration feed).
    """
    fn = getattr(device, "warm_up", None)
    if callable(fn):
        fn()


def set_rt_priority(priority: int) -> None:
    """Run this process under SCHED_FIFO at ``priority`` (1..99): it preempts every ordinary one.

    Raises :class:`NodeError` saying why if the OS refuses (needs root or CAP_SYS_NICE, or an
    ``rtprio`` limit in /etc/security/limits.conf).
    """
    if not 1 <= priority <= 99:
        raise NodeError(f"real-time priority must be 1..99 (SCHED_FIFO), got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        raise NodeError("this OS has no SCHED_FIFO (os.sched_setscheduler)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise NodeError(f"SCHED_FIFO priority {priority} refused: run as root, give python CAP_SYS_NICE "
                        "(setcap cap_sys_nice+ep), or allow rtprio in /etc/security/limits.conf") from None
