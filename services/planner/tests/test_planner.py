"""The whole planner step: closed loop on a LIP plant, SP vs RP, trajectory (17), schema."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from sbip_planner.lip import GRAVITY, lip_matrices
from sbip_planner.planner import MotionPlanner

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model
from sbip.runtime.messages import make_header, validate

MPC_DT = 0.01


@pytest.fixture(scope="module")
def anymal():
    cfg = resolve("anymal_c", overrides={"planner": {"acc_filter_beta": 0.0, "zmp0_source": "imu"}})
    return cfg, build_robot_model(cfg["robot"])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


class LipPlant:
    """The robot as the planner's model: a LIP whose ZMP is the planned one of each step."""

    def __init__(self, q0: np.ndarray, height: float) -> None:
        self.q = q0.copy()
        self.s = np.array([[q0[0], 0.0], [q0[1], 0.0]])  # rows x, y: [pos, vel]
        self.u = q0[:2].copy()
        self.w = math.sqrt(GRAVITY / height)
        self.yaw = 0.0

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = self.q.copy()
        q[:2] = self.s[:, 0]
        q[3:7] = yaw_quat(self.yaw)
        rot = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
        v = np.zeros(18)
        v[:3] = rot.T @ np.array([self.s[0, 1], self.s[1, 1], 0.0])
        acc = np.array([*(self.w**2 * (self.s[:, 0] - self.u)), 0.0])
        imu = rot.T @ (acc - np.array([0.0, 0.0, -GRAVITY]))
        return q, v, imu

    def advance(self, dt: float) -> None:
        a, b = lip_matrices(self.w, dt)
        self.s = self.s @ a.T + np.outer(self.u, b)


def walk(cfg, robot, kind, cmd_of_t, t_end, terrain=None):
    planner = MotionPlanner(cfg, kind, robot)
    plant = LipPlant(robot.q_standing, cfg["robot"]["base_height"])
    plans, interval = [], None
    for i in range(int(round(t_end / MPC_DT))):
        t = i * MPC_DT
        q, v, imu = plant.measure()
        out = planner.step(t, q, v, imu, terrain, cmd_of_t(t))
        k = planner.gait.grid_index(t)
        if k != interval and planner.gait.stepping_at(t) and plans:
            # new footstep: the plant walks on the ZMP planned for it before the switch
            plant.u = plans[-1]["zmp"][1].copy()
            out = planner.step(t, *plant.measure(), terrain, cmd_of_t(t))
        interval = k
        plant.yaw = math.atan2(
            2 * out["base_orientation"][1, 2] * out["base_orientation"][1, 3],
            1 - 2 * out["base_orientation"][1, 2] ** 2,
        )
        plans.append(out)
        plant.advance(MPC_DT)
    return planner, plant, plans


def test_constant_command_converges_and_zmps_advance_by_v_ts(anymal) -> None:
    cfg, robot = anymal
    v = np.array([0.2, 0.05])
    planner, plant, plans = walk(
        cfg, robot, "rigid", lambda t: [v[0], v[1], 0.0] if t >= 0.5 else [0, 0, 0], 6.0
    )
    ts = cfg["gait"]["swing_duration"]
    # ZMP of consecutive footsteps, read at the first tick of each footstep
    firsts = [p["zmp"][0] for p in plans if p["phase"][0] < 1e-6 and not p["contact"][0].all()]
    steps = np.diff(np.array(firsts), axis=0)[-5:]
    np.testing.assert_allclose(steps, np.tile(v * ts, (5, 1)), atol=2e-4)
    # planned mean CoM velocity over the last footsteps equals the command
    pos = np.array([p["base_position"][0, :2] for p in plans])
    mean_v = (pos[-1] - pos[-1 - 100]) / (100 * MPC_DT)
    np.testing.assert_allclose(mean_v, v, atol=2e-3)
    w = math.sqrt(GRAVITY / cfg["robot"]["base_height"])
    kappa = (w * ts / 2) / math.tanh(w * ts / 2)
    # planned end-of-step velocity of the periodic orbit, and the MPC's first state
    np.testing.assert_allclose(planner.info.mpc.x.states[1, 1], kappa * v[0], atol=1e-3)
    np.testing.assert_allclose(planner.info.mpc.y.states[1, 1], kappa * v[1], atol=1e-3)
    assert planner.info.mpc_failures == 0


