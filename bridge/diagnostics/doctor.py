"""``hilbridge doctor``: can this rig run on this machine and these interfaces?

Checks, in order (each gives OK, WARN, FAIL or INFO with what to do):

* the rig config parses and its harness fits its buses (:func:`protocols.busload.check_harness`);
* python-can and the project's ``hilbridge`` interface plugin are installed;
* every interface in the config's ``[hardware]`` table (:mod:`bridge.rig.hardware`): its bitrates
  (``bitrate``/``data_bitrate``, or ``f_clock``/``f_clock_mhz`` with ``nom_*``/``data_*``
  timing, or what ``ip -details link`` reports for SocketCAN) equal the harness's
  (``bus.sensor.bitrate`` …), CAN FD where the harness bus is FD, and it opens (errors are
  explained: missing module or vendor library, device not found, interface down, nothing
  listening);
* external devices: which frames a real device playing them must send and receive;
* the host: loopback hub, vcan0, timer slack, load (real-time jitter).

Exit status 1 if any check FAILs.
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import socket
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from bridge.rig.hardware import BusConfig, Hardware, Role, explain_open_error, split_config
from firmware_sim.base import ParamError
from protocols.errors import HarnessError
from protocols.wires import Harness


class Status(enum.Enum):
    OK = "OK"
    WARN = "WARN"
    FAIL = "FAIL"
    INFO = "INFO"


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report."""

    status: Status
    what: str
    detail: str

    def line(self) -> str:
        return f"{self.status.value:<5} {self.what}: {self.detail}"


#: Interfaces whose python-can backend has no CAN FD.
_CLASSIC_ONLY = {"gs_usb": "python-can's gs_usb backend (pyusb) speaks classic CAN only; for CAN FD on a CANable "
                           "with candleLight firmware use the Linux kernel gs_usb driver: interface = \"socketcan\", "
                           "channel = \"can0\"",
                 "socketcand": "python-can's stock socketcand client has no CAN FD; use interface = "
                               "\"hilbridge\" against a hilbridge hub"}



def _ip_link(channel: str) -> dict[str, Any] | None:
    """``ip -details -json link show dev CHANNEL``, or None if unavailable."""
    try:
        out = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel], capture_output=True,
                             text=True, timeout=3, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    try:
        data = json.loads(out.stdout)
    except json.JSONDecodeError:
        return None
    return data[0] if isinstance(data, list) and data else None


def configured_bitrates(cfg: BusConfig) -> tuple[float | None, float | None, str]:
    """(nominal bit/s, data bit/s, where they come from) of a bus configuration."""
    kw = cfg.kwargs

    def num(key: str) -> float | None:
        v = kw.get(key)
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None

    f_clock = num("f_clock") or ((num("f_clock_mhz") or 0.0) * 1e6) or None
    nominal = data = None
    how = "config"
    if f_clock is not None and num("nom_brp"):
        nominal = f_clock / (num("nom_brp") * (1 + (num("nom_tseg1") or 0) + (num("nom_tseg2") or 0)))  # type: ignore[operator]
        how = "config timing (f_clock / (brp (1 + tseg1 + tseg2)))"
    if f_clock is not None and num("data_brp"):
        data = f_clock / (num("data_brp") * (1 + (num("data_tseg1") or 0) + (num("data_tseg2") or 0)))  # type: ignore[operator]
    nominal = num("bitrate") or nominal
    data = num("data_bitrate") or data
    if cfg.interface == "socketcan" and nominal is None:
        info = _ip_link(str(cfg.channel))
        if info is not None:
            li = info.get("linkinfo", {})
            if li.get("info_kind") == "vcan":
                return None, None, "vcan (no bitrate: the bus budget is modelled)"
            bt = li.get("info_data", {}).get("bittiming", {})
            dbt = li.get("info_data", {}).get("data_bittiming", {})
            return (float(bt["bitrate"]) if "bitrate" in bt else None,
                    float(dbt["bitrate"]) if "bitrate" in dbt else None, "ip -details link")
    return nominal, data, how


