"""The lean planner step against the frozen reference (``planner_reference``, the planner
as it was before the fast path): the same inputs must give bit-identical plans, MPC
solutions and diagnostics, tick after tick, in every planner mode.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from sbip_planner import kernels
from sbip_planner.gait import TrotGait
from sbip_planner.lip import GRAVITY, StepModel, lip_matrices
from sbip_planner.planner import MotionPlanner
from sbip_planner.trajectory import SwingTrajectory, evaluate_swing

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model

sys.path.insert(0, str(Path(__file__).parent))
from planner_reference.gait import TrotGait as RefGait  # noqa: E402
from planner_reference.lip import StepModel as RefStepModel  # noqa: E402
from planner_reference.planner import MotionPlanner as RefPlanner  # noqa: E402
from planner_reference.trajectory import SwingTrajectory as RefSwing  # noqa: E402

MPC_DT = 0.01
_ROBOTS: dict[str, object] = {}


def _robot(cfg: dict):
    name = cfg["robot"]["name"]
    if name not in _ROBOTS:
        _ROBOTS[name] = build_robot_model(cfg["robot"])
    return _ROBOTS[name]


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()
    if isinstance(a, float) or isinstance(b, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    return a == b


def assert_same_plan(new: dict, ref: dict, where: str) -> None:
    assert new.keys() == ref.keys(), where
    for key in ref:
        assert _same(new[key], ref[key]), f"{where}: {key} differs: {new[key]} vs {ref[key]}"


def walk_both(
    cfg: dict,
    kind: str,
    ticks: int,
    command,
    terrain_of_t=None,
    seed: int = 0,
    noise: float = 0.0,
) -> int:
    """Drive the reference and the new planner with the same states; compare every tick.

    The plant is a LIP following the reference plan's ZMPs (as in the benchmark), with
    optional seeded joint, yaw and velocity perturbations so that the feet, the IMU and the
    foot velocities are not the nominal ones. Returns the number of stepping ticks.
    """
    robot = _robot(cfg)
    ref = RefPlanner(cfg, kind, robot)
    new = MotionPlanner(cfg, kind, robot)
    rng = np.random.default_rng(seed)
    h = cfg["robot"]["base_height"]
    w = math.sqrt(GRAVITY / h)
    q0 = robot.q_standing.copy()
    s = np.array([[q0[0], 0.0], [q0[1], 0.0]])
    u = q0[:2].copy()
    interval, last, stepping = None, None, 0
    for i in range(ticks):
        t = i * MPC_DT
        q = q0.copy()
        q[:2] = s[:, 0]
        v = np.zeros(robot.model.nv)
        v[:2] = s[:, 1]
        if noise:
            yaw = noise * rng.normal()
            q[3:7] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
            q[7:] += noise * rng.normal(size=q.size - 7)
            v[2:] += noise * rng.normal(size=v.size - 2)
        imu = np.array([*(w * w * (s[:, 0] - u)), GRAVITY]) + noise * rng.normal(size=3)
        cmd = np.asarray(command(t), dtype=float)
        terrain = terrain_of_t(t) if terrain_of_t is not None else None
        out_ref = ref.step(t, q, v, imu, terrain, cmd)
        out_new = new.step(t, q, v, imu, terrain, cmd)
        assert_same_plan(out_new, out_ref, f"tick {i} (t = {t:.2f})")
        for axis in ("x", "y"):
            a, b = getattr(new.info.mpc, axis), getattr(ref.info.mpc, axis)
            assert _same(a.zmp, b.zmp) and _same(a.states, b.states)
            assert a.found == b.found and a.iterations == b.iterations
        assert new.info.mpc_failures == ref.info.mpc_failures
        assert _same(new.info.zmp0, ref.info.zmp0)
        assert _same(new.info.t_rem, ref.info.t_rem)
        assert _same(new.info.plane, ref.info.plane)
        stepping += int(not out_ref["contact"].all())
        k = ref.gait.grid_index(t)
        if k != interval and last is not None:
            u = last["zmp"][1].copy()
        interval, last = k, out_ref
        a, b = lip_matrices(w, MPC_DT)
        s = s @ a.T + np.outer(u, b)
    return stepping


def start_stop(vx: float = 0.3, vy: float = 0.05, yaw_rate: float = 0.0):
    """Stand, walk from 0.25 s, stop at 1.33 s, walk again from 1.62 s."""

    def command(t: float) -> np.ndarray:
        on = 0.25 <= t < 1.33 or t >= 1.62
        return np.array([vx, vy, yaw_rate]) if on else np.zeros(3)

    return command


def soft_terrain(kp: float = 2000.0, kd: float = 100.0, incline: tuple = (0.0, 0.0)):
    """A sinking, slowly tilting estimate whose kp estimate drifts (RLS-like)."""

    def terrain(t: float) -> dict:
        return {
            "plane": np.array([incline[0], incline[1], -0.02 - 0.01 * math.sin(3.0 * t)]),
            "delta_avg": 0.02 + 0.01 * math.sin(5.0 * t),
            "penetration": np.array([0.02, 0.015, 0.025, 0.01]) * (1.0 + 0.2 * math.sin(t)),
            "kp_est": kp * (1.0 + 0.1 * math.sin(2.0 * t)),
            "kd_est": kd,
        }

    return terrain


CASES = {
    "soft_default": ("anymal_c", "soft", {}, soft_terrain(), {}),
    "rigid_default": ("anymal_c", "rigid", {}, None, {}),
    "rigid_zero_ground": ("anymal_c", "rigid", {"rigid_ground": "zero"}, None, {}),
    "rigid_stance_feet": ("anymal_c", "rigid", {"rigid_ground": "stance_feet"}, None, {}),
    "soft_qp_dynamics": ("anymal_c", "soft", {"mpc_dynamics": "soft"}, soft_terrain(), {}),
    "time_varying_force": (
        "anymal_c",
        "soft",
        {"vertical_model": "time_varying"},
        soft_terrain(),
        {},
    ),
    "time_varying_penetration_measured": (
        "anymal_c",
        "soft",
        {
            "vertical_model": "time_varying",
            "vertical_state": "penetration",
            "pendulum_height": "measured",
            "zmp0_source": "imu",
            "mpc_dynamics": "soft",
        },
        soft_terrain(kp=4000.0),
        {},
    ),
    "yaw_incline_orient": (
        "anymal_c",
        "soft",
        {"orient_to_terrain": True, "velocity_tracking": "end_of_step"},
        soft_terrain(incline=(0.08, -0.05)),
        {"yaw_rate": 0.4},
    ),
    "velocity_difference_fraction": (
        "anymal_c",
        "soft",
        {
            "zmp0_source": "velocity_difference",
            "swing_horizontal_fraction": 0.7,
            "touchdown_velocity": 0.1,
            "foothold_freeze_phase": 0.5,
        },
        soft_terrain(),
        {"yaw_rate": -0.3},
    ),
    "long_plan_many_footsteps": (
        "anymal_c",
        "soft",
        {"plan_mpc_periods": 45},
        soft_terrain(),
        {"yaw_rate": 0.2},
    ),
    "solo12_soft": ("solo12", "soft", {}, soft_terrain(400.0, 15.0), {}),
    "solo12_rigid": ("solo12", "rigid", {}, None, {"yaw_rate": 0.3}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_fast_planner_step_is_bit_identical_to_the_reference(name: str) -> None:
    robot, kind, planner_cfg, terrain, cmd = CASES[name]
    cfg = resolve(robot, overrides={"planner": planner_cfg})
    stepping = walk_both(cfg, kind, 220, start_stop(**cmd), terrain, seed=len(name), noise=0.01)
    assert stepping > 100  # the walk did step (and stood, and started again)


def test_noise_free_walk_is_bit_identical() -> None:
    cfg = resolve("anymal_c")
    walk_both(cfg, "soft", 150, start_stop(0.15, 0.0), soft_terrain())


def test_gait_schedule_matches_the_per_time_queries() -> None:
    pairs = [(0, 3), (1, 2)]
    rng = np.random.default_rng(1)
    for _ in range(20):
        gait, compiled, ref = TrotGait(0.2, pairs), TrotGait(0.2, pairs), RefGait(0.2, pairs)
        compiled.compiled = kernels.schedule
        for t in np.round(np.arange(0.0, 3.0, 0.01), 10):
            moving = bool(rng.random() < 0.8)
            for g in (gait, compiled, ref):
                g.update(t, moving)
            ts = t + 0.005 * np.arange(41)
            for g in (gait, compiled):
                k, stepping, contact, phase = g.schedule(ts)
                assert k.tolist() == [ref.grid_index(x) for x in ts]
                assert stepping.tolist() == [ref.stepping_at(x) for x in ts]
                assert np.array_equal(contact, [ref.contact_at(x) for x in ts])
                assert phase.tobytes() == np.array([ref.phase(x) for x in ts]).tobytes()


def test_step_model_flows_match_matrices() -> None:
    models = [
        (StepModel.linear(0.13, 0.5), RefStepModel.linear(0.13, 0.5)),
        (
            StepModel.time_varying(0.2, 0.5, 4000.0, 200.0, 52.0, 0.02, 0.1, 20),
            RefStepModel.time_varying(0.2, 0.5, 4000.0, 200.0, 52.0, 0.02, 0.1, 20),
        ),
        (StepModel(0.0, [1.0, 2.0]), RefStepModel(0.0, [1.0, 2.0])),
    ]
    taus = [-0.01, 0.0, 0.003, 0.05, 0.1, 0.1999, 0.2, 0.25]
    for new, ref in models:
        out, w2 = new.flows(taus)
        for i, tau in enumerate(taus):
            a, _ = ref.matrices(tau)
            assert out[i].tobytes() == a.tobytes()
            assert w2[i] == ref.omega2_at(tau)
        for x, y in zip(new.matrices(), ref.matrices(), strict=True):
            assert x.tobytes() == y.tobytes()
        if new.constant:  # the compiled closed form of the planner's sampling
            flows, b = np.empty((len(taus), 2, 2)), np.empty((len(taus), 2))
            w = math.sqrt(max(new.omega2[0], 0.0))
            kernels.pendulum_flows(np.array(taus), w, new.duration, flows, b)
            for i, tau in enumerate(taus):
                a_ref, b_ref = ref.matrices(tau)
                assert flows[i].tobytes() == a_ref.tobytes()
                assert b[i].tobytes() == b_ref.tobytes()


def test_swing_evaluation_matches_the_reference() -> None:
    rng = np.random.default_rng(2)
    for _ in range(300):
        t_lift = float(rng.uniform(0.0, 2.0))
        t_now = t_lift + float(rng.choice([0.0, rng.uniform(0.0, 0.2)]))
        args = (
            t_now,
            t_lift,
            0.2,
            rng.normal(size=3),
            rng.normal(size=3),
            rng.normal(size=2),
            float(rng.normal()),
            float(rng.normal()),
            float(rng.normal()),
            float(rng.choice([1.0, rng.uniform(0.05, 1.0)])),
        )
        new, ref = SwingTrajectory(*args), RefSwing(*args)
        assert new.h_coef.tobytes() == ref.h_coef.tobytes()
        assert new.foothold.tobytes() == ref.foothold.tobytes()
        for (ta, ca), (tb, cb) in zip(new.v_pieces, ref.v_pieces, strict=True):
            assert ta == tb and ca.tobytes() == cb.tobytes()
        pos, vel, acc = np.empty(3), np.empty(3), np.empty(3)
        for t in t_lift + rng.uniform(-0.05, 0.25, size=8):
            expected = ref.evaluate(t)
            for got in (new.evaluate(t),):
                assert all(g.tobytes() == e.tobytes() for g, e in zip(got, expected, strict=True))
            kernels.evaluate_swing_compiled(new.params, t, pos, vel, acc)
            assert all(
                g.tobytes() == e.tobytes() for g, e in zip((pos, vel, acc), expected, strict=True)
            )
            evaluate_swing(new.params, t, pos, vel, acc)
            assert all(
                g.tobytes() == e.tobytes() for g, e in zip((pos, vel, acc), expected, strict=True)
            )


def test_only_the_foot_frames_are_placed_the_same_way() -> None:
    cfg = resolve("anymal_c")
    robot = _robot(cfg)
    planner = MotionPlanner(cfg, "soft", robot)
    rng = np.random.default_rng(4)
    q = robot.q_standing.copy()
    q[7:] += 0.1 * rng.normal(size=q.size - 7)
    v = rng.normal(size=robot.model.nv)
    rot, feet, vel = planner._kinematics(q, v)
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q, v)
    pin.updateFramePlacements(robot.model, data)
    for i, f in enumerate(planner.foot_ids):
        assert feet[i].tobytes() == data.oMf[f].translation.tobytes()
        lin = pin.getFrameVelocity(robot.model, data, f, pin.LOCAL_WORLD_ALIGNED).linear
        assert vel[i].tobytes() == lin.tobytes()
    assert rot.tobytes() == data.oMi[1].rotation.tobytes()


def test_time_varying_models_match_the_reference() -> None:
    rng = np.random.default_rng(5)
    for _ in range(500):
        args = (
            float(rng.uniform(0.0, 0.3)),
            0.5,
            float(rng.uniform(100.0, 1e5)),
            float(rng.uniform(0.0, 500.0)),
            50.0,
            float(rng.uniform(-0.01, 0.05)),
            float(0.1 * rng.normal()),
            int(rng.integers(1, 40)),
        )
        new, ref = StepModel.time_varying(*args), RefStepModel.time_varying(*args)
        assert new.omega2.tobytes() == ref.omega2.tobytes()
        for x, y in zip(new.matrices(), ref.matrices(), strict=True):
            assert x.tobytes() == y.tobytes()
        taus = rng.uniform(-0.05, 0.35, 6).tolist()
        flows, w2 = new.flows(taus)
        for i, tau in enumerate(taus):
            assert new.flow(tau).tobytes() == ref.flow(tau).tobytes()
            assert flows[i].tobytes() == ref.matrices(tau)[0].tobytes()
            assert w2[i] == ref.omega2_at(tau)


def test_node_finite_check_matches_the_per_field_one() -> None:
    from sbip.runtime.node import all_finite

    rng = np.random.default_rng(6)
    base = {
        "t": np.arange(11.0),
        "base_position": rng.normal(size=(11, 3)),
        "foot_positions": rng.normal(size=(11, 4, 3)),
        "step_height": 0.1,
        "contact": np.ones((11, 4), dtype=bool),
        "kind": "soft",
    }
    for key in ("t", "base_position", "foot_positions", "step_height", None):
        for bad in (np.nan, np.inf, -np.inf):
            fields = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in base.items()}
            if key == "step_height":
                fields[key] = bad
            elif key is not None:
                fields[key].flat[int(rng.integers(fields[key].size))] = bad
            old = all(
                np.all(np.isfinite(v)) for k, v in fields.items() if k not in ("kind", "contact")
            )
            assert all_finite(fields, skip=("kind", "contact")) == old == (key is None)
