"""The paper's tables III, IV and V and the absolute KPIs of an experiment, ours beside
the paper's figures, as Markdown (from an experiment's ``summary.json`` entries)."""

from __future__ import annotations

import math

from sbip.experiments.definitions import BASELINES
from sbip.experiments.summary import baselines, fall_count
from sbip.experiments.tables import relative_text

PAPER_T3 = {  # relative change SC+SP vs RC+RP: h_rmse, l_rmse, slip, CoT (63)
    ("anymal_c", "rigid"): (3, 4, 0.1, 1),
    ("anymal_c", "soft_anymal"): (-12, -36, 3.6, -10),
    ("solo12", "rigid"): (0.9, 0.6, -0.4, 1),
    ("solo12", "soft_solo"): (-10, -50, 1, -58),
}
PAPER_T4 = {"soft_anymal": (0.9, 0.5), "table4_t2": (0.6, 0.4)}  # SC+SP, RC+RP [m/s]
PAPER_T5 = {0.0: (-69, -80, -27), 5.0: (-29, -58, -25), 10.0: (-13, 3, -10)}


def num(x: float) -> str:
    """A KPI as the tables print it: 4 significant digits, n/a for NaN or none."""
    return "n/a" if x is None or math.isnan(x) else f"{x:.4g}"


def _falls(entries: list[dict]) -> str:
    """``0/3 / 3/3 / 0/3``: the runs that fell, of each entry."""
    return " / ".join(f"{fall_count(e):.0f}/{e['runs']}" for e in entries)


def _fell_head(bases: list[dict]) -> str:
    return "fell (" + " / ".join([*(b["combo"] for b in bases), "SC+SP"]) + ")"


def table3(summary: list[dict]) -> str:
    by = {(e["robot"], e["terrain"], e["combo"]): e for e in summary}
    base = baselines(summary)
    heads = {_fell_head(b) for b in base.values()}
    head = heads.pop() if len(heads) == 1 else "fell (baselines / SC+SP)"
    rows = [
        f"| terrain - robot | runs | {head} | h_RMSE ours (paper) | "
        "l_RMSE ours (paper) | slip ours (paper) | CoT ours (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    for (robot, terrain), paper in PAPER_T3.items():
        sc, rc = by.get((robot, terrain, "SC+SP")), base.get((robot, terrain, 0.0))
        if sc is None or rc is None:
            continue
        cells = [
            f"{relative_text(sc, rc, k)} (paper {p:+g} %)"
            for k, p in zip(("h_rmse", "l_rmse", "slip", "cot_tau2"), paper, strict=True)
        ]
        fell = _falls([*rc, sc])
        rows.append(f"| {terrain} - {robot} | {sc['runs']} | {fell} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def table4(summary: list[dict]) -> str:
    by = {(e["terrain"], e["combo"]): e for e in summary}
    present = [c for c in BASELINES if any(e["combo"] == c for e in summary)]
    rows = [
        "| terrain | runs | SC+SP ours (paper) | "
        + " | ".join(f"{c} ours{' (paper)' if c == 'RC+RP' else ''}" for c in present)
        + " |",
        "|---|---|---|" + "---|" * len(present),
    ]

    def speed(e: dict) -> str:
        return f"{e['cmd_speed_at_fall_mean']:.2f} ± {e['cmd_speed_at_fall_std']:.2f} m/s"

    for terrain, (p_sc, p_rc) in PAPER_T4.items():
        sc = by.get((terrain, "SC+SP"))
        if sc is None or (terrain, "RC+RP") not in by:
            continue
        cells = [
            f"{speed(by[(terrain, c)])}{f' ({p_rc} m/s)' if c == 'RC+RP' else ''}"
            if (terrain, c) in by
            else "not run"
            for c in present
        ]
        rows.append(
            f"| {terrain} | {sc['runs']} | {speed(sc)} ({p_sc} m/s) | " + " | ".join(cells) + " |"
        )
    return "\n".join(rows)


def table5(summary: list[dict]) -> str:
    by = {(e["incline_deg"], e["combo"]): e for e in summary}
    base = {inc: b for (_, _, inc), b in baselines(summary).items()}
    heads = {_fell_head(b) for b in base.values()}
    head = heads.pop() if len(heads) == 1 else "fell (baselines / SC+SP)"
    rows = [
        f"| incline | {head} | h_RMSE ours (paper) | l_RMSE ours (paper) | CoT ours (paper) |",
        "|---|---|---|---|---|",
    ]
    for inc, paper in PAPER_T5.items():
        sc, rc = by.get((inc, "SC+SP")), base.get(inc)
        if sc is None or rc is None:
            continue
        cells = [
            f"{relative_text(sc, rc, k)} (paper {p:+g} %)"
            for k, p in zip(("h_rmse", "l_rmse", "cot_tau2"), paper, strict=True)
        ]
        rows.append(f"| {inc:g} deg | {_falls([*rc, sc])} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def absolute(summary: list[dict]) -> str:
    keys = (
        "h_rmse",
        "l_rmse",
        "slip",
        "slip_per_m",
        "cot_paper",
        "cot_tau2",
        "cot_mech",
        "mean_speed",
        "fell",
    )
    rows = [
        "| robot | terrain | combo | " + " | ".join(keys) + " |",
        "|---|---|---|" + "---|" * len(keys),
    ]
    for e in summary:
        rows.append(
            f"| {e['robot']} | {e['terrain']} | {e['combo']} | "
            + " | ".join(f"{num(e[f'{k}_mean'])} ± {num(e[f'{k}_std'])}" for k in keys)
            + " |"
        )
    return "\n".join(rows)


def fall_speeds(summary: list[dict]) -> list[str]:
    rows = ["| terrain | combo | runs | commanded speed at the fall [m/s] |", "|---|---|---|---|"]
    for e in summary:
        rows.append(
            f"| {e['terrain']} | {e['combo']} | {e['runs']} | "
            f"{e['cmd_speed_at_fall_mean']:.2f} ± {e['cmd_speed_at_fall_std']:.2f} |"
        )
    return ["\n".join(rows), ""]
