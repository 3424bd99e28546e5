"""``hilbridge node``."""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import can.cli

from bridge.cli.common import add_param_args, fail, port_number
from bridge.experiments.registry import EXPERIMENTS, experiment_rig
from bridge.rig.config import parse_sets
from bridge.runtime.os_rt import process_age_s
from bridge.transports.busmap import map_from_args
from firmware_sim.base import ParamError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("node", help="run one device alone on a bus (its own process, or against real hardware)")
    p.add_argument("device", help="node name: pmac, daq, machine (or feed_drive for the feed-drive rig); with "
                                  "--realtime a comma list runs those devices co-located in this process")
    can.cli.add_bus_arguments(p)
    p.add_argument("--bus", action="append", default=[], metavar="NAME=CHANNEL",
                   help="put harness bus NAME on CHANNEL (default: all buses on --channel)")
    p.add_argument("--experiment", default="linear-groove", choices=sorted(EXPERIMENTS),
                   help="experiment whose rig this node belongs to (default linear-groove)")
    add_param_args(p)
    p.add_argument("--out", type=Path, help="write logs (NAME.logs/, one .npy per column, as the node runs), "
                   "the frames it sent (NAME.traffic/) and statistics (NAME.json) here")
    p.add_argument("--progress", action="store_true",
                   help="print 'ready' when on the bus, then 'progress T' lines (simulated seconds)")
    p.add_argument("--host-link", choices=["pty", "tcp", "both"], default=None,
                   help="pmac only: serve its PMAC-style ASCII host link on a pseudo-terminal (first stdout line "
                        "'pty: /dev/pts/N') and/or loopback TCP ('tcp: 127.0.0.1:N'); sets pmac.autostart=false "
                        "and pmac.hold_after_end=true unless given with --set (docs/pmac-host-link.md)")
    p.add_argument("--host-link-port", type=port_number, default=0, metavar="N",
                   help="TCP port of the host link (default 0: any free port, printed)")
    p.add_argument("--host-link-pace", type=float, default=1.0, metavar="X",
                   help="with --host-link: at most X simulated seconds per wall second (default 1 = real time; "
                        "0 = as fast as the inputs allow)")
    from bridge.cli.common import add_node_args
    add_node_args(p)
    p.set_defaults(func=cmd_node)


def cmd_node(args: argparse.Namespace) -> int:
    from bridge.rig.node_process import keep_logs, report_faults, save_node_output
    from bridge.runtime.node import NodeRuntime
    from bridge.transports.virtual import shutdown_all

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    host_link = getattr(args, "host_link", None)
    if host_link is not None and args.device != "pmac":
        return fail(f"--host-link is the PMAC's terminal: run it with `hilbridge node pmac`, not {args.device!r}")
    if host_link is not None and not (args.host_link_pace >= 0):
        return fail(f"--host-link-pace must be >= 0 (0 = as fast as the inputs allow), got {args.host_link_pace}")
    try:
        values = parse_sets(args.sets)
        if host_link is not None:  # the host starts programs, and the controller stays up after them
            values.setdefault("pmac.autostart", "false")
            values.setdefault("pmac.hold_after_end", "true")
        from bridge.cli.common import prepare_config

        config, hardware = prepare_config(args.config)  # a [hardware] table is for real time
        if hardware.devices and not args.realtime:
            return fail(f"{args.config} maps devices to interfaces ([hardware]): that needs --realtime")
        rig = experiment_rig(args.experiment, config=config, values=values)
    except (ParamError, ValueError) as exc:
        return fail(str(exc))
    if "," in args.device and not args.realtime:
        return fail(f"{args.device!r}: several devices in one process (co-located) run in real time: add --realtime")
    for device in args.device.split(","):
        if device not in rig.spec.devices:
            return fail(f"no device {device!r} in this rig (devices: {', '.join(rig.spec.devices)})")
    if args.realtime:
        from bridge.rig.node_process import run_realtime_node

        return run_realtime_node(args, rig, hardware)
    if "interface" not in args:
        return fail("give the bus: --interface … --channel … (e.g. -i socketcan -c vcan0)")
    kwargs = dict(getattr(args, "bus_kwargs", {}) or {})
    for key in ("bitrate", "data_bitrate"):
        if key in args:
            kwargs[key] = getattr(args, key)
    try:
        busmap = map_from_args(rig.harness, args.interface, getattr(args, "channel", None), args.bus, kwargs)
        buses = busmap.open(rig.harness, rig.harness.buses_of(args.device))
    except Exception as exc:
        return fail(f"cannot open the buses for {args.device}: {exc}")
    try:
        # A PMAC serving its host link waits for its peers for as long as it serves (alone, if need be).
        rt = NodeRuntime(rig.make_device(args.device), rig.harness, buses,
                         input_timeout_s=rig.params.f("run.input_timeout_s"),
                         heartbeat_hz=rig.params.f("node.heartbeat_hz"),
                         boot_timeout_s=math.inf if host_link is not None else rig.params.f("run.boot_timeout_s"),
                         booted_s=process_age_s())
        keep_logs(rt, args.out)
        last = [0.0]

        def progress(t_ns: int) -> None:
            if args.progress and t_ns / 1e9 - last[0] >= 0.05:
                last[0] = t_ns / 1e9
                print(f"progress {last[0]:.3f}", flush=True)

        link = None
        if host_link is not None:
            from bridge.runtime.host_link import HostLink, HostLinkError, Pacer

            link = HostLink.for_node(rt)
            try:
                if host_link in ("pty", "both"):
                    print(f"pty: {link.open_pty()}", flush=True)
                if host_link in ("tcp", "both"):
                    host, port = link.open_tcp(args.host_link_port)
                    print(f"tcp: {host}:{port}", flush=True)
            except HostLinkError as exc:
                link.close()
                return fail(str(exc))
            if args.host_link_pace > 0:
                Pacer(rt.call_soon, lambda: rt.t_done_ns, args.host_link_pace).start()
            peers = sorted({p for ps in rt.peers().values() for p in ps})
            print(f"{args.device}: the host link serves now; the run starts once {', '.join(peers)} "
                  "are on the bus (Ctrl-C ends)", file=sys.stderr, flush=True)
        if args.progress:  # built and on its buses: what the orchestrator's start-up progress counts
            print("ready", flush=True)
        try:
            rt.run(progress)
        except KeyboardInterrupt:
            if link is None:
                raise
            print(f"{args.device}: interrupted at t = {rt.t_done_ns / 1e9:.6f} s", file=sys.stderr)
        finally:
            if link is not None:
                link.close()
        if args.progress:
            print(f"progress {rt.t_done_ns / 1e9:.6f}", flush=True)
    finally:
        shutdown_all(buses.values())
    if args.out is not None:
        save_node_output(args.out, rt)
    print(f"{args.device}: done at t = {rt.t_done_ns / 1e9:.6f} s, {rt.frames_sent} frames sent, "
          f"{rt.frames_received} received", file=sys.stderr)
    return report_faults(rt)
