"""State estimator benchmark: ``sbip bench state [--robot R] [--ticks N] [--json] [--compare]``.

Times the service's per-tick function (:class:`sbip_state.node.StateTick`: schedule
lookup, Pinocchio kinematics and inverse dynamics, the EKF prediction and the stacked
update) on a scripted trot: the joints oscillate, the IMU reads a bobbing base, and the
diagonal pairs alternate every footstep (two stance feet; the first footstep all four, the
largest update). Prints p50, p99 and max in microseconds, wall and thread CPU time.

``--compare`` is before/after in one run: the frozen numpy tick
(``services/state/tests/state_reference``, source checkout only) and the current one tick
alternately on the same inputs. The host reference is a bare ``mj_step`` of the robot's
MuJoCo model (the emulator's, when ``sbip_sim`` is installed) timed in the same run, so
that a figure can be carried to another machine: issue 12's host does it in 12 us for
ANYmal C, and the target tick p99 <= 300 us is 25 of them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sbip.bench.context import BenchContext, add_output_args, emit, time_ticks
from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model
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


WARMUP_TICKS = 10  # first ticks: imports and caches


def _reference_tick(cfg: dict[str, Any]):
    """The frozen numpy tick (the state service before its compiled kernels)."""
    tests = Path(__file__).resolve().parents[1] / "tests"
    if not (tests / "state_reference").is_dir():
        raise SystemExit("--compare needs the source checkout (services/state/tests)")
    sys.path.insert(0, str(tests))
    from state_reference.node import StateTick as ReferenceTick

    return ReferenceTick(None, cfg)


def bare_mj_step_us(cfg: dict[str, Any], steps: int = 2000) -> float | None:
    """Thread CPU [us] of one bare ``mj_step`` of the emulator's model standing (median of
    5 rounds); None without the sim service."""
    try:
        import mujoco
        from sbip_sim.emulator import Emulator
    except ImportError:
        return None
    em = Emulator(cfg)
    model, data = em.model, mujoco.MjData(em.model)
    data.qpos[:] = em.data.qpos
    mujoco.mj_forward(model, data)
    rounds = []
    for _ in range(5):
        t0 = time.thread_time()
        for _ in range(steps // 5):
            mujoco.mj_step(model, data)
        rounds.append((time.thread_time() - t0) / (steps // 5) * 1e6)
    return float(np.median(rounds))


def run_case(cfg: dict[str, Any], ticks: int, compare: bool = False) -> dict[str, Any]:
    """Time ``ticks`` state ticks; per label ("" or " before" / " after")."""
    ticks_by_label = {"": StateTick(None, cfg)}
    if compare:
        ticks_by_label = {" before": _reference_tick(cfg), " after": StateTick(None, cfg)}
    stance: dict[str, list[int]] = {label: [] for label in ticks_by_label}
    timed = time_ticks(
        ticks_by_label,
        list(scripted(cfg, ticks)),
        min(WARMUP_TICKS, ticks // 10),
        lambda label, out: stance[label].append(int(out["state/estimate"]["contact"].sum())),
    )
    return {
        label: {**r, "mean_stance_feet": float(np.mean(stance[label]))}
        for label, r in timed.items()
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(prog="sbip bench state", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", action="append", help="robot config name (repeatable)")
    parser.add_argument("--ticks", type=int, default=4000, help="control ticks per robot")
    parser.add_argument(
        "--compare",
        action="store_true",
        help="before/after in one run: the frozen numpy tick and the current one, A B B A",
    )
    add_output_args(parser)
    args = parser.parse_args(argv)
    if args.ticks < 20:
        parser.error("--ticks must be >= 20")
    ctx = BenchContext("state", argv)
    results: dict[str, Any] = {}
    references: dict[str, float | None] = {}
    for robot in args.robot or ["anymal_c", "solo12"]:
        cfg = resolve(robot)
        references[robot] = bare_mj_step_us(cfg)
        for label, r in run_case(cfg, args.ticks, args.compare).items():
            results[robot + label] = r
    if emit(ctx, {"ticks": args.ticks, "cases": results, "mj_step_us": references}, args):
        return 0
    print(
        f"state estimator benchmark, {args.ticks} control ticks per robot [us] (target p99 <= 300"
        " on issue 12's host, = 25 bare mj_step of ANYmal C there)"
    )
    print(
        f"{'robot':17s} {'tick p50':>9s} {'p99':>7s} {'max':>7s} {'cpu p50':>8s} {'p99':>7s}"
        f" {'stance':>7s} {'mj_step':>8s} {'cpu p99/mj_step':>16s}"
    )
    for name, r in results.items():
        w, c = r["tick"], r["tick_cpu"]
        ref = references[name.split()[0]]
        ratio = f"{c['p99_us'] / ref:16.1f}" if ref else f"{'-':>16s}"
        print(
            f"{name:17s} {w['p50_us']:9.0f} {w['p99_us']:7.0f} {w['max_us']:7.0f}"
            f" {c['p50_us']:8.0f} {c['p99_us']:7.0f} {r['mean_stance_feet']:7.2f}"
            f" {ref or float('nan'):8.1f} {ratio}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
