"""What several commands share: common arguments and loading the harness."""

from __future__ import annotations

import argparse
import atexit
import logging
import os
import shutil
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Any

from bridge.rig.config import make_rig
from bridge.rig.hardware import Hardware, split_config
from firmware_sim.base import ParamError
from protocols.wires import Harness, thesis_harness


def config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, metavar="FILE", help="rig TOML (default: the thesis harness)")


def load_harness(config: Path | None) -> Harness:
    """The harness of a rig TOML, or the thesis harness if ``config`` is None.

    Uses ``bridge.rig.config.load_rig(path) -> (params, harness)`` when it exists, else
    ``bridge.rig.config.make_rig(config=path).harness``. Raises ValueError (ParamError) with the
    rig module's message for a bad file.
    """
    if config is None:
        return thesis_harness()
    return make_rig(config=config).harness


def harness_or_fail(args: argparse.Namespace) -> Harness | int:
    try:
        return load_harness(args.config)
    except (ValueError, OSError) as exc:
        return fail(str(exc))



def add_param_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="rig TOML file")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="set a rig parameter (see `hilbridge params`), repeatable")

LOG_LEVELS = ("debug", "info", "warning", "error")


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535 (0: any free port), got {value}")
    return value


def setup_logging(level: str) -> None:
    logging.basicConfig(
        stream=sys.stderr,
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )





def add_node_args(p: argparse.ArgumentParser) -> None:
    """Real-time options of ``hilbridge node``."""
    g = p.add_argument_group("real time")
    g.add_argument("--realtime", action="store_true",
                   help="pace the device by the wall clock, latest-value inputs (docs/real-hardware.md)")
    g.add_argument("--epoch-ns", default=None, metavar="N|-",
                   help="CLOCK_MONOTONIC ns of t = 0, shared by all nodes; '-': print 'ready', read 'epoch N' "
                        "from stdin (default: 100 ms after start)")
    g.add_argument("--cycle-us", action="append", default=[], metavar="US|NODE=US",
                   help="cycle period (default: the shortest frame period of the device's outputs); NODE=US for "
                        "one of several co-located devices, repeatable")
    g.add_argument("--spin-us", type=float, default=None, metavar="US",
                   help="spin on the clock this long before each deadline instead of sleeping (default 50; 10 under "
                        "SCHED_FIFO)")
    g.add_argument("--heartbeat-misses", type=int, default=None, metavar="N",
                   help="heartbeat periods of silence after which a peer is lost (default 4)")
    g.add_argument("--max-duration", type=float, default=None, metavar="S",
                   help="stop after this much (simulated = wall) time")
    g.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run under SCHED_FIFO at priority N (1..99; root or CAP_SYS_NICE), or fail: preempts ordinary "
                        "processes, for a punctual loop on a busy host (default: the device's priority where "
                        "permitted, see --ordinary-scheduling)")
    g.add_argument("--cpus", default=None, metavar="LIST",
                   help="run on these CPUs only (sched_setaffinity), e.g. 1 or 0,1 (default: all)")
    g.add_argument("--ordinary-scheduling", action="store_true",
                   help="no SCHED_FIFO and no mlockall (by default a real-time node takes both where permitted "
                        "and says which took effect)")
    g.add_argument("--hardware", type=Path, default=None, metavar="FILE",
                   help="take this device's buses from the [hardware] table of FILE")
    g.add_argument("--faults", default=None, metavar="SPEC",
                   help="inject seeded faults into the frames this node sends, e.g. drop=0.01,duplicate=0.01,"
                        "reorder=0.01,seed=3 (bridge/transports/faults.py)")


