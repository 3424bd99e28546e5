"""Waiting for a recording subprocess to have frames on disk (shared by the recording tests)."""

from __future__ import annotations

import subprocess
import time
import warnings
from pathlib import Path

import pytest

from bridge.recording.mcap_io import McapFormatError, McapTruncatedWarning, scan_mcap


def wait_for_frames(path: Path, proc: subprocess.Popen[bytes], timeout_s: float = 120.0) -> None:
    """Poll the growing file until a chunk with CAN frames is on disk (no fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        if path.exists() and path.stat().st_size > 0:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", McapTruncatedWarning)
                try:
                    if any(item.topic.startswith("/can/") for item in scan_mcap(path)):
                        return
                except McapFormatError:  # not even the magic written yet
                    pass
        time.sleep(0.05)  # polling the file, not synchronising
    pytest.fail(f"{path}: no frames on disk within {timeout_s} s")
