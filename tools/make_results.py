"""Write docs/RESULTS.md from the experiment outputs in results/ (run after experiments).

.venv/bin/python tools/make_results.py
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from sbip.experiments import fall_count, relative_text, summary_markdown

ROOT = Path(__file__).resolve().parent.parent

PAPER_T3 = {  # relative change SC+SP vs RC+RP: h_rmse, l_rmse, slip, CoT (63)
    ("anymal_c", "rigid"): (3, 4, 0.1, 1),
    ("anymal_c", "soft_anymal"): (-12, -36, 3.6, -10),
    ("solo12", "rigid"): (0.9, 0.6, -0.4, 1),
    ("solo12", "soft_solo"): (-10, -50, 1, -58),
}


def num(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.4g}"


def table3(summary: list[dict]) -> str:
    rows = [
        "| terrain - robot | runs | fell (RC+RP / SC+SP) | h_RMSE ours (paper) | "
        "l_RMSE ours (paper) | slip ours (paper) | CoT ours (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    by = {(e["robot"], e["terrain"], e["combo"]): e for e in summary}
    for (robot, terrain), paper in PAPER_T3.items():
        sc, rc = by.get((robot, terrain, "SC+SP")), by.get((robot, terrain, "RC+RP"))
        if sc is None or rc is None:
            continue
        cells = [
            f"{relative_text(sc, rc, k)} ({p:+g} %)"
            for k, p in zip(("h_rmse", "l_rmse", "slip", "cot_tau2"), paper, strict=True)
        ]
        fell = f"{fall_count(rc):.0f}/{rc['runs']} / {fall_count(sc):.0f}/{sc['runs']}"
        rows.append(f"| {terrain} - {robot} | {sc['runs']} | {fell} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


PAPER_T4 = {"soft_anymal": (0.9, 0.5), "table4_t2": (0.6, 0.4)}  # SC+SP, RC+RP [m/s]
PAPER_T5 = {0.0: (-69, -80, -27), 5.0: (-29, -58, -25), 10.0: (-13, 3, -10)}


def table4(summary: list[dict]) -> str:
    rows = [
        "| terrain | runs | SC+SP ours (paper) | RC+RP ours (paper) |",
        "|---|---|---|---|",
    ]
    by = {(e["terrain"], e["combo"]): e for e in summary}
    for terrain, (p_sc, p_rc) in PAPER_T4.items():
        sc, rc = by.get((terrain, "SC+SP")), by.get((terrain, "RC+RP"))
        if sc and rc:
            rows.append(
                f"| {terrain} | {sc['runs']} | {sc['cmd_speed_at_fall_mean']:.2f} ± "
                f"{sc['cmd_speed_at_fall_std']:.2f} m/s ({p_sc} m/s) | "
                f"{rc['cmd_speed_at_fall_mean']:.2f} ± {rc['cmd_speed_at_fall_std']:.2f} m/s "
                f"({p_rc} m/s) |"
            )
    return "\n".join(rows)


def table5(summary: list[dict]) -> str:
    rows = [
        "| incline | fell (RC+RP / SC+SP) | h_RMSE ours (paper) | l_RMSE ours (paper) | "
        "CoT ours (paper) |",
        "|---|---|---|---|---|",
    ]
    by = {(e["incline_deg"], e["combo"]): e for e in summary}
    for inc, paper in PAPER_T5.items():
        sc, rc = by.get((inc, "SC+SP")), by.get((inc, "RC+RP"))
        if sc is None or rc is None:
            continue
        cells = [
            f"{relative_text(sc, rc, k)} ({p:+g} %)"
            for k, p in zip(("h_rmse", "l_rmse", "cot_tau2"), paper, strict=True)
        ]
        fell = f"{fall_count(rc):.0f}/{rc['runs']} / {fall_count(sc):.0f}/{sc['runs']}"
        rows.append(f"| {inc:g} deg | {fell} | " + " | ".join(cells) + " |")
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


def main() -> None:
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
                "Relative change of SC+SP against RC+RP, ours beside the paper's "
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
                "damping), relative change of SC+SP against RC+RP beside the paper's "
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
    parts.append(Path(ROOT / "docs" / "results_discussion.md").read_text())
    (ROOT / "docs" / "RESULTS.md").write_text("\n\n".join(parts))
    print("wrote docs/RESULTS.md")


if __name__ == "__main__":
    main()
