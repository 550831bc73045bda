"""Write docs/RESULTS.md and the README's status from the outputs in results/.

.venv/bin/python tools/make_results.py            # after experiments or benchmarks
.venv/bin/python tools/make_results.py --check    # exit 1 if a generated doc is out of date

Every figure the generated text quotes comes from a file the code wrote: the experiments'
``results/<name>/summary.json`` (with ``context.json``: date, commit, machine) and the
benchmarks' ``results/bench/*.json`` (``sbip bench ... --out``, with machine and load).
``docs/results_discussion.md`` writes its figures as references, ``{{EXPERIMENT SELECTOR
KEY FORMAT}}``, and its claims about every run as ``{{check EXPERIMENTS SELECTOR
walks|falls}}``, expanded here (see :func:`figure`, :func:`claim`). Any other document
(README.md, docs/*.md, docs/perf/*.md, services/*/README.md) quotes figures of one JSON
file through a template block, ``<!-- figures from results/bench/x.json ... -->``
(:mod:`sbip.docs.template`), expanded here too: a new benchmark table needs its file and a
block, no code.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import re
import sys
import textwrap
import tomllib
from pathlib import Path

from sbip.docs import template as doc_template
from sbip.docs.generated import write_or_check
from sbip.experiments.paper import (
    BASELINES,
    baselines,
    fall_count,
    relative_change,
    relative_text,
    strongest,
    summary_markdown,
)

ROOT = Path(__file__).resolve().parent.parent

PAPER_T3 = {  # relative change SC+SP vs RC+RP: h_rmse, l_rmse, slip, CoT (63)
    ("anymal_c", "rigid"): (3, 4, 0.1, 1),
    ("anymal_c", "soft_anymal"): (-12, -36, 3.6, -10),
    ("solo12", "rigid"): (0.9, 0.6, -0.4, 1),
    ("solo12", "soft_solo"): (-10, -50, 1, -58),
}


def num(x: float) -> str:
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


PAPER_T4 = {"soft_anymal": (0.9, 0.5), "table4_t2": (0.6, 0.4)}  # SC+SP, RC+RP [m/s]
PAPER_T5 = {0.0: (-69, -80, -27), 5.0: (-29, -58, -25), 10.0: (-13, 3, -10)}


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


ABLATIONS = {
    # folder prefix under results/: (config file, what it is)
    "ablation_rp_stance_feet": (
        "config/ablations/rp_stance_feet.toml",
        "RP planning on the plane under the last stance feet (a contact plane that sinks "
        "with the feet, without the estimator's filter or any penetration term) instead "
        "of the undeformed initial plane",
    ),
    "ablation_wbc_full_regularization": (
        "config/ablations/wbc_full_regularization.toml",
        "sigma of (32) on the whole reduced Hessian, as printed (`wbc.regularization = "
        '"full"`), instead of on the task null space only',
    ),
}


def fall_speeds(summary: list[dict]) -> list[str]:
    rows = ["| terrain | combo | runs | commanded speed at the fall [m/s] |", "|---|---|---|---|"]
    for e in summary:
        rows.append(
            f"| {e['terrain']} | {e['combo']} | {e['runs']} | "
            f"{e['cmd_speed_at_fall_mean']:.2f} ± {e['cmd_speed_at_fall_std']:.2f} |"
        )
    return ["\n".join(rows), ""]


def ablations() -> list[str]:
    """One section per ablation run folder (results/<prefix>_<experiment>/)."""
    parts = []
    for prefix, (config, what) in ABLATIONS.items():
        for name in ("table3", "fig8", "table4", "table5"):
            folder = ROOT / "results" / f"{prefix}_{name}"
            path = folder / "summary.json"
            if not path.is_file():
                continue
            summary = json.loads(path.read_text())
            combos = ",".join(sorted({e["combo"] for e in summary}))
            parts.append(
                "\n".join(
                    [
                        f"## Ablation: {name} with {what}\n",
                        f"Command: `sbip experiment {name} --runs 3 --combos {combos} "
                        f"--config {config} --out results/{folder.name}`\n",
                        "Absolute values, mean ± std over the runs (compare with the "
                        f"{name} section above):\n",
                        absolute(summary),
                        "",
                        *(fall_speeds(summary) if name == "table4" else []),
                    ]
                )
            )
    return parts


def _envelope_grid(tables: dict, sl: dict, combo: str, relative: bool = False) -> str:
    """One combination of one envelope slice as a table: a row per y value, a column per
    x value, each cell ``h/l`` RMSE [m/s] when every run walked (``relative``: their
    change against RC+RP*, with the baseline), else ``fell n/m``."""
    x, y = tables["axes"]
    m = sl["combos"][combo]

    def rel(k: str, i: int, j: int) -> str:
        v, base = m[f"{k}_rel"][i][j], m[f"{k}_base"][i][j]
        return "n/a" if v is None else f"{v * 100:+.0f} % vs {base}"

    rows = [f"| {y} \\ {x} | " + " | ".join(f"{v:g}" for v in tables[x]) + " |"]
    rows.append("|---|" + "---|" * len(tables[x]))
    for i, yv in enumerate(tables[y]):
        cells = []
        for j in range(len(tables[x])):
            runs, falls = m["runs"][i][j], m["falls"][i][j]
            if not runs:
                cells.append("not run")
            elif falls:
                cells.append(f"fell {falls:.0f}/{runs}")
            elif relative:
                cells.append(f"{rel('h_rmse', i, j)} / {rel('l_rmse', i, j)}")
            else:
                cells.append(f"{m['h_rmse'][i][j]:.3f}/{m['l_rmse'][i][j]:.3f}")
        rows.append(f"| {yv:g} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _goal_lines(goal: dict) -> list[str]:
    def cells(failing: list[dict]) -> str:
        return "; ".join(
            f"kp {c['kp']:g}, kd {c['kd']:g}, heading {c['heading_deg']:g}"
            + (f" (l_RMSE {c['l_rmse']:.3f})" if c.get("l_rmse") is not None else "")
            for c in failing
        )

    walk = (
        f"- SC+SP walks every run on kp >= {goal['kp_min']:g} N/m with kd >= "
        f"{goal['kd_min']:g} N s/m at {goal['speed']:g} m/s (flat; the goal asks 10 s, these "
        f"runs last {goal['duration']:g} s): **{goal['walk']}** ({goal['walk_cells']} cells run"
    )
    walk += f"; falls on {cells(goal['walk_failing'])})." if goal["walk_failing"] else ")."
    lat = (
        f"- SC+SP lateral velocity RMSE <= {goal['l_rmse_max']:g} m/s on "
        f"{goal['l_rmse_incline_deg']:g} deg slopes at every heading: **{goal['l_rmse']}** "
        f"({goal['l_rmse_cells']} cells run"
    )
    lat += f"; missed on {cells(goal['l_rmse_failing'])})." if goal["l_rmse_failing"] else ")."
    return [walk, lat]


def envelopes() -> list[str]:
    """One section per ``sbip experiment envelope`` folder (results/envelope_*)."""
    parts = []
    for path in sorted((ROOT / "results").glob("envelope_*/envelope.json")):
        tables = json.loads(path.read_text())
        folder = path.parent
        command = _context(folder.name).get("command") or "sbip experiment envelope"
        section = [
            f"## Envelope: {ROBOTS.get(tables['robot'], tables['robot'])} "
            f"(grid `{tables['grid']}`)\n",
            f"Command: `{command}` (grid in `config/experiments/envelope.toml`; "
            f"{_machine(_context(folder.name))})\n",
            "Per cell: heading/lateral velocity RMSE [m/s] when every run walked its "
            f"{tables['duration']:g} s, else the runs that fell.\n",
            *_goal_lines(tables["goal"]),
            "",
        ]
        for sl in tables["slices"]:
            fixed = ", ".join(f"{k} {v:g}" for k, v in sl["fixed"].items())
            for combo in sl["combos"]:
                section += [f"{combo}, {fixed}:\n", _envelope_grid(tables, sl, combo), ""]
            for combo in (c for c in sl["combos"] if c not in BASELINES):
                section += [
                    f"{combo} h/l RMSE against RC+RP*, {fixed} (n/a: both baselines fell):\n",
                    _envelope_grid(tables, sl, combo, relative=True),
                    "",
                ]
        for png in sorted(folder.glob("envelope*.png")):
            section.append(f"![{png.stem}](../results/{folder.name}/{png.name})\n")
        parts.append("\n".join(section))
    return parts


def state_estimator() -> list[str]:
    """The proprioceptive state estimator's validation (results/state_estimator)."""
    path = ROOT / "results" / "state_estimator" / "summary.json"
    if not path.is_file():
        return [
            "## State estimator\n\nNot run yet in this revision "
            "(`sbip experiment state_estimator`).\n"
        ]
    summary = json.loads(path.read_text())
    t = summary["targets"]
    rows = [
        "| robot | terrain | runs | falls | v RMSE [m/s] mean (max) | target | rigid model v RMSE | "
        "soft model gain | height err max [cm] | yaw drift max [deg] | NEES (3 dof) | met |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in summary["conditions"]:
        soft = c["terrain"] != "rigid"
        rows.append(
            f"| {c['robot']} | {c['terrain']} | {c['runs']} | {c['fell']} | "
            f"{c['velocity_rmse_mean']:.4f} ({c['velocity_rmse_max']:.4f}) | "
            f"<= {c['velocity_rmse_target']:g} | {c['rigid_model_velocity_rmse_mean']:.4f} | "
            f"{c['soft_model_gain'] * 100:+.0f} %{' (>= +30 %)' if soft else ''} | "
            f"{c['height_error_max'] * 100:.2f} | {c['yaw_drift_deg_max']:.2f} | "
            f"{c['nees_mean']:.2f} | {'yes' if c['met'] else '**no**'} |"
        )
    return [
        "\n".join(
            [
                "## State estimator\n",
                "Command: `sbip experiment state_estimator` (SC+SP, `--noise`, "
                f"{summary['duration']:g} s walks at 0.15 m/s, planner, WBC and terrain "
                "estimator fed by `state/estimate` with the soft contact model; 3 seeds). "
                "The rigid contact model is scored by re-running the state service's tick "
                'with `contact_model = "rigid"` on the same recorded sensor data. '
                f"Targets: height error <= {t['height_error'] * 100:g} cm and yaw drift <= "
                f"{t['yaw_drift_deg']:g} deg after the walk; on soft ground the soft model's "
                f"velocity RMSE at least {t['soft_model_gain'] * 100:g} % below the rigid one's.\n",
                *rows,
                "",
            ]
        )
    ]


AGAINST_STAR = (
    "against RC+RP*, the stronger of the two baselines on each KPI (RC+RP plans on the "
    "undeformed initial plane, the paper's literal baseline; RC+RPcp on the contact plane "
    "under its last stance feet; each cell names the one it was; n/a when both fell)"
)


def results_md() -> str:
    """The text of docs/RESULTS.md."""
    parts = [Path(ROOT / "docs" / "results_intro.md").read_text()]
    for name in ("table3", "fig8", "table4", "table5"):
        path = ROOT / "results" / name / "summary.json"
        if not path.is_file():
            parts.append(
                f"## {name}\n\nNot run yet in this revision "
                f"(`sbip experiment {name} --runs 3 --out results/{name}`).\n"
            )
            continue
        summary = json.loads(path.read_text())
        runs_md = summary_markdown(name, summary)
        section = [
            f"## {name}\n",
            f"Command: `sbip experiment {name} --runs 3 --out results/{name}`\n",
        ]
        if name == "table3":
            section += [
                f"Relative change of SC+SP {AGAINST_STAR}, ours beside the paper's "
                "Table III. CoT here is the inverse of (63) as printed (sum of squared "
                "torques per metre of progress, lower is better), the reading under "
                "which the paper's negative CoT changes are improvements.\n",
                table3(summary),
                "",
            ]
        if name == "table4":
            section += [
                "Commanded speed at the first base or knee contact, ours beside the "
                "paper's Table IV (mean ± std over the runs; each run lasts until the "
                "fall or 130 s).\n",
                table4(summary),
                "",
            ]
        if name == "table5":
            section += [
                "SOLO12 on the foam-like terrain (kp 1000, kd 20: our choice of "
                f"damping), relative change of SC+SP {AGAINST_STAR} beside the paper's "
                "Table V (which comes from hardware experiments).\n",
                table5(summary),
                "",
            ]
        section += [
            "Absolute values, mean ± std over the runs:\n",
            absolute(summary),
            "",
            "<details><summary>generated table</summary>\n",
            runs_md,
            "</details>\n",
        ]
        for png in sorted((ROOT / "results" / name).glob("*.png")):
            section.append(f"![{png.stem}](../results/{name}/{png.name})\n")
        parts.append("\n".join(section))
    parts += ablations()
    parts += envelopes()
    parts += state_estimator()
    discussion = Path(ROOT / "docs" / "results_discussion.md").read_text()
    discussion = re.sub(r"<!--.*?-->\n*", "", discussion, flags=re.S)  # notes for its editors
    parts.append(expand_figures(discussion))
    return "\n\n".join(parts)


# ---- figures quoted in prose: references expanded from the summaries -----------------------

FIGURE = re.compile(r"\{\{([^{}]+)\}\}")
ROBOTS = {"anymal_c": "ANYmal C", "solo12": "SOLO12"}


def load_summary(name: str) -> list[dict] | None:
    path = ROOT / "results" / name / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _select(summary: list[dict], selector: str) -> list[dict]:
    """Entries matching ``robot/terrain/combo[@incline]`` (fnmatch patterns)."""
    where, _, incline = selector.partition("@")
    parts = where.split("/")
    if len(parts) != 3:
        raise ValueError(f"selector {selector!r} is not robot/terrain/combo[@incline]")
    out = []
    for e in summary:
        values = (e["robot"], e["terrain"], e["combo"])
        if all(fnmatch.fnmatchcase(v, pat) for v, pat in zip(values, parts, strict=True)) and (
            not incline or float(incline) == float(e["incline_deg"])
        ):
            out.append(e)
    return out


def _one(e: dict, key: str, fmt: str, summary: list[dict]) -> tuple[float, str]:
    if fmt == "pct":  # a relative change, as the tables print it (n/a against a fall)
        kpi = key.removesuffix("_rel")
        bases = baselines(summary).get((e["robot"], e["terrain"], e["incline_deg"]), [])
        rel = relative_change(e, strongest(bases, kpi), kpi)
        return rel, relative_text(e, bases, kpi)
    if fmt.startswith("±"):  # mean ± std of the KPI
        spec = fmt[1:]
        return e[f"{key}_mean"], f"{e[f'{key}_mean']:{spec}} ± {e[f'{key}_std']:{spec}}"
    if fmt == "falls":  # runs that fell, of the runs
        n = round(e["fell_mean"] * e["runs"])
        return n, f"{n} of {e['runs']}"
    v = e[key]
    return v, f"{v:{fmt}}"


def figure(ref: str) -> str:
    """The text of one reference ``EXPERIMENT SELECTOR KEY FORMAT``.

    EXPERIMENT is a folder of results/ (``table3``, ``ablation_rp_stance_feet_fig8``);
    SELECTOR ``robot/terrain/combo[@incline]`` with fnmatch patterns; KEY a summary key
    (``h_rmse_mean``, ``h_rmse_rel``, ``fall_time_mean``; the KPI name for ``±`` and
    ``falls``); FORMAT a format spec (``.3f``), ``pct`` (relative change, ``-95 %``),
    ``±.2f`` (mean ± std) or ``falls`` (``3 of 3``). Several matching entries give the
    range: ``0.046-0.060``, ``+11 % to +53 %``.
    """
    words = ref.split()
    if words[:1] == ["check"]:
        return claim(ref)
    if len(words) != 4:
        raise ValueError(f"{{{{{ref}}}}}: want EXPERIMENT SELECTOR KEY FORMAT")
    name, selector, key, fmt = words
    summary = load_summary(name)
    if summary is None:
        raise ValueError(f"{{{{{ref}}}}}: no results/{name}/summary.json")
    entries = _select(summary, selector)
    if not entries:
        raise ValueError(f"{{{{{ref}}}}}: no entry of results/{name} matches {selector}")
    values = sorted((_one(e, key, fmt, summary) for e in entries), key=lambda vt: vt[0])
    texts = list(dict.fromkeys(t for _, t in values))
    if len(texts) == 1:
        return texts[0]
    if fmt.startswith("±") or fmt == "falls":
        raise ValueError(f"{{{{{ref}}}}}: {len(entries)} entries match; {fmt} needs one")
    return f"{texts[0]} to {texts[-1]}" if fmt == "pct" else f"{texts[0]}-{texts[-1]}"


def claim(ref: str) -> str:
    """``check EXPERIMENTS SELECTOR walks|falls``: a claim of the prose about every run.

    EXPERIMENTS is a comma-separated list of results/ folders. ``walks``: no run of any
    matching entry fell; ``falls``: every run of every matching entry fell. Expands to
    nothing when the claim holds; ValueError (the generator fails) when it does not."""
    words = ref.split()
    if len(words) != 4 or words[3] not in ("walks", "falls"):
        raise ValueError(f"{{{{{ref}}}}}: want check EXPERIMENTS SELECTOR walks|falls")
    _, names, selector, what = words
    entries = []
    for name in names.split(","):
        summary = load_summary(name)
        if summary is None:
            raise ValueError(f"{{{{{ref}}}}}: no results/{name}/summary.json")
        entries += [(name, e) for e in _select(summary, selector)]
    if not entries:
        raise ValueError(f"{{{{{ref}}}}}: no entry matches {selector}")
    for name, e in entries:
        n = round(e["fell_mean"] * e["runs"])
        if (what == "walks" and n != 0) or (what == "falls" and n != e["runs"]):
            raise ValueError(
                f"{{{{{ref}}}}} is false: {name} {e['robot']}/{e['terrain']}/{e['combo']} "
                f"@{e['incline_deg']:g} fell in {n} of {e['runs']} runs"
            )
    return ""


def expand_figures(text: str) -> str:
    """``text`` with every ``{{...}}`` reference replaced by its figure."""
    return FIGURE.sub(lambda m: figure(m.group(1).strip()), text)


# ---- the README's status, from the latest results and benchmark files ---------------------


def markers(name: str) -> tuple[str, str]:
    """The lines around a generated block ``name`` in a Markdown file."""
    return (
        f"<!-- {name}: generated by tools/make_results.py from results/; do not edit -->",
        f"<!-- {name}: end -->",
    )


STATUS_BEGIN, STATUS_END = markers("status")
STATUS_EXPERIMENTS = ("table3", "fig8", "table5")  # fixed-speed walks


def _context(name: str) -> dict:
    path = ROOT / "results" / name / "context.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _terrain_label(terrain: str, incline: float) -> str:
    presets = tomllib.loads((ROOT / "config" / "terrains" / "presets.toml").read_text())
    p = presets.get(terrain, {})
    label = (
        "rigid ground"
        if terrain == "rigid"
        else f"{terrain} (kp {p.get('kp', 0):g}, kd {p.get('kd', 0):g})"
    )
    return label + (f" at {incline:g} deg" if incline else "")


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
                where = _terrain_label(e["terrain"], incline)
                falls.append(f"{who} on {where} ({n_fell} of {e['runs']} runs{at}; {name})")

    def where(terrain: str, inclines: list[float]) -> str:
        label = _terrain_label(terrain, 0.0)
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


def bench_reports() -> dict[str, dict]:
    """results/bench/*.json by file stem (``sbip bench ... --out``)."""
    folder = ROOT / "results" / "bench"
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}


