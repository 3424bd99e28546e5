"""``hilbridge slcan-adapter``."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Any

import can.cli

from bridge.cli.common import LOG_LEVELS, port_number, setup_logging


def register(subparsers: argparse._SubParsersAction) -> None:
    slcan = subparsers.add_parser(
        "slcan-adapter",
        help="emulate an SLCAN (Lawicel/CANable) adapter on a pty, bridged to a python-can bus",
        description=(
            "Creates a pseudo-terminal that python-can's stock 'slcan' interface opens like a "
            "CANable, bridged to the bus given by the bus arguments. The first stdout line is "
            "'pty: /dev/pts/N'; with --tcp-port the second is 'tcp: socket://127.0.0.1:PORT'."
        ),
    )
    can.cli.add_bus_arguments(slcan)
    slcan.add_argument(
        "--tcp-port",
        type=port_number,
        default=None,
        help="also serve SLCAN on 127.0.0.1:PORT (0: any free port)",
    )
    slcan.add_argument("--log-level", choices=LOG_LEVELS, default="info")
    slcan.set_defaults(func=_run_slcan_adapter)


def _run_slcan_adapter(args: argparse.Namespace) -> int:
    import can
    import can.cli

    from bridge.transports.slcan_adapter import SlcanAdapter

    setup_logging(args.log_level)
    try:
        bus = can.cli.create_bus_from_namespace(args)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__
        print(f"hilbridge slcan-adapter: cannot open the bus: {cause or exc}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    adapter = SlcanAdapter(bus, tcp_port=args.tcp_port)
    try:
        try:
            path = adapter.start()
        except OSError as exc:
            print(f"hilbridge slcan-adapter: cannot start: {exc}", file=sys.stderr)
            return 1
        print(f"pty: {path}", flush=True)
        if adapter.tcp_port is not None:
            print(f"tcp: socket://127.0.0.1:{adapter.tcp_port}", flush=True)
        logging.getLogger("bridge.transports.slcan_adapter").info(
            "SLCAN adapter on %s bridging %s", path, bus.channel_info
        )
        while not stop.wait(0.5):
            if adapter.bus_error is not None:
                print(
                    f"hilbridge slcan-adapter: the bus failed: {adapter.bus_error}", file=sys.stderr
                )
                return 1
    finally:
        adapter.stop()
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
