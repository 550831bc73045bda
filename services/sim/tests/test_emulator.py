"""The emulator core: standing, drives, safe mode, outputs and conventions."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_sim.emulator import Emulator, validate_command

from sbip.config.layers import resolve

G = 9.81
SOFT = {"anymal_c": "soft_anymal", "solo12": "soft_solo"}


def stand(emulator: Emulator, seconds: float) -> dict[str, np.ndarray]:
    hold = emulator.hold_command()
    heights, penetration, tilt = [], [], []
    base = leg = False
    for _ in range(round(seconds * emulator.control_hz)):
        emulator.step_control(hold)
        truth = emulator.truth()
        heights.append(truth["base_position"][2])
        penetration.append(truth["penetration"].max())
        x, y, _, _ = truth["base_quaternion"]
        tilt.append(1.0 - 2.0 * (x * x + y * y))  # base z axis . world z
        base |= truth["base_contact"]
        leg |= truth["leg_contact"]
    return {
        "height": np.array(heights),
        "penetration": np.array(penetration),
        "tilt": np.array(tilt),
        "base_contact": base,
        "leg_contact": leg,
        "truth": emulator.truth(),
    }


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
def test_standing_ten_seconds_rigid_and_soft(robot):
    runs = {}
    for terrain in ("rigid", SOFT[robot]):
        emulator = Emulator(resolve(robot, terrain))
        z0 = emulator.truth()["base_position"][2]
        run = stand(emulator, 10.0)
        assert not run["base_contact"] and not run["leg_contact"]
        assert np.all(run["height"] > 0.75 * z0) and np.all(run["height"] < z0 + 0.005)
        assert run["tilt"].min() > np.cos(np.deg2rad(3.0))
        truth = run["truth"]
        assert np.linalg.norm(truth["base_velocity"]) < 0.01
        # Standing still: the terrain carries the weight.
        mass = emulator.sim_model.robot.mass
        # Exact at rest (measured 3.5e-13 after 10 s).
        assert truth["contact_forces"][:, 2].sum() == pytest.approx(mass * G, rel=1e-6)
        assert truth["contact"].all()
        runs[terrain] = run
    rigid, soft = runs["rigid"], runs[SOFT[robot]]
    # Same joint torques on both terrains: the base is lower on soft ground by the extra
    # mean foot penetration. At rest each foot sinks f_i / kp (front and hind carry
    # different shares) and the f_i sum to m g, so the mean is exactly m g / (4 kp) on each
    # terrain: the extra sink is m g / 4 (1 / kp_soft - 1 / kp_rigid).
    drop = rigid["height"][-1] - soft["height"][-1]
    extra = soft["truth"]["penetration"].mean() - rigid["truth"]["penetration"].mean()
    assert drop == pytest.approx(extra, abs=0.002)
    kp, kp_rigid = soft["truth"]["terrain_kp"], rigid["truth"]["terrain_kp"]
    assert extra == pytest.approx(mass * G / 4 * (1 / kp - 1 / kp_rigid), rel=1e-4)
    if robot == "anymal_c":
        assert rigid["penetration"].max() < 1e-3  # rigid preset: sinks less than 1 mm


def test_reset_places_feet_on_the_terrain_incline():
    emulator = Emulator(resolve("solo12", "foam", overrides={"terrain": {"incline_deg": 10.0}}))
    distance = emulator.terrain.signed_distance(emulator.truth()["foot_positions"])
    assert distance.min() == pytest.approx(0.0, abs=1e-12)
    assert distance.max() < 2e-3  # the standing feet are coplanar in the base frame
    quat = emulator.truth()["base_quaternion"]
    # Base z axis along the terrain normal.
    x, y, z, w = quat
    base_z = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(base_z, emulator.normal, atol=1e-12)
    run = stand(emulator, 1.0)
    assert not run["base_contact"]


@pytest.fixture(scope="module")
def anymal_rigid() -> Emulator:
    return Emulator(resolve("anymal_c", "rigid"))


def test_drive_pd_law_and_clamp(anymal_rigid):
    em = anymal_rigid
    em.reset()
    for _ in range(20):
        em.step_control(em.hold_command())
    rng = np.random.default_rng(0)
    command = {
        "tau": rng.normal(0.0, 5.0, 12),
        "q_des": em.sim_model.robot.q_standing[7:] + rng.normal(0.0, 0.05, 12),
        "v_des": rng.normal(0.0, 0.1, 12),
        "kp": np.full(12, 50.0),
        "kd": np.full(12, 2.0),
    }
    state = em.state()
    q, v = state["q"][7:], state["v"][6:]
    info = em.step_control(command, dt_control=em.dt)
    assert not info["safe_mode"] and info["steps"] == 1
    expected = command["tau"] + 50.0 * (command["q_des"] - q) + 2.0 * (command["v_des"] - v)
    np.testing.assert_allclose(em.truth()["tau_applied"], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(em.state()["tau_measured"], expected, rtol=1e-12, atol=1e-12)
    assert not em.truth()["tau_clamped"]
    big = {"tau": np.array([500.0, -500.0] * 6)}
    em.step_control(big, dt_control=em.dt)
    np.testing.assert_allclose(em.truth()["tau_applied"], np.array([80.0, -80.0] * 6))
    assert em.truth()["tau_clamped"]


@pytest.mark.parametrize(
    "command",
    [
        None,
        {"tau": np.full(12, np.nan)},
        {"tau": np.zeros(12), "kp": np.full(12, np.inf), "q_des": np.zeros(12)},
        {"tau": np.zeros(11)},
        {"q_des": np.zeros(12)},
        {"tau": np.zeros(12), "kd": -np.ones(12)},
    ],
)
def test_invalid_command_gives_safe_mode_damping(anymal_rigid, command):
    em = anymal_rigid
    em.reset()
    for _ in range(10):
        em.step_control(em.hold_command())
    v = em.state()["v"][6:]
    info = em.step_control(command, dt_control=em.dt)
    assert info["safe_mode"] and em.safe_mode and isinstance(info["reason"], str)
    tau = em.truth()["tau_applied"]
    assert np.all(np.isfinite(tau))
    np.testing.assert_allclose(tau, -em.damping_gain * v, rtol=1e-12, atol=1e-12)
    assert validate_command({"tau": np.zeros(12)}, 12) is None


def test_state_conventions_against_truth(anymal_rigid):
    em = anymal_rigid
    em.reset()
    hold = em.hold_command()
    for _ in range(200):
        em.step_control(hold)
    # Standing still: the accelerometer reads +g along the world vertical, in base.
    state, truth = em.state(), em.truth()
    x, y, z, w = truth["base_quaternion"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(state["imu_linear_acceleration"], R.T @ [0, 0, G], atol=0.02)
    # Push it into motion and compare frames.
    em.step_control({"tau": np.array([10.0, -20.0, 15.0] * 4)})
    state, truth = em.state(), em.truth()
    np.testing.assert_allclose(state["q"][0:3], truth["base_position"])
    np.testing.assert_allclose(state["q"][3:7], truth["base_quaternion"])
    np.testing.assert_allclose(state["imu_orientation"], truth["base_quaternion"])
    x, y, z, w = truth["base_quaternion"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(state["v"][0:3], R.T @ truth["base_velocity"], atol=1e-12)
    np.testing.assert_allclose(state["v"][3:6], R.T @ truth["base_angular_velocity"], atol=1e-12)
    np.testing.assert_allclose(state["imu_angular_velocity"], state["v"][3:6])
    # The accelerometer is the finite difference of the base velocity minus gravity.
    v_before = truth["base_velocity"].copy()
    em.step_control({"tau": np.zeros(12)}, dt_control=em.dt)
    accel_world = (em.truth()["base_velocity"] - v_before) / em.dt
    x, y, z, w = em.truth()["base_quaternion"]
    state = em.state()
    R1 = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(
        state["imu_linear_acceleration"], R1.T @ (accel_world - [0, 0, -G]), atol=1e-9
    )


def test_time_is_integer_ns_and_runs_are_deterministic():
    cfg = resolve("solo12", "soft_solo")
    runs = []
    for _ in range(2):
        em = Emulator(cfg)
        rng = np.random.default_rng(5)
        stamps = []
        for _ in range(40):
            cmd = em.hold_command()
            cmd["tau"] = rng.normal(0.0, 0.2, 12)
            stamps.append(em.time_ns)
            em.step_control(cmd)
        runs.append((stamps, em.state(), em.truth()))
    (stamps_a, state_a, truth_a), (stamps_b, state_b, truth_b) = runs
    assert stamps_a == stamps_b == [k * 5_000_000 for k in range(40)]
    for key in ("q", "v", "imu_linear_acceleration", "tau_measured"):
        assert state_a[key].tobytes() == state_b[key].tobytes()
    assert truth_a["contact_forces"].tobytes() == truth_b["contact_forces"].tobytes()


def test_noise_off_by_default_seeded_when_on():
    base = resolve("solo12", "rigid")
    em = Emulator(base)
    em.step_control(em.hold_command())
    state, truth = em.state(), em.truth()
    np.testing.assert_array_equal(state["q"][0:3], truth["base_position"])
    noisy = []
    for seed in (1, 1, 2):
        cfg = resolve("solo12", "rigid", overrides={"sim": {"noise": True, "seed": seed}})
        em = Emulator(cfg)
        em.step_control(em.hold_command())
        noisy.append(em.state())
    assert noisy[0]["q"].tobytes() == noisy[1]["q"].tobytes()
    assert noisy[0]["q"].tobytes() != noisy[2]["q"].tobytes()
    error = noisy[0]["q"][7:] - state["q"][7:]
    assert 0.0 < np.abs(error).max() < 6 * base["sim"]["joint_position_noise"]
    assert np.linalg.norm(noisy[0]["q"][3:7]) == pytest.approx(1.0)


def test_base_contact_detected_when_the_robot_collapses():
    em = Emulator(resolve("anymal_c", "soft_anymal"))
    fell = False
    for _ in range(round(3.0 * em.control_hz)):
        em.step_control({"tau": np.zeros(12)})  # limp robot
        fell |= em.truth()["base_contact"]
    assert fell
    # It lies on the floor instead of sinking through it.
    assert em.truth()["base_position"][2] > 0.0


def test_implicit_terrain_matches_fine_explicit_eq5_on_the_robot():
    """ANYmal C on soft ground: implicit at 2 kHz vs eq. (5) explicit at 20 kHz."""
    runs = {}
    for scheme, hz in (("explicit", 20000.0), ("implicit", 2000.0)):
        cfg = resolve(
            "anymal_c",
            "soft_anymal",
            overrides={"rates": {"physics_hz": hz}, "sim": {"terrain_scheme": scheme}},
        )
        em = Emulator(cfg)
        hold = em.hold_command()
        depth = []
        for _ in range(100):  # 0.5 s: the drop onto the soft ground and its rebound
            em.step_control(hold)
            depth.append(em.truth()["penetration"].copy())
        runs[scheme] = np.array(depth)
    reference = runs["explicit"]
    assert reference.max() > 0.05
    assert np.abs(runs["implicit"] - reference).max() < 0.01 * reference.max()


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
def test_drop_onto_rigid_ground_is_stable(robot):
    """A 5 cm drop on kp = 1e6 at 2 kHz: no blow-up, sub-millimetre touchdown."""
    em = Emulator(resolve(robot, "rigid"))
    q, _ = em.standing_state()
    q[2] += 0.05
    em.reset(q)
    hold = em.hold_command()
    depth, heights = [], []
    for _ in range(200):
        em.step_control(hold)
        truth = em.truth()
        depth.append(truth["penetration"].max())
        heights.append(truth["base_position"][2])
    assert max(depth) < 2e-3
    assert max(heights[40:]) < q[2] - 0.04  # no bounce back up to the drop height
    assert np.linalg.norm(em.truth()["base_velocity"]) < 0.01


def test_settle_time_starts_the_run_settled_at_t0():
    cfg = resolve("solo12", "soft_solo", overrides={"sim": {"settle_time": 1.0}})
    em = Emulator(cfg)
    assert em.time_ns == 0
    truth = em.truth()
    mass = em.sim_model.robot.mass
    kp = cfg["terrain"]["kp"]
    # Settled on soft ground: each foot carries about m g / 4 and sinks m g / (4 kp); the
    # base still moves after 1 s of settling (measured: all four feet 0.14 % short).
    np.testing.assert_allclose(truth["penetration"], mass * G / (4 * kp), rtol=5e-3)
    assert np.linalg.norm(truth["base_velocity"]) < 0.02


def test_initial_joint_perturbation_is_seeded_and_keeps_feet_on_the_terrain():
    from sbip_sim.emulator import Emulator

    from sbip.config.layers import resolve

    def start(seed):
        cfg = resolve(
            "solo12", "rigid", overrides={"sim": {"seed": seed, "initial_joint_std": 0.03}}
        )
        em = Emulator(cfg)
        em.reset()
        return em.state()["q"], em.truth()

    q1, truth1 = start(1)
    q1b, _ = start(1)
    q2, _ = start(2)
    np.testing.assert_array_equal(q1, q1b)
    assert np.abs(q1[7:] - q2[7:]).max() > 0.01
    # The lowest foot just touches: no foot starts inside the rigid terrain.
    assert truth1["penetration"].max() < 1e-6


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
def test_non_finite_terrain_forces_end_the_run_as_diverged(kernel):
    """A stance foot's anchor corrupted to NaN gives NaN terrain forces: both physics paths
    stop with SimulationDivergedError (the node's exit EXIT_DIVERGED) at that step instead
    of stepping on with a non-finite state."""
    from sbip_sim.emulator import SimulationDivergedError

    em = Emulator(resolve("anymal_c", "soft_anymal", overrides={"sim": {"physics_kernel": kernel}}))
    em.step_control(em.hold_command())
    assert np.isfinite(em.truth()["contact_forces"]).all() and em.terrain.anchored.all()
    t0 = em.time
    em.terrain.anchor[0] = np.nan
    with pytest.raises(SimulationDivergedError, match="non-finite"):
        em.step_control(em.hold_command())
    assert em.time == pytest.approx(t0 + em.dt)  # the first step with NaN forces


def test_truth_with_non_finite_forces_is_refused_not_published():
    """The forces truth() reports are checked: NaN there (whatever its origin) ends the run
    as diverged instead of going out on sim/truth unchecked by the trusted encoder."""
    from sbip_sim.emulator import SimulationDivergedError

    em = Emulator(resolve("anymal_c", "soft_anymal"))
    em.step_control(em.hold_command())
    assert np.isfinite(em.truth()["contact_forces"]).all()
    em.terrain.forces[1, 2] = np.nan
    with pytest.raises(SimulationDivergedError, match="non-finite terrain forces"):
        em.truth()


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
def test_drive_gives_no_torque_in_the_direction_of_motion_above_max_speed(kernel):
    """The drive's speed envelope, on one physics step: above robot.drive_max_speed the
    torque that would speed a joint up is zero, the one braking it is kept, joints below
    the speed are untouched; tau_clamped reports the cut."""
    em = Emulator(resolve("solo12", "rigid", overrides={"sim": {"physics_kernel": kernel}}))
    limit, top = em.torque_limit, em.max_speed
    assert top == 60.0  # config/robots/solo12.toml
    v = np.array([1.5, -1.5, 1.5, -1.5, 0.5, -0.5] * 2) * top  # above, above, ..., below
    tau = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0] * 2) * 0.5 * limit
    em.data.qvel[em.sim_model.dof_index] = v
    em.step_control({"tau": tau}, dt_control=em.dt)
    accelerating = (np.abs(v) > top) & (tau * v > 0)
    assert accelerating.sum() == 4
    np.testing.assert_array_equal(em.truth()["tau_applied"], np.where(accelerating, 0.0, tau))
    assert em.truth()["tau_clamped"]


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
def test_a_torque_pumping_command_in_the_air_stays_bounded_not_diverged(kernel):
    """A valid command that pumps energy (tau = +-limit along each joint's velocity, the
    sign-flipping saturated output a WBC gave a SOLO12 thrown in the air after a link
    loss) spins the free legs; with the drive's speed envelope the run stays bounded for
    1 s. Without it (max speed 1e6) the same command diverges within 0.4 s, and the state
    check catches the huge-but-finite values MuJoCo goes on integrating (1e185 once)."""
    from sbip_sim.emulator import SimulationDivergedError

    def pump(max_speed: float | None) -> float:
        overrides: dict = {"sim": {"physics_kernel": kernel}}
        if max_speed is not None:
            overrides["robot"] = {"drive_max_speed": max_speed}
        em = Emulator(resolve("solo12", "soft_solo", overrides=overrides))
        em.data.qpos[2] += 20.0  # no ground within the second
        fastest = 0.0
        for _ in range(200):
            v = em.state()["v"][6:]
            em.step_control({"tau": em.torque_limit * np.where(v >= 0.0, 1.0, -1.0)})
            fastest = max(fastest, float(np.abs(em.data.qvel).max()))
        return fastest

    assert pump(None) < 1000.0  # measured ~400 rad/s (coupled legs, base spin)
    with pytest.raises(SimulationDivergedError, match="diverged"):
        pump(1e6)
