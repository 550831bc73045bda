"""KPIs (60)-(63) on synthetic recordings whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sbip.analysis.kpi import (
    command_start_time,
    compute_kpis,
    heading_lateral,
    hold_times,
    yaw_from_quaternion,
)

DT = 0.005
MASS = 50.0


def quat_zyx(roll, pitch, yaw):
    """x y z w of R = Rz(yaw) Ry(pitch) Rx(roll), by quaternion products."""

    def mul(a, b):
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return np.array(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ]
        )

    qz = np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
    qy = np.array([0, math.sin(pitch / 2), 0, math.cos(pitch / 2)])
    qx = np.array([math.sin(roll / 2), 0, 0, math.cos(roll / 2)])
    return mul(mul(qz, qy), qx)


def recording(seconds=6.0, start=1.0, vx=0.3, vy=0.1, yaw_rate=0.2, err_h=0.0, err_l=0.0):
    """A robot that stands until ``start`` and then walks with velocity error (err_h,
    err_l) in its heading frame while it turns at ``yaw_rate``."""
    t = np.arange(int(round(seconds / DT)) + 1) * DT
    n = len(t)
    walking = t >= start
    cmd_vx = np.where(walking, vx, 0.0)
    cmd_vy = np.where(walking, vy, 0.0)
    yaw = 0.4 + yaw_rate * t
    vh = np.where(walking, vx + err_h, 0.0)
    vl = np.where(walking, vy + err_l, 0.0)
    vel = np.column_stack(
        [
            np.cos(yaw) * vh - np.sin(yaw) * vl,
            np.sin(yaw) * vh + np.cos(yaw) * vl,
            0.05 * np.sin(7 * t),
        ]
    )
    return {
        "t": t,
        "base_velocity_world": vel,
        "cmd_vx": cmd_vx,
        "cmd_vy": cmd_vy,
        "foot_velocities": np.zeros((n, 4, 3)),
        "foot_contact": np.ones((n, 4), bool),
        "tau": np.ones((n, 12)),
        "joint_velocities": np.zeros((n, 12)),
        "mass": MASS,
        "base_yaw": yaw,
    }


def test_yaw_from_quaternion_inverts_zyx_composition():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p = rng.uniform(-0.5, 0.5, 2)
        y = rng.uniform(-math.pi + 1e-3, math.pi - 1e-3)
        assert yaw_from_quaternion(quat_zyx(r, p, y)) == pytest.approx(y, abs=1e-12)


def test_heading_lateral_projection():
    v_h, v_l = heading_lateral(np.array([[0.0, 1.0, 0.0]]), np.array([math.pi / 2]))
    assert (v_h[0], v_l[0]) == pytest.approx((1.0, 0.0), abs=1e-15)


def test_constant_velocity_error_gives_that_rmse():
    rec = recording(err_h=0.04, err_l=-0.03)
    # Before the command starts, a large error that the window must exclude.
    rec["base_velocity_world"][rec["t"] < 1.0, :2] = 5.0
    k = compute_kpis(**rec)
    assert k["t_start"] == pytest.approx(1.0)
    assert k["h_rmse"] == pytest.approx(0.04, rel=1e-12)
    assert k["l_rmse"] == pytest.approx(0.03, rel=1e-12)
    assert k["n_samples"] == pytest.approx(1001)
    assert k["duration"] == pytest.approx(5.0, rel=1e-12)
    speed = math.hypot(0.34, 0.07)
    assert k["distance"] == pytest.approx(speed * 5.0, rel=1e-12)
    assert k["mean_speed"] == pytest.approx(speed, rel=1e-12)
    # Same recording given as quaternions (with roll and pitch that must not matter).
    quat = np.array([quat_zyx(0.1, -0.2, y) for y in rec.pop("base_yaw")])
    k2 = compute_kpis(**rec, base_quaternion=quat)
    assert k2["h_rmse"] == pytest.approx(0.04, rel=1e-9)


def test_sinusoidal_error_rmse_is_amplitude_over_sqrt2():
    rec = recording(seconds=5.0, start=1.0, yaw_rate=0.0)
    t = rec["t"]
    yaw = rec["base_yaw"]
    e = 0.1 * np.sin(2 * np.pi * 2.0 * (t - 1.0))  # whole periods over [1, 5] s
    rec["base_velocity_world"][:, 0] += np.cos(yaw) * e
    rec["base_velocity_world"][:, 1] += np.sin(yaw) * e
    k = compute_kpis(**rec, t_end=5.0 - DT)  # N samples covering whole periods
    assert k["h_rmse"] == pytest.approx(0.1 / math.sqrt(2), rel=1e-9)
    assert k["l_rmse"] == pytest.approx(0.0, abs=1e-12)


def test_one_sliding_foot_gives_known_slip():
    rec = recording(seconds=4.0, start=1.0)
    t = rec["t"]
    # Foot 2 slides at 0.02 m/s horizontally (3-4-5 direction) from t = 2 to t = 3.5 while
    # in contact; it also moves vertically (not slip) and fast in swing from 3.5 on.
    sliding = (t >= 2.0) & (t < 3.5)
    rec["foot_velocities"][sliding, 2] = [0.012, -0.016, 0.3]
    swing = t >= 3.5
    rec["foot_contact"][swing, 2] = False
    rec["foot_velocities"][swing, 2] = [1.0, 1.0, 1.0]
    k = compute_kpis(**rec)
    assert k["slip"] == pytest.approx(0.02 * 1.5, rel=1e-9)
    assert k["slip_per_m"] == pytest.approx(0.03 / k["distance"], rel=1e-12)


def test_known_torques_give_known_cot():
    rec = recording(seconds=3.0, start=1.0, vx=0.5, vy=0.0, err_h=-0.1, err_l=0.2)
    t = rec["t"]
    walking = t >= 1.0
    # Standing: big torques with a zero command, excluded from (63) by the window and
    # by the zero-command rule.
    rec["tau"][~walking] = 50.0
    rec["tau"][walking] = 2.0
    rec["joint_velocities"][walking] = 0.5
    rec["joint_velocities"][walking, ::2] = -0.5  # half the joints do negative work
    # A moment of zero command inside the window, with huge torques: excluded from (63).
    pause = (t >= 2.0) & (t < 2.1)
    rec["cmd_vx"][pause] = 0.0
    rec["tau"][pause] = 100.0
    k = compute_kpis(**rec, t_start=1.0)
    moving = walking & ~pause
    n_moving = moving.sum()
    # v_hor . v_des / |v_des| = heading speed 0.4; sum tau^2 = 12 * 4 per sample.
    assert k["cot_paper"] == pytest.approx(n_moving * 0.4 / (n_moving * 48.0), rel=1e-12)
    # Conventional: per-joint |tau qdot| = 1 W x 12 joints over 2 s (pause joints: 100 x 0.5).
    energy = 12 * 1.0 * (2.0 - 0.1) + 12 * 50.0 * 0.1
    distance = math.hypot(0.4, 0.2) * 2.0
    assert k["distance"] == pytest.approx(distance, rel=1e-9)
    assert k["cot_mech"] == pytest.approx(energy / (MASS * 9.81 * distance), rel=1e-9)
    # Net power: 6 joints +1 W and 6 joints -1 W cancel.
    assert k["cot_mech_net"] == pytest.approx(0.0, abs=1e-12)
    assert k["progress"] == pytest.approx(0.4 * (2.0 - 0.1), rel=1e-9)


def test_fall_detected_at_its_time_with_the_command_speed():
    rec = recording(seconds=6.0, start=1.0, vx=0.3, vy=0.4)
    t = rec["t"]
    n = len(t)
    base = np.zeros(n, bool)
    leg = np.zeros(n, bool)
    leg[t >= 4.2] = True
    base[t >= 4.5] = True
    k = compute_kpis(**rec, base_contact=base, leg_contact=leg)
    assert k["fell"] == 1.0
    assert k["fall_time"] == pytest.approx(4.2)
    assert k["cmd_speed_at_fall"] == pytest.approx(0.5)
    k = compute_kpis(**rec, base_contact=np.zeros(n, bool), leg_contact=np.zeros(n, bool))
    assert k["fell"] == 0.0 and math.isnan(k["fall_time"])
    # A fallen state from another detector counts the same, and names its source.
    fallen = t >= 3.0
    k = compute_kpis(**rec, base_contact=base, fallen=fallen, fall_source="state")
    assert (k["fell"], k["fall_time"], k["fall_source"]) == (1.0, pytest.approx(3.0), "state")
    # No fall flags at all: unknown, never "did not fall".
    k = compute_kpis(**rec)
    assert math.isnan(k["fell"]) and k["fall_source"] is None


def test_window_helpers_and_errors():
    t = np.arange(5) * 0.1
    np.testing.assert_allclose(hold_times(t), [0.1, 0.1, 0.1, 0.1, 0.0])
    assert command_start_time(t, np.array([0, 0, 0.1, 0.1, 0]), np.zeros(5)) == pytest.approx(0.2)
    assert math.isnan(command_start_time(t, np.zeros(5), np.zeros(5)))
    rec = recording()
    rec["cmd_vx"][:] = 0.0
    rec["cmd_vy"][:] = 0.0
    with pytest.raises(ValueError, match="t_start"):
        compute_kpis(**rec)
    rec = recording()
    rec["tau"] = rec["tau"][:, :6]
    with pytest.raises(ValueError, match="joint_velocities"):
        compute_kpis(**rec)
    k = compute_kpis(**recording(), start_delay=2.0, t_end=5.0)
    assert (k["t_start"], k["t_end"]) == pytest.approx((3.0, 5.0))
    assert k["duration"] == pytest.approx(2.0)
