"""The emulated rig minus one device: what your device is tested against.

::

    with EmulatedRig("linear-groove", device_under_test="daq", compensation="deflection",
                     duration_s=1.0, workdir=tmp) as rig:
        start_my_daq(dbc=rig.dbc, sensor=rig.bus_kwargs("sensor"), control=rig.bus_kwargs("control"))
        run = rig.run()                 # the other nodes, in real time, until the run ends
    run.summary, run.logs["pmac"], rig.recording

The device under test is marked ``external`` (bridge/rig/hardware.py): the orchestrator
starts every other node in its own process on the wall clock from one shared epoch, and they
wait for the external device's frames like they would for the emulated one's. Everything on
the buses, the device's own frames too, is recorded to :attr:`EmulatedRig.recording`
(``hilbridge decode`` / ``hilbridge report`` read it).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from bridge.experiments.contract import Options
from bridge.experiments.registry import RigSettings, build_rig
from bridge.experiments.run import ExperimentRun, run_experiment
from bridge.rig.hardware import parse_hardware
from bridge.rig.orchestrate import hub_realtime
from bridge.runtime.realtime import RealtimeOptions
from bridge.transports.busmap import Transport, vcan_reason
from bridge.transports.hub import HubServer
from firmware_sim.base import ParamError, ParamValue
from protocols.dbc import generate_dbc
from protocols.errors import HilbridgeError

#: The channel the rig uses when the kernel has it.
VCAN_CHANNEL = "vcan0"


class RigRunError(HilbridgeError, RuntimeError):
    """The emulated rig's run failed or did not end in time (the message says which node and why)."""