def test_yaw_rate_command_turns_the_velocity(anymal) -> None:
    cfg, robot = anymal
    cmd = np.array([0.2, 0.0, 0.4])
    planner, plant, plans = walk(
        cfg, robot, "rigid", lambda t: cmd if t >= 0.2 else np.zeros(3), 4.0
    )
    # commanded yaw: integrated from the first footstep (0.2 s) to the last tick (3.99 s)
    yaw = cmd[2] * (3.99 - 0.2)
    assert planner._yaw_cmd == pytest.approx(yaw, abs=1e-9)
    # the planned velocity over the last second points along the (turning) heading
    pos = np.array([p["base_position"][0, :2] for p in plans])
    d = pos[-1] - pos[-41]
    heading = math.atan2(d[1], d[0])
    assert heading == pytest.approx(yaw - cmd[2] * 0.2, abs=0.05)  # mid of the last 0.4 s
    assert np.linalg.norm(d) / 0.4 == pytest.approx(0.2, rel=0.03)
    # base orientation and angular velocity of the plan follow the yaw command
    q = plans[-1]["base_orientation"][0]
    assert 2 * math.atan2(q[2], q[3]) == pytest.approx(yaw, abs=1e-9)
    np.testing.assert_allclose(plans[-1]["base_angular_velocity"][0], [0.0, 0.0, cmd[2]])
    # footholds keep the stance shape rotated by the commanded yaw at touchdown
    fh = plans[-1]["footholds"][:, :2]
    lf, rh = fh[0], fh[3]
    ang = math.atan2(lf[1] - rh[1], lf[0] - rh[0])
    t_land = plans[-1]["t"][0] + planner.info.t_rem
    yaw_land = yaw + cmd[2] * planner.info.t_rem
    assert t_land > 3.99
    assert math.remainder(
        ang - (yaw_land + cfg["planner"]["foothold_angle"]), 2 * math.pi
    ) == pytest.approx(0, abs=1e-9)


def test_step_length_limit_holds_in_the_planner(anymal) -> None:
    cfg, robot = anymal
    planner, plant, plans = walk(cfg, robot, "rigid", lambda t: [3.0, 0.0, 0.0], 2.0)
    d = cfg["planner"]["max_step_length"]
    for p in plans:
        assert np.all(np.abs(np.diff(p["zmp"], axis=0)) <= d + 1e-6)
    assert max(np.abs(np.diff(p["zmp"][:, 0])).max() for p in plans) > d - 1e-4


def standing(cfg, robot, kind, terrain=None, cmd=(0.0, 0.0, 0.0), t=0.0):
    planner = MotionPlanner(cfg, kind, robot)
    q = robot.q_standing.copy()
    out = planner.step(t, q, np.zeros(18), np.array([0.0, 0.0, GRAVITY]), terrain, np.array(cmd))
    return planner, out


def test_footholds_of_a_standing_robot_are_the_nominal_stance(anymal) -> None:
    cfg, robot = anymal
    planner, out = standing(cfg, robot, "rigid")
    r, dg = cfg["planner"]["foothold_radius"], cfg["planner"]["foothold_angle"]
    np.testing.assert_allclose(out["zmp"], 0.0, atol=1e-9)  # at rest: every ZMP under the CoM
    expected = {
        "LF_FOOT": (r * math.cos(dg), r * math.sin(dg)),
        "RF_FOOT": (r * math.cos(dg), -r * math.sin(dg)),
        "LH_FOOT": (-r * math.cos(dg), r * math.sin(dg)),
        "RH_FOOT": (-r * math.cos(dg), -r * math.sin(dg)),
    }
    for i, name in enumerate(robot.foot_names):
        np.testing.assert_allclose(out["footholds"][i, :2], expected[name], atol=1e-9)
    assert out["contact"].all()
    np.testing.assert_allclose(out["base_velocity"], 0.0, atol=1e-12)


def test_solo12_footholds_follow_its_own_foot_names() -> None:
    cfg = resolve("solo12")
    robot = build_robot_model(cfg["robot"])
    _, out = standing(cfg, robot, "rigid")
    r, dg = cfg["planner"]["foothold_radius"], cfg["planner"]["foothold_angle"]
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_standing)
    for i, f in enumerate(robot.foot_frame_ids):
        actual = data.oMf[f].translation[:2]
        fh = out["footholds"][i, :2]
        assert np.sign(fh[0]) == np.sign(actual[0]) and np.sign(fh[1]) == np.sign(actual[1])
        assert np.hypot(*fh) == pytest.approx(r)
        assert abs(math.atan2(abs(fh[1]), abs(fh[0]))) == pytest.approx(dg)