def _check_bitrates(device: str, names: list[str], cfg: BusConfig, harness: Harness) -> list[Check]:
    what = f"{device} {'+'.join(names)} bitrate"
    nominal, data, how = configured_bitrates(cfg)
    if how.startswith("vcan"):
        return [Check(Status.INFO, what, how)]
    out: list[Check] = []
    for name in names:
        b = harness.bus(name)
        if nominal is None:
            out.append(Check(Status.WARN, what, f"not set ({cfg.describe()}): the driver's setting is used, the harness "
                                                 f"expects {b.bitrate} bit/s on {name!r} (bus.{name}.bitrate): set bitrate"))
        elif round(nominal) != b.bitrate:
            out.append(Check(Status.FAIL, what, f"{name!r}: the interface runs {nominal:.0f} bit/s ({how}), the harness "
                                                 f"expects {b.bitrate} (bus.{name}.bitrate): every node of a CAN bus "
                                                 f"needs the same bitrate; set bitrate = {b.bitrate} or "
                                                 f"--set bus.{name}.bitrate={nominal:.0f}"))
        if b.fd and b.data_bitrate:
            if data is None:
                out.append(Check(Status.WARN, what, f"{name!r} is CAN FD with a {b.data_bitrate} bit/s data phase "
                                                     "(bus.{0}.data_bitrate); the config sets none".format(name)))
            elif round(data) != b.data_bitrate:
                out.append(Check(Status.FAIL, what, f"{name!r}: data phase {data:.0f} bit/s ({how}), the harness "
                                                     f"expects {b.data_bitrate} (bus.{name}.data_bitrate)"))
    if not out:
        rates = f"{nominal:.0f}" + (f"/{data:.0f}" if data else "")
        out.append(Check(Status.OK, what, f"{rates} bit/s ({how}) as the harness"))
    return out


def _check_fd(device: str, names: list[str], cfg: BusConfig, harness: Harness) -> list[Check]:
    fd_buses = [n for n in names if harness.bus(n).fd]
    if not fd_buses:
        return []
    what = f"{device} {'+'.join(names)} CAN FD"
    if cfg.interface in _CLASSIC_ONLY:
        return [Check(Status.FAIL, what, f"{', '.join(fd_buses)} is CAN FD but {_CLASSIC_ONLY[cfg.interface]}")]
    if cfg.kwargs.get("fd") is False:
        return [Check(Status.FAIL, what, f"{', '.join(fd_buses)} is CAN FD but the config sets fd = false")]
    if cfg.interface == "socketcan":
        info = _ip_link(str(cfg.channel))
        if info is not None and int(info.get("mtu", 72)) < 72:
            return [Check(Status.FAIL, what, f"{cfg.channel} has MTU {info.get('mtu')}: CAN FD needs 72 "
                                              f"(`sudo ip link set {cfg.channel} mtu 72` for vcan, `fd on` for can)")]
    return [Check(Status.OK, what, "FD frames allowed")]


def _tcp_reachable(cfg: BusConfig, timeout_s: float) -> str | None:
    host = str(cfg.kwargs.get("host", "127.0.0.1"))
    port = int(cfg.kwargs.get("port", 29536))
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return explain_open_error(cfg, ConnectionRefusedError(str(exc)))


def _check_open(device: str, names: list[str], cfg: BusConfig, harness: Harness, timeout_s: float) -> Check:
    what = f"{device} {'+'.join(names)} open"
    if cfg.interface in ("socketcand", "hilbridge"):
        problem = _tcp_reachable(cfg, timeout_s)  # the stock socketcand client retries for 10 s otherwise
        if problem is not None:
            return Check(Status.FAIL, what, f"{cfg.describe()}: {problem}")
    fd = any(harness.bus(n).fd for n in names)
    try:
        bus = can.Bus(**cfg.bus_kwargs(fd))
    except Exception as exc:  # any backend error is a finding to explain, not a crash
        return Check(Status.FAIL, what, f"{cfg.describe()}: {explain_open_error(cfg, exc)}")
    try:
        state = ""
        with contextlib.suppress(NotImplementedError, AttributeError, can.CanError):
            state = f", state {bus.state.name}"
        return Check(Status.OK, what, f"{bus.channel_info}{state}")
    finally:
        bus.shutdown()


def check_hardware(hw: Hardware, harness: Harness, devices: list[str], timeout_s: float = 2.0) -> list[Check]:
    """Checks of every device's interfaces (module docstring)."""
    out: list[Check] = []
    try:
        hw.check(harness, devices)
    except ParamError as exc:
        return [Check(Status.FAIL, "hardware table", str(exc))]
    for device in devices:
        role = hw.role(device)
        if role is Role.EMULATED:
            out.append(Check(Status.INFO, device, "emulated on the run's transport (hub or vcan)"))
            continue
        if role is Role.EXTERNAL:
            sends = [f"{w.name} 0x{w.can_id:03X}" for w in harness.outputs_of(device)]
            recvs = [f"{w.name} 0x{w.can_id:03X}" for w in harness.inputs_of(device)]
            buses = ", ".join(f"{b} {harness.bus(b).bitrate}" + (f"/{harness.bus(b).data_bitrate} FD" if
                              harness.bus(b).fd else "") for b in harness.buses_of(device))
            out.append(Check(Status.INFO, device, f"played by a real device (not started): it must send "
                                                  f"{', '.join(sends) or 'nothing'} and read {', '.join(recvs) or 'nothing'}"
                                                  f" on {buses} bit/s, as `hilbridge dbc` describes"))
            continue
        cfgs = hw.bus_configs(harness, device)
        groups: dict[tuple[str, str], list[str]] = {}
        for name, cfg in cfgs.items():
            groups.setdefault(cfg.key(), []).append(name)
        for names in groups.values():
            cfg = cfgs[names[0]]
            out += _check_bitrates(device, names, cfg, harness)
            out += _check_fd(device, names, cfg, harness)
            out.append(_check_open(device, names, cfg, harness, timeout_s))
    return out


