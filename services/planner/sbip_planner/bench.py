"""Planner benchmark: ``sbip bench mpc [--robot R] [--ticks N] [--json]``.

Walks the planner in closed loop on its own model (a LIP plant whose ZMP is the planned
one of each footstep, as in the tests) and times, per MPC tick, the footstep QPs of both
axes together (``FootstepMpc.solve``, matrix updates included) and the full
``MotionPlanner.step`` (kinematics, MPC, footholds, splines, sampling). Prints p50, p99
and max in microseconds, per planner kind and MPC dynamics mode.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from sbip.config import resolve
from sbip.robot_model import build_robot_model
from sbip_planner.lip import GRAVITY, lip_matrices
from sbip_planner.planner import MotionPlanner


def _quantiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e6
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def run_case(cfg: dict, robot, kind: str, ticks: int) -> dict:
    """Time ``ticks`` planner steps walking at the configured command."""
    planner = MotionPlanner(cfg, kind, robot)
    mpc_dt = 1.0 / cfg["rates"]["mpc_hz"]
    h = cfg["robot"]["base_height"]
    w = math.sqrt(GRAVITY / h)
    q = robot.q_standing.copy()
    s = np.array([[q[0], 0.0], [q[1], 0.0]])
    u = q[:2].copy()
    cmd = np.array([max(cfg["command"]["vx"], 0.15), cfg["command"]["vy"], 0.0])
    terrain = None
    if kind == "soft":
        terrain = {
            "plane": np.array([0.0, 0.0, -0.05]),
            "delta_avg": 0.02,
            "penetration": np.full(4, 0.02),
            "kp_est": float(cfg["terrain"]["kp"]),
            "kd_est": float(cfg["terrain"]["kd"]),
        }
    mpc_times, step_times = [], []
    interval = None
    last = None
    for i in range(ticks):
        t = i * mpc_dt
        q[:2] = s[:, 0]
        v = np.zeros(18)
        v[:2] = s[:, 1]
        imu = np.array([*(w * w * (s[:, 0] - u)), GRAVITY])
        k = planner.gait.grid_index(t)
        if k != interval and last is not None:
            u = last["zmp"][1].copy()
        interval = k
        t0 = time.perf_counter()
        last = planner.step(t, q, v, imu, terrain, cmd)
        step_times.append(time.perf_counter() - t0)
        mpc_times.append(planner.info.mpc.solve_time)
        a, b = lip_matrices(w, mpc_dt)
        s = s @ a.T + np.outer(u, b)
    return {
        "mpc_both_axes": _quantiles(mpc_times[10:]),
        "planner_step": _quantiles(step_times[10:]),
        "ticks": ticks,
        "mpc_failures": planner.info.mpc_failures,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(prog="sbip bench mpc", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="anymal_c", help="robot config name")
    parser.add_argument("--ticks", type=int, default=500, help="MPC ticks per case")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    results = {}
    robot = None
    cases = [
        ("rigid", "hard", "linearised"),
        ("soft", "hard", "linearised"),
        ("soft", "soft", "linearised"),
        ("soft", "hard", "time_varying"),
    ]
    for kind, dynamics, vertical in cases:
        cfg = resolve(
            args.robot,
            overrides={"planner": {"mpc_dynamics": dynamics, "vertical_model": vertical}},
        )
        if robot is None:
            robot = build_robot_model(cfg["robot"])
        name = f"{kind}/{dynamics}/{vertical}"
        results[name] = run_case(cfg, robot, kind, args.ticks)
    if args.json:
        print(json.dumps({"robot": args.robot, "cases": results}, indent=2))
        return 0
    print(f"planner benchmark, {args.robot}, {args.ticks} MPC ticks per case [us]")
    print(
        f"{'planner/dynamics/vertical':34s} {'MPC p50':>8s} {'p99':>8s} {'max':>8s}"
        f" {'step p50':>9s} {'p99':>8s} {'max':>8s}"
    )
    for name, r in results.items():
        m, s = r["mpc_both_axes"], r["planner_step"]
        print(
            f"{name:34s} {m['p50_us']:8.0f} {m['p99_us']:8.0f} {m['max_us']:8.0f}"
            f" {s['p50_us']:9.0f} {s['p99_us']:8.0f} {s['max_us']:8.0f}"
        )
    return 0