def rigid_terrain(robot, cfg):
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.q_standing)
    feet = np.array([data.oMf[f].translation for f in robot.foot_frame_ids])
    ground = np.array([0.0, 0.0, feet[:, 2].mean() - cfg["robot"]["foot_radius"]])
    return {
        "plane": ground,
        "normal": np.array([0.0, 0.0, 1.0]),
        "delta_avg": 0.0,
        "penetration": np.zeros(4),
        "kp_est": 1e6,
        "kd_est": 100.0,
    }


def test_soft_planner_with_a_rigid_terrain_estimate_equals_the_rigid_planner(anymal) -> None:
    cfg, robot = anymal
    terrain = rigid_terrain(robot, cfg)
    cmd = lambda t: [0.15, 0.02, 0.1] if t >= 0.3 else [0, 0, 0]  # noqa: E731
    _, _, soft = walk(cfg, robot, "soft", cmd, 1.5, terrain)
    _, _, rigid = walk(cfg, robot, "rigid", cmd, 1.5, None)
    for a, b in zip(soft, rigid, strict=True):
        for key, value in a.items():
            if key == "kind":
                continue
            # equal up to round-off of the least-squares initial plane of RP (~1e-13)
            np.testing.assert_allclose(value, b[key], atol=1e-9, err_msg=key)


def test_soft_planner_plans_on_the_deformed_plane(anymal) -> None:
    cfg, robot = anymal
    p = cfg["planner"]
    terrain = rigid_terrain(robot, cfg)
    delta = 0.13  # ANYmal C on the soft preset: m g / (2 kp) = 0.128 m
    terrain["plane"] = terrain["plane"] - [0.0, 0.0, delta]
    terrain["delta_avg"] = delta
    _, soft = standing(cfg, robot, "soft", terrain)
    _, rigid = standing(cfg, robot, "rigid")
    ground = terrain["plane"][2]
    h = p["clearance_min"] + delta + p["base_thickness"] / 2  # (19) active, below h_max (18)
    assert soft["base_height"] == pytest.approx(h)
    np.testing.assert_allclose(soft["base_position"][:, 2], ground + h)
    np.testing.assert_allclose(
        rigid["base_position"][:, 2], ground + delta + cfg["robot"]["base_height"]
    )
    assert soft["step_height"] == pytest.approx(p["step_height"] + p["step_height_max_increase"])
    assert rigid["step_height"] == pytest.approx(p["step_height"])
    r_foot = cfg["robot"]["foot_radius"]
    np.testing.assert_allclose(soft["footholds"][:, 2], ground + r_foot - p["touchdown_depth"])
    np.testing.assert_allclose(
        rigid["footholds"][:, 2], ground + delta + r_foot - p["touchdown_depth"]
    )


def test_base_trajectory_is_17_from_the_measurement(anymal) -> None:
    cfg, robot = anymal
    planner = MotionPlanner(cfg, "rigid", robot)
    q = robot.q_standing.copy()
    q[:2] = [0.03, -0.01]
    v = np.zeros(18)
    v[:2] = [0.12, 0.04]
    imu = np.array([0.3, -0.1, GRAVITY])  # level base: world acceleration (0.3, -0.1)
    planner.step(
        0.0,
        robot.q_standing,
        np.zeros(18),
        np.array([0, 0, GRAVITY]),
        None,
        np.array([0.2, 0.0, 0.0]),
    )
    out = planner.step(0.05, q, v, imu, None, np.array([0.2, 0.0, 0.0]))  # mid-footstep
    h = cfg["robot"]["base_height"]
    zmp0 = q[:2] - h * np.array([0.3, -0.1]) / GRAVITY
    np.testing.assert_allclose(out["zmp"][0], zmp0, atol=1e-12)
    dt = 1.0 / cfg["rates"]["control_hz"]
    a, b = lip_matrices(math.sqrt(GRAVITY / h), dt)
    for axis in range(2):
        s = a @ np.array([q[axis], v[axis]]) + b * zmp0[axis]
        assert out["base_position"][1, axis] == pytest.approx(s[0], abs=1e-12)
        assert out["base_velocity"][1, axis] == pytest.approx(s[1], abs=1e-12)
    np.testing.assert_allclose(out["base_acceleration"][0, :2], [0.3, -0.1], atol=1e-12)
    np.testing.assert_allclose(np.diff(out["t"]), dt)
    span = out["t"][-1] - out["t"][0]
    assert span >= 4 / cfg["rates"]["mpc_hz"] + cfg["latency"]["plan"] - 1e-12