def _machine(ctx: dict) -> str:
    from sbip.bench.context import context_line

    return context_line(ctx)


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
    return f"{head}{body} ({_machine(ctx)})"


def _realtime_lines(reports: dict[str, dict]) -> list[str]:
    lines = [_stack_line(stem, r) for stem, r in reports.items() if r.get("bench") == "stack"]
    if not lines:
        return ["- **Realtime**: no `sbip bench stack` file in results/bench/."]
    return [
        "- **The whole stack** (`sbip bench stack --out results/bench/...`, ANYmal C SC+SP; "
        "realtime depends on the machine and its load, quoted with each):",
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
        parts[-1] = f"`{stem}`: {parts[-1]} ({_machine(r['context'])})"
    if not parts:
        return []
    return ["- **Component timings** (`sbip bench ... --out results/bench/...`):"] + [
        f"  - {p}" for p in parts
    ]


def readme_status() -> str:
    """The README's status block: what works and what does not, from results/."""
    ctx = _context("table3")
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
        *_component_line(reports),
        STATUS_END,
    ]
    return "\n".join(_wrap(line) for line in lines)


def _wrap(line: str, width: int = 90) -> str:
    """A Markdown line wrapped at ``width`` (list items indented under their text)."""
    if len(line) <= width or line.startswith("<!--"):
        return line
    indent = " " * (len(line) - len(line.lstrip(" -")))
    return textwrap.fill(
        line, width, subsequent_indent=indent, break_long_words=False, break_on_hyphens=False
    )


