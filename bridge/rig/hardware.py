"""Mixed rigs: which python-can interface each device's buses are on, or that a real device plays it.

The rig config (TOML, the same file as the parameters) may carry a ``[hardware]`` table::

    [hardware]
    daq = "external"                 # a real DAQ is this node: `hilbridge run` does not start it

    [hardware.machine.sensor]        # harness bus "sensor" of the emulated machine
    interface = "pcan"
    channel = "PCAN_USBBUS1"
    fd = true
    f_clock_mhz = 80
    nom_brp = 1
    nom_tseg1 = 63
    nom_tseg2 = 16
    nom_sjw = 16
    data_brp = 1
    data_tseg1 = 11
    data_tseg2 = 4
    data_sjw = 4

    [hardware.machine.control]
    interface = "pcan"
    channel = "PCAN_USBBUS2"
    bitrate = 1000000

A device is ``"external"`` (played by a real device), ``"emulated"`` (the default: on the
run's transport, the hub or vcan), or a table. A table gives each harness bus the device
uses as a sub-table of python-can ``can.Bus`` keyword arguments (``interface`` and
``channel`` required, everything else passed through), or the same keys directly for every
bus of the device (``[hardware.pmac] interface = "socketcan", channel = "can0"``).
``fd`` defaults to the harness bus's kind. See docs/real-hardware.md for each adapter.

Everything outside ``[hardware]`` is rig parameters (:func:`bridge.rig.config.make_rig`);
:func:`split_config` separates the two.
"""

from __future__ import annotations

import enum
import errno
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from bridge.rig.config import HARDWARE_TABLE, read_toml
from firmware_sim.base import ParamError
from protocols.wires import Harness

#: The table of a rig config that holds the hardware mapping.
_TABLE_KEY = HARDWARE_TABLE
#: Key under which a device's one-for-all-buses interface is kept.
_ALL = "*"


class Role(enum.Enum):
    """Who plays a device in a mixed rig."""

    EMULATED = "emulated"  # our node, on the run's transport
    INTERFACE = "interface"  # our node, on the configured python-can interfaces
    EXTERNAL = "external"  # a real device: not started


@dataclass(frozen=True)
class BusConfig:
    """One harness bus of one device: python-can ``can.Bus`` keyword arguments."""

    interface: str
    channel: str | int
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def key(self) -> tuple[str, str]:
        """Buses with the same key are one physical bus (one python-can object)."""
        return self.interface, str(self.channel)

    def bus_kwargs(self, fd: bool) -> dict[str, Any]:
        """Everything ``can.Bus`` is called with (``fd`` filled in from the harness if not given)."""
        kw = {"interface": self.interface, "channel": self.channel, **dict(self.kwargs)}
        kw.setdefault("fd", fd)
        return kw

    def describe(self) -> str:
        extra = ", ".join(f"{k}={v!r}" for k, v in self.kwargs.items())
        return f"{self.interface}:{self.channel}" + (f" ({extra})" if extra else "")


@dataclass(frozen=True)
class DeviceHardware:
    """Where one device of the rig is."""

    device: str
    role: Role
    buses: Mapping[str, BusConfig] = field(default_factory=dict)
    shared: bool = False  # one interface table for every bus of the device


@dataclass(frozen=True)
class Hardware:
    """The ``[hardware]`` table of a rig config."""

    devices: Mapping[str, DeviceHardware] = field(default_factory=dict)
    source: str = ""

    def role(self, device: str) -> Role:
        d = self.devices.get(device)
        return Role.EMULATED if d is None else d.role

    @property
    def external(self) -> list[str]:
        return sorted(n for n, d in self.devices.items() if d.role is Role.EXTERNAL)

    def with_external(self, devices: list[str]) -> Hardware:
        """This table with ``devices`` played by external devices too (``hilbridge run --external``)."""
        out = dict(self.devices)
        for name in devices:
            d = out.get(name)
            if d is not None and d.role is Role.INTERFACE:
                raise ParamError(f"--external {name}: {self._where()} gives {name!r} interfaces of its own; "
                                 "it cannot be external as well")
            out[name] = DeviceHardware(name, Role.EXTERNAL)
        return Hardware(out, self.source)

    def check(self, harness: Harness, devices: list[str]) -> None:
        """Refuse devices the rig does not have and interface tables that miss a bus."""
        for name in self.devices:
            if name not in devices:
                raise ParamError(f"{self._where()}: the rig has no device {name!r} (devices: {', '.join(devices)})")
            self._check_device(harness, name)

    def _where(self) -> str:
        return f"[{_TABLE_KEY}]" + (f" in {self.source}" if self.source else "")

    def _check_device(self, harness: Harness, name: str) -> None:
        d = self.devices[name]
        if d.role is not Role.INTERFACE or d.shared:
            return
        used = harness.buses_of(name)
        missing = [b for b in used if b not in d.buses]
        if missing:
            raise ParamError(
                f"{self._where()}: device {name!r} uses buses {', '.join(used)} but no interface is given for "
                f"{', '.join(missing)}: add [hardware.{name}.{missing[0]}] with interface and channel"
            )
        extra = [b for b in d.buses if b not in used]
        if extra:
            raise ParamError(f"{self._where()}: device {name!r} has no bus {extra[0]!r} in this harness "
                             f"(its buses: {', '.join(used)})")

    def bus_configs(self, harness: Harness, device: str) -> dict[str, BusConfig]:
        """Logical bus name -> its configuration, for every bus ``device`` uses."""
        d = self.devices.get(device)
        if d is None or d.role is not Role.INTERFACE:
            raise ParamError(f"device {device!r} has no interface table in [{_TABLE_KEY}]"
                             + (f" of {self.source}" if self.source else ""))
        self._check_device(harness, device)
        used = harness.buses_of(device)
        if d.shared:
            return {b: d.buses[_ALL] for b in used}
        return {b: d.buses[b] for b in used}

    def open(self, harness: Harness, device: str) -> dict[str, can.BusABC]:
        """Open the python-can buses of ``device``: logical bus name -> bus (shared per channel)."""
        cfgs = self.bus_configs(harness, device)
        by_key: dict[tuple[str, str], can.BusABC] = {}
        out: dict[str, can.BusABC] = {}
        try:
            for name, cfg in cfgs.items():
                if cfg.key() not in by_key:
                    fd = any(harness.bus(n).fd for n, c in cfgs.items() if c.key() == cfg.key())
                    by_key[cfg.key()] = can.Bus(**cfg.bus_kwargs(fd))
                out[name] = by_key[cfg.key()]
        except BaseException:
            for b in by_key.values():
                b.shutdown()
            raise
        return out


