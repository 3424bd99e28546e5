"""Filter designs memoised on disk equal scipy's, and spare a process the scipy.signal import."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from firmware_sim.cutting import Material, ToolGeometry, _compute_waveform_shape, _waveform_shape
from firmware_sim.dsp import SosFilter, butter_lowpass_sos, sosfilt_exact
from firmware_sim.machine import Machine


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HILBRIDGE_CACHE_DIR", str(tmp_path))
    return tmp_path / "designs"


@pytest.mark.parametrize(("order", "cutoff_hz", "fs_hz"), [(5, 1300.0, 10_000.0), (3, 338.4, 752.0), (8, 4000.0, 10_000.0)])
def test_butterworth_from_the_cache_is_scipys(cache: Path, order: int, cutoff_hz: float, fs_hz: float) -> None:
    ref = signal.butter(order, cutoff_hz, btype="low", fs=fs_hz, output="sos")
    first = butter_lowpass_sos(order, cutoff_hz, fs_hz)  # computed, stored
    assert len(list(cache.glob("butter_lowpass_sos-*.npz"))) == 1
    again = butter_lowpass_sos(order, cutoff_hz, fs_hz)  # from the file
    assert first.tobytes() == ref.tobytes() and again.tobytes() == ref.tobytes()


def test_loadcell_design_from_the_cache_is_scipys(cache: Path) -> None:
    args = (2_500.0, 0.05, 1000.0, 25e-6)
    wn = 2 * np.pi * args[0]
    num = np.polymul([wn * wn], [args[2], 0.0])
    den = np.polymul([1.0, 2 * args[1] * wn, wn * wn], [args[2], 1.0])
    ad, bd, cd, dd, _ = signal.cont2discrete(signal.tf2ss(num, den), args[3], method="zoh")
    b_ref, a_ref = signal.ss2tf(ad, bd, cd, dd)
    for _ in range(2):  # computed, then read back
        b, a = Machine._loadcell_tf(*args)
        assert b.tobytes() == np.asarray(b_ref[0]).tobytes() and a.tobytes() == np.asarray(a_ref).tobytes()


def test_a_damaged_or_foreign_file_is_computed_again(cache: Path) -> None:
    ref = butter_lowpass_sos(5, 1300.0, 10_000.0)
    (path,) = cache.glob("butter_lowpass_sos-*.npz")
    path.write_bytes(b"not a design")
    assert butter_lowpass_sos(5, 1300.0, 10_000.0).tobytes() == ref.tobytes()
    np.savez(path, key=np.array("another design"), n=np.array(1), a0=np.zeros((3, 6)))
    assert butter_lowpass_sos(5, 1300.0, 10_000.0).tobytes() == ref.tobytes()


def test_an_unwritable_cache_only_costs_the_computation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache directory would be")
    monkeypatch.setenv("HILBRIDGE_CACHE_DIR", str(blocker))
    ref = signal.butter(5, 1300.0, fs=10_000.0, output="sos")
    assert butter_lowpass_sos(5, 1300.0, 10_000.0).tobytes() == ref.tobytes()


def test_chunk_matrix_sosfilt_is_scipys() -> None:
    rng = np.random.default_rng(2)
    for order in (1, 2, 5, 7):
        sos = signal.butter(order, float(rng.uniform(50, 4000)), fs=10_000.0, output="sos")
        x = rng.standard_normal((6, 11))
        zi = rng.standard_normal((sos.shape[0], 6, 2))
        y_ref, z_ref = signal.sosfilt(sos, x, axis=-1, zi=zi)
        y, z = sosfilt_exact(sos, x, zi)
        assert y.tobytes() == y_ref.tobytes() and z.tobytes() == z_ref.tobytes()
    SosFilter(signal.butter(5, 1300.0, fs=10_000.0, output="sos"))  # builds from it


def test_a_warm_cache_spares_the_scipy_signal_import(tmp_path: Path) -> None:
    code = ("import sys\n"
            "from firmware_sim.base import Params\n"
            "from firmware_sim.daq import Daq\n"
            "from firmware_sim.machine import Machine\n"
            "from protocols.wires import thesis_harness\n"
            "h = thesis_harness()\n"
            "Machine(Params(Machine.PARAMS), h); Daq(Params(Daq.PARAMS), h)\n"
            "print('scipy.signal' in sys.modules)\n")
    env = {**os.environ, "HILBRIDGE_CACHE_DIR": str(tmp_path), "HILBRIDGE_KERNELS": "numpy"}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
            for _ in range(2)]
    assert [r.stdout.strip() for r in runs] == ["True", "False"]


def test_force_waveform_table_from_the_cache_is_the_computed_one(cache: Path) -> None:
    """The machine's force-waveform table comes from the file bit for bit, per tool and material:
    another tilt is another entry, not the first one's table."""
    for tilt in (25.0, 20.0):
        geometry, material = ToolGeometry(tilt_deg=tilt), Material()
        args = (geometry, material, 10.0, 60.0, 9, 32, 24)
        ref = _compute_waveform_shape(*args)
        _waveform_shape.cache_clear()
        first = _waveform_shape(*args)  # computed, stored
        _waveform_shape.cache_clear()
        again = _waveform_shape(*args)  # from the file
        assert first.tobytes() == ref.tobytes() and again.tobytes() == ref.tobytes()
        assert again.shape == ref.shape and not again.flags.writeable
    assert len(list(cache.glob("waveform_shape-*.npz"))) == 2
    _waveform_shape.cache_clear()
