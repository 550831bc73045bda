"""Emulator speed: physics step of the emulator against a bare mj_step, standing under a hold.

Run: ``sbip bench sim`` or ``.venv/bin/python services/sim/bench_sim.py`` (``--json``,
``--out FILE``, ``--seconds``, ``--kernel``). Per case it prints the emulator's physics step (compiled and,
unless ``--kernel compiled``, the numpy reference), a bare ``mj_step`` of the same model,
measured in the same run, and their ratios. Timing is CPU time of this thread
(``time.thread_time``), in ``--rounds`` interleaved rounds (emulator, bare, emulator, ...)
whose median is reported, so other processes on the machine disturb it little. Prints
figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import mujoco

from sbip.bench.context import BenchContext, add_output_args, emit
from sbip.config.layers import resolve
from sbip_sim.emulator import Emulator

CASES = (
    ("anymal_c", "rigid"),
    ("anymal_c", "soft_anymal"),
    ("solo12", "rigid"),
    ("solo12", "soft_solo"),
)


def _emulator(robot: str, terrain: str, kernel: str, physics_hz: float | None) -> Emulator:
    overrides: dict[str, Any] = {"sim": {"physics_kernel": kernel}}
    if physics_hz:
        overrides["rates"] = {"physics_hz": physics_hz}
    return Emulator(resolve(robot, terrain, overrides=overrides))


def _time_emulator(emulator: Emulator, ticks: int) -> tuple[float, int]:
    """CPU seconds and physics steps of ``ticks`` control periods under the hold."""
    hold = emulator.hold_command()
    before = emulator.step_count
    t0 = time.thread_time()
    for _ in range(ticks):
        emulator.step_control(hold)
    return time.thread_time() - t0, emulator.step_count - before


def _time_bare(model: mujoco.MjModel, data: mujoco.MjData, steps: int) -> float:
    t0 = time.thread_time()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return time.thread_time() - t0


def bench_case(
    robot: str,
    terrain: str,
    seconds: float,
    physics_hz: float | None,
    kernels: tuple[str, ...] = ("compiled", "reference"),
    rounds: int = 5,
) -> dict:
    """Time ``seconds`` of sim time per round of one robot standing on one terrain."""
    ems = {kernel: _emulator(robot, terrain, kernel, physics_hz) for kernel in kernels}
    first = ems[kernels[0]]
    ticks = max(1, round(seconds * first.control_hz / rounds))
    # MuJoCo alone (no terrain, no drives) on the same model, from the standing state.
    model, data = first.model, mujoco.MjData(first.model)
    data.qpos[:] = first.data.qpos
    mujoco.mj_forward(model, data)
    per_step: dict[str, list[float]] = {kernel: [] for kernel in (*kernels, "bare")}
    steps = 0
    for _ in range(rounds):
        for kernel, em in ems.items():
            cpu, steps = _time_emulator(em, ticks)
            per_step[kernel].append(1e6 * cpu / steps)
        per_step["bare"].append(1e6 * _time_bare(model, data, steps) / steps)
    med = {kernel: statistics.median(values) for kernel, values in per_step.items()}
    row: dict[str, Any] = {
        "robot": robot,
        "terrain": terrain,
        "physics_hz": first.physics_hz,
        "sim_seconds_per_round": ticks / first.control_hz,
        "rounds": rounds,
        "kernel": first.kernel,
        "kernel_load_s": first.kernel_load_s,
        "us_per_step": med[kernels[0]],
        "bare_mujoco_us_per_step": med["bare"],
        "ratio": med[kernels[0]] / med["bare"],
        "steps_per_s": 1e6 / med[kernels[0]],
        "realtime_factor": 1e6 / med[kernels[0]] / first.physics_hz,
    }
    if "reference" in ems and kernels[0] != "reference":
        row["reference_us_per_step"] = med["reference"]
        row["reference_ratio"] = med["reference"] / med["bare"]
        row["speedup"] = med["reference"] / med[kernels[0]]
    return row


def main(argv: list[str] | None = None) -> int:
    """Print the emulator benchmark; return 0."""
    parser = argparse.ArgumentParser(prog="sbip bench sim", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="sim time per case [s]")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (median)")
    parser.add_argument("--physics-hz", type=float, default=None, help="override physics rate")
    parser.add_argument(
        "--kernel",
        choices=("both", "compiled", "reference"),
        default="both",
        help="physics step to time; both: compiled, with the numpy reference alongside",
    )
    add_output_args(parser)
    args = parser.parse_args(argv)
    ctx = BenchContext("sim", argv)
    kernels = {"both": ("compiled", "reference")}.get(args.kernel, (args.kernel,))
    quiet = args.json
    if not quiet:
        print(f"load average {os.getloadavg()[0]:.2f}; CPU time, median of {args.rounds} rounds")
    rows = []
    for robot, terrain in CASES:
        row = bench_case(robot, terrain, args.seconds, args.physics_hz, kernels, args.rounds)
        rows.append(row)
        if quiet:
            continue
        ref = ""
        if "reference_us_per_step" in row:
            ref = (
                f"; numpy reference {row['reference_us_per_step']:5.0f} us "
                f"({row['reference_ratio']:4.1f}x, compiled {row['speedup']:4.1f}x faster)"
            )
        print(
            f"{robot:9s} {terrain:12s} {row['physics_hz']:6.0f} Hz {row['kernel']}: "
            f"{row['us_per_step']:6.1f} us/step, bare mj_step "
            f"{row['bare_mujoco_us_per_step']:5.1f} us, ratio {row['ratio']:4.2f}"
            f" ({row['realtime_factor']:4.1f}x realtime){ref}",
            flush=True,
        )
    emit(ctx, {"seconds": args.seconds, "rounds": args.rounds, "cases": rows}, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
