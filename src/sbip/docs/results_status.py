"""The README's status block: what walks and what falls, tracking, the speed ramp, the
whole stack in realtime and the components' timings, from the latest ``results/``."""

from __future__ import annotations

import math

from sbip.docs.blocks import markers, wrap
from sbip.docs.results_files import (
    ROBOTS,
    bench_reports,
    load_summary,
    machine,
    run_context,
    terrain_label,
)

STATUS_BEGIN, STATUS_END = markers("status")
STATUS_EXPERIMENTS = ("table3", "fig8", "table5")  # fixed-speed walks


def _walk_and_fall_lines() -> list[str]:
    walks: dict[tuple[str, str], dict[str, list[float]]] = {}
    falls: list[str] = []
    for name in STATUS_EXPERIMENTS:
        for e in load_summary(name) or []:
            incline = float(e["incline_deg"])
            n_fell = round(e["fell_mean"] * e["runs"])
            who = f"{ROBOTS.get(e['robot'], e['robot'])} {e['combo']}"
            if n_fell == 0:
                terrains = walks.setdefault((e["robot"], e["combo"]), {})
                terrains.setdefault(e["terrain"], []).append(incline)
            else:
                at = (
                    f", at {e['fall_time_mean']:.1f} s"
                    if math.isfinite(e["fall_time_mean"])
                    else ""
                )
                where = terrain_label(e["terrain"], incline)
                falls.append(f"{who} on {where} ({n_fell} of {e['runs']} runs{at}; {name})")

    def where(terrain: str, inclines: list[float]) -> str:
        label = terrain_label(terrain, 0.0)
        if inclines == [0.0]:
            return label
        return label + " at " + "/".join(f"{i:g}" for i in sorted(set(inclines))) + " deg"

    walk_text = "; ".join(
        f"{ROBOTS.get(r, r)} {c} on " + ", ".join(where(t, i) for t, i in terrains.items())
        for (r, c), terrains in sorted(walks.items())
    )
    return [
        f"- **Walks** (every run of its experiment, lockstep): {walk_text}.",
        "- **Falls** (what does not work): " + ("; ".join(falls) if falls else "none") + ".",
    ]


def _tracking_line() -> str:
    parts = []
    for e in load_summary("table3") or []:
        if e["combo"] == "SC+SP":
            parts.append(
                f"{ROBOTS.get(e['robot'], e['robot'])} on {e['terrain']} "
                f"{e['h_rmse_mean']:.3f}/{e['l_rmse_mean']:.3f}"
            )
    return "- **Tracking**, SC+SP heading/lateral velocity RMSE [m/s] (table3): " + (
        "; ".join(parts) + "." if parts else "not run."
    )


def _speed_line() -> str:
    parts = [
        f"{e['combo']} on {e['terrain']} {e['cmd_speed_at_fall_mean']:.2f} ± "
        f"{e['cmd_speed_at_fall_std']:.2f} m/s"
        for e in load_summary("table4") or []
    ]
    return "- **Speed ramp** (table4, ANYmal C), commanded speed at the fall: " + (
        "; ".join(parts) + "." if parts else "not run."
    )


def _stack_line(stem: str, r: dict) -> str:
    """One ``sbip bench stack`` file. In realtime the backend's own state->command figure
    is quoted: under ``--rt`` the recorder is starved and its receive times lag."""
    ctx = r["context"]
    rt = " --rt" if " --rt" in ctx["command"] else ""
    head = (
        f"  - `{stem}`: {ROBOTS.get(r['robot'], r['robot'])} on {r['terrain']}, {r['mode']}{rt}, "
        f"WBC {r['control_hz']:g} Hz: {'**fell**' if r['fell'] else 'walked'} over the "
        f"recorded {r['duration_s']:.1f} s"
    )
    if r["mode"] == "lockstep":
        body = f"; real-time factor {r['real_time_factor']:.2f}"
    else:
        wbc, sim = r["services"].get("wbc", {}), r["services"].get("sim", {})
        lat = (sim.get("latency_us") or {}) if sim else {}
        body = f"; the WBC missed {wbc.get('missed_pct', float('nan')):.0f} % of its periods"
        if lat.get("p50"):
            body += (
                f", state->command applied (measured by the backend) p50 "
                f"{lat['p50'] / 1e3:.1f} ms, p99 {lat['p99'] / 1e3:.1f} ms"
            )
    return f"{head}{body} ({machine(ctx)})"


def _realtime_lines(reports: dict[str, dict]) -> list[str]:
    lines = [_stack_line(stem, r) for stem, r in reports.items() if r.get("bench") == "stack"]
    if not lines:
        return ["- **Realtime**: no `sbip bench stack` file in results/bench/."]
    return [
        "- **The whole stack** (`sbip bench stack --out results/bench/...`, ANYmal C SC+SP; "
        "realtime depends on the machine and its load, quoted with each):",
        *lines,
    ]


