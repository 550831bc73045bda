"""Whole-body controller (paper (37)-(59)) against Pinocchio's own dynamics and kinematics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from sbip_wbc.controller import WholeBodyController

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model

ROBOTS = ["anymal_c", "solo12"]
DT = 0.005
G = 9.81
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module", params=ROBOTS)
def setup(request):
    cfg = resolve(request.param)
    robot = build_robot_model(cfg["robot"])
    return cfg, robot


def controller(setup, kind):
    cfg, robot = setup
    return WholeBodyController(cfg, kind=kind, robot=robot)


def perturbed_state(robot, seed=0, scale=1.0):
    """Standing pose with a tilted, lowered base, bent joints and a random velocity."""
    rng = np.random.default_rng(seed)
    model = robot.model
    q = robot.q_standing.copy()
    rpy = scale * rng.uniform(-0.05, 0.05, 3)
    q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(rpy)).coeffs()
    q[7:] += scale * rng.uniform(-0.1, 0.1, model.nq - 7)
    v = scale * rng.uniform(-0.2, 0.2, model.nv)
    return q, v


def trot_contact(cfg, pair=0):
    feet = cfg["robot"]["feet"]
    names = cfg["robot"]["diagonal_pairs"][pair]
    return np.array([f in names for f in feet])


def walking_reference(wbc, q, v, contact):
    """Track a forward motion from the current pose; swing feet lift by 5 cm."""
    ref = wbc.standing_reference(q)
    ref.base_velocity = np.array([0.2, 0.0, 0.0])
    ref.base_acceleration = np.array([0.3, 0.0, 0.0])
    ref.base_angular_velocity = np.array([0.0, 0.0, 0.1])
    for i in np.flatnonzero(~contact):
        ref.foot_positions[i] += [0.02, 0.0, 0.05]
        ref.foot_velocities[i] = [0.3, 0.0, 0.2]
        ref.foot_accelerations[i] = [0.0, 0.0, -1.0]
    return ref


def terrain(cfg):
    return cfg["terrain"]["kp"], cfg["terrain"]["kd"]


def foot_jacobians(robot, q, v):
    """Independent kinematics: LWA foot Jacobians and J_dot v via computeJointJacobians
    and computeJointJacobiansTimeVariation."""
    model = robot.model
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.computeJointJacobiansTimeVariation(model, data, q, v)
    pin.updateFramePlacements(model, data)
    LWA = pin.LOCAL_WORLD_ALIGNED
    J = np.array([pin.getFrameJacobian(model, data, f, LWA)[:3] for f in robot.foot_frame_ids])
    Jd = np.array(
        [pin.getFrameJacobianTimeVariation(model, data, f, LWA)[:3] for f in robot.foot_frame_ids]
    )
    return J, Jd @ v


def run(wbc, q, v, ref, contact, kp, kd, ticks=1, normal=UP):
    out = None
    for _ in range(ticks):
        out = wbc.step(q, v, ref, contact, normal, kp, kd, DT)
        assert out.found
    return out


# -- kinematic terms the controller relies on --------------------------------------------


def test_foot_bias_acceleration_matches_finite_differences(setup):
    """J_dot v (from data.a after computeAllTerms) is the derivative of the world foot
    velocity along q(t) = q (+) v t at constant v, by central differences."""
    cfg, robot = setup
    model = robot.model
    data = model.createData()
    q, v = perturbed_state(robot, seed=1, scale=3.0)
    _, Jdv = foot_jacobians(robot, q, v)
    pin.computeAllTerms(model, data, q, v)
    LWA = pin.LOCAL_WORLD_ALIGNED

    def foot_vel(qq):
        d = model.createData()
        pin.forwardKinematics(model, d, qq, v)
        return np.array(
            [pin.getFrameVelocity(model, d, f, LWA).linear for f in robot.foot_frame_ids]
        )

    eps = 1e-6
    fd = (
        foot_vel(pin.integrate(model, q, v * eps)) - foot_vel(pin.integrate(model, q, -v * eps))
    ) / (2 * eps)
    for i, f in enumerate(robot.foot_frame_ids):
        got = pin.getFrameClassicalAcceleration(model, data, f, LWA).linear
        np.testing.assert_allclose(got, fd[i], atol=1e-6 * max(1.0, np.abs(fd).max()))
        np.testing.assert_allclose(Jdv[i], fd[i], atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_base_tasks_use_world_frame_velocity(setup):
    """Base linear task: the world base acceleration is R v_dot_B + R (w_B x v_B). Check by
    integrating the base twist for a short time with a constant v_dot."""
    cfg, robot = setup
    model = robot.model
    q, v = perturbed_state(robot, seed=2, scale=3.0)
    a = np.random.default_rng(0).uniform(-1, 1, model.nv)

    def world_base_velocity(qq, vv):
        d = model.createData()
        pin.forwardKinematics(model, d, qq, vv)
        return d.oMi[1].rotation @ vv[:3], d.oMi[1].rotation @ vv[3:6]

    eps = 1e-6
    lin_p, ang_p = world_base_velocity(
        pin.integrate(model, q, v * eps + 0.5 * a * eps**2), v + a * eps
    )
    lin_m, ang_m = world_base_velocity(
        pin.integrate(model, q, -v * eps + 0.5 * a * eps**2), v - a * eps
    )
    R = pin.Quaternion(q[3:7]).toRotationMatrix()
    wB, vB = v[3:6], v[:3]
    np.testing.assert_allclose(
        (lin_p - lin_m) / (2 * eps), R @ a[:3] + R @ np.cross(wB, vB), atol=1e-5
    )
    np.testing.assert_allclose((ang_p - ang_m) / (2 * eps), R @ a[3:6], atol=1e-5)


# -- the controller ----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["rigid", "soft"])
def test_standing_normal_forces_carry_the_weight(setup, kind):
    cfg, robot = setup
    wbc = controller(setup, kind)
    q = robot.q_standing.copy()
    v = np.zeros(robot.model.nv)
    ref = wbc.standing_reference(q)
    kp, kd = terrain(cfg)
    # The soft history starts at zero penetration: hold the state and let delta_d settle.
    out = run(wbc, q, v, ref, np.ones(4, bool), kp, kd, ticks=1 if kind == "rigid" else 200)
    weight = robot.mass * G
    assert out.f_c[:, 2].sum() == pytest.approx(weight, rel=2e-3)
    assert np.abs(out.f_c[:, :2].sum(axis=0)).max() < 2e-3 * weight
    if kind == "soft":
        # Settled penetration: kp * delta = f_n at every foot (delta_dot = 0).
        np.testing.assert_allclose(kp * out.delta_d, out.f_c[:, 2], rtol=1e-3)


@pytest.mark.parametrize("kind", ["rigid", "soft"])
@pytest.mark.parametrize("n_stance", [2, 4])
def test_solution_satisfies_floating_base_dynamics(setup, kind, n_stance):
    """ABA with the solved torques and contact forces reproduces the solved v_dot."""
    cfg, robot = setup
    model = robot.model
    wbc = controller(setup, kind)
    q, v = perturbed_state(robot, seed=3)
    contact = trot_contact(cfg) if n_stance == 2 else np.ones(4, bool)
    ref = walking_reference(wbc, q, v, contact)
    kp, kd = terrain(cfg)
    out = run(wbc, q, v, ref, contact, kp, kd, ticks=3)
    assert not out.torque_saturated
    J, _ = foot_jacobians(robot, q, v)
    tau_gen = np.concatenate([np.zeros(6), out.tau]) + np.einsum("ikn,ik->n", J, out.f_c)
    a = pin.aba(model, model.createData(), q, v, tau_gen)
    np.testing.assert_allclose(a, out.v_dot, atol=1e-6 * max(1.0, np.abs(a).max()))
    assert np.all(out.f_c[~contact] == 0.0)


@pytest.mark.parametrize("kind", ["rigid", "soft"])
def test_friction_force_and_torque_limits_hold(setup, kind):
    """A demanding reference (fast base, high swing foot) makes the limits bind; the
    solution stays inside the pyramid, the force bounds and the torque limits."""
    cfg, robot = setup
    wcfg = cfg["wbc"]
    wbc = controller(setup, kind)
    q, v = perturbed_state(robot, seed=4)
    contact = trot_contact(cfg, pair=1)
    ref = walking_reference(wbc, q, v, contact)
    ref.base_acceleration = np.array([6.0, -4.0, 3.0])
    ref.base_angular_acceleration = np.array([20.0, -30.0, 10.0])
    kp, kd = terrain(cfg)
    out = run(wbc, q, v, ref, contact, kp, kd, ticks=3)
    tau_max = cfg["robot"]["torque_limit"]
    mu = wcfg["mu"]
    # Recompute the torques from (39) with independent terms, without the output clip.
    model = robot.model
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.nonLinearEffects(model, data, q, v)
    J, _ = foot_jacobians(robot, q, v)
    tau = M[6:] @ out.v_dot + h[6:] - np.einsum("ikn,ik->n", J[:, :, 6:], out.f_c)
    np.testing.assert_allclose(tau, out.tau, atol=1e-6 * tau_max)
    assert np.abs(tau).max() <= tau_max * (1 + 1e-6)
    # The limits do bind (otherwise the test would prove nothing).
    binding_torque = np.abs(tau).max() > 0.999 * tau_max
    fz = out.f_c[contact, 2]
    binding_force = np.any(fz > wcfg["normal_force_max"] * 0.999) or np.any(
        fz < wcfg["normal_force_min"] * 1.001
    )
    ft = np.linalg.norm(out.f_c[contact, :2], axis=1)
    assert fz.min() >= wcfg["normal_force_min"] - 1e-6
    assert fz.max() <= wcfg["normal_force_max"] + 1e-6
    # Pyramid with n sides along heading/lateral: every side u_k'f_t <= mu f_n.
    theta = 2 * np.pi * np.arange(wcfg["friction_sides"]) / wcfg["friction_sides"]
    R = pin.Quaternion(q[3:7]).toRotationMatrix()
    hdg = R[:, 0] - R[2, 0] * UP
    hdg /= np.linalg.norm(hdg)
    lat = np.cross(UP, hdg)
    for f in out.f_c[contact]:
        sides = np.cos(theta) * (hdg @ f) + np.sin(theta) * (lat @ f)
        assert np.all(sides <= mu * f[2] + 1e-6)
    binding_friction = np.any(ft > 0.99 * mu * fz)
    assert binding_torque or binding_force or binding_friction


@pytest.mark.parametrize("kind", ["rigid", "soft"])
def test_unreachable_tracking_target_leaves_higher_levels_unchanged(setup, kind):
    cfg, robot = setup
    model = robot.model
    q, v = perturbed_state(robot, seed=5)
    contact = trot_contact(cfg)
    kp, kd = terrain(cfg)
    outs = []
    for far in (False, True):
        wbc = controller(setup, kind)
        ref = walking_reference(wbc, q, v, contact)
        if far:
            ref.base_position = ref.base_position + [5.0, -3.0, 2.0]
            ref.base_acceleration = np.array([500.0, 300.0, -400.0])
            ref.foot_accelerations[~contact] += 1000.0
        # One tick from a fresh controller: with more, the soft history (shifted with the
        # delta_d that level 4 chose) would differ and change level 3's problem.
        outs.append(run(wbc, q, v, ref, contact, kp, kd))
    near, far = outs
    assert far.level_residuals[3, 0] > 50.0 * max(near.level_residuals[3, 0], 1.0)
    # Levels 1-3 from the HQP, and recomputed independently from the outputs.
    np.testing.assert_allclose(far.level_residuals[:3], near.level_residuals[:3], atol=1e-6)
    J, Jdv = foot_jacobians(robot, q, v)
    data = model.createData()
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    h = pin.nonLinearEffects(model, data, q, v)
    for out in outs:
        dyn = M[:6] @ out.v_dot + h[:6] - np.einsum("ikn,ik->n", J[:, :, :6], out.f_c)
        assert np.abs(dyn).max() < 1e-6 * robot.mass * G
        assert np.abs(out.tau).max() <= cfg["robot"]["torque_limit"] * (1 + 1e-6)
        assert not out.torque_saturated
    # The contact level's task values are the same in both runs: RC the stance feet's
    # accelerations (3); SC their tangential accelerations and, from a fresh history,
    # a_n + delta_d / dt^2 of (54) (a_n and delta_d alone are free below level 3).
    values = []
    for out in outs:
        acc = np.einsum("ikn,n->ik", J[contact], out.v_dot) + Jdv[contact]
        if kind == "soft":
            acc[:, 2] += out.delta_d[contact] / DT**2
        values.append(acc)
    np.testing.assert_allclose(values[1], values[0], atol=1e-6 * max(1.0, np.abs(values[0]).max()))


@pytest.mark.parametrize("n_stance", [2, 4])
def test_soft_contact_with_stiff_terrain_approaches_rigid(setup, n_stance):
    """The torques converge to RC's as kp grows (error about 1/kp).

    The terrain normal is that of a plane through the stance feet, as on real ground: with
    two stance feet at different heights of a horizontal terrain, the squeezing force
    along the line between them would be free in RC (left to level 5) but, in SC, tied to
    the feet's normal accelerations by (55) however stiff the terrain, a different
    lexicographic problem.
    """
    cfg, robot = setup
    q, v = perturbed_state(robot, seed=6, scale=0.3)
    contact = trot_contact(cfg) if n_stance == 2 else np.ones(4, bool)
    feet = controller(setup, "rigid").foot_positions(q)[contact]
    normal = UP
    if n_stance == 2:
        e = (feet[1] - feet[0]) / np.linalg.norm(feet[1] - feet[0])
        normal = UP - e[2] * e
        normal /= np.linalg.norm(normal)
    kd = 100.0
    errors = []
    for kp in (1e6, 1e8):
        taus = {}
        for kind in ("rigid", "soft"):
            wbc = controller(setup, kind)
            ref = walking_reference(wbc, q, v, contact)
            # A few ticks let the soft history settle (time constant kd / kp).
            taus[kind] = run(wbc, q, v, ref, contact, kp, kd, ticks=10, normal=normal).tau
        scale = np.abs(taus["rigid"]).max()
        errors.append(np.abs(taus["soft"] - taus["rigid"]).max() / scale)
    assert errors[1] < 1e-3
    assert errors[1] < 0.1 * errors[0]  # and it is the stiffness that closes the gap


def test_soft_contact_model_rows_hold_with_history(setup):
    """(55): f_n = kp delta_d + kd (delta_d - delta_{k-1}) / dt at every stance foot, with the
    history shifted after each solve and reset at touchdown."""
    cfg, robot = setup
    wbc = controller(setup, "soft")
    q = robot.q_standing.copy()
    v = np.zeros(robot.model.nv)
    kp, kd = terrain(cfg)
    contact = np.ones(4, bool)
    ref = wbc.standing_reference(q)
    # From a zero history the first ticks ask the feet to sink at delta/dt^2 and the
    # torque limits make level 3 a compromise; once settled it is met exactly.
    out = run(wbc, q, v, ref, contact, kp, kd, ticks=100)
    prev = out.delta_d.copy()
    # A push on the base makes the forces (and delta_d) change from tick to tick.
    ref.base_position = ref.base_position + [0.0, 0.0, 0.01]
    for _ in range(5):
        out = run(wbc, q, v, ref, contact, kp, kd)
        assert out.level_residuals[2, 0] < 1e-6 * kp * max(out.delta_d.max(), 1e-3)
        f_n = out.f_c[:, 2]
        np.testing.assert_allclose(
            f_n, kp * out.delta_d + kd * (out.delta_d - prev) / DT, rtol=1e-5, atol=1e-6
        )
        np.testing.assert_array_equal(wbc.delta_prev1, out.delta_d)
        np.testing.assert_array_equal(wbc.delta_prev2, prev)
        assert np.all(out.delta_d >= -1e-9)
        prev = out.delta_d.copy()
    # Lift-off of two feet, then touchdown: their history restarts from zero.
    trot = trot_contact(cfg)
    run(wbc, q, v, ref, trot, kp, kd)
    assert np.all(wbc.delta_prev1[~trot] == 0.0)
    assert np.all(wbc.delta_prev2[~trot] == 0.0)
    out = run(wbc, q, v, ref, contact, kp, kd)
    landed = ~trot
    assert np.all(out.delta_d[landed] > 0.0)
    np.testing.assert_array_equal(wbc.delta_prev1, out.delta_d)
    assert np.all(wbc.delta_prev2[landed] == 0.0)  # the landed feet restarted from zero


def test_solver_failure_keeps_last_safe_torques(setup):
    cfg, robot = setup
    wbc = controller(setup, "soft")
    q = robot.q_standing.copy()
    v = np.zeros(robot.model.nv)
    kp, kd = terrain(cfg)
    good = run(wbc, q, v, wbc.standing_reference(q), np.ones(4, bool), kp, kd)
    bad_v = v.copy()
    bad_v[7] = np.nan
    out = wbc.step(q, bad_v, wbc.standing_reference(q), np.ones(4, bool), UP, kp, kd, DT)
    assert not out.found
    np.testing.assert_array_equal(out.tau, good.tau)
    assert np.all(np.isfinite(out.tau))


def test_inclined_terrain_normal_tilts_the_forces(setup):
    """On a 10 deg slope with mu = 1 the friction pyramid is built around the terrain
    normal: the stance forces stay inside it."""
    cfg, robot = setup
    wbc = controller(setup, "rigid")
    q = robot.q_standing.copy()
    v = np.zeros(robot.model.nv)
    slope = np.deg2rad(10.0)
    n = np.array([-np.sin(slope), 0.0, np.cos(slope)])
    kp, kd = terrain(cfg)
    out = run(wbc, q, v, wbc.standing_reference(q), np.ones(4, bool), kp, kd, normal=n)
    mu = cfg["wbc"]["mu"]
    for f in out.f_c:
        fn = f @ n
        ft = f - fn * n
        assert fn >= cfg["wbc"]["normal_force_min"] - 1e-6
        assert np.abs(ft).max() <= mu * fn + 1e-6
    assert out.f_c[:, 2].sum() == pytest.approx(robot.mass * G, rel=2e-3)
