"""The fastest the rig's servo-period chain can run through the hub on this machine, with no device work.

    python benchmarks/hub_floor.py                   # 3000 periods (4 simulated s), ~10 s here
    python benchmarks/hub_floor.py --periods 6000 --repeat 3

Every 752 Hz servo period of a three-process rig is one chain PMAC → machine → DAQ → PMAC: the
machine needs the period's servo frame, the DAQ the period's force frame (and the PMAC's
promise), the PMAC the encoder and ``daq_out`` frames of the period before its next tick
(docs/benchmarks.md, *Rig speed*). Through the hub each arrow is two TCP legs (sender → hub →
receiver), so a period costs at least six process wake-ups in a row, whatever the devices do.

Three stand-in processes play that chain with the rig's frames and buses and nothing else: each
connects to the hub with the ``hilbridge`` interface on the ``control`` and ``sensor`` channels,
asks the hub not to send it the IDs it does not read (as a node does), sends one step's frames
in one write, and waits in ``select`` for the frames the real node would wait for:

* PMAC: the servo frame (``control``), after the machine's encoder and force frames and the
  DAQ's ``daq_out`` frame of the period before (``sensor``);
* machine: three encoder frames and one force frame (``sensor``), after the period's servo frame;
* DAQ: one ``daq_out`` frame (``sensor``), after the period's servo (``control``) and force frames.

Baseline, measured in the same run: one TCP round trip between two processes on loopback with
no hub (``ping-pong``), i.e. two legs. Printed per row: wall µs per period, CPU µs per period
(all processes, the hub's thread included), the legs in a row per period, wall µs per leg, and
the ceiling this puts on a hub run: the 1329.8 µs servo period over the chain's wall time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import select
import socket
import sys
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can

from bridge.transports.hub import HubServer
from bridge.transports.hub_client import HubBus

SERVO_PERIOD_US = 1e6 / 752.0
# the rig's IDs (protocols/harness): control bus, then sensor bus
SERVO = 0x100
ENCODER, FORCE, DAQ_OUT = 0x180, 0x200, 0x210
#: what each stand-in reads: (channel, IDs), and what it sends per step: (channel, [IDs])
READS: dict[str, dict[str, set[int]]] = {
    "pmac": {"sensor": {ENCODER, FORCE, DAQ_OUT}, "control": set()},
    "machine": {"control": {SERVO}, "sensor": set()},
    "daq": {"control": {SERVO}, "sensor": {FORCE}},
}
SENDS: dict[str, list[tuple[str, list[int]]]] = {
    "pmac": [("control", [SERVO])],
    "machine": [("sensor", [ENCODER, ENCODER, ENCODER, FORCE])],
    "daq": [("sensor", [DAQ_OUT])],
}
#: per period, the frames each stand-in needs before its step: {ID: count}
NEEDS: dict[str, dict[int, int]] = {
    "pmac": {ENCODER: 3, DAQ_OUT: 1},
    "machine": {SERVO: 1},
    "daq": {SERVO: 1, FORCE: 1},
}
ALL_IDS = {SERVO, ENCODER, FORCE, DAQ_OUT}


def stand_in(name: str, port: int, periods: int, pipe: Connection) -> None:
    """One node process of the chain: connect, wait for the start, then ``periods`` steps."""
    buses = {ch: HubBus(ch, port=port) for ch in ("control", "sensor")}
    for ch, bus in buses.items():
        bus.ignore_ids(ALL_IDS - READS[name][ch])
    by_fd = {bus.fileno(): bus for bus in buses.values()}
    got: dict[int, int] = dict.fromkeys(ALL_IDS, 0)
    need = NEEDS[name]
    pipe.send("ready")
    pipe.recv()  # everyone is connected: go
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for k in range(periods):
        if name != "pmac" or k > 0:  # the PMAC's first step needs nothing
            while any(got[i] < n * (k + (0 if name == "pmac" else 1)) for i, n in need.items()):
                for fd in select.select(list(by_fd), [], [], 5.0)[0]:
                    for msg in by_fd[fd].drain_ready():
                        got[msg.arbitration_id] += 1
        data = k.to_bytes(8, "little")
        for ch, ids in SENDS[name]:
            bus = buses[ch]
            bus.begin_batch()
            for i in ids:
                bus.send(can.Message(arbitration_id=i, is_extended_id=False, data=data))
            bus.end_batch()
    pipe.send((time.process_time() - cpu0, time.perf_counter() - wall0))
    for bus in buses.values():
        bus.shutdown()


def hub_chain(periods: int) -> dict[str, float]:
    """The three stand-ins through a hub in this process's background thread."""
    hub = HubServer(port=0)
    port = hub.start()
    ctx = mp.get_context("fork")
    pipes: dict[str, Connection] = {}
    procs: list[Any] = []
    try:
        for name in READS:
            mine, theirs = ctx.Pipe()
            p = ctx.Process(target=stand_in, args=(name, port, periods, theirs), daemon=True)
            p.start()
            pipes[name] = mine
            procs.append(p)
        for pipe in pipes.values():
            if not pipe.poll(60.0):
                raise SystemExit("hub_floor: a stand-in did not connect to the hub within 60 s")
            pipe.recv()
        hub_cpu0 = hub.thread_cpu_s()
        t0 = time.perf_counter()
        for pipe in pipes.values():
            pipe.send("go")
        results = {name: pipe.recv() for name, pipe in pipes.items()}
        wall = time.perf_counter() - t0
        hub_cpu = hub.thread_cpu_s() - hub_cpu0
        for p in procs:
            p.join(10)
    finally:
        hub.stop()
    cpu = sum(c for c, _ in results.values()) + hub_cpu
    return {"wall_us": wall / periods * 1e6, "cpu_us": cpu / periods * 1e6, "legs": 6.0}


