"""``sbip experiment NAME``: the paper's experiments, run on the distributed stack.

Every run is a real ``sbip up`` (separate processes over Zenoh, lockstep, recorded); the
KPIs come from its MCAP alone. Runs of one configuration differ only by their seed, which
seeds a perturbation of the initial joint angles (``sim.initial_joint_std``).

Definitions (``../shared/paper/parameters.md``):
- ``table3``: ANYmal C and SOLO12, rigid and soft terrain, SC+SP vs RC+RP, 0.15 m/s, 10 s.
- ``fig8``: ANYmal C, terrains (1750, 75) and (1750, 150), the four combinations, 0.2 m/s.
- ``table4``: ANYmal C, (2000, 100) and (1500, 75), SC+SP vs RC+RP, the command rises by
  0.1 m/s every 10 s from 0 until the base touches the terrain.
- ``table5``: SOLO12 on foam (1000 N/m) inclined 0, 5, 10 deg, SC+SP vs RC+RP, 0.1 m/s.

Every experiment runs two baselines: RC+RP, whose RP plans on the undeformed initial plane
(the paper's literal baseline), and RC+RPcp, whose RP plans on the contact plane under the
last stance feet. Relative changes are against the stronger of the two on each KPI,
"RC+RP*" (:func:`strongest`; ``docs/decisions.md``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sbip.bench.context import RunContext
from sbip.recording.mcap_io import open_recording, read_metadata
from sbip.runtime.processes import free_port_block

# Runs of one configuration differ by their seed through the initial joint angles (std
# [rad]), as a robot put down by hand; sensor noise (--noise) stays off: see RESULTS.md.
INITIAL_JOINT_STD = 0.03
COMBOS = {
    "RC+RP": ("rigid", "rigid"),
    "RC+RPcp": ("rigid", "rigid"),
    "SC+RP": ("soft", "rigid"),
    "RC+SP": ("rigid", "soft"),
    "SC+SP": ("soft", "soft"),
}
KPIS = (
    "h_rmse",
    "l_rmse",
    "slip",
    "slip_per_m",
    "cot_paper",
    "cot_tau2",
    "cot_mech",
    "distance",
    "mean_speed",
    "fell",
    "fall_time",
    "cmd_speed_at_fall",
)
# KPIs that measure the fall itself: compared with a baseline that fell as they are (Table
# IV's runs all end in a fall). Every other KPI of a baseline that fell in any run averages
# a walk with a fall: its relative change is not computed (n/a, with the fall count).
FALL_KPIS = ("fell", "fall_time", "cmd_speed_at_fall")
# Per-run fields of an envelope cell (sbip.experiments.envelope.EnvelopeSpec), numbers in runs.csv.
ENVELOPE_FIELDS = ("kp", "kd", "heading_deg", "speed")
# Per-run fields kept beside the KPIs (not averaged).
RUN_FIELDS = (*KPIS, "fall_source")
# The baselines, the paper's literal one first (it wins ties), and the flags that make them.
BASELINES = ("RC+RP", "RC+RPcp")
COMBO_FLAGS = {"RC+RPcp": ("--rigid-ground", "stance_feet")}
# Which way a KPI improves (-1: lower is better), for picking the stronger baseline; KPIs
# with no better direction (distance, mean_speed) take the baseline picked for h_rmse.
BETTER = {
    "h_rmse": -1,
    "l_rmse": -1,
    "slip": -1,
    "slip_per_m": -1,
    "cot_paper": 1,
    "cot_tau2": -1,
    "cot_mech": -1,
    "fell": -1,
    "fall_time": 1,
    "cmd_speed_at_fall": 1,
}


@dataclass(frozen=True)
class RunSpec:
    """One run: the scenario, the controller combination and the seed."""

    experiment: str
    robot: str
    terrain: str
    combo: str
    seed: int
    vx: float
    duration: float
    incline_deg: float = 0.0
    ramp_step: float = 0.0
    ramp_period: float = 10.0
    extra: tuple[str, ...] = field(default=())

    @property
    def name(self) -> str:
        inc = f"-inc{self.incline_deg:g}" if self.incline_deg else ""
        return f"{self.robot}-{self.terrain}{inc}-{self.combo.replace('+', '')}-s{self.seed}"

    def flags(self) -> list[str]:
        wbc, planner = COMBOS[self.combo]
        out = [
            "--robot",
            self.robot,
            "--terrain",
            self.terrain,
            "--wbc",
            wbc,
            "--planner",
            planner,
            "--vx",
            str(self.vx),
            "--duration",
            str(self.duration),
            "--seed",
            str(self.seed),
            "--initial-joint-std",
            str(INITIAL_JOINT_STD),
            "--incline-deg",
            str(self.incline_deg),
        ]
        if self.ramp_step:
            out += [
                "--ramp-step",
                str(self.ramp_step),
                "--ramp-period",
                str(self.ramp_period),
                "--stop-on-fall",
            ]
        return out + list(COMBO_FLAGS.get(self.combo, ())) + list(self.extra)


def plan_runs(name: str, runs: int, duration: float | None = None) -> list[RunSpec]:
    """Every run of experiment ``name``."""
    seeds = range(runs)
    specs: list[RunSpec] = []
    if name == "table3":
        for robot, terrains in (
            ("anymal_c", ("rigid", "soft_anymal")),
            ("solo12", ("rigid", "soft_solo")),
        ):
            for terrain in terrains:
                for combo in (*BASELINES, "SC+SP"):
                    specs += [
                        RunSpec(name, robot, terrain, combo, s, 0.15, duration or 10.0)
                        for s in seeds
                    ]
    elif name == "fig8":
        for terrain in ("fig8_t1", "fig8_t2"):
            for combo in COMBOS:
                specs += [
                    RunSpec(name, "anymal_c", terrain, combo, s, 0.2, duration or 10.0)
                    for s in seeds
                ]
    elif name == "table4":
        for terrain in ("soft_anymal", "table4_t2"):
            for combo in (*BASELINES, "SC+SP"):
                # Command 0 for the first 10 s, then +0.1 m/s every 10 s (up to 1.2 m/s).
                specs += [
                    RunSpec(
                        name,
                        "anymal_c",
                        terrain,
                        combo,
                        s,
                        0.0,
                        duration or 130.0,
                        ramp_step=0.1,
                        ramp_period=10.0,
                        extra=("--start-time", "0.0"),
                    )
                    for s in seeds
                ]
    elif name == "table5":
        for incline in (0.0, 5.0, 10.0):
            for combo in (*BASELINES, "SC+SP"):
                specs += [
                    RunSpec(
                        name, "solo12", "foam", combo, s, 0.1, duration or 10.0, incline_deg=incline
                    )
                    for s in seeds
                ]
    else:
        raise ValueError(f"unknown experiment {name!r}; known: table3, fig8, table4, table5")
    return specs


def resumed_row(spec: RunSpec, out_dir: Path) -> dict[str, Any] | None:
    """The row of a run that finished earlier in ``out_dir`` (None: run it again)."""
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    mcap = out_dir / "runs" / f"{spec.name}.mcap"
    # The recorder writes its summary metadata on a clean stop.
    if not (mcap.is_file() and "recording" in read_metadata(mcap)):
        return None
    row = {
        **asdict(spec),
        "name": spec.name,
        "mcap": str(mcap),
        "exit": 0,
        "wall_s": math.nan,
        "resumed": True,
    }
    row.pop("extra")
    try:
        k = kpis_from_mcap(mcap)
        row.update({key: v for key, v in k.items() if key in RUN_FIELDS})
    except ValueError as exc:
        k, row["error"] = {}, str(exc)
    # A run stopped early (Ctrl-C) also has a clean file: keep only complete ones.
    if k and (k["t_end"] >= spec.duration - 0.01 or k["fell"] == 1.0):
        return row
    return None


def run_one(
    spec: RunSpec,
    out_dir: Path,
    timeout: float,
    resume: bool = False,
    extra_args: tuple[str, ...] = (),
    preexec_fn: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run one configuration with ``sbip up`` (plus ``extra_args``) and score its recording
    (``preexec_fn``: run in the ``sbip up`` child before it starts)."""

    mcap = out_dir / "runs" / f"{spec.name}.mcap"
    mcap.parent.mkdir(parents=True, exist_ok=True)
    if resume:
        row = resumed_row(spec, out_dir)
        if row is not None:
            return row
    port = free_port_block()
    cmd = [
        sys.executable,
        "-m",
        "sbip",
        "up",
        *spec.flags(),
        *extra_args,
        "--record",
        str(mcap),
        "--base-port",
        str(port),
        "--namespace",
        f"exp/{spec.name}",
        "--no-kpi",
        "--log-dir",
        str(out_dir / "logs" / spec.name),
    ]
    t0 = time.monotonic()
    proc = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        preexec_fn=preexec_fn,
    )
    row: dict[str, Any] = {
        **asdict(spec),
        "name": spec.name,
        "mcap": str(mcap),
        "exit": proc.returncode,
        "wall_s": time.monotonic() - t0,
    }
    row.pop("extra")
    row.update(score(mcap))
    if proc.returncode != 0:
        row["error"] = (row.get("error", "") + " " + proc.stderr[-500:]).strip()
    return row


