"""Before/after in one run: the frozen reference planner (``tests/planner_reference``, the
code before the lean hot path) and the current one, stepped alternately on the same
states (A B A B), each tick timed in thread CPU time (robust to a loaded machine) and in
wall time.

Run: .venv/bin/python services/planner/benchmarks/ab_reference.py [--robot R] [--ticks N]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from sbip_planner.lip import GRAVITY, lip_matrices
from sbip_planner.planner import MotionPlanner

from sbip.config import resolve
from sbip.robot_model import build_robot_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from planner_reference.planner import MotionPlanner as ReferencePlanner  # noqa: E402

CASES = [
    ("rigid", "hard", "linearised"),
    ("soft", "hard", "linearised"),
    ("soft", "soft", "linearised"),
    ("soft", "hard", "time_varying"),
]


def _q(values: list[float]) -> str:
    a = np.asarray(values[10:]) * 1e6
    return f"{np.percentile(a, 50):7.0f} {np.percentile(a, 99):7.0f} {a.max():7.0f}"


def run_case(cfg: dict, robot, kind: str, ticks: int) -> dict[str, list[float]]:
    """The benchmark's closed loop (``sbip bench mpc``), both planners on each state."""
    planners = {
        "before": ReferencePlanner(cfg, kind, robot),
        "after": MotionPlanner(cfg, kind, robot),
    }
    times: dict[str, list[float]] = {f"{n} {c}": [] for n in planners for c in ("cpu", "wall")}
    mpc_dt = 1.0 / cfg["rates"]["mpc_hz"]
    w = math.sqrt(GRAVITY / cfg["robot"]["base_height"])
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
    interval, last = None, None
    for i in range(ticks):
        t = i * mpc_dt
        q[:2] = s[:, 0]
        v = np.zeros(18)
        v[:2] = s[:, 1]
        imu = np.array([*(w * w * (s[:, 0] - u)), GRAVITY])
        k = planners["after"].gait.grid_index(t)
        if k != interval and last is not None:
            u = last["zmp"][1].copy()
        interval = k
        order = ("before", "after") if i % 2 == 0 else ("after", "before")
        for name in order:
            c0, w0 = time.thread_time(), time.perf_counter()
            out = planners[name].step(t, q, v, imu, terrain, cmd)
            times[f"{name} wall"].append(time.perf_counter() - w0)
            times[f"{name} cpu"].append(time.thread_time() - c0)
            if name == "after":
                last = out
        a, b = lip_matrices(w, mpc_dt)
        s = s @ a.T + np.outer(u, b)
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="anymal_c")
    parser.add_argument("--ticks", type=int, default=500)
    args = parser.parse_args()
    robot = None
    print(f"planner step, {args.robot}, {args.ticks} ticks per case, p50 p99 max [us]")
    print(f"{'case':32s} {'':12s} {'p50':>7s} {'p99':>7s} {'max':>7s}")
    for kind, dynamics, vertical in CASES:
        cfg = resolve(
            args.robot,
            overrides={"planner": {"mpc_dynamics": dynamics, "vertical_model": vertical}},
        )
        robot = robot or build_robot_model(cfg["robot"])
        times = run_case(cfg, robot, kind, args.ticks)
        for key, values in times.items():
            print(f"{kind + '/' + dynamics + '/' + vertical:32s} {key:12s} {_q(values)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
