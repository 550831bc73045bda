"""Emulator speed: physics steps per second, standing under a joint PD hold.

Run: ``sbip bench sim`` or ``.venv/bin/python services/sim/bench_sim.py`` (``--json``,
``--seconds``). Prints figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import mujoco

from sbip.config import resolve
from sbip_sim.emulator import Emulator

CASES = (
    ("anymal_c", "rigid"),
    ("anymal_c", "soft_anymal"),
    ("solo12", "rigid"),
    ("solo12", "soft_solo"),
)


def bench_case(robot: str, terrain: str, seconds: float, physics_hz: float | None) -> dict:
    """Time ``seconds`` of sim time of one robot standing on one terrain."""
    overrides: dict[str, Any] = {}
    if physics_hz:
        overrides["rates"] = {"physics_hz": physics_hz}
    emulator = Emulator(resolve(robot, terrain, overrides=overrides))
    hold = emulator.hold_command()
    ticks = round(seconds * emulator.control_hz)
    t0 = time.perf_counter()
    for _ in range(ticks):
        emulator.step_control(hold)
    wall = time.perf_counter() - t0
    steps = emulator.step_count
    # MuJoCo alone (no terrain, no drives) on the same model, for reference.
    model, data = emulator.model, mujoco.MjData(emulator.model)
    t1 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    bare = time.perf_counter() - t1
    return {
        "robot": robot,
        "terrain": terrain,
        "physics_hz": emulator.physics_hz,
        "sim_seconds": seconds,
        "steps_per_s": steps / wall,
        "us_per_step": 1e6 * wall / steps,
        "realtime_factor": seconds / wall,
        "control_ticks_per_s": ticks / wall,
        "bare_mujoco_us_per_step": 1e6 * bare / steps,
    }


def main(argv: list[str] | None = None) -> int:
    """Print the emulator benchmark; return 0."""
    parser = argparse.ArgumentParser(prog="sbip bench sim", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="sim time per case [s]")
    parser.add_argument("--physics-hz", type=float, default=None, help="override physics rate")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    for robot, terrain in CASES:
        row = bench_case(robot, terrain, args.seconds, args.physics_hz)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(
                f"{robot:9s} {terrain:12s} {row['physics_hz']:6.0f} Hz: "
                f"{row['steps_per_s']:7.0f} steps/s ({row['us_per_step']:5.0f} us/step, "
                f"{row['realtime_factor']:4.1f}x realtime, "
                f"{row['control_ticks_per_s']:5.0f} control ticks/s); "
                f"bare mj_step {row['bare_mujoco_us_per_step']:4.1f} us",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