def _float(value: Any) -> float:
    """A KPI value of a run (a float, or a string read back from runs.csv); NaN if none."""
    try:
        return float(value) if value not in (None, "") else math.nan
    except ValueError:
        return math.nan


def score(mcap: Path | str) -> dict[str, Any]:
    """The KPIs of one run's recording, or ``error`` when it cannot be scored (missing,
    corrupt, truncated: the shared rules of ``sbip.recording.mcap_io``)."""
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    try:
        open_recording(mcap)
        return {k: v for k, v in kpis_from_mcap(mcap).items() if k in RUN_FIELDS}
    except ValueError as exc:  # RecordingError, or not a stack recording
        return {"error": str(exc)}


def is_valid(row: dict[str, Any]) -> bool:
    """A run that exited cleanly and was scored from a complete recording."""
    return int(row["exit"]) == 0 and not row.get("error")


def _mean_std(values: list[float]) -> tuple[float, float]:
    arr = np.array([v for v in values if v is not None and not math.isnan(v)], float)
    if arr.size == 0:
        return math.nan, math.nan
    return float(arr.mean()), float(arr.std(ddof=0))


def fall_count(entry: dict[str, Any]) -> float:
    """Runs of a summary entry that fell; NaN when a run's fall is unknown (``fell`` NaN:
    no sim/truth and no robot model). Summaries written before ``falls`` existed scored
    every run with sim/truth: ``fell_mean`` x runs."""
    if "falls" not in entry:
        return entry["fell_mean"] * entry["runs"]
    return math.nan if entry["falls_unknown"] else float(entry["falls"])


