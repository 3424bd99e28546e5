"""One node's process: ``hilbridge node DEVICE`` in real time, and writing its output for the orchestrator."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bridge.rig.hardware import Hardware, Role, load_hardware
from bridge.runtime.node import NodeRuntime
from bridge.runtime.results import EXIT_FAULT, json_text
from firmware_sim.base import ParamError


def save_node_output(out: Path, rt: NodeRuntime) -> None:
    """What ``hilbridge node --out DIR`` leaves: DIR/NAME.npz (logs) and DIR/NAME.json (stats)."""
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / f"{rt.name}.npz", **rt.device.logs())  # type: ignore[arg-type]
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


def _open_node_buses(args: argparse.Namespace, rig: Any, hardware: Hardware) -> dict[str, Any]:
    from bridge.transports.busmap import map_from_args
    from bridge.transports.reconnect import open_buses

    device = args.device
    if hardware.role(device) is Role.INTERFACE:
        return hardware.open(rig.harness, device)
    if "interface" not in args:
        raise ValueError("give the bus: --interface … --channel … (e.g. -i socketcan -c vcan0), or a [hardware] "
                         f"table for {device!r} (--hardware FILE)")
    kwargs = dict(getattr(args, "bus_kwargs", {}) or {})
    for key in ("bitrate", "data_bitrate"):
        if key in args:
            kwargs[key] = getattr(args, key)
    busmap = map_from_args(rig.harness, args.interface, getattr(args, "channel", None), args.bus, kwargs)
    return open_buses(busmap, rig.harness, rig.harness.buses_of(device))


def run_realtime_node(args: argparse.Namespace, rig: Any, hardware: Hardware | None = None) -> int:
    """``hilbridge node DEVICE --realtime``: the node loop, its outputs and its report."""
    from bridge.rig.node_process import save_node_output
    from bridge.runtime.epoch import read_epoch
    from bridge.runtime.node import NodeError
    from bridge.runtime.os_rt import set_rt_priority, warm_up
    from bridge.runtime.realtime import RealtimeRuntime, format_realtime
    from bridge.transports.faults import FaultSpec, FaultSpecError, FaultyBus
    from bridge.transports.virtual import shutdown_all

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    if getattr(args, "host_link", None) is not None:
        return _fail("--host-link serves the PMAC in virtual time; it is not available with --realtime")
    try:
        hw = load_hardware(args.hardware) if args.hardware is not None else (hardware or Hardware())
        spec = FaultSpec.parse(args.faults) if args.faults else None
    except (ParamError, FaultSpecError) as exc:
        return _fail(str(exc))
    epoch: int | None = None
    if args.epoch_ns not in (None, "-"):
        try:
            epoch = int(args.epoch_ns)
        except ValueError:
            return _fail(f"--epoch-ns expects CLOCK_MONOTONIC ns or '-', got {args.epoch_ns!r}")
    if args.cycle_us is not None and not args.cycle_us > 0:
        return _fail(f"--cycle-us must be > 0, got {args.cycle_us}")
    try:
        buses = _open_node_buses(args, rig, hw)
    except Exception as exc:  # report any backend's failure to open, with its own words
        from bridge.rig.hardware import BusConfig, explain_open_error

        iface = getattr(args, "interface", "?")
        hint = explain_open_error(BusConfig(str(iface), str(getattr(args, "channel", "?"))), exc)
        return _fail(f"cannot open the buses for {args.device}: {hint}")
    infos = {id(b): b.channel_info for b in buses.values()}
    print(f"{args.device}: buses: {'; '.join(infos.values())}", file=sys.stderr, flush=True)
    run_buses = dict(buses)
    if spec is not None:
        ids = {w.can_id for w in rig.harness.outputs_of(args.device)}
        wrapped: dict[int, FaultyBus] = {}
        for name, b in buses.items():
            if id(b) not in wrapped:
                wrapped[id(b)] = FaultyBus(b, spec, ids=ids)
            run_buses[name] = wrapped[id(b)]
    kwargs: dict[str, Any] = {"input_timeout_s": rig.params.f("run.input_timeout_s"),
                              "heartbeat_hz": rig.params.f("node.heartbeat_hz")}
    if args.heartbeat_misses is not None:
        kwargs["heartbeat_misses"] = args.heartbeat_misses
    if args.spin_us is not None:
        if not args.spin_us >= 0:
            return _fail(f"--spin-us must be >= 0, got {args.spin_us}")
        kwargs["spin_ns"] = round(args.spin_us * 1e3)
    try:
        rt = RealtimeRuntime(rig.make_device(args.device), rig.harness, run_buses, epoch_ns=epoch,
                             cycle_ns=None if args.cycle_us is None else round(args.cycle_us * 1e3),
                             max_duration_s=args.max_duration, **kwargs)
        warm_up(rt.device)  # before 'ready': lazily built tables would cost the first cycles
        if args.rt_priority is not None:
            set_rt_priority(args.rt_priority)
        if args.epoch_ns == "-":
            rt.epoch_ns = read_epoch()
        last = [0.0]

        def progress(t_ns: int) -> None:
            if args.progress and t_ns / 1e9 - last[0] >= 0.05:
                last[0] = t_ns / 1e9
                print(f"progress {last[0]:.3f}", flush=True)

        try:
            rt.run(progress)
        except KeyboardInterrupt:
            rt.finish()
            print(f"{args.device}: interrupted at t = {rt.t_done_ns / 1e9:.6f} s", file=sys.stderr)
        if args.progress:
            print(f"progress {rt.t_done_ns / 1e9:.6f}", flush=True)
    except NodeError as exc:
        return _fail(str(exc))
    finally:
        shutdown_all(run_buses.values())
    if args.out is not None:
        save_node_output(args.out, rt)
    print(format_realtime(args.device, rt.realtime_stats()), file=sys.stderr)
    if spec is not None:
        counts = {k: 0 for k in ("frames", "dropped", "duplicated", "reordered", "error_frames")}
        for b in {id(x): x for x in run_buses.values()}.values():
            if isinstance(b, FaultyBus):
                for k, v in b.counts.as_dict().items():
                    counts[k] += v
        print(f"{args.device}: injected faults {counts}", file=sys.stderr)
    print(f"{args.device}: done at t = {rt.t_done_ns / 1e9:.6f} s ({rt.stop_reason}), {rt.frames_sent} frames sent, "
          f"{rt.frames_received} received", file=sys.stderr)
    return report_faults(rt)
