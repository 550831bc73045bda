"""An experiment's output files and their text: runs.csv, summary.csv, summary.md (the
Markdown tables of mean ± std and relative changes), summary.json, and the plots."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

from sbip.experiments.definitions import BASELINES, KPIS
from sbip.experiments.summary import (
    baseline_list,
    baselines,
    comparable,
    fall_count,
    kpi_float,
    relative_change,
    strongest,
    summarise,
)

# Per-run fields of an envelope cell (sbip.experiments.envelope.EnvelopeSpec), numbers in runs.csv.
ENVELOPE_FIELDS = ("kp", "kd", "heading_deg", "speed")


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
    bases = baseline_list(bases)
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
                r[key] = kpi_float(r[key])
    return rows