class EmulatedRig:
    """An experiment's rig without ``device_under_test``, for a device of your own to complete.

    ``transport``: ``"auto"`` (vcan0 if it is up, else a hub started here), ``"hub"`` or
    ``"socketcan"``. ``heartbeat_misses``: heartbeat periods of silence after which the rig's
    nodes give up on a peer (your device's heartbeat, if it sends one; default 10). ``record``:
    record the run to :attr:`recording` (default; the recorder costs some CPU beside the real-time
    nodes: on a loaded machine, ``record=False`` leaves them more).
    ``compensation``, ``tuning``, ``tool``, ``duration_s``, ``settings``, ``seed``: as for
    :func:`bridge.run_experiment`.
    """

    def __init__(self, experiment: str = "linear-groove", *, device_under_test: str, workdir: Path | str,
                 compensation: str | None = None, tuning: str | None = None, tool: str | None = None,
                 duration_s: float | None = None, settings: Mapping[str, ParamValue] | None = None,
                 seed: int | None = None, transport: str | Transport = Transport.AUTO,
                 heartbeat_misses: int = 10, record: bool = True) -> None:
        self.experiment = experiment
        self.device_under_test = device_under_test
        self.workdir = Path(workdir)
        self._run_args: dict[str, Any] = {"compensation": compensation, "tuning": tuning, "tool": tool,
                                          "duration_s": duration_s, "settings": dict(settings or {}), "seed": seed}
        self.rig, _ = build_rig(RigSettings(experiment, Options(compensation, tuning, tool), dict(settings or {}),
                                            None, seed, duration_s))
        if device_under_test not in self.rig.spec.devices:
            raise ParamError(f"{experiment}'s rig has no device {device_under_test!r} "
                             f"(devices: {', '.join(self.rig.spec.devices)})")
        self.transport = self._resolve(Transport(transport) if isinstance(transport, str) else transport)
        self.heartbeat_misses = heartbeat_misses
        self._hub: HubServer | None = None
        self.hub_port: int | None = None
        self._thread: threading.Thread | None = None
        self._result: ExperimentRun | None = None
        self._error: BaseException | None = None
        self.workdir.mkdir(parents=True, exist_ok=True)
        #: the rig's DBC: every frame and signal your device reads and writes
        self.dbc = self.workdir / "rig.dbc"
        self.dbc.write_text(generate_dbc(self.rig.harness))
        #: every frame on the buses, your device's included, and the rig's logs (after :meth:`run`)
        self.recording: Path | None = self.workdir / "run.mcap" if record else None

    @staticmethod
    def _resolve(transport: Transport) -> Transport:
        if transport is Transport.AUTO:
            return Transport.SOCKETCAN if vcan_reason(VCAN_CHANNEL) is None else Transport.HUB
        if transport not in (Transport.HUB, Transport.SOCKETCAN):
            raise ParamError(f"transport {transport.value!r}: a device of your own joins the rig over the hub or "
                             "socketcan (vcan0), or auto")
        return transport

    # -- the bus your device joins ---------------------------------------------------------------
    @property
    def buses(self) -> list[str]:
        """The harness buses the device under test is on."""
        return list(self.rig.harness.buses_of(self.device_under_test))

    def bus_kwargs(self, bus: str) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus(**…)`` for harness bus ``bus`` (e.g. ``"sensor"``)."""
        fd = self.rig.harness.bus(bus).fd
        if self.transport is Transport.SOCKETCAN:
            return {"interface": "socketcan", "channel": VCAN_CHANNEL, "fd": fd}
        self._start_hub()
        return {"interface": "hilbridge", "channel": bus, "host": "127.0.0.1", "port": self.hub_port, "fd": fd}

    def bus_spec(self, bus: str) -> str:
        """:meth:`bus_kwargs` as ``key=value,…`` text (for a device started as its own process)."""
        return ",".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in self.bus_kwargs(bus).items())

    def _start_hub(self) -> None:
        if self._hub is None and self.transport is Transport.HUB:
            self._hub = HubServer(host="127.0.0.1", port=0)
            self.hub_port = self._hub.start()
            hub_realtime(self._hub)  # SCHED_FIFO where permitted, as a real-time run gives its own hub

    # -- the run ----------------------------------------------------------------------------------
    def run(self) -> ExperimentRun:
        """Start every other node in real time and wait until the run ends; its summary and logs.

        Start your device first (on :meth:`bus_kwargs`): the nodes begin at once."""
        self._start_hub()
        hub = ("127.0.0.1", self.hub_port) if self.hub_port is not None else None
        return run_experiment(self.experiment, **self._run_args, transport=self.transport, record=self.recording,
                              report_dir=None, hub_address=hub,
                              realtime=RealtimeOptions(heartbeat_misses=self.heartbeat_misses),
                              hardware=parse_hardware({self.device_under_test: "external"}))

    def start(self) -> None:
        """:meth:`run` in a background thread (your device's loop can then run in this one)."""
        if self._thread is not None:
            raise RigRunError("the rig is already running")
        self._start_hub()

        def target() -> None:
            try:
                self._result = self.run()
            except BaseException as exc:  # handed to wait(), which raises it in the test's thread
                self._error = exc

        self._thread = threading.Thread(target=target, name=f"hilbridge-{self.experiment}", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        """Whether a :meth:`start`-ed run is still going."""
        return self._thread is not None and self._thread.is_alive()

    def wait(self, timeout_s: float = 300.0) -> ExperimentRun:
        """The result of a :meth:`start`-ed run (RigRunError if it failed or outlasted ``timeout_s``)."""
        if self._thread is None:
            raise RigRunError("start() the rig first")
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RigRunError(f"the rig's run did not end within {timeout_s:g} s")
        if self._error is not None:
            raise RigRunError(f"the rig's run failed: {self._error}") from self._error
        assert self._result is not None  # internal: the thread ended without an error
        return self._result

    def close(self) -> None:
        """Stop the hub (after the run; a started run is waited for first)."""
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(60)
        if self._hub is not None:
            self._hub.stop()
            self._hub = None

    def __enter__(self) -> EmulatedRig:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