def add_run_args(r: argparse.ArgumentParser) -> None:
    """Real-time options of ``hilbridge run``."""
    g = r.add_argument_group("real time")
    g.add_argument("--realtime", action="store_true",
                   help="run every node in real time (own process, shared epoch); the [hardware] table of --config "
                        "maps devices to interfaces or to 'external' (docs/real-hardware.md)")
    g.add_argument("--cycle-us", action="append", default=[], metavar="NODE=US",
                   help="cycle period of one node (default: the shortest frame period of its outputs), repeatable")
    g.add_argument("--spin-us", type=float, default=None, metavar="US", help="spin before each deadline (default 50; 10 under SCHED_FIFO)")
    g.add_argument("--heartbeat-misses", type=int, default=None, metavar="N",
                   help="heartbeat periods of silence after which a peer is lost (default 4)")
    g.add_argument("--faults", action="append", default=[], metavar="NODE=SPEC",
                   help="inject seeded faults into what NODE sends, e.g. machine=drop=0.001,seed=1, repeatable")
    g.add_argument("--rt-priority", action="append", default=[], metavar="NODE=N",
                   help="run NODE (or hub) under SCHED_FIFO at priority N (1..99; root), repeatable (default: "
                        "pmac 50, daq 45, machine 40, hub 60 where permitted)")
    g.add_argument("--cpus", action="append", default=[], metavar="NODE=LIST",
                   help="run NODE (or hub) on these CPUs only, e.g. machine=1 or pmac=0,1, repeatable")
    g.add_argument("--ordinary-scheduling", action="store_true",
                   help="no SCHED_FIFO and no mlockall for the nodes and the hub")
    g.add_argument("--external", action="append", default=[], metavar="DEVICE",
                   help="a real (or otherwise started) device plays DEVICE: it is not started, and the other "
                        "devices run co-located in one process, only their wires to DEVICE on the interface "
                        "(like [hardware] DEVICE = \"external\"), repeatable")


def realtime_options(args: argparse.Namespace) -> Any:
    """False, or the :class:`bridge.runtime.realtime.RealtimeOptions` of ``hilbridge run --realtime``."""
    from bridge.transports.faults import FaultSpec

    if not args.realtime:
        for opt in ("cycle_us", "faults", "rt_priority", "cpus", "external", "ordinary_scheduling"):
            if getattr(args, opt, None):
                raise ParamError(f"--{opt.replace('_', '-')} needs --realtime")
        return False
    from bridge.runtime.realtime import RealtimeOptions

    cycles: dict[str, float] = {}
    for item in args.cycle_us:
        node, sep, value = item.partition("=")
        try:
            cycles[node] = float(value)
        except ValueError:
            cycles[node] = -1.0
        if not sep or not cycles[node] > 0:
            raise ParamError(f"--cycle-us expects NODE=MICROSECONDS > 0, got {item!r}")
    faults: dict[str, str] = {}
    for item in args.faults:
        node, sep, spec = item.partition("=")
        if not sep:
            raise ParamError(f"--faults expects NODE=SPEC, got {item!r}")
        FaultSpec.parse(spec)  # refuse a bad spec here, not in a node process
        faults[node] = spec
    prio: dict[str, int] = {}
    for item in args.rt_priority:
        node, sep, value = item.partition("=")
        if not sep or not value.isdigit() or not 1 <= int(value) <= 99:
            raise ParamError(f"--rt-priority expects NODE=N with N in 1..99, got {item!r}")
        prio[node] = int(value)
    cpus: dict[str, str] = {}
    for item in args.cpus:
        node, sep, value = item.partition("=")
        if not sep or not value or not all(c.strip().isdigit() for c in value.split(",")):
            raise ParamError(f"--cpus expects NODE=LIST of CPU numbers, e.g. machine=1 or pmac=0,1, got {item!r}")
        cpus[node] = value
    return RealtimeOptions(heartbeat_misses=args.heartbeat_misses, spin_us=args.spin_us, cycle_us=cycles,
                           faults=faults, rt_priority=prio, cpus=cpus, ordinary=args.ordinary_scheduling)


_TMP: list[str] = []


def _tmpdir() -> Path:
    if not _TMP:
        _TMP.append(tempfile.mkdtemp(prefix="hilbridge-config-"))
        atexit.register(shutil.rmtree, _TMP[0], True)
    return Path(_TMP[0])


def prepare_config(config: Path | None) -> tuple[Path | None, Hardware]:
    """Split ``--config`` into the parameter file make_rig reads and the ``[hardware]`` table."""
    return split_config(config, _tmpdir())


#: Set (to "1") by ``hilbridge --debug``; inherited by the node processes a run starts.
DEBUG_ENV = "HILBRIDGE_DEBUG"


def debugging() -> bool:
    """True under ``--debug`` (here or in the ``hilbridge run`` that started this process)."""
    return os.environ.get(DEBUG_ENV, "") == "1"


def fail(msg: str, code: int = 2) -> int:
    """Print ``hilbridge: error: MSG`` on stderr and return the exit code ``code``.

    Under ``--debug``, called while an exception is being handled, print its traceback first.
    """
    if debugging() and sys.exc_info()[1] is not None:
        traceback.print_exc(file=sys.stderr)
    print(f"hilbridge: error: {msg}", file=sys.stderr)
    return code