def comparable(baseline: dict[str, Any], kpi: str) -> bool:
    """Whether ``kpi`` of an entry may be compared with this baseline entry: only fall
    KPIs when the baseline fell in a run (or its falls are unknown)."""
    return kpi in FALL_KPIS or fall_count(baseline) == 0.0


def _as_list(bases: dict[str, Any] | list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    if bases is None:
        return []
    return [bases] if isinstance(bases, dict) else list(bases)


def strongest(
    bases: dict[str, Any] | list[dict[str, Any]] | None, kpi: str
) -> dict[str, Any] | None:
    """RC+RP* for ``kpi``: of the baseline entries of a scenario (one entry or several),
    the best mean of ``kpi`` among those it may be compared with (:func:`comparable`, a
    finite mean); the paper's RC+RP wins a tie. KPIs with no better direction take the
    baseline picked for h_rmse. None when no baseline may be compared."""
    bases = sorted(
        _as_list(bases),
        key=lambda b: BASELINES.index(b["combo"]) if b["combo"] in BASELINES else len(BASELINES),
    )
    if kpi not in BETTER:
        return strongest(bases, "h_rmse")
    ok = [b for b in bases if comparable(b, kpi) and math.isfinite(_float(b[f"{kpi}_mean"]))]
    if not ok:
        return None
    return max(ok, key=lambda b: BETTER[kpi] * _float(b[f"{kpi}_mean"]))  # first max wins


def relative_change(entry: dict[str, Any], baseline: dict[str, Any] | None, kpi: str) -> float:
    """(KPI - KPI_base) / |KPI_base| of the means; NaN without a comparable baseline."""
    if baseline is None or not comparable(baseline, kpi):
        return math.nan
    b, v = _float(baseline[f"{kpi}_mean"]), _float(entry[f"{kpi}_mean"])
    if b == 0.0 or math.isnan(b):
        return math.nan
    return (v - b) / abs(b)


def _fell_text(b: dict[str, Any]) -> str:
    falls = fall_count(b)
    return "falls unknown" if math.isnan(falls) else f"fell {falls:.0f}/{b['runs']}"


def relative_text(
    entry: dict[str, Any], bases: dict[str, Any] | list[dict[str, Any]] | None, kpi: str
) -> str:
    """The relative change of ``kpi`` against RC+RP* (:func:`strongest` of ``bases``, one
    baseline entry or the scenario's list) as a table shows it: ``+12 % vs RC+RPcp``;
    ``n/a (baseline fell 3/3)`` when every baseline fell (one ``;``-separated note each
    when there are several); ``n/a`` when there is none."""
    bases = _as_list(bases)
    if not bases:
        return "n/a"
    base = strongest(bases, kpi)
    if base is None:
        fallen = [b for b in bases if not comparable(b, kpi)]
        if not fallen:
            return "n/a"
        if len(bases) == 1:
            return f"n/a (baseline {_fell_text(bases[0])})"
        return "n/a (" + "; ".join(f"{b['combo']} {_fell_text(b)}" for b in fallen) + ")"
    rel = relative_change(entry, base, kpi)
    return "n/a" if math.isnan(rel) else f"{rel * 100:+.0f} % vs {base['combo']}"


def baselines(summary: list[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    """The baseline entries (RC+RP, RC+RPcp: those present) of each (robot, terrain,
    incline) scenario."""
    out: dict[tuple, list[dict[str, Any]]] = {}
    for e in summary:
        if e["combo"] in BASELINES:
            out.setdefault((e["robot"], e["terrain"], e["incline_deg"]), []).append(e)
    return out


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std of each KPI per (robot, terrain, incline, combo) over the valid runs
    (``runs``; ``failed`` counts the others, see :func:`is_valid`), with the relative
    change against RC+RP* of the same scenario (``KPI_rel``: (KPI - KPI_base) /
    |KPI_base|, NaN when every baseline fell, see ``comparable``) and which baseline that
    was (``KPI_base``, :func:`strongest`)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["robot"], r["terrain"], r["incline_deg"], r["combo"]), []).append(r)
    out = []
    for (robot, terrain, incline, combo), group in sorted(groups.items()):
        rs = [r for r in group if is_valid(r)]
        entry: dict[str, Any] = {
            "robot": robot,
            "terrain": terrain,
            "incline_deg": incline,
            "combo": combo,
            "runs": len(rs),
            "failed": len(group) - len(rs),
        }
        for k in KPIS:
            entry[f"{k}_mean"], entry[f"{k}_std"] = _mean_std([r.get(k) for r in rs])
        fell = [_float(r.get("fell")) for r in rs]
        entry["falls"] = sum(f == 1.0 for f in fell)
        entry["falls_unknown"] = sum(math.isnan(f) for f in fell)
        sources = sorted({str(r["fall_source"]) for r in rs if r.get("fall_source")})
        entry["fall_source"] = "/".join(sources) or None
        out.append(entry)
    base = baselines(out)
    for e in out:
        bases = base.get((e["robot"], e["terrain"], e["incline_deg"]), [])
        for k in KPIS:
            b = strongest(bases, k)
            e[f"{k}_rel"] = relative_change(e, b, k)
            e[f"{k}_base"] = None if b is None else b["combo"]
    return out


def _fmt(x: float, digits: int = 4) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}g}"


