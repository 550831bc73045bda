"""The planner README's generated tables: the MPC benchmark (``results/bench/mpc.json``)
and the comparison of its vertical models (``results/planner/compare_vertical.json``)."""

from __future__ import annotations

import json

from sbip.docs.blocks import markers, wrap
from sbip.docs.results_files import ROBOTS, ROOT, machine

PLANNER_README = ROOT / "services" / "planner" / "README.md"


def mpc_bench_block() -> str:
    begin, end = markers("mpc-bench")
    path = ROOT / "results" / "bench" / "mpc.json"
    if not path.is_file():
        return f"{begin}\nNo `results/bench/mpc.json` yet (`sbip bench mpc --out ...`).\n{end}"
    r = json.loads(path.read_text())
    rows = [
        f"`{r['context']['command']}`, {ROBOTS.get(r['robot'], r['robot'])}, {r['ticks']} "
        f"ticks per case, on {machine(r['context'])} [us]:",
        "",
        "| planner / dynamics / vertical | MPC p50 | p99 | step p50 | p99 | step CPU p50 | p99 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in r["cases"].items():
        m, w, u = c["mpc_both_axes"], c["planner_step"], c["planner_step_cpu"]
        rows.append(
            f"| {name} | {m['p50_us']:.0f} | {m['p99_us']:.0f} | {w['p50_us']:.0f} | "
            f"{w['p99_us']:.0f} | {u['p50_us']:.0f} | {u['p99_us']:.0f} |"
        )
    return "\n".join([begin, *(wrap(r) if not r.startswith("|") else r for r in rows), end])


def compare_vertical_block() -> str:
    begin, end = markers("compare-vertical")
    path = ROOT / "results" / "planner" / "compare_vertical.json"
    if not path.is_file():
        return f"{begin}\nNo `results/planner/compare_vertical.json` yet.\n{end}"
    r = json.loads(path.read_text())
    ctx = r["context"]
    commit = ((ctx.get("git") or {}).get("commit") or "?")[:10]
    rows = [
        f"From `{ctx['command']}` ({ctx['date_utc'][:10]}, commit {commit}; deterministic, "
        "no timing). Open loop, one footstep, started on the periodic orbit of the command; "
        "error of the predicted end-of-step CoM state against `solve_ivp` of (6)+(8) "
        "(position mm / velocity mm/s):",
        "",
        "| case | f | linearised | time-varying |",
        "|---|---|---|---|",
    ]
    for name, case in r["cases"].items():
        for i, row in enumerate(case["open_loop"]):
            lin, tv = row["linearised"], row["time_varying"]
            rows.append(
                f"| {name if i == 0 else ''} | {row['touchdown_fraction']:g} | "
                f"{lin['position_mm']:+.2f} / {lin['velocity_mm_s']:+.1f} | "
                f"{tv['position_mm']:+.3f} / {tv['velocity_mm_s']:+.2f} |"
            )
    rows += [
        "",
        f"Closed loop, {r['duration_s']:g} s: an SBIP plant ((6)+(8), vertical state reset at "
        "each touchdown to `(f delta_eq, 0)`) walked by the MPC (hard dynamics, `orbit_mean`) "
        "on each model, re-planned at 100 Hz from the exact state; mean velocity error over "
        "the second half [%] / velocity RMSE against the command [mm/s] (as (60)); the "
        "time-varying model also with the stiffness estimate off by -30 % / +30 %:",
        "",
        "| case | f | linearised | time-varying | kp x0.7 | kp x1.3 |",
        "|---|---|---|---|---|---|",
    ]
    keys = ("linearised", "time_varying", "time_varying_kp_x0.7", "time_varying_kp_x1.3")
    for name, case in r["cases"].items():
        for i, row in enumerate(case["closed_loop"]):
            cells = " | ".join(
                f"{row[k]['mean_velocity_error_pct']:+.1f} / {row[k]['velocity_rmse_mm_s']:.1f}"
                for k in keys
            )
            rows.append(f"| {name if i == 0 else ''} | {row['touchdown_fraction']:g} | {cells} |")
    return "\n".join([begin, *(wrap(r) if not r.startswith("|") else r for r in rows), end])
