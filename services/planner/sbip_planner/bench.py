"""Planner benchmark: ``sbip bench mpc [--robot R] [--ticks N] [--json] [--compare]``.

Walks the planner in closed loop on its own model (a LIP plant whose ZMP is the planned
one of each footstep, as in the tests) and times, per MPC tick, the footstep QPs of both
axes together (``FootstepMpc.solve``, matrix updates included) and the full
``MotionPlanner.step`` (kinematics, MPC, footholds, splines, sampling), in wall time and
in thread CPU time (which a loaded machine inflates less). Prints p50, p99 and max in
microseconds, per planner kind and MPC dynamics mode.

``--compare`` is before/after in one run: the frozen pre-optimisation planner
(``services/planner/tests/planner_reference``, source checkout only) and the current one
step alternately on the same states (A B, B A, ...).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sbip.bench.context import BenchContext, add_output_args, emit, quantiles_us
from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model
from sbip_planner.lip import GRAVITY, lip_matrices
from sbip_planner.planner import MotionPlanner

CASES = [
    ("rigid", "hard", "linearised"),
    ("soft", "hard", "linearised"),
    ("soft", "soft", "linearised"),
    ("soft", "hard", "time_varying"),
]


def reference_planner_class() -> type:
    """The frozen reference planner of the source checkout's tests."""
    tests = Path(__file__).resolve().parents[1] / "tests"
    if not (tests / "planner_reference").is_dir():
        raise SystemExit("--compare needs the source checkout (services/planner/tests)")
    sys.path.insert(0, str(tests))
    from planner_reference.planner import MotionPlanner as ReferencePlanner

    return ReferencePlanner


def run_case(
    cfg: dict, robot, kind: str, ticks: int, planner_classes: dict[str, type] | None = None
) -> dict[str, Any]:
    """Time ``ticks`` planner steps walking at the configured command.

    With several ``planner_classes`` (label -> class), each steps on the same states, in
    alternating order; the plant follows the first one's plans. Returns per label.
    """
    classes = planner_classes or {"": MotionPlanner}
    planners = {label: cls(cfg, kind, robot) for label, cls in classes.items()}
    lead = next(iter(planners))
    times = {label: {"mpc": [], "wall": [], "cpu": []} for label in planners}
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
    interval = None
    last = None
    labels = list(planners)
    for i in range(ticks):
        t = i * mpc_dt
        q[:2] = s[:, 0]
        v = np.zeros(18)
        v[:2] = s[:, 1]
        imu = np.array([*(w * w * (s[:, 0] - u)), GRAVITY])
        k = planners[lead].gait.grid_index(t)
        if k != interval and last is not None:
            u = last["zmp"][1].copy()
        interval = k
        for label in labels if i % 2 == 0 else labels[::-1]:
            planner = planners[label]
            c0, t0 = time.thread_time(), time.perf_counter()
            out = planner.step(t, q, v, imu, terrain, cmd)
            times[label]["wall"].append(time.perf_counter() - t0)
            times[label]["cpu"].append(time.thread_time() - c0)
            times[label]["mpc"].append(planner.info.mpc.solve_time)
            if label == lead:
                last = out
        a, b = lip_matrices(w, mpc_dt)
        s = s @ a.T + np.outer(u, b)
    return {
        label: {
            "mpc_both_axes": quantiles_us(times[label]["mpc"][10:]),
            "planner_step": quantiles_us(times[label]["wall"][10:]),
            "planner_step_cpu": quantiles_us(times[label]["cpu"][10:]),
            "ticks": ticks,
            "mpc_failures": planners[label].info.mpc_failures,
        }
        for label in planners
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(prog="sbip bench mpc", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="anymal_c", help="robot config name")
    parser.add_argument("--ticks", type=int, default=500, help="MPC ticks per case")
    add_output_args(parser)
    parser.add_argument(
        "--compare",
        action="store_true",
        help="before/after in one run: the frozen reference and the current planner, A B A B",
    )
    args = parser.parse_args(argv)
    ctx = BenchContext("mpc", argv)
    classes = {"": MotionPlanner}
    if args.compare:
        classes = {" before": reference_planner_class(), " after": MotionPlanner}
    results = {}
    robot = None
    for kind, dynamics, vertical in CASES:
        cfg = resolve(
            args.robot,
            overrides={"planner": {"mpc_dynamics": dynamics, "vertical_model": vertical}},
        )
        if robot is None:
            robot = build_robot_model(cfg["robot"])
        for label, r in run_case(cfg, robot, kind, args.ticks, classes).items():
            results[f"{kind}/{dynamics}/{vertical}{label}"] = r
    if emit(ctx, {"robot": args.robot, "ticks": args.ticks, "cases": results}, args):
        return 0
    print(f"planner benchmark, {args.robot}, {args.ticks} MPC ticks per case [us]")
    print(
        f"{'planner/dynamics/vertical':41s} {'MPC p50':>8s} {'p99':>7s} {'max':>7s}"
        f" {'step p50':>9s} {'p99':>7s} {'max':>7s} {'cpu p50':>8s} {'p99':>7s} {'max':>7s}"
    )
    for name, r in results.items():
        m, s, c = r["mpc_both_axes"], r["planner_step"], r["planner_step_cpu"]
        print(
            f"{name:41s} {m['p50_us']:8.0f} {m['p99_us']:7.0f} {m['max_us']:7.0f}"
            f" {s['p50_us']:9.0f} {s['p99_us']:7.0f} {s['max_us']:7.0f}"
            f" {c['p50_us']:8.0f} {c['p99_us']:7.0f} {c['max_us']:7.0f}"
        )
    return 0
