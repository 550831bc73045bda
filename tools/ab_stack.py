"""Two configurations of the whole stack, run alternately: ``sbip bench stack`` A, B, A, B...

A change of process discipline (priorities, threads, rates) shows only in the whole stack,
and the machine's load drifts over minutes; alternating the two sides run by run gives
both the same drift. Each side is a name and an optional TOML merged over the defaults
(``--config``); the bench arguments after ``--`` are the same for both.

Writes per run: load at its start, start-up, per service the ticks done and periods missed in %
and the CPU seconds, the backend's state->command p99, whether the robot fell; and per
side the medians and worst values.

Example:
    .venv/bin/python tools/ab_stack.py --a before:config/ablations/rt_priorities_equal.toml \\
        --b after --rounds 5 --out results/bench/stack_rt_priorities_ab.json \\
        -- --mode realtime --rt --robot solo12 --control-hz 400 --duration 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from sbip.bench.context import RunContext  # noqa: E402
from sbip.bench.stack import SERVICE_RATE  # noqa: E402
from sbip.runtime.processes import sbip_cmd  # noqa: E402

SERVICES = tuple(SERVICE_RATE)  # the services bench stack reports ticks and misses of


def _side(spec: str) -> tuple[str, str | None]:
    name, _, config = spec.partition(":")
    if not name:
        raise argparse.ArgumentTypeError(f"bad side {spec!r}: use NAME or NAME:CONFIG.toml")
    if config and not (ROOT / config).is_file() and not Path(config).is_file():
        raise argparse.ArgumentTypeError(f"no such config file: {config}")
    return name, config or None


def run_once(config: str | None, bench_args: list[str]) -> dict:
    """One ``sbip bench stack --json`` run; its report, reduced to the compared figures."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "report.json"
        cmd = sbip_cmd("bench", "stack", *bench_args, "--out", str(out))
        if config:
            cmd += ["--config", config]
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if done.returncode != 0 or not out.is_file():
            raise SystemExit(f"ab_stack: {' '.join(cmd)} failed: {done.stderr.strip()[-300:]}")
        report = json.loads(out.read_text())
    services = report["services"]
    return {
        "load": report["context"]["load_start"][0],
        "fell": report["fell"],
        "state_to_command_p99_ms": report["state_to_command_us"]["p99"] / 1e3,
        "real_time_factor": report["real_time_factor"],
        "startup_s": report["startup_s"],
        **{
            f"{s}_{what}": services[s][key]
            for s in SERVICES
            if s in services
            for what, key in (("missed_pct", "missed_pct"), ("ticked_pct", "ticked_pct"))
        },
        **{f"{s}_cpu_s": services[s]["cpu_s"] for s in services if "cpu_s" in services[s]},
    }


def summary(runs: list[dict]) -> dict:
    """Median of every figure, worst missed and least ticked per service, falls."""
    out = {"runs": len(runs), "fell": sum(bool(r["fell"]) for r in runs)}
    for key in runs[0]:
        if key == "fell":
            continue
        values = [r[key] for r in runs]
        out[f"{key}_median"] = statistics.median(values)
        if key.endswith("missed_pct") or key.endswith("p99_ms") or key == "startup_s":
            out[f"{key}_max"] = max(values)
        if key.endswith("ticked_pct"):
            out[f"{key}_min"] = min(values)
    out["worst_missed_pct"] = max(r[f"{s}_missed_pct"] for r in runs for s in SERVICES)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("ab_stack: give the bench arguments after --", file=sys.stderr)
        return 2
    split = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--a", type=_side, required=True, help="NAME[:CONFIG.toml], run first")
    p.add_argument("--b", type=_side, required=True, help="NAME[:CONFIG.toml]")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv[:split])
    bench_args = argv[split + 1 :]
    if args.a[0] == args.b[0]:
        p.error("the two sides need different names")
    ctx = RunContext("tools/ab_stack.py " + " ".join(argv).replace(" -- ", " -- sbip bench stack "))
    runs: dict[str, list[dict]] = {args.a[0]: [], args.b[0]: []}
    for i in range(args.rounds):
        for name, config in (args.a, args.b):
            runs[name].append(run_once(config, bench_args))
            r = runs[name][-1]
            print(
                f"round {i + 1} {name}: load {r['load']:.1f}, worst missed "
                f"{max(r[f'{s}_missed_pct'] for s in SERVICES):.2f} %, p99 "
                f"{r['state_to_command_p99_ms']:.2f} ms, fell {r['fell']}",
                flush=True,
            )
    result = {
        "what": "sbip bench stack, two configurations alternately (tools/ab_stack.py)",
        "sides": {name: config for name, config in (args.a, args.b)},
        "bench_args": bench_args,
        "runs": runs,
        "summary": {name: summary(r) for name, r in runs.items()},
        "context": ctx.context(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
