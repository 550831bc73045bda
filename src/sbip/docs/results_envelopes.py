"""The sections of docs/RESULTS.md from ``sbip experiment envelope``'s folders
(``results/envelope_*/envelope.json``): the goal's verdicts and one grid per slice and
combination."""

from __future__ import annotations

import json

from sbip.docs.results_files import ROBOTS, ROOT, machine, run_context
from sbip.experiments.definitions import BASELINES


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
        command = run_context(folder.name).get("command") or "sbip experiment envelope"
        section = [
            f"## Envelope: {ROBOTS.get(tables['robot'], tables['robot'])} "
            f"(grid `{tables['grid']}`)\n",
            f"Command: `{command}` (grid in `config/experiments/envelope.toml`; "
            f"{machine(run_context(folder.name))})\n",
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
