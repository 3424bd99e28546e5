"""One node's process: ``hilbridge node DEVICE`` in real time, and writing its output for the orchestrator."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from bridge.rig.config import Rig
from bridge.rig.hardware import Hardware, Role, load_hardware
from bridge.runtime.logstore import keep_node_logs
from bridge.runtime.node import NodeRuntime
from bridge.runtime.os_rt import process_age_s
from bridge.runtime.results import EXIT_FAULT, json_text
from bridge.transports.busmap import BusMap
from firmware_sim.base import ParamError


def keep_logs(rt: NodeRuntime, out: Path | None) -> None:
    """``hilbridge node --out DIR``: the node's logs go to DIR/NAME.logs and DIR/NAME.traffic as
    it runs (bridge.runtime.logstore); without ``--out`` they are not kept at all."""
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    keep_node_logs(rt.device, rt.traffic, out)


def save_node_output(out: Path, rt: NodeRuntime) -> None:
    """What ``hilbridge node --out DIR`` leaves: DIR/NAME.logs/ (one ``.npy`` per logged column,
    :func:`bridge.runtime.logstore.read_node_logs`), DIR/NAME.traffic/ and DIR/NAME.json (stats)."""
    rt.device.logs()
    rt.traffic.result()
    (out / f"{rt.name}.json").write_text(json_text(rt.stats(), indent=None))


def report_faults(rt: NodeRuntime) -> int:
    """Print what ended the node's run in a fault on stderr; the node's exit code (0 or EXIT_FAULT)."""
    faults = rt.fault_report()
    for f in faults:
        print(f"{rt.name}: the run ended in a fault: {f['text']}", file=sys.stderr)
    return EXIT_FAULT if faults else 0


def _fail(msg: str) -> int:
    print(f"hilbridge: error: {msg}", file=sys.stderr)
    return 2


def _busmap_of(args: argparse.Namespace, rig: Rig, device: str) -> BusMap:
    from bridge.transports.busmap import map_from_args

    if "interface" not in args:
        raise ValueError("give the bus: --interface … --channel … (e.g. -i socketcan -c vcan0), or a [hardware] "
                         f"table for {device!r} (--hardware FILE)")
    kwargs = dict(getattr(args, "bus_kwargs", {}) or {})
    for key in ("bitrate", "data_bitrate"):
        if key in args:
            kwargs[key] = getattr(args, key)
    return map_from_args(rig.harness, args.interface, getattr(args, "channel", None), args.bus, kwargs)


def _open_node_buses(args: argparse.Namespace, rig: Rig, hardware: Hardware, device: str,
                     names: list[str] | None = None) -> dict[str, Any]:
    """Open the logical buses ``names`` (default: all of ``device``'s) on its [hardware] interfaces or the run's bus."""
    from bridge.transports.reconnect import open_buses

    if hardware.role(device) is Role.INTERFACE:
        opened = hardware.open(rig.harness, device)
        return opened if names is None else {n: opened[n] for n in names}
    busmap = _busmap_of(args, rig, device)
    return open_buses(busmap, rig.harness, rig.harness.buses_of(device) if names is None else names)


def _cycles_ns(args: argparse.Namespace, devices: list[str]) -> dict[str, int]:
    """``--cycle-us US`` (one device) or ``--cycle-us NODE=US`` (any), repeatable, as ns per device."""
    out: dict[str, int] = {}
    for item in args.cycle_us or []:
        node, sep, value = str(item).rpartition("=")
        if not sep:
            if len(devices) > 1:
                raise ValueError(f"--cycle-us {item}: several devices run here ({', '.join(devices)}): "
                                 "give NODE=US")
            node = devices[0]
        try:
            us = float(value)
        except ValueError:
            us = -1.0
        if not us > 0 or node not in devices:
            raise ValueError(f"--cycle-us expects US > 0 or NODE=US for a device run here ({', '.join(devices)}), "
                             f"got {item!r}")
        out[node] = round(us * 1e3)
    return out


def _rt_setup(args: argparse.Namespace, devices: list[str]) -> Any:
    """SCHED_FIFO, affinity, mlockall for this process, as asked (or the defaults where permitted)."""
    from bridge.runtime.os_rt import DEFAULT_PRIORITIES, apply_rt_setup

    ordinary = bool(getattr(args, "ordinary_scheduling", False))
    priority = args.rt_priority
    if priority is None and not ordinary:
        priority = max(DEFAULT_PRIORITIES.get(d, 40) for d in devices)
    cpus = None
    if getattr(args, "cpus", None):
        try:
            cpus = {int(c) for c in str(args.cpus).split(",") if c.strip()}
        except ValueError:
            raise ValueError(f"--cpus expects CPU numbers like 0 or 0,1, got {args.cpus!r}") from None
    return apply_rt_setup(priority, cpus, lock_memory=not ordinary, required=args.rt_priority is not None)


def run_realtime_node(args: argparse.Namespace, rig: Rig, hardware: Hardware | None = None) -> int:
    """``hilbridge node DEVICE[,DEVICE…] --realtime``: the loop, its outputs and its report.

    One device: its own loop on its buses. Several: co-located in this process on in-process
    buses (:mod:`bridge.runtime.colocated`), with only the buses that reach devices outside
    the group opened on the interface.
    """
    from bridge.runtime.colocated import LocalFabric, RealtimeGroup
    from bridge.runtime.epoch import read_epoch
    from bridge.runtime.node import NodeError
    from bridge.runtime.os_rt import warm_up
    from bridge.runtime.realtime import (
        DEFAULT_SPIN_NS,
        FIFO_SPIN_NS,
        RealtimeRuntime,
        format_realtime,
    )
    from bridge.transports.faults import FaultSpec, FaultSpecError, FaultyBus
    from bridge.transports.virtual import shutdown_all

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    devices = [d.strip() for d in str(args.device).split(",") if d.strip()]
    label = "+".join(devices)
    if getattr(args, "host_link", None) is not None:
        return _fail("--host-link serves the PMAC in virtual time; it is not available with --realtime")
    unknown = [d for d in devices if d not in rig.spec.devices]
    if unknown or len(set(devices)) != len(devices):
        return _fail(f"--realtime devices {args.device!r}: each once, from {', '.join(rig.spec.devices)}")
    try:
        hw = load_hardware(args.hardware) if args.hardware is not None else (hardware or Hardware())
        spec = FaultSpec.parse(args.faults) if args.faults else None
        cycles = _cycles_ns(args, devices)
    except (ParamError, FaultSpecError, ValueError) as exc:
        return _fail(str(exc))
    if spec is not None and len(devices) > 1:
        return _fail("--faults injects into one node's frames: run that device in its own process")
    epoch: int | None = None
    if args.epoch_ns not in (None, "-"):
        try:
            epoch = int(args.epoch_ns)
        except ValueError:
            return _fail(f"--epoch-ns expects CLOCK_MONOTONIC ns or '-', got {args.epoch_ns!r}")
    harness = rig.harness
    fabric: LocalFabric | None = None
    try:
        if len(devices) == 1:
            buses = _open_node_buses(args, rig, hw, devices[0])
        else:
            # only the buses that reach devices outside the group go over the interface
            outside = [n for n in rig.spec.devices if n not in devices]
            names = [b.name for b in harness.buses
                     if any(x.producer in outside or any(c in outside for c in x.consumers)
                            for x in harness.on_bus(b.name))
                     and any(b.name in harness.buses_of(d) for d in devices)]
            buses = _open_node_buses(args, rig, hw, devices[0], names) if names else {}
    except Exception as exc:  # report any backend's failure to open, with its own words
        from bridge.rig.hardware import BusConfig, explain_open_error

        iface = getattr(args, "interface", "?")
        hint = explain_open_error(BusConfig(str(iface), str(getattr(args, "channel", "?"))), exc)
        return _fail(f"cannot open the buses for {label}: {hint}")
    infos = {id(b): b.channel_info for b in buses.values()}
    print(f"{label}: buses: {'; '.join(infos.values()) or 'none (every device is here)'}", file=sys.stderr,
          flush=True)
    run_buses = dict(buses)
    if spec is not None:
        ids = {w.can_id for w in harness.outputs_of(devices[0])}
        wrapped: dict[int, FaultyBus] = {}
        for name, b in buses.items():
            if id(b) not in wrapped:
                wrapped[id(b)] = FaultyBus(b, spec, ids=ids)
            run_buses[name] = wrapped[id(b)]
    kwargs: dict[str, Any] = {"input_timeout_s": rig.params.f("run.input_timeout_s"),
                              "heartbeat_hz": rig.params.f("node.heartbeat_hz"),
                              "boot_timeout_s": rig.params.f("run.boot_timeout_s"), "booted_s": process_age_s()}
    if args.heartbeat_misses is not None:
        kwargs["heartbeat_misses"] = args.heartbeat_misses
    spin_ns: int | None = None
    if args.spin_us is not None:
        if not args.spin_us >= 0:
            return _fail(f"--spin-us must be >= 0, got {args.spin_us}")
        spin_ns = kwargs["spin_ns"] = round(args.spin_us * 1e3)
    rts: list[RealtimeRuntime] = []
    try:
        if len(devices) == 1:
            node_buses = {devices[0]: run_buses}
        else:
            fabric = LocalFabric(harness, devices, run_buses)
            node_buses = {d: fabric.buses_for(d) for d in devices}
        for d in devices:
            rts.append(RealtimeRuntime(rig.make_device(d), harness, node_buses[d], epoch_ns=epoch,
                                       cycle_ns=cycles.get(d), max_duration_s=args.max_duration, **kwargs))
            keep_logs(rts[-1], args.out)
            warm_up(rts[-1].device)  # before 'ready': lazily built tables would cost the first cycles
        group = None
        if fabric is not None:
            group = RealtimeGroup(rts, fabric, harness, spin_ns=DEFAULT_SPIN_NS if spin_ns is None else spin_ns,
                                  fixed_cycles=cycles)
        setup = _rt_setup(args, devices)
        setup.gc = "young generations between cycles"  # what the loop does (bridge.runtime.os_rt.quiet_gc)
        print(f"{label}: {setup.describe()}", file=sys.stderr, flush=True)
        for rt in rts:
            rt.os_setup = setup
            if spin_ns is None and setup.sched_fifo:
                rt.spin_ns = FIFO_SPIN_NS
        if group is not None:
            group.os_setup = setup
            if spin_ns is None and setup.sched_fifo:
                group.spin_ns = FIFO_SPIN_NS
        if args.epoch_ns == "-":
            e = read_epoch()
            for rt in rts:
                rt.epoch_ns = e
        last = [0.0]

        def progress(t_ns: int) -> None:
            if args.progress and t_ns / 1e9 - last[0] >= 0.05:
                last[0] = t_ns / 1e9
                print(f"progress {last[0]:.3f}", flush=True)

        try:
            if group is not None:
                group.run(progress)
            else:
                rts[0].run(progress)
        except KeyboardInterrupt:
            for rt in rts:
                rt.finish()
            print(f"{label}: interrupted at t = {max(rt.t_done_ns for rt in rts) / 1e9:.6f} s", file=sys.stderr)
        if args.progress:
            print(f"progress {max(rt.t_done_ns for rt in rts) / 1e9:.6f}", flush=True)
    except (NodeError, ValueError) as exc:
        return _fail(str(exc))
    finally:
        if fabric is not None:
            fabric.shutdown()
        shutdown_all(run_buses.values())
    code = 0
    if group is not None:
        for rt in rts:
            rt.colocated = group.stats()
    for rt in rts:
        if args.out is not None:
            save_node_output(args.out, rt)
        print(format_realtime(rt.name, rt.realtime_stats()), file=sys.stderr)
    if group is not None:
        print(f"{label}: co-located, {group.stats()}", file=sys.stderr)
    if spec is not None:
        counts = {k: 0 for k in ("frames", "dropped", "duplicated", "reordered", "error_frames")}
        for b in {id(x): x for x in run_buses.values()}.values():
            if isinstance(b, FaultyBus):
                for k, v in b.counts.as_dict().items():
                    counts[k] += v
        print(f"{label}: injected faults {counts}", file=sys.stderr)
    for rt in rts:
        print(f"{rt.name}: done at t = {rt.t_done_ns / 1e9:.6f} s ({rt.stop_reason}), {rt.frames_sent} frames sent, "
              f"{rt.frames_received} received", file=sys.stderr)
        code = max(code, report_faults(rt))
    return code
