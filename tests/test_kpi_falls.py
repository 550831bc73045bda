"""Falls from robot/state alone (sbip.analysis.falls): synthetic poses with known answers, the
config's tip-over angles against the robot model, and real recordings scored with and
without their sim/truth channel (what a robot without the emulator records)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sbip.analysis.falls import (
    FallLimits,
    fall_limits,
    fallen_from_state,
    ground_from_feet,
    roll_pitch,
)
from sbip.analysis.kpi_mcap import kpis_from_mcap
from sbip.recording.mcap_io import recorded_config
from sbip.testing import rewrite_without, run_sbip

GOLDEN = Path(__file__).parent / "golden"
LIMITS = FallLimits(
    roll_max=math.radians(26.0),
    pitch_max=math.radians(34.0),
    base_height_min=0.25,
    leg_height_min=0.3,
)
RADIUS = 0.03
FEET_IN_BASE = np.array(
    [[0.36, 0.25, -0.53], [-0.36, 0.25, -0.53], [0.36, -0.25, -0.53], [-0.36, -0.25, -0.53]]
)


def rotation_and_quat(roll: float, pitch: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """R = Rz(yaw) Ry(pitch) Rx(roll) and its quaternion x y z w, from Pinocchio."""
    import pinocchio as pin

    rot = pin.rpy.rpyToMatrix(roll, pitch, yaw)
    return rot, pin.Quaternion(rot).coeffs().copy()


def pose(roll=0.0, pitch=0.0, height=0.56, fold=0.0, n=1):
    """A robot standing on z = 0 with its base at ``height``, tilted by roll and pitch with
    rigid legs, its feet pulled up by ``fold`` [m] (legs folding under it)."""
    rot, q = rotation_and_quat(roll, pitch, 0.3)
    base = np.array([0.1, -0.2, height])
    feet = base + (FEET_IN_BASE + [0.0, 0.0, fold]) @ rot.T
    return np.tile(base, (n, 1)), np.tile(q, (n, 1)), np.tile(feet, (n, 1, 1))


def test_ground_from_feet_recovers_an_inclined_plane():
    rng = np.random.default_rng(1)
    a, b, c = math.tan(math.radians(10.0)), -0.05, 0.2
    xy = rng.uniform(-0.5, 0.5, (4, 2))
    normal = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1)
    # Foot centres one radius above the plane, along its normal.
    feet = np.column_stack([xy, a * xy[:, 0] + b * xy[:, 1] + c]) + RADIUS * normal
    ground = ground_from_feet(feet, RADIUS)
    np.testing.assert_allclose(ground.normal, normal, atol=1e-12)
    np.testing.assert_allclose(ground.height(feet), RADIUS, atol=1e-12)
    point = np.array([0.3, 0.1, a * 0.3 + b * 0.1 + c])
    assert ground.height(point + 0.4 * normal) == pytest.approx(0.4, abs=1e-12)
    with pytest.raises(ValueError, match="3 feet"):
        ground_from_feet(feet[:2], RADIUS)


def test_roll_pitch_invert_the_zyx_composition():
    rng = np.random.default_rng(2)
    angles = rng.uniform(-1.2, 1.2, (50, 3))
    roll, pitch = roll_pitch(np.array([rotation_and_quat(*a)[1] for a in angles]))
    np.testing.assert_allclose(roll, angles[:, 0], atol=1e-12)
    np.testing.assert_allclose(pitch, angles[:, 1], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        ({}, set()),
        ({"roll": math.radians(25.0)}, set()),
        ({"roll": math.radians(27.0)}, {"tilt"}),
        ({"pitch": math.radians(-35.0)}, {"tilt"}),
        # Sunk into soft ground with the legs straight: only the base height says so.
        ({"height": 0.24}, {"low"}),
        ({"height": 0.26}, set()),
        # Feet pulled up by 0.28 m: the base is 0.56 - 0.28 = 0.28 m above its feet's
        # contact points (limit 0.3), the feet in the air.
        ({"fold": 0.28}, {"legs"}),
        ({"fold": 0.24}, set()),
    ],
)
def test_each_criterion_fires_beyond_its_limit_only(kwargs, expected):
    ground = ground_from_feet(pose()[2][0], RADIUS)
    flags = fallen_from_state(*pose(**kwargs), ground, LIMITS, RADIUS)
    assert {k for k in ("tilt", "low", "legs") if flags[k][0]} == expected
    assert bool(flags["fallen"][0]) == bool(expected)


def test_limits_from_config_scale_with_the_standing_height_and_the_sink():
    cfg = {"roll_max_deg": 26.0, "pitch_max_deg": 34.0, "height_fraction": 0.5, "leg_fraction": 0.6}
    rigid = fall_limits(cfg, standing_height=0.56, mass=52.0, terrain_kp=1e6)
    soft = fall_limits(cfg, standing_height=0.56, mass=52.0, terrain_kp=2000.0)
    assert rigid.roll_max == pytest.approx(math.radians(26.0))
    assert soft.base_height_min == pytest.approx(0.5 * (0.56 - 52.0 * 9.81 / (2 * 2000.0)))
    assert rigid.base_height_min == pytest.approx(0.5 * (0.56 - 52.0 * 9.81 / 2e6))
    assert soft.leg_height_min == rigid.leg_height_min == pytest.approx(0.6 * 0.56)


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
def test_config_tilt_limits_are_the_tip_over_angles_of_the_model(robot):
    """Rolled on rigid legs, the CoM passes over the line of the feet at atan(w / h)."""
    import pinocchio as pin

    from sbip.config.layers import resolve
    from sbip.model.robot_model import build_robot_model

    cfg = resolve(robot)
    model = build_robot_model(cfg["robot"])
    data = model.model.createData()
    q = model.q_standing
    pin.framesForwardKinematics(model.model, data, q)
    com = pin.centerOfMass(model.model, data, q)
    feet = np.array([data.oMf[i].translation for i in model.foot_frame_ids])
    height = com[2] - (feet[:, 2].mean() - cfg["robot"]["foot_radius"])
    roll = math.degrees(math.atan(np.abs(feet[:, 1] - com[1]).min() / height))
    pitch = math.degrees(math.atan(np.abs(feet[:, 0] - com[0]).min() / height))
    # The config rounds down to whole degrees.
    assert 0.0 <= roll - cfg["falls"]["roll_max_deg"] < 1.0, roll
    assert 0.0 <= pitch - cfg["falls"]["pitch_max_deg"] < 1.0, pitch


def agree(path: Path, tmp_path: Path) -> tuple[dict, dict]:
    """KPIs of a recording, and of its copy without sim/truth."""
    bare = tmp_path / f"{path.stem}-no-truth.mcap"
    rewrite_without(path, bare, {"sim/truth"})
    with_truth, without = kpis_from_mcap(path), kpis_from_mcap(bare)
    assert (with_truth["fall_source"], without["fall_source"]) == ("truth", "state")
    assert (with_truth["source"], without["source"]) == ("sim/truth", "robot/state")
    assert without["fell"] == with_truth["fell"], (with_truth, without)
    # Noise off: the measured base velocity is the emulator's, so tracking scores agree.
    for key in ("h_rmse", "l_rmse", "progress"):
        assert without[key] == pytest.approx(with_truth[key], rel=1e-9, abs=1e-12), key
    return with_truth, without


@pytest.mark.parametrize("name", ["anymal_soft", "solo12_soft"])
def test_walking_golden_scores_the_same_without_truth(tmp_path, name):
    with_truth, without = agree(GOLDEN / f"{name}.mcap", tmp_path)
    assert with_truth["fell"] == 0.0


def test_fallen_run_scores_the_same_without_truth(tmp_path, base_port):
    """ANYmal C with RC+RP on kp 2000 ground: its knee touches the ground at about 1.5 s
    (sim/truth; 1.15 s before the drives' speed envelope, when its joints spun to 338
    rad/s); from its state alone the fall is found within one trot step (0.2 s)."""
    path = tmp_path / "fall.mcap"
    out = run_sbip(
        "up", "--robot", "anymal_c", "--terrain", "soft_anymal", "--wbc", "rigid",
        "--planner", "rigid", "--vx", "0.15", "--start-time", "0.5", "--duration", "2.6",
        "--record", str(path), "--base-port", str(base_port), "--no-kpi",
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    with_truth, without = agree(path, tmp_path)
    assert with_truth["fell"] == 1.0
    swing = recorded_config(path)["gait"]["swing_duration"]
    assert abs(without["fall_time"] - with_truth["fall_time"]) <= swing, (with_truth, without)


def test_decimated_truth_scores_on_the_states_it_covers(tmp_path):
    """sim.truth_every = 4 (every 4th tick's truth recorded): the KPIs still come from
    sim/truth, on the states it covers, and agree with the full truth's."""
    golden = GOLDEN / "anymal_soft.mcap"
    cfg = recorded_config(golden)
    period = round(1e9 / cfg["rates"]["control_hz"])
    cfg["sim"]["truth_every"] = 4
    sparse = tmp_path / "sparse.mcap"
    rewrite_without(
        golden, sparse, set(), config=cfg,
        keep=lambda topic, stamp: topic != "sim/truth" or (stamp // period) % 4 == 0,
    )  # fmt: skip
    full, decimated = kpis_from_mcap(golden), kpis_from_mcap(sparse)
    assert decimated["source"] == "sim/truth" and decimated["fall_source"] == "truth"
    assert decimated["fell"] == full["fell"] == 0.0
    for key in ("h_rmse", "l_rmse", "progress", "slip"):
        assert decimated[key] == pytest.approx(full[key], rel=0.1), key
    assert math.isfinite(decimated["slip"])


def test_fall_is_unknown_without_truth_or_a_robot_model(tmp_path):
    """No sim/truth and no recorded config (no kinematics): fell is NaN, never 0."""
    bare = tmp_path / "bare.mcap"
    rewrite_without(GOLDEN / "anymal_soft.mcap", bare, {"sim/truth"}, metadata={"config"})
    k = kpis_from_mcap(bare, mass=52.0)
    assert math.isnan(k["fell"]) and k["fall_source"] is None
    out = run_sbip("kpi", str(bare), "--mass", "52", "--json")
    assert out.returncode == 0, out.stderr
    assert '"fell": null' in out.stdout and '"fall_source": null' in out.stdout
    # A robot this version has no fall limits for (a hardware robot of its own): unknown.
    cfg = recorded_config(GOLDEN / "anymal_soft.mcap")
    cfg["robot"]["name"] = "my_robot"
    cfg.pop("falls", None)
    rewrite_without(GOLDEN / "anymal_soft.mcap", bare, {"sim/truth"}, config=cfg)
    k = kpis_from_mcap(bare)
    assert math.isnan(k["fell"]) and k["fall_source"] is None
    # The same robot under its own name: the state decides.
    cfg["robot"]["name"] = "anymal_c"
    rewrite_without(GOLDEN / "anymal_soft.mcap", bare, {"sim/truth"}, config=cfg)
    assert (kpis_from_mcap(bare)["fell"], kpis_from_mcap(bare)["fall_source"]) == (0.0, "state")
