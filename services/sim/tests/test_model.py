"""The MuJoCo plant against the Pinocchio model it was built from."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from sbip_sim.model import pin_mass_matrix_and_bias

ROBOTS = ("anymal_c", "solo12")


def random_state(sm, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = np.array(sm.robot.q_standing, dtype=float)
    q[0:3] = rng.normal(0.0, 0.5, 3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    q[7:] += rng.uniform(-0.4, 0.4, 12)
    v = rng.normal(0.0, 1.0, 18)
    return q, v


def velocity_map(data, sm) -> np.ndarray:
    """T with qvel_mujoco = T v_pinocchio (base linear velocity: base -> world)."""
    T = np.eye(sm.mj_model.nv)
    T[:3, :3] = data.xmat[sm.base_body].reshape(3, 3)
    return T


def mj_at(sm, q, v):
    data = mujoco.MjData(sm.mj_model)
    data.qpos[:], data.qvel[:] = sm.pin_to_mj(q, v)
    mujoco.mj_forward(sm.mj_model, data)
    return data


@pytest.mark.parametrize("robot", ROBOTS)
def test_mass_and_joint_order(sim_models, robot):
    sm = sim_models[robot]
    m = sm.mj_model
    assert float(np.sum(m.body_mass)) == pytest.approx(sm.robot.mass, rel=1e-12)
    assert sm.robot.model.nv == m.nv == 18
    assert sm.robot.model.nq == m.nq == 19
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    hinges = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == hinge]
    assert tuple(hinges) == tuple(sm.robot.model.names[2:]) == sm.joint_names
    # Limits carried over (ANYmal's HAA are the only narrow ones).
    for name in sm.joint_names:
        jid = sm.robot.model.getJointId(name)
        iq = sm.robot.model.joints[jid].idx_q
        np.testing.assert_allclose(
            m.joint(name).range,
            [sm.robot.model.lowerPositionLimit[iq], sm.robot.model.upperPositionLimit[iq]],
        )


@pytest.mark.parametrize("robot", ROBOTS)
def test_conversions_round_trip_and_integrate_alike(sim_models, robot):
    sm = sim_models[robot]
    rng = np.random.default_rng(1)
    q, v = random_state(sm, rng)
    q2, v2 = sm.mj_to_pin(*sm.pin_to_mj(q, v))
    np.testing.assert_allclose(q2, q, atol=1e-14)
    np.testing.assert_allclose(v2, v, atol=1e-13)
    # Integrating the same velocity for a short time gives the same configuration.
    dt = 1e-3
    qpos, qvel = sm.pin_to_mj(q, v)
    mujoco.mj_integratePos(sm.mj_model, qpos, qvel, dt)
    q_pin = pin.integrate(sm.robot.model, q, v * dt)
    q_mj, _ = sm.mj_to_pin(qpos, qvel)
    if np.dot(q_mj[3:7], q_pin[3:7]) < 0:
        q_mj[3:7] *= -1
    # MuJoCo's free joint integrates position with the world velocity held, Pinocchio
    # along the body screw: they agree to second order in dt.
    np.testing.assert_allclose(q_mj, q_pin, atol=5 * dt**2)


@pytest.mark.parametrize("robot", ROBOTS)
def test_feet_and_jacobians_match_pinocchio(sim_models, robot):
    sm = sim_models[robot]
    model = sm.robot.model
    data_pin = model.createData()
    rng = np.random.default_rng(2)
    for _ in range(5):
        q, v = random_state(sm, rng)
        data = mj_at(sm, q, v)
        pin.forwardKinematics(model, data_pin, q, v)
        pin.updateFramePlacements(model, data_pin)
        for site, fid in zip(sm.foot_sites, sm.robot.foot_frame_ids, strict=True):
            np.testing.assert_allclose(
                data.site_xpos[site], data_pin.oMf[fid].translation, atol=1e-12
            )
            jac = np.zeros((3, sm.mj_model.nv))
            mujoco.mj_jacSite(sm.mj_model, data, jac, None, int(site))
            vel_pin = pin.getFrameVelocity(
                model, data_pin, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            ).linear
            np.testing.assert_allclose(jac @ data.qvel, vel_pin, atol=1e-11)


@pytest.mark.parametrize("robot", ROBOTS)
def test_dynamics_match_pinocchio(sim_models, robot):
    """Gravity, mass matrix, bias and inverse dynamics agree to 1e-6 relative."""
    sm = sim_models[robot]
    model = sm.robot.model
    data_pin = model.createData()
    rng = np.random.default_rng(3)
    nv = sm.mj_model.nv
    for _ in range(10):
        q, v = random_state(sm, rng)
        data = mj_at(sm, q, v)
        T = velocity_map(data, sm)
        # Mass matrix: kinetic energy 1/2 v' M_pin v = 1/2 qvel' M_mj qvel.
        M_mj = np.zeros((nv, nv))
        mujoco.mj_fullM(sm.mj_model, data, M_mj)
        M_pin, h_pin = pin_mass_matrix_and_bias(sm.robot, q, v)
        np.testing.assert_allclose(T.T @ M_mj @ T, M_pin, rtol=0, atol=1e-6 * np.abs(M_pin).max())
        # Bias: qvel = T v gives qacc = T a + Tdot v, Tdot v = R (omega x v_lin).
        tdot_v = np.zeros(nv)
        tdot_v[:3] = T[:3, :3] @ np.cross(v[3:6], v[:3])
        h_mj = T.T @ (data.qfrc_bias + M_mj @ tdot_v)
        np.testing.assert_allclose(h_mj, h_pin, rtol=0, atol=1e-6 * np.abs(h_pin).max())
        # Gravity alone.
        g_pin = pin.computeGeneralizedGravity(model, data_pin, q)
        data0 = mj_at(sm, q, np.zeros(nv))
        np.testing.assert_allclose(
            T.T @ data0.qfrc_bias, g_pin, rtol=0, atol=1e-6 * np.abs(g_pin).max()
        )
        # Inverse dynamics at a random acceleration: mj_inverse vs RNEA.
        a = rng.normal(0.0, 2.0, nv)
        tau_pin = pin.rnea(model, data_pin, q, v, a)
        data.qacc[:] = T @ a + tdot_v
        # Random states put the base into the floor: leave constraint forces out.
        flags = sm.mj_model.opt.disableflags
        sm.mj_model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        try:
            mujoco.mj_inverse(sm.mj_model, data)
        finally:
            sm.mj_model.opt.disableflags = flags
        tau_mj = T.T @ data.qfrc_inverse
        np.testing.assert_allclose(tau_mj, tau_pin, rtol=0, atol=1e-6 * np.abs(tau_pin).max())


@pytest.mark.parametrize("robot", ROBOTS)
def test_model_compiles_without_warnings_and_feet_do_not_collide(sim_models, robot):
    sm = sim_models[robot]
    m = sm.mj_model
    data = mujoco.MjData(m)
    data.qpos[:], data.qvel[:] = sm.pin_to_mj(sm.robot.q_standing, np.zeros(18))
    data.qpos[2] = -1.0  # sunk deep: only base/floor may make MuJoCo contacts
    mujoco.mj_forward(m, data)
    assert all(w.number == 0 for w in data.warning)
    for k in range(data.ncon):
        pair = {int(data.contact.geom1[k]), int(data.contact.geom2[k])}
        assert pair == {sm.floor_geom, sm.base_geom}
    assert data.ncon > 0
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in sm.leg_geoms)


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
def test_shank_capsule_leaves_out_what_sinks_on_the_paper_terrain(robot):
    # services/sim/README.md (Falls): the shank below the capsule sinks with the foot,
    # about twice the static trot sink m g / (2 kp) (a suddenly applied load on a spring).
    # The per-robot fraction must leave out 1.8 to 3 times that static sink on the robot's
    # soft paper terrain: less and a walking robot's shank "touches" the ground, more and
    # a knee on the ground goes unseen.
    from sbip.config.layers import default_terrain, resolve
    from sbip.model.robot_model import build_robot_model

    cfg = resolve(robot, default_terrain(robot))
    model = build_robot_model(cfg["robot"])
    foot = model.model.getFrameId(cfg["robot"]["feet"][0])
    shank = float(np.linalg.norm(model.model.frames[foot].placement.translation))
    sink = model.mass * 9.81 / (2.0 * cfg["terrain"]["kp"])
    left_out = (1.0 - cfg["robot"]["shank_collision_fraction"]) * shank
    assert 1.8 * sink <= left_out <= 3.0 * sink, (left_out, sink)