def _runs(e: dict[str, Any]) -> str:
    return f"{e['runs']} ({e['failed']} failed)" if e.get("failed") else str(e["runs"])


def markdown_table(summary: list[dict[str, Any]], kpis: tuple[str, ...]) -> str:
    """Mean ± std of ``kpis`` per entry, with the relative change against RC+RP*
    (``relative_text``: the change and which baseline); ``fell`` as the count of runs
    that fell."""
    head = "| robot | terrain | incline | combo | runs | " + " | ".join(kpis) + " |"
    lines = [head, "|" + "---|" * (5 + len(kpis))]
    base = baselines(summary)
    for e in summary:
        b = base.get((e["robot"], e["terrain"], e["incline_deg"]), [])
        cells = []
        for k in kpis:
            if k == "fell":
                falls = fall_count(e)
                cells.append("n/a" if math.isnan(falls) else f"{falls:.0f}/{e['runs']}")
                continue
            cell = f"{_fmt(e[f'{k}_mean'])} ± {_fmt(e[f'{k}_std'], 2)}"
            if e["combo"] not in BASELINES:
                rel = relative_text(e, b, k)
                if rel != "n/a":
                    cell += f" ({rel})"
            cells.append(cell)
        lines.append(
            f"| {e['robot']} | {e['terrain']} | {e['incline_deg']:g} | {e['combo']} "
            f"| {_runs(e)} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def summary_markdown(name: str, summary: list[dict[str, Any]]) -> str:
    """The ``summary.md`` of an experiment (from its summary entries)."""
    kpis = (
        ("cmd_speed_at_fall", "fall_time")
        if name == "table4"
        else ("h_rmse", "l_rmse", "slip", "slip_per_m", "cot_tau2", "cot_mech", "fell")
    )
    return (
        f"# {name}\n\nMean ± std over runs; (relative change vs RC+RP*, the stronger "
        "baseline on that KPI: RC+RP plans on the undeformed plane, RC+RPcp on the contact "
        "plane; n/a where every baseline fell in a run: a walk compared with a fall); fell: "
        "runs that fell.\n\n" + markdown_table(summary, kpis) + "\n"
    )


def write_tables(name: str, rows: list[dict], out_dir: Path) -> list[dict]:
    """runs.csv, summary.csv, summary.md and summary.json of ``rows`` (no plots)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = sorted({k for r in rows for k in r})
    with (out_dir / "runs.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    summary = summarise(rows)
    with (out_dir / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    (out_dir / "summary.md").write_text(summary_markdown(name, summary))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def write_outputs(name: str, rows: list[dict], out_dir: Path) -> list[dict]:
    """The tables of :func:`write_tables` and the experiment's plots (from the MCAPs)."""
    summary = write_tables(name, rows, out_dir)
    try:
        from sbip.analysis.plots import experiment_plots

        experiment_plots(name, rows, summary, out_dir)
    except ImportError as exc:
        print(f"sbip experiment: no plots ({exc}); pip install matplotlib", file=sys.stderr)
    return summary


def read_runs(path: Path) -> list[dict[str, Any]]:
    """The rows of a runs.csv with their numbers as numbers (KPIs NaN where empty)."""
    with path.open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for key in ("seed", "exit"):
            r[key] = int(r[key])
        for key in ("incline_deg", "vx", "duration", "wall_s", *KPIS, *ENVELOPE_FIELDS):
            if key in r:
                r[key] = _float(r[key])
    return rows


def rescore(name: str, out_dir: Path, grid: tuple[str, Any] | None = None) -> int:
    """Recompute every run's KPIs from its recording and rewrite the outputs (``grid``:
    the name and grid of an envelope, whose maps are rewritten too)."""
    rows = read_runs(out_dir / "runs.csv")
    for r in rows:
        r.pop("error", None)
        r.update(score(r["mcap"]))
    summary = write_outputs(name, rows, out_dir)
    if grid is not None:
        from sbip.experiments.envelope import write_envelope

        write_envelope(*grid, rows, summary, out_dir)
    print((out_dir / "summary.md").read_text())
    return report_failed(rows)


def report_failed(rows: list[dict[str, Any]]) -> int:
    """List the runs that failed (exit, unreadable or truncated recording) on stderr; the
    exit code of the experiment: 1 if any did."""
    failed = [r for r in rows if not is_valid(r)]
    for r in failed:
        reason = (r.get("error") or "").strip().splitlines()
        print(
            f"sbip experiment: FAILED {r['name']} (exit {r['exit']})"
            + (f": {reason[-1][:200]}" if reason else ""),
            file=sys.stderr,
        )
    if failed:
        print(
            f"sbip experiment: {len(failed)} of {len(rows)} runs failed; the summary counts "
            "only the valid ones",
            file=sys.stderr,
        )
    return 1 if failed else 0


def _run_local(
    specs: list[RunSpec],
    out_dir: Path,
    timeout: float,
    resume: bool,
    extra: tuple[str, ...],
    jobs: int,
) -> Iterator[dict[str, Any]]:
    """Rows of ``specs`` run as local processes, ``jobs`` at a time, as they finish."""
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_one, s, out_dir, timeout, resume, extra) for s in specs]
        for fut in as_completed(futures):
            yield fut.result()


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in[:1] == ["state_estimator"]:  # its own flags: sbip.experiments.state_estimator
        from sbip.experiments.state_estimator import main as state_main

        return state_main(args_in[1:])
    p = argparse.ArgumentParser(
        prog="sbip experiment",
        description=__doc__.split("\n\n")[0],
        epilog="example: sbip experiment table3 --runs 3 --out results/table3 "
        "(also: sbip experiment state_estimator --help)",
    )
    p.add_argument("name", choices=("table3", "fig8", "table4", "table5", "envelope"))
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="runs per configuration (seeds 0..; default 3, an envelope's from its grid)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default results/NAME, results/envelope_GRID for an envelope)",
    )
    p.add_argument("--robot", default=None, help="envelope: the robot (its grid by default)")
    p.add_argument(
        "--grid",
        default=None,
        help="envelope: the table of --grid-file to run (default: the robot's name)",
    )
    p.add_argument(
        "--grid-file",
        default=None,
        help="envelope: the grid file (default config/experiments/envelope.toml)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=max(1, (os.cpu_count() or 2) // 2),
        help="runs in parallel (each stack uses about 1.5 cores)",
    )
    p.add_argument("--duration", type=float, default=None, help="override run length [s]")
    p.add_argument("--timeout", type=float, default=1800.0, help="per run [s wall]")
    p.add_argument(
        "--resume", action="store_true", help="keep the runs whose recording finished in --out"
    )
    p.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask cluster: its scheduler (tcp://host:8786), or local:N for N local "
        "workers; recordings and KPIs come back to --out (docs/deployment.md)",
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="recompute KPIs and outputs from the MCAPs already in --out",
    )
    p.add_argument(
        "--combos",
        default=None,
        help="comma-separated subset of the combinations to run, e.g. RC+RP,SC+SP",
    )
    p.add_argument(
        "--config",
        default=None,
        help="TOML file layered into every run (an ablation); use with its own --out",
    )
    args = p.parse_args(argv)
    if (args.runs is not None and args.runs < 1) or args.jobs < 1:
        print("sbip experiment: --runs and --jobs must be >= 1", file=sys.stderr)
        return 2
    extra: tuple[str, ...] = ()
    if args.config is not None:
        if not Path(args.config).is_file():
            print(f"sbip experiment: no config file {args.config}", file=sys.stderr)
            return 2
        extra = ("--config", str(Path(args.config).resolve()))
    grid = None
    if args.name == "envelope":
        from sbip.experiments.envelope import plan

        grid_name = args.grid or args.robot
        if grid_name is None:
            print("sbip experiment envelope: give --robot or --grid", file=sys.stderr)
            return 2
        try:
            g, specs = plan(grid_name, args.runs, args.duration, args.grid_file)
        except ValueError as exc:
            print(f"sbip experiment envelope: {exc}", file=sys.stderr)
            return 2
        if args.robot is not None and specs[0].robot != args.robot:
            print(
                f"sbip experiment envelope: grid {grid_name!r} is for {specs[0].robot}",
                file=sys.stderr,
            )
            return 2
        grid = (grid_name, g)
        out_dir = Path(args.out or f"results/envelope_{grid_name}")
    else:
        if args.robot or args.grid or args.grid_file:
            print("sbip experiment: --robot/--grid/--grid-file are for envelope", file=sys.stderr)
            return 2
        out_dir = Path(args.out or f"results/{args.name}")
        specs = plan_runs(args.name, args.runs or 3, args.duration)
    if args.rescore:
        return rescore(args.name, out_dir, grid)
    if args.combos is not None:
        wanted = {c.strip() for c in args.combos.split(",") if c.strip()}
        known = {s.combo for s in specs}
        if not wanted or not wanted <= known:
            print(
                f"sbip experiment: --combos {args.combos!r}: {args.name} has {sorted(known)}",
                file=sys.stderr,
            )
            return 2
        specs = [s for s in specs if s.combo in wanted]
    rows: list[dict] = []
    t0 = time.monotonic()
    context = RunContext(
        " ".join(["sbip", "experiment", *(argv if argv is not None else sys.argv[1:])])
    )
    from sbip.experiments.cluster import ClusterError, run_on_cluster

    if args.cluster is not None:
        results = run_on_cluster(args.cluster, specs, out_dir, args.timeout, args.resume, extra)
    else:
        results = _run_local(specs, out_dir, args.timeout, args.resume, extra, args.jobs)
    try:
        with tqdm(total=len(specs), unit="run", file=sys.stderr, disable=None) as bar:
            for row in results:
                rows.append(row)
                bar.set_postfix_str(f"last {row['name']}, exit {row['exit']}")
                bar.update()
    except ClusterError as exc:  # raised before any run is submitted
        print(f"sbip experiment: {exc}", file=sys.stderr)
        return 2
    rows.sort(key=lambda r: r["name"])
    summary = write_outputs(args.name, rows, out_dir)
    if grid is not None:
        from sbip.experiments.envelope import write_envelope

        write_envelope(*grid, rows, summary, out_dir)
    context.write(out_dir / "context.json")  # machine, load, versions, commit, date
    print((out_dir / "summary.md").read_text())
    print(
        f"sbip experiment: {len(rows)} runs in {time.monotonic() - t0:.0f} s; outputs in {out_dir}"
    )
    return report_failed(rows)
