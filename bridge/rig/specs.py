"""The rigs: which device classes play which node, and how each rig's harness is built from its parameters."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from firmware_sim.base import Device, Param, ParamValue
from protocols.wires import Harness, thesis_harness

RIG_PARAMS: tuple[Param, ...] = (
    Param("run.seed", 1, "", 0, 2**31 - 1, "seed of every random stream in the rig (noise, form, runout phase)",
          source="modelling choice"),
    Param("run.input_timeout_s", 20.0, "s", 0.1, 3600, "wall time a node waits for an input before reporting it"),
    Param("run.boot_timeout_s", 60.0, "s", 1.0, 86400,
          "wall time a node waits at start for its peers' first frames (at least 4x its own start-up and "
          "the slowest peer heard)", source="modelling choice: processes importing scipy in a slow VM take 20-30 s"),
    Param("bus.sensor.bitrate", 1_000_000, "bit/s", 10_000, 1_000_000, "CAN FD sensor bus nominal bitrate"),
    Param("bus.sensor.data_bitrate", 5_000_000, "bit/s", 0, 8_000_000, "CAN FD sensor bus data-phase bitrate"),
    Param("bus.control.bitrate", 1_000_000, "bit/s", 10_000, 1_000_000, "classic control bus bitrate"),
    Param("bus.ceiling", 0.80, "", 0.01, 1.0, "refuse a harness that loads any bus above this fraction"),
    Param("link.latency_s", 100e-6, "s", 0.0, 0.01,
          "transmission + driver latency added to every link (about one 64-byte FD frame at 1/5 Mbit/s)"),
    Param("link.frame_target_s", 1e-3, "s", 1e-4, 0.01,
          "aim for one frame per wire per this time: sets samples per frame of the 10 kHz wires"),
    Param("node.heartbeat_hz", 100.0, "Hz", 1.0, 1000.0, "heartbeat rate of every node (virtual time)"),
    Param("harness.force_volts_per_n", 0.5, "V/N", 0.01, 10.0,
          "charge-amplifier gain of the load cell outputs (±10 V = ±20 N at 0.5 V/N)"),
    Param("harness.daq_out_volts_per_um", 0.1, "V/um", 0.001, 10.0,
          "DAQ analog-out scaling of the prediction (±10 V = ±100 µm at 0.1 V/µm)"),
    Param("harness.encoder_um_per_count", 0.001, "um", 1e-5, 1.0, "linear encoder resolution"),
)


#: Node name -> "module:Class" of the thesis rig's devices.
THESIS_DEVICES: Mapping[str, str] = {
    "pmac": "firmware_sim.pmac:Pmac",
    "daq": "firmware_sim.daq:Daq",
    "machine": "firmware_sim.machine:Machine",
}


def load_class(path: str) -> type[Device]:
    module, _, cls = path.partition(":")
    obj = getattr(importlib.import_module(module), cls)
    if not (isinstance(obj, type) and issubclass(obj, Device)):
        raise TypeError(f"{path} is not a Device class")
    return obj


def _get(p: Mapping[str, ParamValue], key: str, default: float) -> float:
    v = p.get(key, default)
    return float(v)


def build_thesis_harness(p: Mapping[str, ParamValue]) -> Harness:
    """The thesis harness at the rates and scalings the parameters give."""
    return thesis_harness(
        machine_sample_hz=_get(p, "machine.sample_hz", 10_000.0),
        encoder_hz=_get(p, "machine.encoder_hz", 2_500.0),
        daq_sample_hz=_get(p, "daq.sample_hz", 10_000.0),
        pmac_loop_hz=_get(p, "pmac.loop_hz", 752.0),
        heartbeat_hz=_get(p, "node.heartbeat_hz", 100.0),
        force_volts_per_n=_get(p, "harness.force_volts_per_n", 0.5),
        daq_out_volts_per_um=_get(p, "harness.daq_out_volts_per_um", 0.1),
        encoder_um_per_count=_get(p, "harness.encoder_um_per_count", 0.001),
        sensor_bitrate=int(_get(p, "bus.sensor.bitrate", 1e6)),
        sensor_data_bitrate=int(_get(p, "bus.sensor.data_bitrate", 5e6)),
        control_bitrate=int(_get(p, "bus.control.bitrate", 1e6)),
        ceiling=_get(p, "bus.ceiling", 0.8),
        frame_target_s=_get(p, "link.frame_target_s", 1e-3),
        link_latency_s=_get(p, "link.latency_s", 100e-6),
    )


@dataclass(frozen=True)
class RigSpec:
    """Which devices a rig has and how its harness follows from its parameters."""

    name: str
    devices: Mapping[str, str]
    harness: Callable[[Mapping[str, ParamValue]], Harness]
    extra_params: tuple[Param, ...] = ()

    def device_classes(self) -> dict[str, type[Device]]:
        return {n: load_class(p) for n, p in self.devices.items()}

    def declarations(self) -> tuple[Param, ...]:
        decls: dict[str, Param] = {p.key: p for p in (*RIG_PARAMS, *self.extra_params)}
        for cls in self.device_classes().values():
            for p in cls.PARAMS:
                decls.setdefault(p.key, p)
        return tuple(decls.values())


THESIS_RIG = RigSpec("thesis", THESIS_DEVICES, build_thesis_harness)


def feed_drive_harness_of(p: Mapping[str, ParamValue]) -> Any:
    from firmware_sim.cascade import feed_drive_harness_from_params

    return feed_drive_harness_from_params(p)


#: The second paper's rig: the PMAC-like controller in cascade mode and a feed drive.
FEED_DRIVE_RIG = RigSpec(
    "feed-drive",
    {"pmac": "firmware_sim.cascade:CascadeController", "feed_drive": "firmware_sim.feed_drive:FeedDrive"},
    feed_drive_harness_of,
)


#: §5.7 large grooves: the thesis rig with the large-groove machine (firmware_sim/large_groove.py).
LARGE_GROOVE_RIG = RigSpec("large-groove", {**THESIS_DEVICES, "machine": "firmware_sim.large_groove:LargeGrooveMachine"},
                           build_thesis_harness)
