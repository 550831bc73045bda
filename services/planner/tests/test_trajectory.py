"""Trajectory pieces of IV-C: (18)-(21), swing splines, orientations."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from sbip_planner.trajectory import (
    SwingTrajectory,
    base_height,
    base_rotation,
    cubic_coefficients,
    cubic_evaluate,
    foot_angles,
    footholds_xy,
    quaternion_from_matrix,
    step_height,
)

from sbip.model.plane import fit_plane, plane_normal


def test_step_height_is_piecewise_21() -> None:
    h, dmax = 0.10, 0.05
    assert step_height(h, -0.01, 1.0, dmax) == pytest.approx(h)
    assert step_height(h, 0.0, 1.0, dmax) == pytest.approx(h)
    assert step_height(h, 0.03, 1.0, dmax) == pytest.approx(0.13)
    assert step_height(h, 0.08, 1.0, dmax) == pytest.approx(0.15)
    assert step_height(h, 0.03, 0.5, dmax) == pytest.approx(0.115)  # the authors' gain


def test_base_height_priorities_18_19() -> None:
    nominal, h_max, h_base, h_cl = 0.50, 0.54, 0.18, 0.30
    # small penetration: nominal height satisfies (19)
    assert base_height(nominal, h_max, 0.05, h_base, h_cl) == pytest.approx(0.50)
    # (19) active: h = h_cl + delta + h_base / 2
    assert base_height(nominal, h_max, 0.13, h_base, h_cl) == pytest.approx(0.52)
    # (19) asks for more than (18) allows: (18) wins
    h = base_height(nominal, h_max, 0.2, h_base, h_cl)
    assert h == pytest.approx(h_max)
    assert h - 0.2 - h_base / 2 < h_cl


def test_footholds_reproduce_the_nominal_stance() -> None:
    nominal = np.array([[0.36, 0.25], [-0.36, 0.25], [0.36, -0.25], [-0.36, -0.25]])  # LF LH RF RH
    ang = foot_angles(nominal, 0.64)
    np.testing.assert_allclose(ang, [0.64, np.pi - 0.64, -0.64, -(np.pi - 0.64)])
    zmp = np.array([1.0, -2.0])
    for yaw in (0.0, 0.7, -2.5):
        fh = footholds_xy(zmp, yaw, 0.5, ang)
        rel = fh - zmp
        np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 0.5)
        # in the heading frame: front feet ahead, left feet to the left, at +-Delta-gamma
        c, s = np.cos(yaw), np.sin(yaw)
        local = rel @ np.array([[c, -s], [s, c]])
        np.testing.assert_allclose(
            local,
            0.5
            * np.array(
                [
                    [np.cos(0.64), np.sin(0.64)],
                    [-np.cos(0.64), np.sin(0.64)],
                    [np.cos(0.64), -np.sin(0.64)],
                    [-np.cos(0.64), -np.sin(0.64)],
                ]
            ),
            atol=1e-12,
        )
        # the ZMP is the midpoint of both diagonals (LF-RH, RF-LH)
        np.testing.assert_allclose(0.5 * (fh[0] + fh[3]), zmp, atol=1e-12)
        np.testing.assert_allclose(0.5 * (fh[2] + fh[1]), zmp, atol=1e-12)


def test_cubic_meets_its_boundary_conditions() -> None:
    coef = cubic_coefficients(
        np.array([0.1, -0.2]), np.array([0.3, 0.0]), np.array([0.4, 0.1]), np.zeros(2), 0.15
    )
    p, v, _ = cubic_evaluate(coef, 0.0)
    np.testing.assert_allclose(p, [0.1, -0.2])
    np.testing.assert_allclose(v, [0.3, 0.0])
    p, v, _ = cubic_evaluate(coef, 0.15)
    np.testing.assert_allclose(p, [0.4, 0.1], atol=1e-12)
    np.testing.assert_allclose(v, [0.0, 0.0], atol=1e-12)


def _fd(traj: SwingTrajectory, t: float, eps: float = 1e-6):
    p1, _, _ = traj.evaluate(t - eps)
    p2, _, _ = traj.evaluate(t + eps)
    return (p2 - p1) / (2 * eps)


def test_swing_trajectory_boundary_conditions() -> None:
    lift = np.array([0.3, 0.2, 0.02])
    target = np.array([0.42, 0.25])
    z_apex, z_td = 0.13, 0.005
    tr = SwingTrajectory(1.0, 1.0, 0.2, lift, np.zeros(3), target, z_apex, z_td)
    p, v, _ = tr.evaluate(1.0)
    np.testing.assert_allclose(p, lift)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    # apex at mid-swing with zero vertical velocity: lift over the first half
    p, v, _ = tr.evaluate(1.1)
    assert p[2] == pytest.approx(z_apex)
    assert v[2] == pytest.approx(0.0, abs=1e-12)
    # touchdown position and zero horizontal velocity
    p, v, _ = tr.evaluate(1.2)
    np.testing.assert_allclose(p, [*target, z_td], atol=1e-12)
    np.testing.assert_allclose(v[:2], 0.0, atol=1e-12)
    # velocity continuous at the half (both pieces), and consistent with the position
    _, v_before, _ = tr.evaluate(1.1 - 1e-9)
    _, v_after, _ = tr.evaluate(1.1 + 1e-9)
    np.testing.assert_allclose(v_before, v_after, atol=1e-6)
    for t in (1.03, 1.1 + 1e-4, 1.17):
        np.testing.assert_allclose(tr.evaluate(t)[1], _fd(tr, t), atol=1e-5)
    # the apex is the highest point
    zs = [tr.evaluate(t)[0][2] for t in np.linspace(1.0, 1.2, 201)]
    assert max(zs) == pytest.approx(z_apex, abs=1e-9)


def test_swing_reaches_the_foothold_horizontally_at_its_fraction_and_holds_it() -> None:
    lift = np.array([0.3, 0.2, 0.02])
    target = np.array([0.42, 0.25])
    tr = SwingTrajectory(1.0, 1.0, 0.2, lift, np.zeros(3), target, 0.13, 0.005, 0.0, 0.75)
    full = SwingTrajectory(1.0, 1.0, 0.2, lift, np.zeros(3), target, 0.13, 0.005)
    for t in (1.15, 1.17, 1.2):  # from 3/4 of the swing on: over the foothold, at rest
        p, v, a = tr.evaluate(t)
        np.testing.assert_allclose(p[:2], target, atol=1e-12)
        np.testing.assert_allclose(np.r_[v[:2], a[:2]], 0.0, atol=1e-12)
        # the vertical profile does not depend on the horizontal one
        assert p[2] == pytest.approx(full.evaluate(t)[0][2], abs=1e-12)
    # before: continuous velocity into the hold, ahead of the full-swing cubic
    np.testing.assert_allclose(tr.evaluate(1.15 - 1e-9)[1][:2], 0.0, atol=1e-6)
    p_frac, p_full = tr.evaluate(1.1)[0], full.evaluate(1.1)[0]
    assert p_frac[0] > p_full[0] and p_frac[1] > p_full[1]
    # a re-plan after the fraction holds the (frozen) foothold from then on
    late = SwingTrajectory(1.16, 1.0, 0.2, *tr.evaluate(1.16)[:2], target, 0.13, 0.005, 0.0, 0.75)
    np.testing.assert_allclose(late.evaluate(1.18)[0][:2], target, atol=1e-12)


def test_bad_swing_horizontal_fraction_is_refused() -> None:
    from sbip.config.layers import ConfigError, resolve

    for bad in (0.0, 1.2):
        with pytest.raises(ConfigError, match=f"swing_horizontal_fraction.*got {bad}"):
            resolve("solo12", overrides={"planner": {"swing_horizontal_fraction": bad}})


def test_swing_replan_keeps_position_and_velocity_continuous() -> None:
    lift = np.array([0.3, 0.2, 0.02])
    tr = SwingTrajectory(0.0, 0.0, 0.2, lift, np.zeros(3), np.array([0.42, 0.25]), 0.13, 0.005)
    for t_re in (0.04, 0.13):  # in each half
        p, v, _ = tr.evaluate(t_re)
        new = SwingTrajectory(t_re, 0.0, 0.2, p, v, np.array([0.45, 0.22]), 0.14, -0.01)
        p2, v2, _ = new.evaluate(t_re)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(v2, v, atol=1e-12)
        pe, ve, _ = new.evaluate(0.2)
        np.testing.assert_allclose(pe, [0.45, 0.22, -0.01], atol=1e-12)
        np.testing.assert_allclose(ve[:2], 0.0, atol=1e-12)


def test_rotation_helpers_agree_with_pinocchio() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = pin.Quaternion(rng.normal(size=4).reshape(4, 1)).normalized().toRotationMatrix()
        q = quaternion_from_matrix(r)
        np.testing.assert_allclose(
            pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix(), r, atol=1e-12
        )
    plane = np.array([0.1, -0.05, 0.3])
    n = plane_normal(plane)
    rot = base_rotation(0.4, n)
    np.testing.assert_allclose(rot[:, 2], n)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.arctan2(rot[1, 0], rot[0, 0]) == pytest.approx(0.4, abs=0.02)
    pts = np.array([[0, 0, 0.3], [1, 0, 0.4], [0, 1, 0.25], [1, 1, 0.35]])
    np.testing.assert_allclose(fit_plane(pts), plane, atol=1e-12)
