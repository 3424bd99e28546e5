"""Shared fixtures. Tests never depend on the working directory."""

from __future__ import annotations

import os
import sys
from collections.abc import Generator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def vcan_available(channel: str = "vcan0") -> str | None:
    """None if ``channel`` can be opened as a raw CAN socket, else the reason it cannot."""
    from bridge.transports.busmap import vcan_reason

    return vcan_reason(channel)


VCAN_HOWTO = (
    "needs vcan0: `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
    "sudo ip link set vcan0 mtu 72 && sudo ip link set up vcan0`, or run the vcan tests inside "
    "a Linux VM that has it: `bash tools/vcan_vm.sh` (what `bash .ci/run` does; see docs/ci.md)"
)


#: What ``pytest.importorskip`` says when the module is missing (pytest's own wording).
IMPORTORSKIP_PREFIX = "could not import "


def in_ci() -> bool:
    """True where CI runs the suite (``.ci/run`` sets CI=true, as CI services do)."""
    return os.environ.get("CI", "").lower() == "true"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]
                              ) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """In CI a test skipped for a missing package fails instead: CI installs every extra
    (``pip install -e .[all]``), so such a skip means a feature went untested there."""
    report = yield
    if report.skipped and in_ci() and call.excinfo is not None:
        reason = str(call.excinfo.value)
        if reason.startswith(IMPORTORSKIP_PREFIX):
            report.outcome = "failed"
            report.longrepr = (f"skipped for a missing package, which CI does not allow: {reason}; "
                               "add the package to an extra in pyproject.toml (CI installs .[all])")
    return report


def _deselect_realtime(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Wall-clock tests (``realtime``) run only when the marker expression asks for them.

    They follow the wall clock (real-time nodes), so their bounds are set for their own CI
    stage (``pytest -m realtime``, a load of up to 4 on 2 cores); the default suite
    (``pytest -m "not vcan"``) leaves them out and holds on a busy machine.
    """
    if "realtime" in (config.option.markexpr or ""):
        return
    drop = [i for i in items if "realtime" in i.keywords]
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = [i for i in items if "realtime" not in i.keywords]


@pytest.hookimpl(trylast=True)  # after -m deselection: only selected vcan tests count
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    _deselect_realtime(config, items)
    reason = vcan_available()
    if reason is None:
        return
    # The CI VM sets this: there a vcan test that cannot run is an error, never a silent skip.
    if os.environ.get("HILBRIDGE_REQUIRE_VCAN") == "1" and any("vcan" in i.keywords for i in items):
        raise pytest.UsageError(f"HILBRIDGE_REQUIRE_VCAN=1 but vcan: {reason}; {VCAN_HOWTO}")
    skip = pytest.mark.skip(reason=f"vcan: {reason}; {VCAN_HOWTO}")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)