def _flag(args: list[str], name: str, default: str) -> str:
    return args[args.index(name) + 1] if name in args[:-1] else default


def _tries_lines(reports: dict[str, dict]) -> list[str]:
    """``tools/rt_tries.py`` files: N realtime runs each, against issue 12's targets."""
    lines = []
    for stem, r in reports.items():
        if r.get("bench") != "rt_tries":
            continue
        args, t = r["bench_args"], r["summary"]
        robot = _flag(args, "--robot", "anymal_c")
        lines.append(
            f"  - `{stem}`: {ROBOTS.get(robot, robot)}, WBC {_flag(args, '--control-hz', '200')}"
            f" Hz{' --rt' if '--rt' in args else ''}: walked {t['walked']} of {t['tries']}; "
            f"every service missed <= 0.5 % of its periods in {t['all_services_within_0_5_pct']}"
            f" of {t['tries']} (worst {t['worst_missed_pct']:.2f} %); ticked at least "
            f"{t['sim_ticked_pct_min']:.2f} % (emulator), {t['wbc_ticked_pct_min']:.2f} % (WBC);"
            f" state->command p99 {t['p99_ms_min']:.2f}-{t['p99_ms_max']:.2f} ms "
            f"({machine(r['context'])}, load {t['load_min']:.1f}-{t['load_max']:.1f} at the tries)"
        )
    if not lines:
        return []
    return [
        "- **Realtime tries** (`tools/rt_tries.py`: N runs of `sbip bench stack --mode "
        "realtime`, SC+SP on the robot's soft ground, 10 s each):",
        *lines,
    ]


def _component_line(reports: dict[str, dict]) -> list[str]:
    parts = []
    for stem, r in reports.items():
        if "--compare" in r["context"]["command"]:
            continue  # a before/after file (docs/perf/), not today's figure
        cases = r.get("cases")
        if r.get("bench") == "wbc" and "soft/trot" in cases:
            t = cases["soft/trot"]["tick"]
            parts.append(
                f"WBC tick (soft, trot) p50 {t['p50_us']:.0f} us, p99 {t['p99_us']:.0f} us"
            )
        elif r.get("bench") == "mpc" and "soft/hard/linearised" in cases:
            t = cases["soft/hard/linearised"]["planner_step"]
            parts.append(f"planner step p50 {t['p50_us']:.0f} us, p99 {t['p99_us']:.0f} us")
        elif r.get("bench") == "estimator" and cases:
            t = next(iter(cases.values()))["tick"]
            parts.append(f"estimator tick p50 {t['p50_us']:.0f} us, p99 {t['p99_us']:.0f} us")
        elif r.get("bench") == "sim" and cases:
            c = cases[0]
            parts.append(
                f"emulator physics step {c['us_per_step']:.0f} us at {c['physics_hz']:g} Hz "
                f"({c['realtime_factor']:.1f}x real time)"
            )
        elif r.get("bench") == "bus" and "latency" in r:
            lat = r["latency"]
            parts.append(f"one Zenoh hop p50 {lat['one_hop_p50_us']:.0f} us")
        else:
            continue
        parts[-1] = f"`{stem}`: {parts[-1]} ({machine(r['context'])})"
    if not parts:
        return []
    return ["- **Component timings** (`sbip bench ... --out results/bench/...`):"] + [
        f"  - {p}" for p in parts
    ]


def readme_status() -> str:
    """The README's status block: what works and what does not, from results/."""
    ctx = run_context("table3")
    commit = ((ctx.get("git") or {}).get("commit") or "?")[:10]
    when = (
        f"run {ctx.get('date_utc', '?')[:10]} at commit {commit} on {ctx.get('cpu_model')}"
        if ctx
        else "date not recorded"
    )
    if ctx.get("backfilled"):
        when = f"committed {ctx.get('date_utc', '?')[:10]} in {commit}, machine not recorded"
    reports = bench_reports()
    lines = [
        STATUS_BEGIN,
        "What the stack does today, from the recordings of `sbip experiment` in `results/` "
        f"(table3 {when}; lockstep runs give the same payloads on every machine; tables "
        "and the discussion in `docs/RESULTS.md`) and the benchmark files in "
        "`results/bench/` (figures of one machine, quoted with it):",
        "",
        *_walk_and_fall_lines(),
        _tracking_line(),
        _speed_line(),
        *_realtime_lines(reports),
        *_tries_lines(reports),
        *_component_line(reports),
        STATUS_END,
    ]
    return "\n".join(wrap(line) for line in lines)
