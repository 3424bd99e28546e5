"""Bus throughput and one-way latency per transport, one sender process -> one receiver process.

    python benchmarks/bus_throughput.py            # all transports, ~30-60 s
    python benchmarks/bus_throughput.py --only hub+hilbridge --frames 50000

For each transport:

1. warm-up: the sender repeats a marker frame until the receiver has seen one (so joins,
   the hub's handshake hold for stock socketcand clients, pty start-up are all over);
2. flood: the sender sends ``--frames`` frames as fast as it can; throughput is
   frames received / (last receive time - first send time);
3. paced: ``--paced-frames`` frames at ``--paced-rate-hz``; one-way latency p50/p99 from
   those (receive ``time.perf_counter_ns`` minus the send time carried in the payload: the
   two processes share CLOCK_MONOTONIC).

Payload (8 bytes, or 64 for the FD row): sequence number u32 LE, send time (low 32 bits of
perf_counter_ns) u32 LE. Order and losses are checked from the sequence numbers.

Topologies: ``virtual`` is python-can's in-process bus, so its sender and receiver are two
threads of one process (the baseline the ratio column refers to); the hub runs as a
``hilbridge hub`` process; ``slcan`` is stock slcan client -> pty -> adapter -> adapter ->
pty -> stock slcan client with both adapters in one helper process on a virtual bus;
``remote`` is python-can-remote's WebSocket server (``can_remote``) serving a virtual bus.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import multiprocessing as mp
import os
import platform
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.synchronize import Event as MpEvent
from pathlib import Path
from typing import Any

import can

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

WARMUP_ID = 0x7F0
FLOOD_ID = 0x100
PACED_ID = 0x101
_PAYLOAD = struct.Struct("<II")
_MASK32 = 0xFFFFFFFF


@dataclass
class Spec:
    """One transport: how to start its servers and the bus kwargs of both ends."""

    name: str
    frames: int  # default flood size (slow transports get fewer so a run stays short)
    fd_bytes: int = 0  # 0: classic 8-byte frames; else FD payload length
    servers: (
        Callable[[], contextlib.AbstractContextManager[tuple[dict[str, Any], dict[str, Any]]]]
        | None
    ) = None
    note: str = ""


@dataclass
class Result:
    name: str
    frames_sent: int = 0
    frames_received: int = 0
    in_order: bool = True
    frames_per_s: float = 0.0
    p50_us: float = float("nan")
    p99_us: float = float("nan")
    error: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


# -- the two ends ----------------------------------------------------------------------------


def _message(arbitration_id: int, seq: int, fd_bytes: int) -> can.Message:
    payload = _PAYLOAD.pack(seq & _MASK32, time.perf_counter_ns() & _MASK32)
    if fd_bytes:
        return can.Message(
            arbitration_id=arbitration_id,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=payload + bytes(fd_bytes - len(payload)),
        )
    return can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=payload)


def _quiet_python_can() -> None:
    # python-can's socketcand client logs a warning for every read that ends mid-frame
    logging.getLogger("can").setLevel(logging.ERROR)


def sender_main(
    kwargs: dict[str, Any],
    n_flood: int,
    n_paced: int,
    rate_hz: float,
    fd_bytes: int,
    ev: dict[str, MpEvent],
) -> None:
    _quiet_python_can()
    bus = can.Bus(**kwargs)
    try:
        ev["rx_ready"].wait(30)
        seq = 0
        while not ev["warm"].is_set():  # until the receiver has seen one frame
            bus.send(_message(WARMUP_ID, seq, fd_bytes))
            seq += 1
            ev["warm"].wait(0.01)
        for i in range(n_flood):
            bus.send(_message(FLOOD_ID, i, fd_bytes))
        ev["flood_sent"].set()
        ev["flood_done"].wait(60)
        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        for i in range(n_paced):
            t_next += period
            left = t_next - time.perf_counter()
            if left > 0:
                time.sleep(
                    left
                )  # sleeping (not spinning) lets the virtual bus's receiver thread run
            bus.send(_message(PACED_ID, i, fd_bytes))
        ev["paced_sent"].set()
        ev["done"].wait(60)
    finally:
        bus.shutdown()


def _collect(
    bus: can.BusABC, arbitration_id: int, n: int, sent: MpEvent, ev_warm: MpEvent | None
) -> list[tuple[int, int, int]]:
    """(seq, send_ns_low32, recv_ns) per frame with ``arbitration_id``, until ``n`` or silence."""
    out: list[tuple[int, int, int]] = []
    last = time.monotonic()
    while len(out) < n:
        msg = bus.recv(timeout=0.1)
        now_ns = time.perf_counter_ns()
        if msg is None:
            if sent.is_set() and time.monotonic() - last > 1.0:
                break  # the sender is done and nothing came for 1 s: the rest was lost
            if time.monotonic() - last > 30:
                break
            continue
        last = time.monotonic()
        if msg.arbitration_id != arbitration_id:
            if msg.arbitration_id == WARMUP_ID and ev_warm is not None:
                ev_warm.set()
            continue
        seq, t_low = _PAYLOAD.unpack_from(msg.data)
        out.append((seq, t_low, now_ns))
    return out


def receiver_main(
    kwargs: dict[str, Any], n_flood: int, n_paced: int, ev: dict[str, MpEvent], results: Any
) -> None:
    _quiet_python_can()
    bus = can.Bus(**kwargs)
    try:
        ev["rx_ready"].set()
        flood = _collect(bus, FLOOD_ID, n_flood, ev["flood_sent"], ev["warm"])
        ev["flood_done"].set()
        paced = _collect(bus, PACED_ID, n_paced, ev["paced_sent"], None)
        results.put((flood, paced))
    finally:
        ev["done"].set()
        bus.shutdown()


def _latency_ns(rows: list[tuple[int, int, int]]) -> list[int]:
    return sorted((recv - t_low) & _MASK32 for _, t_low, recv in rows)


def _percentile(sorted_values: list[int], q: float) -> float:
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return float(sorted_values[k])


def _summarise(
    name: str, n_flood: int, flood: list[tuple[int, int, int]], paced: list[tuple[int, int, int]]
) -> Result:
    r = Result(name, frames_sent=n_flood, frames_received=len(flood))
    seqs = [s for s, _, _ in flood]
    r.in_order = seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    if flood:
        _, first_low, first_recv = flood[0]
        first_sent_ns = first_recv - ((first_recv - first_low) & _MASK32)
        span = flood[-1][2] - first_sent_ns
        r.frames_per_s = len(flood) / (span / 1e9) if span > 0 else float("nan")
    lat = _latency_ns(paced)
    r.p50_us = _percentile(lat, 0.50) / 1e3
    r.p99_us = _percentile(lat, 0.99) / 1e3
    r.extra["paced_received"] = len(paced)
    return r


def _events(ctx: Any) -> dict[str, MpEvent]:
    return {
        k: ctx.Event()
        for k in ("rx_ready", "warm", "flood_sent", "flood_done", "paced_sent", "done")
    }


def run_two_processes(
    spec: Spec, tx: dict[str, Any], rx: dict[str, Any], n_flood: int, n_paced: int, rate_hz: float
) -> Result:
    ctx = mp.get_context("fork")
    ev = _events(ctx)
    results = ctx.Queue()
    p_rx = ctx.Process(target=receiver_main, args=(rx, n_flood, n_paced, ev, results))
    p_tx = ctx.Process(target=sender_main, args=(tx, n_flood, n_paced, rate_hz, spec.fd_bytes, ev))
    p_rx.start()
    p_tx.start()
    try:
        flood, paced = results.get(timeout=120)
    except Exception as exc:  # the child died: report, do not hang
        return Result(
            spec.name,
            frames_sent=n_flood,
            error=f"no result ({exc!r}); exit codes rx={p_rx.exitcode} tx={p_tx.exitcode}",
        )
    finally:
        for p in (p_tx, p_rx):
            p.join(30)
            if p.is_alive():
                p.terminate()
    return _summarise(spec.name, n_flood, flood, paced)


def _virtual_in_threads(
    spec: Spec, n_flood: int, n_paced: int, rate_hz: float, results: Any
) -> None:
    """python-can ``virtual`` only works inside one process: two threads there."""
    ev: dict[str, Any] = {
        k: threading.Event()
        for k in ("rx_ready", "warm", "flood_sent", "flood_done", "paced_sent", "done")
    }
    kwargs: dict[str, Any] = {"interface": "virtual", "channel": "bench"}
    rx_bus = can.Bus(**kwargs)
    out: list[Any] = []

    def rx() -> None:
        ev["rx_ready"].set()
        flood = _collect(rx_bus, FLOOD_ID, n_flood, ev["flood_sent"], ev["warm"])
        ev["flood_done"].set()
        paced = _collect(rx_bus, PACED_ID, n_paced, ev["paced_sent"], None)
        out.append((flood, paced))
        ev["done"].set()

    t = threading.Thread(target=rx)
    t.start()
    sender_main(kwargs, n_flood, n_paced, rate_hz, spec.fd_bytes, ev)
    t.join()
    rx_bus.shutdown()
    results.put(out[0])


def run_virtual(spec: Spec, n_flood: int, n_paced: int, rate_hz: float) -> Result:
    ctx = mp.get_context("fork")
    results = ctx.Queue()
    p = ctx.Process(target=_virtual_in_threads, args=(spec, n_flood, n_paced, rate_hz, results))
    p.start()
    flood, paced = results.get(timeout=120)
    p.join(30)
    return _summarise(spec.name, n_flood, flood, paced)


# -- servers -----------------------------------------------------------------------------


@contextlib.contextmanager
def hub_process() -> Iterator[int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "hub", "--port", "0", "--log-level", "warning"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if not line.startswith("hub: "):
            raise RuntimeError(f"hub did not start: {line!r}")
        yield int(line.rsplit(":", 1)[1])
    finally:
        proc.terminate()
        proc.wait(10)


def _hub_servers(
    interface: str, fd: bool
) -> Callable[[], contextlib.AbstractContextManager[tuple[dict[str, Any], dict[str, Any]]]]:
    @contextlib.contextmanager
    def servers() -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        with hub_process() as port:
            if interface == "socketcand":
                kw: dict[str, Any] = {
                    "interface": "socketcand",
                    "channel": "bench",
                    "host": "127.0.0.1",
                    "port": port,
                }
            else:
                kw = {
                    "interface": "hilbridge",
                    "channel": "bench",
                    "host": "127.0.0.1",
                    "port": port,
                    "fd": fd,
                }
            yield kw, dict(kw)

    return servers


def _slcan_helper(paths: Any, stop: MpEvent) -> None:
    from bridge.transports.slcan_adapter import SlcanAdapter

    buses = [can.Bus(interface="virtual", channel="slcan-bench") for _ in range(2)]
    adapters = [SlcanAdapter(b) for b in buses]
    paths.put([a.start() for a in adapters])
    stop.wait(600)
    for a in adapters:
        a.stop()
    for b in buses:
        b.shutdown()


@contextlib.contextmanager
def _slcan_servers() -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    ctx = mp.get_context("fork")
    paths, stop = ctx.Queue(), ctx.Event()
    p = ctx.Process(target=_slcan_helper, args=(paths, stop))
    p.start()
    try:
        a, b = paths.get(timeout=30)
        base = {"interface": "slcan", "sleep_after_open": 0, "bitrate": 1_000_000}
        yield {**base, "channel": a}, {**base, "channel": b}
    finally:
        stop.set()
        p.join(10)


def _remote_helper(ports: Any) -> None:
    logging.disable(logging.INFO)
    from can_remote.server import RemoteServer

    server = RemoteServer("127.0.0.1", 0, channel="remote-bench", interface="virtual")
    ports.put(server.server_port)
    server.serve_forever()


@contextlib.contextmanager
def _remote_servers() -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    ctx = mp.get_context("fork")
    ports = ctx.Queue()
    p = ctx.Process(target=_remote_helper, args=(ports,), daemon=True)
    p.start()
    try:
        port = ports.get(timeout=30)
        kw = {"interface": "remote", "channel": f"ws://127.0.0.1:{port}/"}
        yield kw, dict(kw)
    finally:
        p.terminate()
        p.join(10)


@contextlib.contextmanager
def _vcan_servers() -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    kw = {"interface": "socketcan", "channel": "vcan0"}
    yield kw, dict(kw)


def vcan_reason() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "no AF_CAN in this Python"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind(("vcan0",))
    except OSError as exc:
        return f"vcan0 unavailable ({exc})"
    return None


def remote_reason() -> str | None:
    try:
        import can_remote  # noqa: F401
    except ImportError:
        return "python-can-remote not installed (pip install python-can-remote)"
    return None


SPECS = [
    Spec("virtual", 50_000, note="python-can in-process bus; two threads of one process"),
    Spec(
        "hub+socketcand",
        50_000,
        servers=_hub_servers("socketcand", False),
        note="hub process, python-can stock socketcand client",
    ),
    Spec(
        "hub+hilbridge",
        50_000,
        servers=_hub_servers("hilbridge", False),
        note="hub process, hilbridge interface, classic 8 B",
    ),
    Spec(
        "hub+hilbridge FD64",
        50_000,
        fd_bytes=64,
        servers=_hub_servers("hilbridge", True),
        note="hub process, hilbridge interface, FD 64 B + BRS",
    ),
    Spec(
        "slcan pty",
        5_000,
        servers=_slcan_servers,
        note="stock slcan -> pty -> adapter -> adapter -> pty -> stock slcan",
    ),
    Spec("socketcan vcan0", 50_000, servers=_vcan_servers, note="Linux kernel vcan"),
    Spec(
        "python-can-remote",
        20_000,
        servers=_remote_servers,
        note="can_remote WebSocket server on a virtual bus",
    ),
]


def run(spec: Spec, frames: int | None, paced: int, rate_hz: float) -> Result:
    n = frames if frames is not None else spec.frames
    if spec.name.startswith("socketcan") and (why := vcan_reason()):
        return Result(spec.name, error=f"skipped: {why}")
    if spec.name == "python-can-remote" and (why := remote_reason()):
        return Result(spec.name, error=f"skipped: {why}")
    if spec.servers is None:
        return run_virtual(spec, n, paced, rate_hz)
    try:
        with spec.servers() as (tx, rx):
            return run_two_processes(spec, tx, rx, n, paced, rate_hz)
    except Exception as exc:
        return Result(spec.name, frames_sent=n, error=f"failed: {exc!r}")


def format_table(results: list[Result]) -> str:
    base = next(
        (r.frames_per_s for r in results if r.name == "virtual" and not r.error), float("nan")
    )
    lines = [
        "| transport | frames | received | in order | frames/s | x virtual | latency p50 (µs) | latency p99 (µs) |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in results:
        if r.error:
            lines.append(f"| {r.name} | | | | {r.error} | | | |")
            continue
        lines.append(
            f"| {r.name} | {r.frames_sent} | {r.frames_received} | {'yes' if r.in_order else 'NO'} | "
            f"{r.frames_per_s:,.0f} | {r.frames_per_s / base:.2f} | {r.p50_us:,.0f} | {r.p99_us:,.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--only",
        action="append",
        metavar="NAME",
        help=f"run only these ({', '.join(s.name for s in SPECS)})",
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="flood size for every transport (default: per transport)",
    )
    parser.add_argument(
        "--paced-frames", type=int, default=1000, help="frames of the latency phase (default 1000)"
    )
    parser.add_argument(
        "--paced-rate-hz",
        type=float,
        default=2000.0,
        help="rate of the latency phase (default 2000)",
    )
    args = parser.parse_args(argv)
    specs = [s for s in SPECS if not args.only or s.name in args.only]
    if args.only and len(specs) != len(args.only):
        parser.error(f"unknown transport in {args.only}; choose from {[s.name for s in SPECS]}")
    if args.only and "virtual" not in args.only:
        specs.insert(0, SPECS[0])  # the baseline of the ratio column
    print(
        f"# {platform.node()} {os.cpu_count()} CPUs, Python {platform.python_version()}, python-can {can.__version__}",
        flush=True,
    )
    results = []
    t0 = time.monotonic()
    for spec in specs:
        r = run(spec, args.frames, args.paced_frames, args.paced_rate_hz)
        results.append(r)
        print(
            f"# {spec.name}: {r.frames_per_s:,.0f} frames/s {r.error}", file=sys.stderr, flush=True
        )
    print(format_table(results))
    print(
        f"\n# total {time.monotonic() - t0:.1f} s; latency from {args.paced_frames} frames at {args.paced_rate_hz:g} Hz"
    )
    for s in specs:
        print(f"# {s.name}: {s.note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