def test_plan_is_a_valid_message_and_swing_feet_stay_continuous(anymal) -> None:
    cfg, robot = anymal
    _, _, plans = walk(
        cfg, robot, "soft", lambda t: [0.2, 0.0, 0.0], 1.0, rigid_terrain(robot, cfg)
    )
    for i, p in enumerate(plans):
        validate("plan", {"header": make_header("plan", int(p["t"][0] * 1e9), i), **p})
    # the plan at tick i+1 starts where the plan at tick i was at that time (swing feet)
    n = 0
    for a, b in zip(plans[:-1], plans[1:], strict=True):
        k = 2  # 0.01 s at 200 Hz
        swing = ~a["contact"][k] & ~b["contact"][0]
        if swing.any() and b["phase"][0] > 1e-9:
            np.testing.assert_allclose(
                b["foot_positions"][0, swing], a["foot_positions"][k, swing], atol=1e-9
            )
            np.testing.assert_allclose(
                b["foot_velocities"][0, swing], a["foot_velocities"][k, swing], atol=1e-9
            )
            n += 1
    assert n > 50
    # touchdown at the planned foothold with zero horizontal velocity
    landings = 0
    for p in plans:
        for k in range(1, len(p["t"])):
            landed = p["contact"][k] & ~p["contact"][k - 1]
            if landed.any():
                np.testing.assert_allclose(
                    p["foot_positions"][k, landed], p["footholds"][landed], atol=1e-12
                )
                if k < 2 or p["contact"][k - 2, landed].any():
                    continue
                # the horizontal cubic's velocity at touchdown, by exact Taylor expansion
                # from the two samples before it (constant jerk): zero
                dt = p["t"][k] - p["t"][k - 1]
                a1, a2 = (
                    p["foot_accelerations"][k - 1, landed, :2],
                    p["foot_accelerations"][k - 2, landed, :2],
                )
                v_td = p["foot_velocities"][k - 1, landed, :2] + a1 * dt + 0.5 * (a1 - a2) * dt
                np.testing.assert_allclose(v_td, 0.0, atol=1e-9)
                landings += 1
    assert landings > 10


def test_gait_start_and_stop_in_the_planner(anymal) -> None:
    cfg, robot = anymal
    cmd = lambda t: [0.2, 0.0, 0.0] if 0.33 <= t < 1.25 else [0.0, 0.0, 0.0]  # noqa: E731
    _, _, plans = walk(cfg, robot, "rigid", cmd, 2.0)
    for p in plans:
        t = p["t"][0]
        if t < 0.4 - 1e-9 or t >= 1.4 - 1e-9:
            assert p["contact"][0].all(), t
        else:
            assert p["contact"][0].sum() == 2, t
    last = plans[-1]
    np.testing.assert_allclose(last["base_velocity"], 0.0)
    # standing base reference: centred over the feet
    np.testing.assert_allclose(
        last["base_position"][0, :2], last["foot_positions"][0, :, :2].mean(axis=0)
    )


def test_time_varying_planner_equals_linearised_at_equilibrium_and_differs_in_a_transient() -> None:
    cfg_tv = resolve(
        "anymal_c",
        overrides={
            "planner": {
                "acc_filter_beta": 0.0,
                "vertical_model": "time_varying",
                "vertical_state": "penetration",
                "zmp0_source": "imu",
            }
        },
    )
    cfg_force = resolve(
        "anymal_c",
        overrides={
            "planner": {
                "acc_filter_beta": 0.0,
                "vertical_model": "time_varying",
                "zmp0_source": "imu",
            }
        },
    )
    cfg_lin = resolve(
        "anymal_c", overrides={"planner": {"acc_filter_beta": 0.0, "zmp0_source": "imu"}}
    )
    robot = build_robot_model(cfg_tv["robot"])
    terrain = rigid_terrain(robot, cfg_tv)
    kp = 2000.0
    terrain["kp_est"], terrain["kd_est"] = kp, 100.0
    delta_eq_2 = robot.mass * GRAVITY / (2 * kp)
    q = robot.q_standing.copy()
    v = np.zeros(18)
    v[0] = 0.2
    imu = np.array([0.0, 0.0, GRAVITY])
    cmd = np.array([0.2, 0.0, 0.0])

    def plan(cfg, penetration):
        pl = MotionPlanner(cfg, "soft", robot)
        ter = dict(terrain, penetration=np.asarray(penetration, dtype=float))
        pl.step(0.0, q, v, imu, ter, cmd)  # first footstep starts: touchdown state seen
        return pl, pl.step(0.05, q, v, imu, ter, cmd)

    # stance pair at the two-foot equilibrium, no motion of the feet: the same plan
    eq = np.zeros(4)
    eq[[1, 2]] = delta_eq_2  # LH, RF in stance (LF, RH swing first)
    _, a = plan(cfg_tv, eq)
    _, b = plan(cfg_lin, eq)
    for key in ("zmp", "base_position", "base_velocity", "footholds"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-9, err_msg=key)
    # force-consistent state: the IMU reads 1 g and the feet are still, so delta is the
    # equilibrium whatever the estimator's penetration says
    pl, a = plan(cfg_force, np.zeros(4))
    assert pl.step_models.touchdown == pytest.approx((delta_eq_2, 0.0), abs=1e-12)
    for key in ("zmp", "base_position", "base_velocity", "footholds"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-9, err_msg=key)
    # stance pair just landed (no penetration): the pendulum is unloaded early in the step
    pl, c = plan(cfg_tv, np.zeros(4))
    # (first of 20 intervals, midpoint value; the LIP has g / h = 19.6 1/s^2)
    assert pl.info.current_model.omega2_at(0.0) < 0.02 * GRAVITY / cfg_tv["robot"]["base_height"]
    assert np.abs(c["zmp"][1:, 0] - b["zmp"][1:, 0]).max() > 1e-3


