"""``sbip experiment state_estimator``: the proprioceptive state estimator, validated.

ANYmal C SC+SP on soft (2000, 100) and rigid ground, SOLO12 SC+SP on soft (400, 15) and
rigid, sensor noise on, 3 seeds each, 10 s walks whose planner, WBC and terrain estimator
are fed by the estimate (``--state-source estimate``, soft contact model). Each recording
is scored against ``sim/truth`` (``sbip.analysis.state_kpi``), then re-filtered offline with the
rigid contact model on the same recorded sensor data (the service's regress target, the
same per-tick code), so that the two contact models are compared on identical inputs.

Targets (issue 16): velocity RMSE <= 0.05 m/s (ANYmal C), <= 0.03 m/s (SOLO12); height
error <= 2 cm and yaw drift <= 2 deg after 10 s; on soft ground the soft model's velocity
RMSE at least 30 % below the rigid model's.

Writes ``results/state_estimator/summary.json`` (``tools/make_results.py`` makes the
table in docs/RESULTS.md from it).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from sbip.analysis.state_kpi import score_state
from sbip.recording.mcap_io import read_messages, recorded_config
from sbip.runtime.node import due_stamp, seconds_to_ns

CONDITIONS = (
    ("anymal_c", "soft_anymal", 0.05),
    ("anymal_c", "rigid", 0.05),
    ("solo12", "soft_solo", 0.03),
    ("solo12", "rigid", 0.03),
)
HEIGHT_MAX = 0.02  # [m]
YAW_MAX_DEG = 2.0
SOFT_GAIN_MIN = 0.30


def refilter_rmse(path: Path, overrides: dict[str, Any]) -> float:
    """Velocity RMSE [m/s] of the state service's tick re-run on a recording with
    ``[state]`` overrides (inputs matched by the lockstep due-input rule)."""
    from sbip.regress.offline import load_target

    cfg = copy.deepcopy(recorded_config(path))
    cfg["state"].update(overrides)
    target = load_target("state", cfg)
    period = seconds_to_ns(target.period)
    keys = {"robot/state", "sim/truth", *target.inputs}
    states, by_key = [], {k: {} for k in keys}
    for rec in read_messages(path, keys):
        msg = rec.decode()
        if rec.key == "robot/state":
            states.append(msg)
        else:
            by_key[rec.key][msg["header"]["stamp"]] = msg
    errors = []
    for state in states:
        t = state["header"]["stamp"]
        if t % period:
            continue
        inputs = {}
        for key, (p, lat) in target.inputs.items():
            stamp = due_stamp(t, seconds_to_ns(p), seconds_to_ns(lat))
            inputs[key] = None if stamp is None else by_key[key].get(stamp)
        out = target.tick(t, state, inputs)["state/estimate"]
        truth = by_key["sim/truth"].get(t)
        if truth is not None:
            errors.append(out["base_velocity"] - truth["base_velocity"])
    e = np.array(errors)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def run_condition(
    robot: str, terrain: str, seed: int, duration: float, out_dir: Path, timeout: float
) -> dict[str, Any]:
    """One closed-loop run on the estimate, scored, and its rigid-model re-filter."""
    from sbip.experiments.definitions import RunSpec
    from sbip.experiments.runs import run_one

    spec = RunSpec("state_estimator", robot, terrain, "SC+SP", seed, 0.15, duration)
    row = run_one(spec, out_dir, timeout, extra_args=("--noise", "--state-source", "estimate"))
    mcap = Path(row["mcap"])
    try:
        row["state"] = score_state(mcap)
        row["rigid_model_velocity_rmse"] = refilter_rmse(mcap, {"contact_model": "rigid"})
    except (ValueError, FileNotFoundError) as exc:
        row["error"] = (row.get("error", "") + f" state scoring: {exc}").strip()
    return row


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for robot, terrain, vmax in CONDITIONS:
        mine = [r for r in rows if r["robot"] == robot and r["terrain"] == terrain and "state" in r]
        if not mine:
            continue
        v = [r["state"]["velocity_rmse"] for r in mine]
        vr = [r["rigid_model_velocity_rmse"] for r in mine]
        h = [r["state"]["height_error"] for r in mine]
        y = [r["state"]["yaw_drift_deg"] for r in mine]
        nees = [r["state"]["nees_mean"] for r in mine]
        gain = 1.0 - float(np.mean(v)) / float(np.mean(vr))
        soft = terrain != "rigid"
        out.append(
            {
                "robot": robot,
                "terrain": terrain,
                "runs": len(mine),
                "fell": sum(bool(r["state"]["fell"]) for r in mine),
                "velocity_rmse_mean": float(np.mean(v)),
                "velocity_rmse_max": float(np.max(v)),
                "velocity_rmse_target": vmax,
                "rigid_model_velocity_rmse_mean": float(np.mean(vr)),
                "soft_model_gain": gain,
                "height_error_max": float(np.max(h)),
                "yaw_drift_deg_max": float(np.max(y)),
                "nees_mean": float(np.mean(nees)),
                "met": bool(
                    max(v) <= vmax
                    and max(h) <= HEIGHT_MAX
                    and max(y) <= YAW_MAX_DEG
                    and (not soft or gain >= SOFT_GAIN_MIN)
                ),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="sbip experiment state_estimator", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--runs", type=int, default=3, help="seeds per condition")
    p.add_argument("--duration", type=float, default=10.0, help="[s] walk length")
    p.add_argument("--jobs", type=int, default=1, help="runs in parallel")
    p.add_argument("--timeout", type=float, default=1800.0, help="per run [s wall]")
    p.add_argument("--out", default="results/state_estimator")
    p.add_argument(
        "--only", default=None, help="comma-separated robot:terrain subset, e.g. solo12:rigid"
    )
    args = p.parse_args(argv)
    if args.runs < 1 or args.jobs < 1 or args.duration <= 0:
        print(
            "sbip experiment state_estimator: --runs, --jobs >= 1, --duration > 0", file=sys.stderr
        )
        return 2
    conditions = [(r, t) for r, t, _ in CONDITIONS]
    if args.only:
        wanted = [tuple(c.split(":")) for c in args.only.split(",")]
        bad = [w for w in wanted if w not in conditions]
        if bad:
            print(
                f"sbip experiment state_estimator: unknown --only {bad}; known {conditions}",
                file=sys.stderr,
            )
            return 2
        conditions = wanted
    out_dir = Path(args.out)
    t0 = time.monotonic()
    jobs = [(r, t, s) for r, t in conditions for s in range(args.runs)]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(
            pool.map(lambda j: run_condition(*j, args.duration, out_dir, args.timeout), jobs)
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {
        "experiment": "state_estimator",
        "duration": args.duration,
        "targets": {
            "velocity_rmse": {r: v for r, _, v in CONDITIONS},
            "height_error": HEIGHT_MAX,
            "yaw_drift_deg": YAW_MAX_DEG,
            "soft_model_gain": SOFT_GAIN_MIN,
        },
        "conditions": summarise(rows),
        "runs": rows,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    for c in summary["conditions"]:
        print(
            f"{c['robot']:9s} {c['terrain']:12s} v_rmse {c['velocity_rmse_mean']:.4f} "
            f"(rigid model {c['rigid_model_velocity_rmse_mean']:.4f}, gain {c['soft_model_gain']:+.0%}) "
            f"h {c['height_error_max'] * 100:.2f} cm yaw {c['yaw_drift_deg_max']:.2f} deg "
            f"NEES {c['nees_mean']:.1f} fell {c['fell']}/{c['runs']} {'met' if c['met'] else 'NOT met'}"
        )
    print(
        f"sbip experiment state_estimator: {len(rows)} runs in {time.monotonic() - t0:.0f} s; {out_dir}/summary.json"
    )
    return 0 if all(r["exit"] == 0 for r in rows) else 1
