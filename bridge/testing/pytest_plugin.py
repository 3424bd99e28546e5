"""The pytest plugin (entry point ``pytest11``: loaded by any pytest in an environment where
hilbridge is installed): the ``hilbridge_rig`` fixture, a factory of :class:`EmulatedRig` s.

::

    def test_my_daq(hilbridge_rig):
        rig = hilbridge_rig("linear-groove", device_under_test="daq", compensation="deflection",
                            duration_s=1.0)
        with can.Bus(**rig.bus_kwargs("sensor")) as sensor:   # your device, on the rig's buses
            rig.start()                                       # the other devices, in real time
            while rig.running:
                ...                                           # read force frames, send daq_out
        run = rig.wait()
        assert run.summary["max_abs_error_um"] < 5

Each rig gets its own directory under the test's ``tmp_path`` (its DBC, its recording) and is
closed (its hub stopped) after the test. ``--hilbridge-transport auto|hub|socketcan`` chooses
the bus of every rig (default auto: vcan0 when it is up, else a hub). docs/testing-your-device.md.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from bridge.testing.emulated_rig import EmulatedRig

#: A factory of emulated rigs: ``hilbridge_rig(experiment, device_under_test=…, **options)``.
RigFactory = Callable[..., "EmulatedRig"]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hilbridge", "hilbridge: your device against the emulated rig")
    group.addoption("--hilbridge-transport", choices=("auto", "hub", "socketcan"), default="auto",
                    help="bus of the hilbridge_rig fixture's rigs (default auto: vcan0 when it is up, else a hub)")


@pytest.fixture
def hilbridge_rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[RigFactory]:
    """Make the emulated rig of an experiment without the device under test (:class:`EmulatedRig`)."""
    # imported here, not with the plugin: every pytest run in the environment loads the plugin,
    # and only a test that asks for a rig needs the rig's machinery (~1 s of imports)
    from bridge.testing.emulated_rig import EmulatedRig

    made: list[EmulatedRig] = []
    default_transport = str(request.config.getoption("--hilbridge-transport"))

    def make(experiment: str = "linear-groove", **kwargs: Any) -> EmulatedRig:
        kwargs.setdefault("transport", default_transport)
        rig = EmulatedRig(experiment, workdir=tmp_path / f"hilbridge-rig-{len(made)}", **kwargs)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()
