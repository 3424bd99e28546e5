"""``hilbridge hub``."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from bridge.cli.common import LOG_LEVELS, port_number, setup_logging
from bridge.transports.hub import (
    DEFAULT_MAX_BAD_LINES,
    DEFAULT_QUEUE_FRAMES,
    HubServer,
    format_address,
)
from protocols.socketcand import DEFAULT_PORT


def register(subparsers: argparse._SubParsersAction) -> None:
    hub = subparsers.add_parser(
        "hub",
        help="run the kernel-free CAN hub (socketcand raw-mode protocol, vcan semantics)",
        description=(
            "Kernel-free CAN bus server: every frame goes to every other client of the same "
            "channel, in order. python-can's stock 'socketcand' interface and the project's "
            "'hilbridge' interface (CAN FD) connect to it. The first stdout line is "
            "'hub: HOST:PORT'."
        ),
    )
    hub.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1, loopback only)"
    )
    hub.add_argument(
        "--port",
        type=port_number,
        default=DEFAULT_PORT,
        help=f"TCP port (default {DEFAULT_PORT}; 0: any free port)",
    )
    hub.add_argument(
        "--echo",
        action="store_true",
        help="send every client its own frames back (clients can override)",
    )
    hub.add_argument(
        "--queue-frames",
        type=positive_int,
        default=DEFAULT_QUEUE_FRAMES,
        metavar="N",
        help=f"frames held for a client that does not read before it is disconnected (default {DEFAULT_QUEUE_FRAMES})",
    )
    hub.add_argument(
        "--max-bad-lines",
        type=positive_int,
        default=DEFAULT_MAX_BAD_LINES,
        metavar="N",
        help=f"malformed commands tolerated per connection (default {DEFAULT_MAX_BAD_LINES})",
    )
    hub.add_argument("--ready-file", type=Path, help="write HOST:PORT to this file once listening")
    hub.add_argument("--log-level", choices=LOG_LEVELS, default="info")
    hub.set_defaults(func=_run_hub)


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _write_ready_file(path: Path, text: str) -> None:
    """Write atomically so a watcher never reads half a line."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, path)


def _run_hub(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    server = HubServer(
        args.host,
        args.port,
        echo=args.echo,
        queue_frames=args.queue_frames,
        max_bad_lines=args.max_bad_lines,
    )

    def ready(host: str, port: int) -> None:
        address = format_address(host, port)
        print(f"hub: {address}", flush=True)
        if args.ready_file is not None:
            _write_ready_file(args.ready_file, address)
        logging.getLogger("bridge.transports.hub").info(
            "hub listening on %s (echo %s, queue %d frames per client)",
            address,
            "on" if args.echo else "off",
            args.queue_frames,
        )

    try:
        server.run_forever(ready)
    except OSError as exc:
        print(
            f"hilbridge hub: cannot listen on {format_address(args.host, args.port)}: {exc}. "
            "Pick another --port (0 = any free port).",
            file=sys.stderr,
        )
        return 1
    return 0