def check_host() -> list[Check]:
    """python-can, the plugin, the loopback hub, vcan, and real-time readiness of this machine."""
    out = [Check(Status.INFO, "python-can", f"{can.__version__} ({sys.executable})")]
    try:
        from importlib.metadata import entry_points

        names = {e.name for e in entry_points(group="can.interface")}
    except Exception:  # metadata lookups vary by installer; a missing plugin shows up below anyway
        names = set()
    if "hilbridge" in names:
        out.append(Check(Status.OK, "hilbridge interface", "registered with python-can (can.Bus(interface=\"hilbridge\"))"))
    else:
        out.append(Check(Status.FAIL, "hilbridge interface", "not registered: `pip install -e .` in the repository"))
    from bridge.transports.hub import HubServer

    try:
        with HubServer(port=0) as hub:
            bus = can.Bus(interface="hilbridge", channel="doctor", port=hub.port, fd=True, connect_timeout_s=2.0)
            bus.shutdown()
        out.append(Check(Status.OK, "hub", "a loopback hub starts and accepts a hilbridge client"))
    except Exception as exc:  # report, do not crash the doctor
        out.append(Check(Status.FAIL, "hub", f"loopback hub failed: {type(exc).__name__}: {exc}"))
    from bridge.transports.busmap import vcan_reason

    reason = vcan_reason()
    out.append(Check(Status.INFO, "vcan0", "available" if reason is None else f"not available ({reason}): the hub is used"))
    from bridge.runtime.os_rt import set_timer_slack

    out.append(Check(Status.OK if set_timer_slack() else Status.INFO, "timer slack",
                     "1 µs (wake-ups within µs of the deadline)" if sys.platform.startswith("linux")
                     else "not settable on this OS"))
    ncpu = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    status = Status.WARN if load > ncpu else Status.OK
    out.append(Check(status, "load", f"{load:.2f} on {ncpu} CPUs" + (": real-time jitter and overruns will suffer; "
                                                                         "see docs/real-hardware.md" if load > ncpu else "")))
    return out


def run_doctor(config: Path | None = None, *, experiment: str = "linear-groove",
               values: Mapping[str, Any] | None = None, host: bool = True, timeout_s: float = 2.0) -> list[Check]:
    """Every check for the rig of ``experiment`` with ``config`` (module docstring)."""
    from bridge.experiments.registry import experiment_rig
    from protocols.busload import check_harness

    checks: list[Check] = []
    with tempfile.TemporaryDirectory(prefix="hilbridge-doctor-") as tmp:
        try:
            params_path, hw = split_config(config, Path(tmp))
            rig = experiment_rig(experiment, config=params_path, values=dict(values or {}))
        except (ParamError, ValueError) as exc:
            return [Check(Status.FAIL, "config", str(exc))]
    checks.append(Check(Status.OK, "config", f"{config or 'defaults'}: rig {rig.spec.name!r}, experiment {experiment}"))
    try:
        loads = check_harness(rig.harness)
        checks.append(Check(Status.OK, "bus budget", ", ".join(
            f"{bl.bus.name} {bl.load:.1%} (ceiling {bl.bus.ceiling:.0%})" for bl in loads)))
    except HarnessError as exc:
        checks.append(Check(Status.FAIL, "bus budget", str(exc)))
    checks += check_hardware(hw, rig.harness, list(rig.spec.devices), timeout_s)
    if host:
        checks += check_host()
    return checks


def report(checks: list[Check]) -> str:
    fails = sum(c.status is Status.FAIL for c in checks)
    warns = sum(c.status is Status.WARN for c in checks)
    tail = f"{fails} failed, {warns} warnings" if fails or warns else "all good"
    return "\n".join([*(c.line() for c in checks), tail]) + "\n"