def with_block(text: str, block: str, begin: str = STATUS_BEGIN, end: str = STATUS_END) -> str:
    """``text`` with the lines from ``begin`` to ``end`` replaced by ``block``."""
    if begin not in text or end not in text:
        raise ValueError(f"markers {begin!r} ... {end!r} not found")
    head, _, rest = text.partition(begin)
    _, _, tail = rest.partition(end)
    return head + block + tail


# ---- the planner README's tables: benchmark and model comparison files ---------------------

PLANNER_README = ROOT / "services" / "planner" / "README.md"


def mpc_bench_block() -> str:
    begin, end = markers("mpc-bench")
    path = ROOT / "results" / "bench" / "mpc.json"
    if not path.is_file():
        return f"{begin}\nNo `results/bench/mpc.json` yet (`sbip bench mpc --out ...`).\n{end}"
    r = json.loads(path.read_text())
    rows = [
        f"`{r['context']['command']}`, {ROBOTS.get(r['robot'], r['robot'])}, {r['ticks']} "
        f"ticks per case, on {_machine(r['context'])} [us]:",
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
    return "\n".join([begin, *(_wrap(r) if not r.startswith("|") else r for r in rows), end])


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
    return "\n".join([begin, *(_wrap(r) if not r.startswith("|") else r for r in rows), end])


# Documents with template blocks (sbip.docs.template): figures from a named JSON file.
TEMPLATE_DOCS = ("README.md", "docs/*.md", "docs/perf/*.md", "services/*/README.md")


def template_docs() -> list[Path]:
    """The Markdown files that may hold template blocks."""
    return sorted({p for pattern in TEMPLATE_DOCS for p in ROOT.glob(pattern)})


def generated() -> dict[Path, str]:
    """Each generated document and the text it should have now."""
    readme = ROOT / "README.md"
    planner = PLANNER_README.read_text()
    for name, block in (
        ("mpc-bench", mpc_bench_block),
        ("compare-vertical", compare_vertical_block),
    ):
        begin, end = markers(name)
        planner = with_block(planner, block(), begin, end)
    docs = {
        ROOT / "docs" / "RESULTS.md": results_md(),
        readme: with_block(readme.read_text(), readme_status()),
        PLANNER_README: planner,
    }
    for path in template_docs():
        text = docs.get(path) or path.read_text()
        if doc_template.has_blocks(text):
            docs[path] = doc_template.expand(text, ROOT, str(path.relative_to(ROOT)))
    return docs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if a generated doc differs"
    )
    args = p.parse_args(argv)
    try:
        docs = generated()
    except ValueError as exc:
        print(f"make_results: {exc}", file=sys.stderr)
        return 2
    return write_or_check(docs, ".venv/bin/python tools/make_results.py", args.check)


if __name__ == "__main__":
    sys.exit(main())
