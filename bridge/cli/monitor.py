"""``hilbridge monitor``."""

from __future__ import annotations

import argparse
import sys

import can
import can.cli

from bridge.cli.common import config_arg, fail, harness_or_fail, port_number
from bridge.recording.format import RecordingError
from bridge.recording.live import DEFAULT_PORT, frame_buses
from bridge.recording.recorder import RunRecorder


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("monitor", help="live view of a bus: every frame's latest values, rates, load, errors")
    config_arg(m)
    can.cli.add_bus_arguments(m)
    m.add_argument("--bus", dest="harness_bus", metavar="NAME",
                   help="harness bus this channel carries (default: look IDs up on every bus)")
    m.add_argument("--once", action="store_true", help="collect for --duration (default 1 s), print once, exit")
    m.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of wall time")
    m.add_argument("--window", type=float, default=1.0, metavar="S", help="rate/load averaging window (s)")
    m.add_argument("--refresh", type=float, default=0.5, metavar="S", help="redraw period on a terminal (s)")
    m.add_argument("--live", nargs="?", type=port_number, const=DEFAULT_PORT, default=None, metavar="PORT",
                   help=f"also serve what it hears to Foxglove (WebSocket on 127.0.0.1:PORT, default {DEFAULT_PORT}; "
                        "0: any free port), decoded as a run recording is (needs the live extra)")
    m.set_defaults(func=cmd_monitor)


# --- monitor --------------------------------------------------------------------------------

def cmd_monitor(args: argparse.Namespace) -> int:
    from bridge.diagnostics.monitor import MonitorState, run_monitor

    harness = harness_or_fail(args)
    if isinstance(harness, int):
        return harness
    try:
        state = MonitorState(harness, args.harness_bus, window_s=args.window)
    except ValueError as exc:
        return fail(str(exc))
    duration = args.duration if args.duration is not None else (1.0 if args.once else None)
    try:
        bus = can.cli.create_bus_from_namespace(args)
    except (can.CanError, ValueError, OSError, ImportError) as exc:
        return fail(f"cannot open the bus: {exc}")
    title = f"{getattr(args, 'interface', '?')}:{getattr(args, 'channel', '?')}"
    live = None
    if args.live is not None:
        try:
            live = RunRecorder(None, harness=harness, experiment="monitor", live_port=args.live)
        except (RecordingError, ValueError) as exc:
            bus.shutdown()
            return fail(str(exc))
        print(f"live view: {live.live_url} (Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr,
              flush=True)
        bus_of = frame_buses(harness, args.harness_bus)
        default_bus = args.harness_bus or harness.buses[0].name

        def tap(msg: can.Message) -> None:
            live.on_frame(bus_of.get((msg.arbitration_id, msg.is_extended_id), default_bus), msg)
    try:
        with bus:
            run_monitor(bus, state, duration_s=duration, interactive=False if args.once else None,
                        refresh_s=args.refresh, title=title, tap=tap if live is not None else None)
    finally:
        if live is not None:
            live.abort("the monitor stopped")
    return 0
