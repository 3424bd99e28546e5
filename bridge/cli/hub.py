"""``hilbridge hub``."""

from __future__ import annotations

import argparse
import logging
import os
import stat
import sys
from pathlib import Path

from bridge.cli.common import LOG_LEVELS, fail, port_number, setup_logging
from bridge.transports.hub import (
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_BAD_LINES,
    DEFAULT_MAX_CLIENTS,
    DEFAULT_QUEUE_BYTES,
    HubServer,
    format_address,
)
from protocols.socketcand import DEFAULT_PORT, TOKEN_ENV

_MAKE_TOKEN = (
    "python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > hub.token && chmod 600 hub.token"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    hub = subparsers.add_parser(
        "hub",
        help="run the kernel-free CAN hub (socketcand raw-mode protocol, vcan semantics)",
        description=(
            "Kernel-free CAN bus server: every frame goes to every other client of the same "
            "channel, in order. python-can's stock 'socketcand' interface and the project's "
            "'hilbridge' interface (CAN FD) connect to it. One stdout line 'hub: HOST:PORT' per "
            "listening address, the first one first. Beyond loopback, see --allow and "
            "--token-file (docs/transports.md, threat model)."
        ),
    )
    hub.add_argument(
        "--host",
        default="127.0.0.1",
        help="address or host name to bind (default: 127.0.0.1, loopback only; '' = every "
        "interface); every non-loopback address is warned about",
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
        "--queue-bytes",
        type=byte_count,
        default=DEFAULT_QUEUE_BYTES,
        metavar="N[k|M]",
        help="bytes (frames and replies) waiting for a client that does not read before it is "
        f"disconnected (default {DEFAULT_QUEUE_BYTES >> 20}M)",
    )
    hub.add_argument(
        "--max-bad-lines",
        type=positive_int,
        default=DEFAULT_MAX_BAD_LINES,
        metavar="N",
        help=f"malformed commands tolerated per connection (default {DEFAULT_MAX_BAD_LINES})",
    )
    hub.add_argument(
        "--max-clients",
        type=positive_int,
        default=None,
        metavar="N",
        help=f"connections at most (default {DEFAULT_MAX_CLIENTS}, fewer if `ulimit -n` is "
        "lower); when full, the oldest connection without a channel makes room",
    )
    hub.add_argument(
        "--idle-timeout",
        type=positive_float,
        default=DEFAULT_IDLE_TIMEOUT_S,
        metavar="SECONDS",
        help="close a connection that opens no channel within this time "
        f"(default {DEFAULT_IDLE_TIMEOUT_S:g})",
    )
    hub.add_argument(
        "--allow",
        nargs="+",
        default=[],
        metavar="CIDR",
        help="only hosts in these networks may connect, e.g. 192.168.7.0/24 127.0.0.1 (list "
        "loopback too if local clients should connect)",
    )
    hub.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="clients must present the token in FILE (mode 0600) first; default: "
        f"${TOKEN_ENV} if set. The hilbridge interface reads ${TOKEN_ENV}; stock socketcand "
        "clients are refused",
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


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite, got {text}")
    return value


def byte_count(text: str) -> int:
    """``4194304``, ``4096k`` or ``4M`` (binary multiples)."""
    scale = {"k": 1 << 10, "K": 1 << 10, "m": 1 << 20, "M": 1 << 20}.get(text[-1:], 1)
    digits = text[:-1] if scale != 1 else text
    if not digits.isdigit() or len(digits) > 12:
        raise argparse.ArgumentTypeError(f"{text!r} is not a byte count (e.g. 4194304, 4096k, 4M)")
    return int(digits) * scale


def read_token(path: Path | None) -> str | None:
    """The token from ``path`` (first line), else from the environment; None if neither.

    Raises ValueError with the next step for a missing, unreadable or empty file.
    """
    if path is None:
        return os.environ.get(TOKEN_ENV) or None
    try:
        mode = path.stat().st_mode
        lines = path.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--token-file {path}: {exc}; create one with: {_MAKE_TOKEN}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        logging.getLogger("bridge.transports.hub").warning(
            "hub: --token-file %s can be read by other users (mode %o): chmod 600 it",
            path, stat.S_IMODE(mode),
        )
    token = lines[0].strip() if lines else ""
    if not token:
        raise ValueError(f"--token-file {path} is empty; create one with: {_MAKE_TOKEN}")
    return token


def _write_ready_file(path: Path, text: str) -> None:
    """Write atomically so a watcher never reads half a line."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, path)


def _run_hub(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        server = HubServer(
            args.host,
            args.port,
            echo=args.echo,
            queue_bytes=args.queue_bytes,
            max_bad_lines=args.max_bad_lines,
            max_clients=args.max_clients,
            idle_timeout_s=args.idle_timeout,
            allow=args.allow,
            token=read_token(args.token_file),
        )
    except ValueError as exc:
        return fail(str(exc))

    def ready(addresses: list[tuple[str, int]]) -> None:
        shown = [format_address(host, port) for host, port in addresses]
        for address in shown:
            print(f"hub: {address}", flush=True)
        if args.ready_file is not None:
            _write_ready_file(args.ready_file, shown[0])
        logging.getLogger("bridge.transports.hub").info(
            "hub listening on %s (echo %s, queue %d bytes per client, at most %d clients%s%s)",
            ", ".join(shown),
            "on" if args.echo else "off",
            args.queue_bytes,
            server.max_clients,
            ", allow " + " ".join(args.allow) if args.allow else "",
            ", token required" if server.token_required else "",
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
