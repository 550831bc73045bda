"""An experiment's runs summarised: mean and std per configuration, and each KPI's
relative change against the stronger baseline, RC+RP* (pure: rows in, entries out).

Relative changes are against the stronger of the two baselines on each KPI, "RC+RP*"
(:func:`strongest`; ``docs/decisions.md``): RC+RP, whose RP plans on the undeformed
initial plane (the paper's literal baseline), and RC+RPcp, whose RP plans on the contact
plane under the last stance feet.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sbip.experiments.definitions import BASELINES, KPIS

# KPIs that measure the fall itself: compared with a baseline that fell as they are (Table
# IV's runs all end in a fall). Every other KPI of a baseline that fell in any run averages
# a walk with a fall: its relative change is not computed (n/a, with the fall count).
FALL_KPIS = ("fell", "fall_time", "cmd_speed_at_fall")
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


def kpi_float(value: Any) -> float:
    """A KPI value of a run (a float, or a string read back from runs.csv); NaN if none."""
    try:
        return float(value) if value not in (None, "") else math.nan
    except ValueError:
        return math.nan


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


def baseline_list(bases: dict[str, Any] | list[dict[str, Any]] | None) -> list[dict[str, Any]]:
    """The baseline entries of a scenario as a list (one entry, several, or none)."""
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
        baseline_list(bases),
        key=lambda b: BASELINES.index(b["combo"]) if b["combo"] in BASELINES else len(BASELINES),
    )
    if kpi not in BETTER:
        return strongest(bases, "h_rmse")
    ok = [b for b in bases if comparable(b, kpi) and math.isfinite(kpi_float(b[f"{kpi}_mean"]))]
    if not ok:
        return None
    return max(ok, key=lambda b: BETTER[kpi] * kpi_float(b[f"{kpi}_mean"]))  # first max wins


def relative_change(entry: dict[str, Any], baseline: dict[str, Any] | None, kpi: str) -> float:
    """(KPI - KPI_base) / |KPI_base| of the means; NaN without a comparable baseline."""
    if baseline is None or not comparable(baseline, kpi):
        return math.nan
    b, v = kpi_float(baseline[f"{kpi}_mean"]), kpi_float(entry[f"{kpi}_mean"])
    if b == 0.0 or math.isnan(b):
        return math.nan
    return (v - b) / abs(b)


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
        fell = [kpi_float(r.get("fell")) for r in rs]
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
