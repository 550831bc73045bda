"""State estimator benchmark: ``sbip bench state [--robot R] [--ticks N] [--json]``.

Times the service's per-tick function (:class:`sbip_state.node.StateTick`: schedule
lookup, Pinocchio kinematics and inverse dynamics, the EKF prediction and the stacked
update) on a scripted trot: the joints oscillate, the IMU reads a bobbing base, and the
diagonal pairs alternate every footstep (two stance feet; the first footstep all four, the
largest update). Prints p50, p99 and max in microseconds, wall and thread CPU time.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from sbip.bench_context import BenchContext, add_output_args, emit, time_ticks
from sbip.config import resolve
from sbip.robot_model import build_robot_model
from sbip_state.node import StateTick


def scripted(cfg: dict[str, Any], ticks: int):
    """(t_ns, state, inputs) of each control tick of the scripted trot."""
    robot = build_robot_model(cfg["robot"])
    dt = 1.0 / cfg["rates"]["control_hz"]
    ts = float(cfg["gait"]["swing_duration"])
    names = list(cfg["robot"]["feet"])
    pairs = [[names.index(f) for f in pair] for pair in cfg["robot"]["diagonal_pairs"]]
    horizon = np.arange(0.0, 1.0, dt)
    n = len(names)
    q0 = robot.q_standing.copy()
    nj = robot.model.nv - 6
    weight = robot.mass * 9.81
    for k in range(ticks):
        t = k * dt
        contact = np.zeros((len(horizon), n), dtype=bool)
        for j, tj in enumerate(t + horizon):
            step = int(tj / ts)
            if step == 0:
                contact[j] = True
            else:
                contact[j, pairs[step % 2]] = True
        q = q0.copy()
        q[7:] += 0.05 * np.sin(2 * np.pi * 2.5 * t + np.arange(nj))
        v = np.zeros(robot.model.nv)
        v[6:] = 0.05 * 2 * np.pi * 2.5 * np.cos(2 * np.pi * 2.5 * t + np.arange(nj))
        state = {
            "header": {"stamp": int(round(t * 1e9))},
            "robot": cfg["robot"]["name"],
            "q": q,
            "v": v,
            "imu_angular_velocity": np.array([0.01, -0.02, 0.0]) * np.sin(t),
            "imu_linear_acceleration": np.array([0.0, 0.0, 9.81 + 0.5 * np.sin(31.4 * t)]),
            "imu_orientation": np.array([0.0, 0.0, 0.0, 1.0]),
            # Torques that hold the weight on the knees: forces above the contact threshold.
            "tau_measured": np.full(nj, -0.02 * weight),
        }
        plan = {"t": t + horizon, "contact": contact}
        yield int(round(t * 1e9)), state, {"planner/plan": plan, "estimator/terrain": None}


def run_case(cfg: dict[str, Any], ticks: int) -> dict[str, Any]:
    inputs = list(scripted(cfg, ticks))
    stance: list[int] = []
    skip = min(10, ticks // 10)  # first ticks: imports and caches
    timed = time_ticks(
        {"": StateTick(None, cfg)},
        inputs,
        skip,
        lambda _, out: stance.append(int(out["state/estimate"]["contact"].sum())),
    )
    return {**timed[""], "mean_stance_feet": float(np.mean(stance))}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(prog="sbip bench state", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", action="append", help="robot config name (repeatable)")
    parser.add_argument("--ticks", type=int, default=4000, help="control ticks per robot")
    add_output_args(parser)
    args = parser.parse_args(argv)
    if args.ticks < 20:
        parser.error("--ticks must be >= 20")
    ctx = BenchContext("state", argv)
    results = {
        robot: run_case(resolve(robot), args.ticks)
        for robot in args.robot or ["anymal_c", "solo12"]
    }
    if emit(ctx, {"ticks": args.ticks, "cases": results}, args):
        return 0
    print(
        f"state estimator benchmark, {args.ticks} control ticks per robot [us] (target p99 <= 300)"
    )
    print(
        f"{'robot':10s} {'tick p50':>9s} {'p99':>7s} {'max':>7s} {'cpu p50':>8s} {'p99':>7s} {'stance':>7s}"
    )
    for name, r in results.items():
        w, c = r["tick"], r["tick_cpu"]
        print(
            f"{name:10s} {w['p50_us']:9.0f} {w['p99_us']:7.0f} {w['max_us']:7.0f}"
            f" {c['p50_us']:8.0f} {c['p99_us']:7.0f} {r['mean_stance_feet']:7.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
