"""The feed-drive plant alone (firmware_sim.feed_drive), driven through ArrayInputs.

References are closed forms: the rigid body behind a first-order current loop, free fall
against a constant drag torque, the paper's eq. 1 and eq. 7, and the failsafe limit
exactly on both sides.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import pytest

from firmware_sim.base import ParamError, ParamValue
from firmware_sim.feed_drive import (
    BRAKE_INERTIA_KG_M2,
    MOTOR_INERTIA_KG_M2,
    NOMINAL_TORQUE_NM,
    FeedDrive,
    drive_params,
    max_feed_force_n,
    static_torque_nm,
)
from firmware_sim.testing import ArrayInputs, CollectOutputs
from protocols.errors import HarnessError
from protocols.feed_drive_wires import DriveStatus, feed_drive_harness
from protocols.frames import Fault, FaultCode

H = feed_drive_harness()
T_ENC = 250e-6
LAT = 100e-6


def _run(values: Mapping[str, ParamValue], torque_nm: tuple[float, float, float], t_end_s: float,
         chunks: int = 1) -> tuple[FeedDrive, CollectOutputs]:
    d = FeedDrive(drive_params(values), H)
    n = int(t_end_s / T_ENC) + 2
    volts = np.tile(np.asarray(torque_nm) / H.wire("torque_cmd").units_per_volt, (n, 1))
    inp, out = ArrayInputs(H, {"torque_cmd": volts}), CollectOutputs()
    edges = np.linspace(0, round(t_end_s * 1e9), chunks + 1).astype(np.int64)[1:]
    for t in edges:
        d.advance(int(t), inp, out)
    return d, out


NO_FRICTION: dict[str, ParamValue] = {"feed_drive.friction_coefficient": 0.0, "feed_drive.preload_torque_nm": 0.0,
               "feed_drive.load_profile": "none"}


def test_paper_reconstructions_of_lost_digits() -> None:
    d = FeedDrive(drive_params(), H)
    # ε = M_n/J_t on x reproduces the paper's a = 2.68 m/s² (eq. 11: a = ε·p/2π) — the screw-inertia fit
    assert NOMINAL_TORQUE_NM / d.J[0] * 0.006 / (2 * math.pi) == pytest.approx(2.68, rel=1e-3)
    # catalogue rated angular accelerations (the paper's ε_M and ε_Mb): 3880 and 3370 rad/s²
    assert pytest.approx(3880, rel=1e-3) == NOMINAL_TORQUE_NM / MOTOR_INERTIA_KG_M2
    assert pytest.approx(3370, rel=1e-3) == NOMINAL_TORQUE_NM / (MOTOR_INERTIA_KG_M2 + BRAKE_INERTIA_KG_M2)
    # eq. 7: F_max·p/(2π·0.9) = 6.66 N·m  <=>  F_max = 6277 N (the paper's "≈ 6.28 kN")
    assert max_feed_force_n() == pytest.approx(6276.9, abs=0.1)
    assert static_torque_nm(6280.0) == pytest.approx(6.663, abs=5e-4)


def test_eq1_and_eq3_against_hand_values() -> None:
    # [1000 + 150(2.68 + 0.01·9.81)]·0.006/(2π·0.9) + 0.2 = 1416.7150·1.061033e-3 + 0.2 (by hand)
    assert static_torque_nm(1000.0, mass_kg=150.0, accel_m_per_s2=2.68, friction_coefficient=0.01,
                            preload_torque_nm=0.2) == pytest.approx(1.703182, rel=1e-6)
    # vertical, up: [0 + 180(0 + 9.81)]·1.061033e-3 = 1.873572; down: −1.873572
    assert static_torque_nm(0.0, mass_kg=180.0, vertical=True) == pytest.approx(1.873572, rel=1e-6)
    assert static_torque_nm(0.0, mass_kg=180.0, vertical=True, upward=False) == pytest.approx(-1.873572, rel=1e-6)


def test_rigid_body_behind_the_current_loop_is_integrated_exactly() -> None:
    u = 2.0
    d, out = _run(NO_FRICTION, (u, 0.0, 0.0), 0.05)
    logs = d.logs()
    t = logs["t_s"]
    tc = 1.0 / (2 * math.pi * 2000.0)
    s = np.maximum(t - LAT, 0.0)  # the torque command arrives one link latency late
    J = d.J[0]
    omega = u / J * (s - tc * (1 - np.exp(-s / tc)))
    theta = u / J * (0.5 * s * s - tc * s + tc * tc * (1 - np.exp(-s / tc)))
    mm = 6.0 / (2 * math.pi)
    np.testing.assert_allclose(logs["x_vel_mm_per_min"], omega * mm * 60, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(logs["x_pos_mm"], theta * mm, rtol=1e-9, atol=1e-12)
    # the encoder is the floor of the motor angle in 8192ths of a turn
    enc = out.array("drive_encoder")
    np.testing.assert_array_equal(enc[:, 0], np.floor(theta * 8192 / (2 * math.pi)))


def test_result_does_not_depend_on_the_plant_step_or_the_chunking() -> None:
    a, _ = _run({**NO_FRICTION, "feed_drive.plant_step_us": 25.0}, (1.0, -0.5, 0.3), 0.02, chunks=1)
    b, _ = _run({**NO_FRICTION, "feed_drive.plant_step_us": 5.0}, (1.0, -0.5, 0.3), 0.02, chunks=7)
    la, lb = a.logs(), b.logs()
    for key in ("x_pos_mm", "y_vel_mm_per_min", "z_pos_mm"):
        np.testing.assert_allclose(la[key], lb[key], rtol=1e-9, atol=1e-12)


def test_gravity_pulls_the_z_head_down_against_the_nut_drag() -> None:
    values = {"feed_drive.load_profile": "none"}
    d, _ = _run(values, (0.0, 0.0, 0.0), 0.05)
    logs = d.logs()
    k = 0.006 / (2 * math.pi * 0.9)
    a = (180.0 * 9.81 * k - 0.2) / d.J[2]  # rad/s², preload drag opposes the fall
    theta = -0.5 * a * logs["t_s"] ** 2
    np.testing.assert_allclose(logs["z_pos_mm"], theta * 6.0 / (2 * math.pi), rtol=1e-9, atol=1e-12)
    # holding the weight: the head drops only until the command arrives (latency + current lag),
    # then static friction holds it still
    d2, out2 = _run(values, (0.0, 0.0, 180.0 * 9.81 * k), 0.05)
    z = d2.logs()["z_pos_mm"]
    assert np.abs(z).max() < 0.2e-3
    assert np.all(z[len(z) // 2:] == z[-1])
    assert int(out2.array("drive_status")[-1, 2]) & DriveStatus.STICK


def test_static_friction_holds_below_and_breaks_away_above_its_torque() -> None:
    values = {"feed_drive.load_profile": "none"}
    tf_y = 0.01 * 250.0 * 9.81 * 0.006 / (2 * math.pi * 0.9) + 0.2
    held, _ = _run(values, (0.0, 0.95 * tf_y, 0.0), 0.05)
    moved, _ = _run(values, (0.0, 1.05 * tf_y, 0.0), 0.05)
    assert held.logs()["y_pos_mm"].max() == 0.0
    assert moved.logs()["y_pos_mm"][-1] > 0.0


def _paper_trip(final_nm: float) -> tuple[FeedDrive, CollectOutputs]:
    return _run({"feed_drive.paper_load_final_nm": final_nm}, (0.0, 0.0, 0.0), 0.3)


def test_paper_load_exactly_at_the_limit_runs() -> None:
    d, out = _paper_trip(6.66)
    assert out.events == [] and d.logs()["fault_t_s"].size == 0
    assert not (out.array("drive_status").astype(int) & DriveStatus.OVERLOAD).any()
    assert d.logs()["x_static_torque_nm"].max() == 6.66


def test_paper_load_one_ulp_above_the_limit_trips_at_the_step() -> None:
    d, out = _paper_trip(math.nextafter(6.66, 7.0))
    assert out.events == [("fault_feed_drive", Fault(FaultCode.OVERLOAD, 1, 2, 200_000))]
    assert d.logs()["fault_t_s"].tolist() == [0.2]
    status = out.array("drive_status").astype(int)
    t_status = np.arange(len(status)) * 1e-3
    assert not (status[t_status < 0.2, 0] & DriveStatus.OVERLOAD).any()
    assert (status[t_status >= 0.2, 0] & DriveStatus.OVERLOAD).all()  # latched from the 0.2 s sample on
    assert not (status[:, 1:] & DriveStatus.OVERLOAD).any()


@pytest.mark.parametrize(("factor", "trips"), [(1 - 1e-9, False), (1 + 1e-9, True)])
def test_feed_force_limit_on_both_sides(factor: float, trips: bool) -> None:
    # y without friction: M_st = |F|·p/(2π η); F at F_max·(1 ± 1e-9)
    f = max_feed_force_n() * factor
    values = {**NO_FRICTION, "feed_drive.y.force_n": -f}
    _, out = _run(values, (0.0, 0.0, 0.0), 0.01)
    assert bool(out.events) is trips


@pytest.mark.parametrize(("factor", "trips"), [(1 - 1e-9, False), (1 + 1e-9, True)])
def test_z_weight_counts_towards_the_static_torque(factor: float, trips: bool) -> None:
    k = 0.006 / (2 * math.pi * 0.9)
    weight = 180.0 * 9.81
    push_down = (6.66 * factor - 0.2) / k - weight  # |F − m g|·k + M_r = 6.66·factor
    _, out = _run({"feed_drive.load_profile": "none", "feed_drive.z.force_n": -push_down}, (0.0, 0.0, 0.0), 0.01)
    assert bool(out.events) is trips


def test_acceleration_torque_does_not_count() -> None:
    # full peak torque on every axis: J·ε = 13.8 N·m, far above 6.66 N·m, and no trip
    _, out = _run({"feed_drive.load_profile": "none"}, (13.8, 13.8, 13.8), 0.05)
    assert out.events == []
    # commands beyond the peak are clipped and flagged
    d, out = _run(NO_FRICTION, (20.0, 0.0, 0.0), 0.01)
    assert d.logs()["x_torque_nm"].max() <= 13.8
    assert int(out.array("drive_status")[-1, 0]) & DriveStatus.TORQUE_LIMIT


def test_bad_configuration_is_refused_with_the_fix() -> None:
    with pytest.raises(ParamError, match="does not divide"):
        FeedDrive(drive_params({"feed_drive.plant_step_us": 30.0}), H)
    with pytest.raises(HarnessError, match="screw_lead_mm"):
        FeedDrive(drive_params(), feed_drive_harness(encoder_counts_per_rev=4096))
    with pytest.raises(ParamError, match="friction torque"):
        FeedDrive(drive_params({"feed_drive.paper_load_initial_nm": 0.1}), H)
    with pytest.raises(ParamError, match="load_profile"):
        drive_params({"feed_drive.load_profile": "fig7"})


def test_harness_fits_its_buses_and_keeps_clear_of_the_thesis_ids() -> None:
    from protocols.busload import check_harness
    from protocols.wires import thesis_harness

    loads = {bl.bus.name: bl.load for bl in check_harness(H)}  # raises above the 80 % ceiling
    assert loads["drive_cmd"] == pytest.approx(0.5535, abs=1e-3)  # 4000 × 135 bits + heartbeat
    assert loads["drive_fb"] == pytest.approx(0.4089, abs=1e-3)
    th = thesis_harness()
    thesis_ids = {w.can_id for w in th.wires} | {e.can_id for e in th.events}
    assert not thesis_ids & ({w.can_id for w in H.wires} | {e.can_id for e in H.events})
    # an 8 kHz servo would overload the command bus: refused, with the wire named
    with pytest.raises(HarnessError, match="torque_cmd"):
        check_harness(feed_drive_harness(servo_hz=8000.0))