def test_rigid_planner_on_an_incline_uses_the_initial_plane() -> None:
    cfg = resolve("solo12", overrides={"planner": {"orient_to_terrain": True}})
    robot = build_robot_model(cfg["robot"])
    slope = math.tan(math.radians(10.0))
    # tilt the standing robot about y so that its feet lie on z = -slope * x + c
    q = robot.q_standing.copy()
    q[3:7] = [0.0, math.sin(math.radians(-10.0) / 2), 0.0, math.cos(math.radians(-10.0) / 2)]
    planner = MotionPlanner(cfg, "rigid", robot)
    out = planner.step(0.0, q, np.zeros(18), np.array([0.0, 0.0, GRAVITY]), None, np.zeros(3))
    ground = planner.info.plane
    assert ground[0] == pytest.approx(slope, rel=1e-6)  # pitch -10 deg: feet rise with x
    assert ground[1] == pytest.approx(0.0, abs=1e-9)
    x, y = out["base_position"][0, :2]
    h = cfg["robot"]["base_height"]
    assert out["base_position"][0, 2] == pytest.approx(
        ground[0] * x + ground[1] * y + ground[2] + h
    )
    # footholds on the plane (sphere centres), the rigid planner stays level
    r_foot = cfg["robot"]["foot_radius"]
    for fh in out["footholds"]:
        z_ground = ground[0] * fh[0] + ground[1] * fh[1] + ground[2]
        expected = z_ground + r_foot * math.sqrt(1 + slope**2) - cfg["planner"]["touchdown_depth"]
        assert fh[2] == pytest.approx(expected)
    np.testing.assert_allclose(out["base_orientation"][0], [0, 0, 0, 1], atol=1e-12)
    # the soft planner with that plane as its estimate aligns the base to it
    soft = MotionPlanner(cfg, "soft", robot)
    terrain = {"plane": ground, "delta_avg": 0.0, "penetration": np.zeros(4)}
    out = soft.step(0.0, q, np.zeros(18), np.array([0.0, 0.0, GRAVITY]), terrain, np.zeros(3))
    quat = out["base_orientation"][0]
    rot = pin.Quaternion(quat[3], quat[0], quat[1], quat[2]).toRotationMatrix()
    np.testing.assert_allclose(
        rot[:, 2], np.array([-slope, 0, 1]) / math.hypot(slope, 1), atol=1e-12
    )