def _bus_config(where: str, table: Mapping[str, Any]) -> BusConfig:
    if not isinstance(table, Mapping):
        raise ParamError(f"{where}: expected a table of python-can arguments, got {table!r}")
    kw = dict(table)
    interface = kw.pop("interface", None)
    channel = kw.pop("channel", None)
    if not isinstance(interface, str) or not interface:
        raise ParamError(f"{where}: needs interface = \"…\" (python-can interface name: pcan, kvaser, slcan, "
                         "gs_usb, socketcan, socketcand, hilbridge, …)")
    if channel is None or isinstance(channel, bool) or not isinstance(channel, str | int):
        raise ParamError(f"{where}: needs channel = \"…\" (e.g. PCAN_USBBUS1, 0, /dev/ttyACM0, can0)")
    for k, v in kw.items():
        if isinstance(v, Mapping | list):
            raise ParamError(f"{where}: {k} = {v!r}: python-can arguments are plain values")
    return BusConfig(interface, channel, kw)


def parse_hardware(table: Mapping[str, Any], source: str = "") -> Hardware:
    """Build :class:`Hardware` from the ``[hardware]`` table (already parsed TOML)."""
    devices: dict[str, DeviceHardware] = {}
    for name, value in table.items():
        where = f"[{_TABLE_KEY}.{name}]" + (f" in {source}" if source else "")
        if isinstance(value, str):
            try:
                role = Role(value)
            except ValueError:
                raise ParamError(f"{where}: {value!r} is not a role: use \"external\" (a real device plays it), "
                                 "\"emulated\", or a table of interfaces") from None
            if role is Role.INTERFACE:
                raise ParamError(f"{where}: give the interfaces as a table, not the word 'interface'")
            devices[name] = DeviceHardware(name, role)
            continue
        if not isinstance(value, Mapping):
            raise ParamError(f"{where}: expected \"external\", \"emulated\" or a table, got {value!r}")
        sub = {k: v for k, v in value.items() if isinstance(v, Mapping)}
        flat = {k: v for k, v in value.items() if not isinstance(v, Mapping)}
        buses: dict[str, BusConfig] = {}
        if flat:  # the same interface for every bus of the device
            if sub:
                raise ParamError(f"{where}: give either one interface for all buses (interface, channel, …) "
                                 f"or one table per bus ({', '.join(sub)}), not both")
            buses = {_ALL: _bus_config(where, flat)}
        for bus, t in sub.items():
            buses[bus] = _bus_config(f"[{_TABLE_KEY}.{name}.{bus}]" + (f" in {source}" if source else ""), t)
        devices[name] = DeviceHardware(name, Role.INTERFACE, buses, shared=bool(flat))
    return Hardware(devices, source)


def load_hardware(path: Path | str) -> Hardware:
    """The ``[hardware]`` table of the rig config at ``path`` (empty if it has none)."""
    table = read_toml(path).get(_TABLE_KEY, {})
    if not isinstance(table, Mapping):
        raise ParamError(f"{path}: 'hardware' must be a table ([hardware]), got {table!r}")
    return parse_hardware(table, str(Path(path).resolve()))


def _toml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise ParamError(f"cannot write {v!r} to a TOML parameter file")


