"""N tries of one realtime stack run, summarised against issue 12's realtime targets.

Runs ``sbip bench stack ARGS --json`` N times one after the other and reports, per try and
over all: walked or fell, each service's missed periods, the emulator's and the WBC's
ticks against the expected count, the emulator-measured state->command p99, the load.

Example:
    .venv/bin/python tools/rt_tries.py --tries 10 --out results/bench/rt_tries_a200.json -- \\
        --mode realtime --rt --robot anymal_c --control-hz 200 --duration 10
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ab_stack import SERVICES, run_once


def _try(args: list[str]) -> dict[str, Any]:
    """One try: ``ab_stack.run_once``'s figures, in this report's terms (or why it failed)."""
    try:
        run = run_once(None, args)
    except SystemExit as exc:  # run_once's one-line reason
        return {"failed": str(exc)}
    missed = {s: run[f"{s}_missed_pct"] for s in SERVICES if f"{s}_missed_pct" in run}
    return {
        "fell": bool(run["fell"]),
        "load_1min": run["load"],
        "startup_s": run["startup_s"],
        "missed_pct": missed,
        "worst_missed_pct": max(missed.values()),
        "sim_ticked_pct": run["sim_ticked_pct"],
        "wbc_ticked_pct": run["wbc_ticked_pct"],
        "state_to_command_p99_ms": run["state_to_command_p99_ms"],
    }


def summarise(tries: list[dict[str, Any]]) -> dict[str, Any]:
    """Figures over the tries that ran (a failed try counts as not walked)."""
    ran = [t for t in tries if "failed" not in t]
    return {
        "tries": len(tries),
        "walked": sum(not t["fell"] for t in ran),
        "all_services_within_0_5_pct": sum(t["worst_missed_pct"] <= 0.5 for t in ran),
        "worst_missed_pct": max(t["worst_missed_pct"] for t in ran),
        "sim_ticked_pct_min": min(t["sim_ticked_pct"] for t in ran),
        "wbc_ticked_pct_min": min(t["wbc_ticked_pct"] for t in ran),
        "p99_ms_min": min(t["state_to_command_p99_ms"] for t in ran),
        "p99_ms_max": max(t["state_to_command_p99_ms"] for t in ran),
        "load_min": min(t["load_1min"] for t in ran),
        "load_max": max(t["load_1min"] for t in ran),
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tries", type=int, default=10)
    parser.add_argument("--out", default=None, help="write the JSON report here")
    args = parser.parse_args(argv[:split])
    bench_args = argv[split + 1 :]
    from sbip.bench.context import BenchContext  # on sys.path through ab_stack

    ctx = BenchContext("rt_tries", argv)
    tries = []
    for i in range(args.tries):
        tries.append(_try(bench_args))
        print(i, json.dumps(tries[-1]), file=sys.stderr, flush=True)
    figures = {"bench_args": bench_args, "summary": summarise(tries), "runs": tries}
    report = ctx.tool_report(figures, "tools/rt_tries.py", argv, args.out)
    print(json.dumps(report["summary"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