def test_rigid_planner_stance_feet_ground_sinks_with_the_latched_feet(anymal) -> None:
    """Ablation ground of RP: the plane under the last stance feet, where "initial_plane"
    keeps the plane of the first tick."""
    _, robot = anymal
    q = robot.q_standing.copy()
    sunk = q.copy()
    sunk[2] -= 0.05  # every foot 5 cm lower, as on soft ground
    acc = np.array([0.0, 0.0, GRAVITY])
    planes = {}
    for ground in ("initial_plane", "stance_feet"):
        cfg = resolve("anymal_c", overrides={"planner": {"rigid_ground": ground}})
        planner = MotionPlanner(cfg, "rigid", robot)
        planner.step(0.0, q, np.zeros(18), acc, None, np.zeros(3))
        first = planner.info.plane.copy()
        for t in (0.2, 0.21):  # a new footstep interval latches the stance feet
            out = planner.step(t, sunk, np.zeros(18), acc, None, np.zeros(3))
        planes[ground] = (first, planner.info.plane.copy(), out)
    first, last, _ = planes["initial_plane"]
    np.testing.assert_allclose(last, first, atol=1e-12)
    first, last, out = planes["stance_feet"]
    np.testing.assert_allclose(last, first - np.array([0.0, 0.0, 0.05]), atol=1e-9)
    h = resolve("anymal_c")["robot"]["base_height"]
    x, y = out["base_position"][0, :2]
    assert out["base_position"][0, 2] == pytest.approx(last[0] * x + last[1] * y + last[2] + h)


def test_rigid_planner_stand_plane_follows_the_standing_feet_until_the_first_step(anymal) -> None:
    """Ablation ground of RP: the plane under the feet at the last tick before the first
    step (the settled stand), frozen from then on."""
    _, robot = anymal
    cfg = resolve("anymal_c", overrides={"planner": {"rigid_ground": "stand_plane"}})
    planner = MotionPlanner(cfg, "rigid", robot)
    acc, cmd = np.array([0.0, 0.0, GRAVITY]), np.array([0.15, 0.0, 0.0])
    q = robot.q_standing.copy()
    planner.step(0.0, q, np.zeros(18), acc, None, np.zeros(3))  # standing: no command yet
    first = planner.info.plane.copy()
    settled = q.copy()
    settled[2] -= 0.004  # the feet settle 4 mm while the robot stands
    planner.step(0.1, settled, np.zeros(18), acc, None, np.zeros(3))
    np.testing.assert_allclose(planner.info.plane, first - [0.0, 0.0, 0.004], atol=1e-9)
    t = 0.1
    while not planner.gait.stepping_at(t):  # walk: the gait's first step comes
        t = round(t + 0.01, 2)
        planner.step(t, settled, np.zeros(18), acc, None, cmd)
    stand = planner.info.plane.copy()
    np.testing.assert_allclose(stand, first - [0.0, 0.0, 0.004], atol=1e-9)
    lower = settled.copy()
    lower[2] -= 0.05  # after the first step the plane no longer follows the feet
    planner.step(t + 0.01, lower, np.zeros(18), acc, None, cmd)
    np.testing.assert_allclose(planner.info.plane, stand, atol=1e-12)


def test_stance_feet_zmp_source_is_the_support_midpoint(anymal) -> None:
    cfg, robot = anymal
    cfg = resolve("anymal_c", overrides={"planner": {"zmp0_source": "stance_feet"}})
    planner = MotionPlanner(cfg, "rigid", robot)
    q = robot.q_standing.copy()
    q[7:] += 0.05  # bend the joints: feet move, not symmetrically about the base
    imu = np.array([1.0, 1.0, GRAVITY])  # ignored by this source
    out = planner.step(0.0, q, np.zeros(18), imu, None, np.array([0.2, 0.0, 0.0]))
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    feet = np.array([data.oMf[f].translation for f in robot.foot_frame_ids])
    stance = out["contact"][0]
    assert stance.sum() == 2
    np.testing.assert_allclose(out["zmp"][0], feet[stance, :2].mean(axis=0), atol=1e-12)


def test_first_footstep_from_standing_walks_on_the_feet_already_down(anymal) -> None:
    cfg, robot = anymal
    planner = MotionPlanner(cfg, "rigid", robot)
    q = robot.q_standing.copy()
    q[7:] += 0.04  # feet not symmetric about the base
    imu = np.array([0.0, 0.0, GRAVITY])
    out = planner.step(0.15, q, np.zeros(18), imu, None, np.array([0.3, 0.0, 0.0]))
    assert out["contact"][0].all() and not out["contact"][-1].all()  # steps from 0.2 s
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    feet = np.array([data.oMf[f].translation[:2] for f in robot.foot_frame_ids])
    first_swing = {robot.foot_names.index(n) for n in cfg["robot"]["diagonal_pairs"][0]}
    support = [i for i in range(4) if i not in first_swing]
    assert planner.info.mpc.found
    np.testing.assert_allclose(out["zmp"][1], feet[support].mean(axis=0), atol=1e-6)
    # the later footsteps are free: the MPC starts accelerating from the second one
    assert out["zmp"][2, 0] != pytest.approx(out["zmp"][1, 0], abs=1e-3)
