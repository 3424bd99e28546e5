"""Running a rig: every node in one process, or each node in its own process.

``run_rig`` is what ``hilbridge run`` calls. In-process runs put the nodes on
python-can ``virtual`` buses and schedule them cooperatively; multi-process runs start
``hilbridge node`` once per device against a hub (started here if needed) or vcan.
Either way the devices exchange only CAN frames, and virtual time makes the result
bit-identical.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from bridge.rig.config import Rig
from bridge.runtime.logstore import keep_node_logs, read_node_logs
from bridge.runtime.node import NodeRuntime
from bridge.runtime.results import EXIT_FAULT, Logs, RunError, RunOutput
from bridge.runtime.schedulers import run_shared_bus
from bridge.transports.busmap import BusMap, Transport, hub_map, socketcan_map, vcan_reason
from bridge.transports.virtual import shutdown_all

_RUN_COUNTER = itertools.count()


def resolve_transport(transport: Transport) -> Transport:
    if transport is not Transport.AUTO:
        return transport
    return Transport.SOCKETCAN if vcan_reason() is None else Transport.HUB


def run_rig(
    rig: Rig,
    transport: Transport = Transport.VIRTUAL,
    *,
    progress: Callable[[float], None] | None = None,
    on_node_ready: Callable[[str], None] | None = None,
    on_frame: Callable[[str, Any, bool], None] | None = None,
    workdir: Path | None = None,
    hub_address: tuple[str, int] | None = None,
    vcan_channel: str = "vcan0",
    realtime: Any = False,
    hardware: Any = None,
) -> RunOutput:
    """Run every node of ``rig`` until they finish.

    ``progress(t_s)`` is called as the simulated time advances (every 0.05 s of it);
    ``on_node_ready(node)`` once per node when it is built and on its buses, before the
    simulation starts (not in real time, where the nodes start together from one epoch).

    ``on_frame(bus_name, msg, True)`` is called once for every frame a node sends: in
    process by the sending node, across processes by a listener on every bus in this
    process (:class:`bridge.transports.listener.FrameListener`), started before the nodes.

    ``realtime``: every node paced by the wall clock from one shared epoch
    (:mod:`bridge.runtime.realtime`; True, or a :class:`bridge.runtime.realtime.RealtimeOptions`); ``hardware`` (:class:`bridge.rig.hardware.Hardware`): devices on
    their own interfaces, or ``external`` (not started).
    """
    transport = resolve_transport(transport)
    rt = {"realtime": realtime, "hardware": hardware, "on_node_ready": on_node_ready}
    if hardware is not None:
        hardware.check(rig.harness, list(rig.spec.devices))
        if hardware.devices and not realtime:
            raise RunError("a [hardware] table (devices on interfaces or external) needs real time: realtime=True")
    if realtime and transport in (Transport.VIRTUAL, Transport.DIRECT):
        raise RunError("real time runs every node in its own process: use the hub or socketcan transport")
    if transport is Transport.VIRTUAL:
        return _run_in_process(rig, progress, on_frame, on_node_ready=on_node_ready)
    if transport is Transport.DIRECT:
        return _run_in_process(rig, progress, on_frame, direct=True, on_node_ready=on_node_ready)
    if transport is Transport.SOCKETCAN:
        reason = vcan_reason(vcan_channel)
        if reason is not None:
            raise RunError(f"--transport socketcan: {reason}. Create it with `modprobe vcan && ip link add dev "
                           f"{vcan_channel} type vcan && ip link set {vcan_channel} mtu 72 up`, or use --transport hub")
        return _run_processes(rig, socketcan_map(rig.harness, vcan_channel), transport, progress, workdir,
                              on_frame, **rt)
    if hub_address is not None:
        check_hub(*hub_address)
        return _run_processes(rig, hub_map(rig.harness, *hub_address), transport, progress, workdir, on_frame,
                              **rt)
    from bridge.transports.hub import HubServer

    # the run's own hub: loopback, and a fresh token so that no other local user's process can
    # join it (the nodes get the token in their environment, not on their command line)
    token = secrets.token_urlsafe(32)
    hub = HubServer(host="127.0.0.1", port=0, token=token)
    port = hub.start()
    try:
        hub_os = hub_realtime(hub, realtime) if realtime else None
        out = _run_processes(rig, hub_map(rig.harness, "127.0.0.1", port, token), transport, progress, workdir,
                             on_frame, **rt)
        if hub_os is not None:
            out.info["hub_os"] = hub_os
        return out
    finally:
        hub.stop()


def hub_realtime(hub: Any, realtime: Any = True) -> dict[str, Any]:
    """SCHED_FIFO and affinity for the thread of a :class:`~bridge.transports.hub.HubServer` that serves a
    real-time run (where permitted; ``realtime``: True or the run's RealtimeOptions); what took effect.

    The hub forwards every node's frames: at ordinary priority on a busy host it would delay them all."""
    from bridge.runtime.node import NodeError
    from bridge.runtime.os_rt import DEFAULT_PRIORITIES, set_rt_priority

    opts = None if isinstance(realtime, bool) else realtime
    tid = hub.thread_id
    out: dict[str, Any] = {"sched_fifo_priority": None, "cpus": None, "refused": {}}
    if tid is None or (opts is not None and opts.ordinary):
        return out
    prio = (opts.rt_priority.get("hub") if opts is not None else None) or DEFAULT_PRIORITIES["hub"]
    try:
        set_rt_priority(prio, tid)
        out["sched_fifo_priority"] = prio
    except NodeError as exc:
        out["refused"]["sched_fifo"] = str(exc)
    cpus = opts.cpus.get("hub") if opts is not None else None
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(tid, {int(c) for c in cpus.split(",")})
        except OSError as exc:
            out["refused"]["affinity"] = str(exc)
    if hasattr(os, "sched_getaffinity"):
        out["cpus"] = sorted(os.sched_getaffinity(tid))
    return out


def check_hub(host: str, port: int, timeout_s: float = 5.0) -> None:
    """Refuse a run on a hub that does not answer, before any node starts (RunError naming --hub)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise RunError(f"--hub {host}:{port}: no hub answers there ({exc.strerror or exc}): start one with "
                       f"`hilbridge hub --port {port}`, or leave out --hub and the run starts its own") from None


def _run_in_process(rig: Rig, progress: Callable[[float], None] | None,
                    on_frame: Callable[[str, Any, bool], None] | None, direct: bool = False,
                    on_node_ready: Callable[[str], None] | None = None) -> RunOutput:
    import can

    from bridge.transports.direct import DirectBus

    prefix = f"hilbridge-{os.getpid()}-{next(_RUN_COUNTER)}-"
    runtimes: list[NodeRuntime] = []
    # One python-can virtual bus per harness bus, shared by the nodes: the scheduler reads
    # each frame once and fans it out to every node but its producer.
    shared: dict[str, Any] = {
        b.name: DirectBus(b.name) if direct else
        can.Bus(interface="virtual", channel=prefix + b.name, receive_own_messages=True)
        for b in rig.harness.buses
    }
    t0 = time.perf_counter()
    sent_only = _sent_only(on_frame)  # record each frame once, when its producer sends it
    # the logs go to disk as the devices run; the directory lives as long as the run's output
    tmp = tempfile.TemporaryDirectory(prefix="hilbridge-logs-")
    try:
        for node in rig.spec.devices:
            buses = {name: shared[name] for name in rig.harness.buses_of(node)}
            rt = NodeRuntime(rig.make_device(node), rig.harness, buses,
                             input_timeout_s=rig.params.f("run.input_timeout_s"),
                             heartbeat_hz=rig.params.f("node.heartbeat_hz"), on_frame=sent_only)
            keep_node_logs(rt.device, rt.traffic, tmp.name, owner=tmp)
            runtimes.append(rt)
            if on_node_ready is not None:
                on_node_ready(node)
        last = [0.0]

        def tick(t_ns: int) -> None:
            if progress is not None and t_ns / 1e9 - last[0] >= 0.05:
                last[0] = t_ns / 1e9
                progress(t_ns / 1e9)

        run_shared_bus(runtimes, list(shared.values()), rig.harness, progress=tick)
    except BaseException:
        tmp.cleanup()
        raise
    finally:
        shutdown_all(shared.values())
    wall = time.perf_counter() - t0
    logs = {rt.name: rt.device.logs() for rt in runtimes}
    traffic = {rt.name: rt.traffic.result() for rt in runtimes}
    stats = {rt.name: rt.stats() for rt in runtimes}
    return RunOutput(Transport.DIRECT if direct else Transport.VIRTUAL, logs, stats, wall,
                     max(rt.t_done_ns for rt in runtimes) / 1e9,
                     frames={rt.name: rt.frames_sent for rt in runtimes}, traffic=traffic)


def _sent_only(on_frame: Callable[[str, Any, bool], None] | None) -> Callable[[str, Any, bool], None] | None:
    if on_frame is None:
        return None

    def sent(bus: str, msg: Any, is_sent: bool) -> None:
        if is_sent:
            on_frame(bus, msg, True)

    return sent


def node_command(node: str, busmap: BusMap, config: Path, out: Path, progress: bool = False, *,
                 realtime: Any = False, hardware_file: str | None = None, experiment: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "bridge.cli", "node", node, *busmap.cli_args(),
           "--config", str(config), "--out", str(out)]
    if experiment is not None:  # which rig (devices, harness) the config belongs to
        cmd += ["--experiment", experiment]
    if progress:
        cmd.append("--progress")
    if realtime:  # the epoch comes on stdin once every node is ready (bridge.runtime.epoch.EpochGate)
        cmd += ["--realtime", "--epoch-ns", "-"]
        if not isinstance(realtime, bool):  # bridge.runtime.realtime.RealtimeOptions
            cmd += realtime.node_args(node)
    if hardware_file is not None:
        cmd += ["--hardware", hardware_file]
    return cmd


def _run_processes(rig: Rig, busmap: BusMap, transport: Transport,
                   progress: Callable[[float], None] | None, workdir: Path | None,
                   on_frame: Callable[[str, Any, bool], None] | None = None, *, realtime: Any = False,
                   hardware: Any = None, on_node_ready: Callable[[str], None] | None = None) -> RunOutput:
    tmp = tempfile.TemporaryDirectory(prefix="hilbridge-run-") if workdir is None else None
    wd = Path(tmp.name) if tmp is not None else Path(workdir)  # type: ignore[arg-type]
    wd.mkdir(parents=True, exist_ok=True)
    config = wd / "rig.toml"
    config.write_text(rig.to_toml())
    procs: dict[str, subprocess.Popen[str]] = {}
    stderr_files = {}
    t0 = time.perf_counter()
    listener = None
    try:
        if on_frame is not None:  # a recorder: listen to every bus here, before the nodes start
            from bridge.transports.listener import FrameListener

            listener = FrameListener(busmap, rig.harness, on_frame)
            listener.start()
        from bridge.rig.hardware import Role

        groups = process_groups(rig, hardware, bool(realtime))
        nodes = [d for g in groups for d in g]
        if not nodes:
            raise RunError("every device is external: there is no node to start")
        leader = ",".join(groups[0])
        experiment = rig.experiment or None
        for group in groups:
            node = ",".join(group)
            stderr_files[node] = (wd / f"{'+'.join(group)}.stderr").open("w+")
            hw_file = hardware.source if hardware is not None and hardware.role(group[0]) is Role.INTERFACE else None
            procs[node] = subprocess.Popen(
                # out of real time every node reports 'ready' (start-up progress); in real time the
                # leader's progress lines are enough: the nodes start together from the epoch
                node_command(node, busmap, config, wd, progress=node == leader or not realtime, realtime=realtime,
                             hardware_file=hw_file, experiment=experiment),
                stdout=subprocess.PIPE, stderr=stderr_files[node], text=True,
                stdin=subprocess.PIPE if realtime else None,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **busmap.node_env()},
            )
        readers: list[Any]
        if realtime:
            from bridge.runtime.epoch import EpochGate

            gate = EpochGate(procs, leader, progress)
            gate.release()
            readers = [gate]
        else:
            readers = [threading.Thread(target=_follow_node, args=(node, p, progress if node == leader else None,
                                                                   on_node_ready), daemon=True)
                       for node, p in procs.items()]
            for r in readers:
                r.start()
        failed = _wait_all(procs)
        for r in readers:
            r.join(5)
        if failed:
            node, code = failed
            stderr_files[node].seek(0)
            err = stderr_files[node].read()
            failure = RunError(node_failure(node, code, transport, err))
            failure.detail = f"stderr of node {node!r}:\n{err[-20000:]}"
            raise failure
        wall = time.perf_counter() - t0
        logs: dict[str, Logs] = {}
        traffic: dict[str, Logs] = {}
        stats: dict[str, dict[str, Any]] = {}
        for node in nodes:  # read from the node's directory as used; tmp lives as long as they do
            logs[node], traffic[node] = read_node_logs(wd, node, owner=tmp)
            stats[node] = json.loads((wd / f"{node}.json").read_text())
        sim = max(float(s["t_done_s"]) for s in stats.values())
        on_bus = {n: frames_on_the_bus(s) for n, s in stats.items()}
        if listener is not None:
            listener.finish(sum(on_bus.values()))
        out = RunOutput(transport, logs, stats, wall, sim, frames=on_bus, traffic=traffic)
        tmp = None  # the output owns it now
        return out
    finally:
        if listener is not None:
            listener.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
        for f in stderr_files.values():
            f.close()
        if tmp is not None:
            tmp.cleanup()


def frames_on_the_bus(stats: Mapping[str, Any]) -> int:
    """How many frames a node put on the run's bus (its statistics): all it sent, or, co-located,
    only those that crossed to the group's interface (the rest stayed in its process)."""
    group = (stats.get("realtime") or {}).get("colocated")
    if group is None:
        return int(stats["frames_sent"])
    return int(group["frames_up_by_member"].get(stats["node"], 0))


def process_groups(rig: Rig, hardware: Any, realtime: bool) -> list[list[str]]:
    """The devices each node process runs: one each, except in real time with an external device.

    Then the emulated devices (those on the run's transport) share one process, co-located on
    in-process buses (:mod:`bridge.runtime.colocated`); devices on their own [hardware]
    interfaces keep a process each; external devices are not started.
    """
    from bridge.rig.hardware import Role

    def role(n: str) -> Role:
        return Role.EMULATED if hardware is None else hardware.role(n)

    devices = [n for n in rig.spec.devices if role(n) is not Role.EXTERNAL]
    external = [n for n in rig.spec.devices if role(n) is Role.EXTERNAL]
    emulated = [n for n in devices if role(n) is Role.EMULATED]
    if not (realtime and external and len(emulated) > 1):
        return [[n] for n in devices]
    return [emulated] + [[n] for n in devices if n not in emulated]


def node_failure(node: str, code: int, transport: Transport, stderr: str) -> str:
    """What a node process that exited with ``code`` tells: its own error line, or how it died.

    A node reports its failures as ``hilbridge: error: …`` (the last such line is its
    reason); a node killed by a signal (``code`` < 0) has none, so the signal is named.
    """
    how = f"exited with code {code}"
    if code < 0:
        try:
            how = f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"was killed by signal {-code}"
    said = [ln.split("error:", 1)[1].strip() for ln in stderr.splitlines() if ln.startswith("hilbridge: error:")]
    if said:
        return f"node {node!r} {how} ({transport.value}): {said[-1]}"
    last = next((ln.strip() for ln in reversed(stderr.splitlines()) if ln.strip()), "")
    if code < 0:
        return (f"node {node!r} {how} during the run ({transport.value}); the others were stopped. Rerun; "
                "if it recurs, look for what ends the process (out of memory: `dmesg`)")
    return (f"node {node!r} {how} ({transport.value})" + (f": {last[:300]}" if last else "")
            + " (--debug shows its stderr)")


def _follow_node(node: str, proc: subprocess.Popen[str], progress: Callable[[float], None] | None,
                 on_ready: Callable[[str], None] | None) -> None:
    """Read a node's stdout to its end: 'ready' (built and on its buses), 'progress T' lines."""
    assert proc.stdout is not None  # internal: started with stdout=PIPE
    for line in proc.stdout:
        if line.startswith("progress ") and progress is not None:
            with contextlib.suppress(IndexError, ValueError):
                progress(float(line.split()[1]))
        elif line.strip() == "ready" and on_ready is not None:
            on_ready(node)


def _wait_all(procs: Mapping[str, subprocess.Popen[str]]) -> tuple[str, int] | None:
    """Wait for every process; on the first failure stop the others and return it.

    A node that ended in a fault (exit :data:`~bridge.runtime.results.EXIT_FAULT`) ran to its
    end and wrote its output: not a failure here (the run's summary reports the fault).
    """
    while True:
        running = False
        for node, p in procs.items():
            code = p.poll()
            if code is None:
                running = True
            elif code not in (0, EXIT_FAULT):
                for other in procs.values():
                    if other.poll() is None:
                        other.terminate()
                return node, code
        if not running:
            return None
        time.sleep(0.05)  # polling child processes, not synchronising devices
