"""Estimator benchmark: ``sbip bench estimator [--robot R] [--ticks N] [--json] [--compare]``.

Times the estimator's per-tick function (:class:`sbip_estimator.node.EstimatorTick`: the
plan's contact schedule at the tick, the core step, the finite check) on a scripted trot:
the base sinks into the terrain and bobs, the legs move, the diagonal pairs alternate
every footstep, so the plane tilts and the online kp, kd estimate is excited. Prints
p50, p99 and max in microseconds, wall and thread CPU time.

``--compare`` is before/after in one run: the frozen pre-optimisation core
(``services/estimator/tests/estimator_reference``, source checkout only) and the current
one tick alternately on the same inputs (A B, B A, ...).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sbip.bench.context import BenchContext, add_output_args, emit, time_ticks
from sbip.config.layers import resolve
from sbip_estimator.core import GRAVITY
from sbip_estimator.node import EstimatorTick


def _reference_tick(cfg: dict[str, Any]) -> EstimatorTick:
    """An :class:`EstimatorTick` whose core is the frozen reference."""
    tests = Path(__file__).resolve().parents[1] / "tests"
    if not (tests / "estimator_reference").is_dir():
        raise SystemExit("--compare needs the source checkout (services/estimator/tests)")
    sys.path.insert(0, str(tests))
    from estimator_reference.core import EstimatorParams, TerrainEstimator

    tick = EstimatorTick(None, cfg)
    tick.core = TerrainEstimator(
        EstimatorParams.from_config(cfg, tick.robot_model.mass), tick.robot_model
    )
    return tick


def scripted_inputs(cfg: dict[str, Any], q0: np.ndarray, nv: int, ticks: int):
    """(t_ns, state, inputs) of each control tick of the scripted trot."""
    dt = 1.0 / cfg["rates"]["control_hz"]
    mpc_dt = 1.0 / cfg["rates"]["mpc_hz"]
    ts = float(cfg["gait"]["swing_duration"])
    names = list(cfg["robot"]["feet"])
    first = {names.index(n) for n in cfg["robot"]["diagonal_pairs"][0]}
    pairs = [np.array([f not in first for f in range(4)]), np.array([f in first for f in range(4)])]
    rng = np.random.default_rng(0)
    for k in range(ticks):
        t = k * dt
        q = q0.copy()
        q[2] -= 0.03 * min(t, 1.0) + 0.01 * math.sin(9.0 * t)
        yaw = 0.2 * t
        q[3:7] = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        q[7:] += 0.05 * np.sin(7.0 * t + np.arange(q.size - 7))
        v = 0.1 * rng.normal(size=nv)
        imu = np.array([0.3 * rng.normal(), 0.3 * rng.normal(), GRAVITY + 3 * math.sin(9 * t)])
        t_plan = math.floor(t / mpc_dt) * mpc_dt
        plan_t = t_plan + dt * np.arange(11)
        contact = np.array(
            [pairs[int(x / ts + 1e-9) % 2] if x >= 0.3 else [True] * 4 for x in plan_t]
        )
        state = {"robot": cfg["robot"]["name"], "q": q, "v": v, "imu_linear_acceleration": imu}
        yield round(t * 1e9), state, {"planner/plan": {"t": plan_t, "contact": contact}}


WARMUP_TICKS = 100  # ticks before the timed ones (caches, allocations, the RLS start)


def run_case(cfg: dict[str, Any], ticks: int, compare: bool) -> dict[str, Any]:
    """Time ``ticks`` estimator ticks; per label ("" or " before" / " after")."""
    ticks_by_label = {"": EstimatorTick(None, cfg)}
    if compare:
        ticks_by_label = {" before": _reference_tick(cfg), " after": EstimatorTick(None, cfg)}
    rm = ticks_by_label[list(ticks_by_label)[-1]].robot_model
    timed = time_ticks(
        ticks_by_label, scripted_inputs(cfg, rm.q_standing, rm.model.nv, ticks), WARMUP_TICKS
    )
    return {
        label: {
            **timed[label],
            "ticks": ticks,
            "rls_updates": tick.core.rls.n_updates,
            "failures": tick.failures,
        }
        for label, tick in ticks_by_label.items()
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(
        prog="sbip bench estimator", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--robot", action="append", help="robot config name (repeatable)")
    parser.add_argument("--ticks", type=int, default=4000, help="control ticks per robot")
    add_output_args(parser)
    parser.add_argument(
        "--compare",
        action="store_true",
        help="before/after in one run: the frozen reference and the current core, A B A B",
    )
    args = parser.parse_args(argv)
    if args.ticks <= WARMUP_TICKS:
        parser.error(f"--ticks must be more than {WARMUP_TICKS} (the warm-up, not timed)")
    ctx = BenchContext("estimator", argv)
    results = {}
    for robot in args.robot or ["anymal_c", "solo12"]:
        for label, r in run_case(resolve(robot), args.ticks, args.compare).items():
            results[f"{robot}{label}"] = r
    if emit(ctx, {"ticks": args.ticks, "cases": results}, args):
        return 0
    print(f"estimator benchmark, {args.ticks} control ticks per robot [us]")
    print(
        f"{'robot':18s} {'tick p50':>9s} {'p99':>7s} {'max':>7s}"
        f" {'cpu p50':>8s} {'p99':>7s} {'max':>7s} {'RLS updates':>12s}"
    )
    for name, r in results.items():
        w, c = r["tick"], r["tick_cpu"]
        print(
            f"{name:18s} {w['p50_us']:9.0f} {w['p99_us']:7.0f} {w['max_us']:7.0f}"
            f" {c['p50_us']:8.0f} {c['p99_us']:7.0f} {c['max_us']:7.0f} {r['rls_updates']:12d}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