def _flat(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def split_config(path: Path | str | None, workdir: Path) -> tuple[Path | None, Hardware]:
    """(a config path holding only the rig parameters, the hardware table).

    Without a ``[hardware]`` table the path is returned unchanged; with one, the parameters
    are written (flattened) to ``workdir/rig-params.toml`` so :func:`bridge.rig.config.make_rig`
    reads exactly what it would have read.
    """
    if path is None:
        return None, Hardware()
    table = read_toml(path)
    if _TABLE_KEY not in table:
        return Path(path), Hardware()
    hw_table = table.pop(_TABLE_KEY)
    if not isinstance(hw_table, Mapping):
        raise ParamError(f"{path}: 'hardware' must be a table ([hardware]), got {hw_table!r}")
    hw = parse_hardware(hw_table, str(Path(path).resolve()))
    workdir.mkdir(parents=True, exist_ok=True)
    out = workdir / "rig-params.toml"
    lines = [f"# rig parameters of {path}, without its hardware table (written by hilbridge)"]
    lines += [f'"{k}" = {_toml_scalar(v)}' for k, v in sorted(_flat(table).items())]
    out.write_text("\n".join(lines) + "\n")
    return out, hw


#: python modules an interface needs, and the pip package that provides each.
_PIP = {"usb": "pyusb", "serial": "pyserial", "gs_usb": "gs_usb", "canlib": "canlib", "pcan": "python-can",
        "can_remote": "python-can-remote", "cantact": "cantact", "ics": "python-ics"}


def explain_open_error(cfg: BusConfig, exc: BaseException) -> str:
    """What a failure to open ``cfg`` means and what to do about it."""
    text = str(exc)
    iface, ch = cfg.interface, cfg.channel
    m = re.search(r"No module named '([\w.]+)'", text)
    if isinstance(exc, ModuleNotFoundError) or m:
        mod = (m.group(1) if m else getattr(exc, "name", "") or "?").split(".")[0]
        pkg = _PIP.get(mod, mod)
        extra = " and `pip install gs_usb`" if iface == "gs_usb" and mod == "usb" else ""
        return f"no module named {mod!r}: the {iface} interface needs it: `pip install {pkg}`{extra}"
    if "Unknown interface type" in text:
        return (f"python-can has no interface {iface!r} (names: pcan, kvaser, slcan, gs_usb, socketcan, socketcand, "
                "hilbridge, virtual, vector, ixxat, …)")
    if iface == "pcan" and ("pcanbasic" in text.lower() or (isinstance(exc, OSError) and "library" in text)):
        return ("PEAK's PCAN-Basic library is not installed (Linux: libpcanbasic from peak-system.com; Windows: the "
                "PCAN-Basic DLL). On Linux the kernel driver peak_usb also makes the adapter can0: use "
                "interface = \"socketcan\"")
    if iface == "pcan" and ("not found" in text.lower() or "PCAN_ERROR_ILLHW" in text or "0x1400" in text):
        return f"device not found: no PEAK adapter on channel {ch!r} (PCAN_USBBUS1 is the first USB adapter); plugged in?"
    if iface == "kvaser" and (isinstance(exc, NameError) or "canlib" in text.lower()):
        return ("Kvaser CANlib is not installed (Linux: linuxcan from kvaser.com; Windows: the Kvaser drivers). On "
                "Linux the kernel driver kvaser_usb also makes the adapter can0: use interface = \"socketcan\"")
    if iface == "slcan":
        if "Permission denied" in text:
            return f"no permission to open {ch}: add yourself to the dialout group (then log in again)"
        if "No such file" in text or "could not open port" in text:
            return (f"device not found: serial port {ch} does not exist: is the CANable (slcan firmware) plugged in? "
                    "`ls /dev/ttyACM* /dev/serial/by-id/`")
    if iface == "gs_usb" and ("not found" in text.lower() or "No backend" in text or "Access denied" in text):
        return ("device not found or not accessible: no gs_usb adapter (CANable with candleLight firmware, USB id "
                "1d50:606f) visible to libusb; plugged in, and a udev rule for non-root access?")
    if iface == "socketcan" and isinstance(exc, OSError):
        if exc.errno == errno.EAFNOSUPPORT:
            return "this kernel (or container) has no SocketCAN: AF_CAN is not supported"
        if exc.errno == errno.ENODEV:
            return (f"device not found: there is no network interface {ch}: `ip link show`; for a USB adapter load its "
                    "driver (peak_usb, kvaser_usb, gs_usb) and plug it in")
        if exc.errno == errno.ENETDOWN:
            return (f"{ch} is down: `sudo ip link set {ch} up type can bitrate 1000000 dbitrate 5000000 fd on` "
                    "(classic: without dbitrate/fd)")
    if iface in ("hilbridge", "socketcand") and ("refused" in text.lower() or isinstance(exc, ConnectionError)):
        host, port = cfg.kwargs.get("host", "127.0.0.1"), cfg.kwargs.get("port", 29536)
        return f"nothing listens at {host}:{port}: start `hilbridge hub --host {host} --port {port}` (or socketcand) there"
    return f"{type(exc).__name__}: {text}"
