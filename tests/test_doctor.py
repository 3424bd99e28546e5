"""``hilbridge doctor`` and the [hardware] table of a rig config (bridge/diagnostics/doctor.py, bridge/rig/hardware.py).

Interfaces that cannot exist here (a serial port that is not there, an unknown backend)
must fail with an explanation; ones that can (python-can ``virtual``) must open, and their
configured bitrates are compared with the harness's.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from bridge.cli.main import main
from bridge.diagnostics.doctor import Check, Status, configured_bitrates, run_doctor
from bridge.rig.hardware import BusConfig, Role, split_config
from firmware_sim.base import ParamError


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def _find(checks: list[Check], what: str) -> list[Check]:
    return [c for c in checks if what in c.what]


def test_defaults_are_healthy() -> None:
    checks = run_doctor(None, host=False)
    assert not [c for c in checks if c.status is Status.FAIL]
    budget = _find(checks, "bus budget")[0]
    assert budget.status is Status.OK and "sensor 44.1%" in budget.detail


def test_an_overloaded_bus_fails_the_budget_check() -> None:
    checks = run_doctor(None, values={"bus.sensor.data_bitrate": 1_000_000}, host=False)
    budget = _find(checks, "bus budget")[0]
    assert budget.status is Status.FAIL and "'sensor'" in budget.detail and "ceiling" in budget.detail


def test_config_splits_into_parameters_and_hardware(tmp_path: Path) -> None:
    cfg = _write(tmp_path, """
seed = 3
[pmac]
compensation = "deflection"
[hardware]
daq = "external"
[hardware.machine]
interface = "virtual"
channel = "m"
""")
    params, hw = split_config(cfg, tmp_path / "work")
    assert params is not None and "[hardware" not in params.read_text() and "interface" not in params.read_text()
    assert '"pmac.compensation" = "deflection"' in params.read_text()
    assert hw.role("daq") is Role.EXTERNAL and hw.role("machine") is Role.INTERFACE and hw.role("pmac") is Role.EMULATED
    assert hw.external == ["daq"]


def test_virtual_interfaces_open_and_a_wrong_bitrate_fails(tmp_path: Path) -> None:
    cfg = _write(tmp_path, """
[hardware.machine.sensor]
interface = "virtual"
channel = "doctor-sensor"
bitrate = 1000000
data_bitrate = 5000000
[hardware.machine.control]
interface = "virtual"
channel = "doctor-control"
bitrate = 500000
""")
    checks = run_doctor(cfg, host=False)
    opened = _find(checks, "machine sensor open") + _find(checks, "machine control open")
    assert [c.status for c in opened] == [Status.OK, Status.OK]
    assert _find(checks, "machine sensor bitrate")[0].status is Status.OK
    bad = _find(checks, "machine control bitrate")[0]
    assert bad.status is Status.FAIL
    assert "500000" in bad.detail and "1000000" in bad.detail and "bus.control.bitrate" in bad.detail
    assert _find(checks, "daq")[0].status is Status.INFO  # emulated


def test_missing_devices_and_modules_are_explained(tmp_path: Path) -> None:
    cfg = _write(tmp_path, """
[hardware.machine]
interface = "slcan"
channel = "/dev/hilbridge-no-such-canable"
bitrate = 1000000
[hardware.pmac]
interface = "no-such-backend"
channel = "x"
""")
    checks = run_doctor(cfg, host=False)
    slcan = _find(checks, "machine sensor+control open")[0]
    assert slcan.status is Status.FAIL and "device not found" in slcan.detail and "/dev/hilbridge-no" in slcan.detail
    unknown = _find(checks, "pmac sensor+control open")[0]
    assert unknown.status is Status.FAIL and "python-can has no interface 'no-such-backend'" in unknown.detail


@pytest.mark.skipif(importlib.util.find_spec("usb") is not None, reason="pyusb is installed here")
def test_gs_usb_without_pyusb_says_which_module_and_that_it_is_classic_only(tmp_path: Path) -> None:
    cfg = _write(tmp_path, """
[hardware.machine]
interface = "gs_usb"
channel = "canable"
index = 0
bitrate = 1000000
""")
    checks = run_doctor(cfg, host=False)
    assert "no module named 'usb'" in _find(checks, "machine sensor+control open")[0].detail
    fd = _find(checks, "machine sensor+control CAN FD")[0]
    assert fd.status is Status.FAIL and "classic CAN only" in fd.detail


def test_bitrate_from_timing_registers() -> None:
    pcan_fd = BusConfig("pcan", "PCAN_USBBUS1", {"fd": True, "f_clock_mhz": 80, "nom_brp": 1, "nom_tseg1": 63,
                                                  "nom_tseg2": 16, "nom_sjw": 16, "data_brp": 1, "data_tseg1": 11,
                                                  "data_tseg2": 4, "data_sjw": 4})
    nominal, data, how = configured_bitrates(pcan_fd)
    # f_clock / (brp (1 + tseg1 + tseg2)): 80 MHz / 80 tq and 80 MHz / 16 tq
    assert (nominal, data) == (1_000_000.0, 5_000_000.0) and "timing" in how


def test_bad_hardware_tables_are_refused_with_the_key(tmp_path: Path) -> None:
    with pytest.raises(ParamError, match="interface"):
        split_config(_write(tmp_path, "[hardware.machine.sensor]\nchannel = 'x'\n"), tmp_path)
    with pytest.raises(ParamError, match="'externl' is not a role"):
        split_config(_write(tmp_path, "[hardware]\ndaq = 'externl'\n"), tmp_path)
    checks = run_doctor(_write(tmp_path, "[hardware.machine.sensor]\ninterface = 'virtual'\nchannel = 'x'\n"),
                        host=False)
    table = _find(checks, "hardware table")[0]
    assert table.status is Status.FAIL and "no interface is given for control" in table.detail


def test_cli_exit_status(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["doctor", "--no-host"]) == 0
    assert "all good" in capsys.readouterr().out
    cfg = _write(tmp_path, "[hardware.daq]\ninterface = 'no-such-backend'\nchannel = 'x'\n")
    assert main(["doctor", "--no-host", "--config", str(cfg)]) == 1
    assert "FAIL" in capsys.readouterr().out