def _pong(sock: socket.socket, rounds: int) -> None:
    for _ in range(rounds):
        select.select([sock], [], [])
        sock.recv(65536)
        sock.send(b"<frame 200 0.000000 0011223344556677>")


def ping_pong(rounds: int) -> dict[str, float]:
    """Baseline: one TCP round trip between two processes on loopback, no hub (two legs)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    ctx = mp.get_context("fork")

    def child(port: int = srv.getsockname()[1]) -> None:
        c = socket.create_connection(("127.0.0.1", port))
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        _pong(c, rounds)

    p = ctx.Process(target=child, daemon=True)
    p.start()
    s, _ = srv.accept()
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    line = b"<frame 100 0.000000 0011223344556677>"
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(rounds):
        s.send(line)
        select.select([s], [], [])
        s.recv(65536)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    p.join(10)
    s.close()
    srv.close()
    # the child's CPU is not visible here; a round is symmetric, so count ours twice
    return {"wall_us": wall / rounds * 1e6, "cpu_us": 2 * cpu / rounds * 1e6, "legs": 2.0}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--periods", type=int, default=3000, help="servo periods per run (default 3000: 4 simulated s)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each row, alternating (default 2)")
    args = ap.parse_args(argv)
    if args.periods < 10 or args.repeat < 1:
        ap.error("--periods must be at least 10 and --repeat at least 1")
    rows: list[tuple[str, Callable[[int], dict[str, float]]]] = [("ping-pong (no hub)", ping_pong),
                                                                  ("hub chain", hub_chain)]
    print(f"# {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; {args.periods} periods per run")
    print(f"{'row':20s} {'wall us/period':>15s} {'CPU us/period':>14s} {'legs':>5s} {'wall us/leg':>12s} "
          f"{'x leg baseline':>15s} {'x real time max':>16s}")
    best: dict[str, dict[str, Any]] = {}
    for _ in range(args.repeat):
        base_leg = None
        for label, fn in rows:
            r = fn(args.periods)
            leg = r["wall_us"] / r["legs"]
            base_leg = leg if base_leg is None else base_leg
            ceiling = f"{SERVO_PERIOD_US / r['wall_us']:.2f}" if label == "hub chain" else "-"
            print(f"{label:20s} {r['wall_us']:15.1f} {r['cpu_us']:14.1f} {r['legs']:5.0f} {leg:12.1f} "
                  f"{leg / base_leg:15.2f} {ceiling:>16s}")
            if label not in best or r["wall_us"] < best[label]["wall_us"]:
                best[label] = r
    chain = best["hub chain"]
    print(f"# best hub chain: {chain['wall_us']:.0f} us wall and {chain['cpu_us']:.0f} us CPU per servo period "
          f"with no device work: a hub run cannot exceed {SERVO_PERIOD_US / chain['wall_us']:.2f}x real time "
          f"on this machine; the devices' own work (benchmarks/rig_profile.py) comes on top")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
