"""``sbip bench stack``: run the real stack once and report how well it kept its rates.

Every figure comes from the run's recording (``sbip up`` records every key):

- per service, from its last status: ticks done against the ticks its rate asks for over
  the run, missed periods in % of those, tick time p50/p99/max;
- state -> command latency p50/p99/max. Lockstep: for every ``robot/command``, the
  recorder's receive time minus its receive time of the ``robot/state`` it answers
  (``input_stamp``), both on one clock. Realtime: the backend's own figure (command
  received minus its state sent, on the backend's clock): the recorder runs behind the
  robot there (lowest priority under ``--rt``), so its receive times are not send times
  (they gave negative latencies);
- start-up: wall time from the launch to the first recorded ``robot/state``;
- real-time factor: sim time covered by the states over the wall time between the first
  and the last (lockstep may run faster than real time; realtime should read 1.0);
- whether the robot fell (``sim/truth``, as ``sbip kpi`` scores it).

Example:
    sbip bench stack --mode realtime --robot anymal_c --control-hz 400 --duration 10
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from sbip.analysis.kpi_mcap import kpis_from_mcap, service_stats
from sbip.bench.context import BenchContext, add_output_args, emit
from sbip.cli.args import add_common_args, config_from_args
from sbip.config.layers import ConfigError
from sbip.recording.mcap_io import read_messages, read_metadata
from sbip.runtime.messages import MessageError

# Which rate each service ticks at (the sim's figures are per control period).
SERVICE_RATE = {
    "sim": "control_hz",
    "wbc": "control_hz",
    "estimator": "control_hz",
    "planner": "mpc_hz",
}


def _pct(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(values.max()),
    }


def stack_figures(record: str | Path, cfg: dict[str, Any], launched_ns: int) -> dict[str, Any]:
    """The figures of one recorded run (see the module doc)."""
    state_recv: dict[int, int] = {}
    first_state = last_state = None
    commands = []
    for rec in read_messages(record, {"robot/state", "robot/command"}):
        if rec.key == "robot/command":
            commands.append(rec)  # matched after: the recorder may hear it before its state
            continue
        state_recv[rec.stamp] = rec.log_time
        if first_state is None:
            first_state = rec
        last_state = rec
    latencies = []
    for rec in commands:
        try:
            answered = rec.decode()["header"].get("input_stamp")
        except MessageError:
            continue
        if answered in state_recv:
            latencies.append((rec.log_time - state_recv[answered]) / 1e3)
    if first_state is None or last_state is None:
        raise RuntimeError(f"{record}: no robot/state recorded: the stack did not run")
    sim_span = (last_state.stamp - first_state.stamp) / 1e9
    wall_span = (last_state.log_time - first_state.log_time) / 1e9
    statuses = service_stats(record)
    services = {}
    for name, rate_key in SERVICE_RATE.items():
        st = statuses.get(name)
        if st is None:
            continue
        expected = int(round(sim_span * float(cfg["rates"][rate_key])))
        services[name] = {
            "ticks": int(st["ticks"]),
            "expected": expected,
            "ticked_pct": 100.0 * st["ticks"] / expected if expected else float("nan"),
            "missed": int(st["deadline_misses"]),
            "missed_pct": 100.0 * st["deadline_misses"] / expected if expected else float("nan"),
            "tick_us": {
                "p50": st["tick_p50_us"],
                "p99": st["tick_p99_us"],
                "max": st["tick_max_us"],
            },
            "note": st.get("note", ""),
            "cpu_s": st.get("cpu_s"),
            "latency_us": {
                "p50": st["latency_p50_us"],
                "p99": st["latency_p99_us"],
                "max": st.get("latency_max_us"),
            },
        }
    latency, source = _pct(np.array(latencies)), "recorder receive times"
    sim = services.get("sim")
    if cfg["mode"] == "realtime":
        latency, source = _pct(np.array([])), "none"
        if sim is not None and sim["latency_us"]["p50"]:
            latency, source = dict(sim["latency_us"]), "backend"
    recording = read_metadata(record).get("recording", {})
    if "cpu_s" in recording:
        services["recorder"] = {"cpu_s": float(recording["cpu_s"])}
    kpis = kpis_from_mcap(record)
    return {
        "mode": cfg["mode"],
        "robot": cfg["robot"]["name"],
        "terrain": cfg["terrain"]["name"],
        "control_hz": float(cfg["rates"]["control_hz"]),
        "duration_s": sim_span,
        "startup_s": (first_state.log_time - launched_ns) / 1e9,
        "wall_s": wall_span,
        "real_time_factor": sim_span / wall_span if wall_span > 0 else float("nan"),
        "state_to_command_us": latency,
        "state_to_command_source": source,
        "commands_matched": len(latencies),
        "services": services,
        "fell": kpis.get("fell") == 1.0,  # NaN (unknown) is not a fall
    }


def format_figures(f: dict[str, Any]) -> str:
    lat = f["state_to_command_us"]
    lines = [
        f"stack benchmark: {f['robot']} on {f['terrain']}, {f['mode']}, WBC "
        f"{f['control_hz']:g} Hz, {f['duration_s']:.2f} s sim in {f['wall_s']:.2f} s wall",
        f"  start-up {f['startup_s']:.2f} s, real-time factor {f['real_time_factor']:.2f}, "
        f"fell: {'yes' if f['fell'] else 'no'}",
        f"  state->command [us]: p50 {lat['p50']:.0f}  p99 {lat['p99']:.0f}  max {lat['max']:.0f}"
        f"  ({f['state_to_command_source']}; {f['commands_matched']} commands recorded)",
        f"  {'service':<10} {'ticks/expected':>15} {'ticked':>8} {'missed':>8} "
        f"{'tick p50/p99/max [us]':>24} {'cpu [s]':>8}",
    ]
    for name, s in f["services"].items():
        if "tick_us" not in s:
            lines.append(f"  {name:<10} {'':>56} {s['cpu_s']:>8.2f}")
            continue
        t = s["tick_us"]
        lines.append(
            f"  {name:<10} {s['ticks']:>7}/{s['expected']:<7} {s['ticked_pct']:>7.1f}% "
            f"{s['missed_pct']:>7.2f}% {t['p50']:>8.0f}/{t['p99']:.0f}/{t['max']:.0f}".ljust(64)
            + (f" {s['cpu_s']:>8.2f}" if s["cpu_s"] is not None else "")
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``sbip bench stack [scenario flags] [--json] [--record FILE]``."""
    from sbip.runtime.launcher import forwarded_flags, run_stack

    parser = argparse.ArgumentParser(
        prog="sbip bench stack",
        description="Run the real stack once (all services as processes, recorded) and "
        "print per-service ticks, missed periods, tick times, state->command latency, "
        "start-up, real-time factor and whether the robot fell.",
    )
    add_common_args(parser)
    add_output_args(parser)
    parser.add_argument("--record", default=None, help="keep the recording here")
    args = parser.parse_args(argv)
    ctx = BenchContext("stack", argv)
    try:
        cfg = config_from_args(args)
    except (ConfigError, FileNotFoundError) as exc:
        print(f"sbip bench stack: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="sbip-bench-") as tmp:
        record = args.record or str(Path(tmp) / "bench.mcap")
        flags = forwarded_flags(parser, args, skip={"json", "out", "record"})
        launched = time.time_ns()
        code = run_stack(cfg, flags, record, log_dir=Path(tmp) / "logs", quiet=True)
        if code != 0:
            for log in sorted((Path(tmp) / "logs").glob("*.log")):
                tail = log.read_text().strip().splitlines()[-3:]
                print(f"{log.name}: " + " | ".join(tail), file=sys.stderr)
            print(f"sbip bench stack: the stack failed (exit {code})", file=sys.stderr)
            return 1
        figures = stack_figures(record, cfg, launched)
    if not emit(ctx, figures, args):
        print(format_figures(figures))
    return 0
