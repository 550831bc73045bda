"""The sections of docs/RESULTS.md: per paper experiment its tables beside the paper's,
the ablations, the envelopes, the state estimator, then the discussion with its figures
expanded."""

from __future__ import annotations

import json
import re
from pathlib import Path

from sbip.docs.results_envelopes import envelopes
from sbip.docs.results_figures import expand_figures
from sbip.docs.results_files import ROOT
from sbip.docs.results_tables import absolute, fall_speeds, table3, table4, table5
from sbip.experiments.tables import summary_markdown

ABLATIONS = {
    # folder prefix under results/: (config file, what it is)
    "ablation_rp_stance_feet": (
        "config/ablations/rp_stance_feet.toml",
        "RP planning on the plane under the last stance feet (a contact plane that sinks "
        "with the feet, without the estimator's filter or any penetration term) instead "
        "of the undeformed initial plane",
    ),
    "ablation_rp_stand_plane": (
        "config/ablations/rp_stand_plane.toml",
        "RP planning on the plane under the feet at the last tick before the first step "
        "(the settled stand) instead of at the first tick, where the feet were dropped",
    ),
    "ablation_touchdown_above": (
        "config/ablations/touchdown_above.toml",
        "swing feet aiming 2.5 cm above the estimated plane (`planner.touchdown_depth = "
        "-0.025`), as the authors' public code does, instead of 2.5 cm below it",
    ),
    "ablation_wbc_full_regularization": (
        "config/ablations/wbc_full_regularization.toml",
        "sigma of (32) on the whole reduced Hessian, as printed (`wbc.regularization = "
        '"full"`), instead of on the task null space only',
    ),
    "ablation_wbc_400hz": (
        "config/ablations/wbc_400hz.toml",
        "every combination's WBC (and the soft contact task's dt, 0.0025 s) at 400 Hz, the "
        "authors' rate, instead of 200 Hz",
    ),
    "ablation_wbc_1khz": (
        "config/ablations/wbc_1khz.toml",
        "every combination's WBC (and the soft contact task's dt, 0.001 s) at 1 kHz instead "
        "of 200 Hz",
    ),
    "ablation_wbc_contact_fixed": (
        "config/ablations/wbc_contact_fixed.toml",
        "the soft WBC's contact model at the kp, kd of the authors' public controller "
        'configuration (`wbc.terrain_source = "fixed"`: ANYmal C 5000 N/m, 100 N s/m; '
        "SOLO12 1000, 1000) instead of the terrain's",
    ),
    "ablation_wbc_history_measured": (
        "config/ablations/wbc_history_measured.toml",
        "a touching-down foot's soft-contact history (56)-(57) from its measured depth and "
        'sinking rate (`wbc.history_init = "measured"`) instead of zero',
    ),
    "ablation_wbc_history_every_tick": (
        "config/ablations/wbc_history_every_tick.toml",
        "every stance foot's soft-contact history (56)-(57) from its measured depth and "
        'sinking rate at every tick (`wbc.history_source = "measured"`) instead of the '
        "task's own last two solutions",
    ),
    "ablation_wbc_history_rate": (
        "config/ablations/wbc_history_rate.toml",
        "a touching-down foot's soft-contact history (56)-(57) from its measured sinking rate "
        'at zero depth (`wbc.history_init = "rate"`) instead of zero',
    ),
    "ablation_wbc_history_rate_fade": (
        "config/ablations/wbc_history_rate_fade.toml",
        "that rate-seeded history and the force modulation (50) ramped over 40 ms after "
        "touchdown and before lift-off, F_max too",
    ),
}
AGAINST_STAR = (
    "against RC+RP*, the stronger of the two baselines on each KPI (RC+RP plans on the "
    "undeformed initial plane, the paper's literal baseline; RC+RPcp on the contact plane "
    "under its last stance feet; each cell names the one it was; n/a when both fell)"
)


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


def _paper_table(name: str, summary: list[dict]) -> list[str]:
    """The lines of an experiment's section that set its table beside the paper's (none
    for fig8, a figure)."""
    if name == "table3":
        return [
            f"Relative change of SC+SP {AGAINST_STAR}, ours beside the paper's "
            "Table III. CoT here is the inverse of (63) as printed (sum of squared "
            "torques per metre of progress, lower is better), the reading under "
            "which the paper's negative CoT changes are improvements.\n",
            table3(summary),
            "",
        ]
    if name == "table4":
        return [
            "Commanded speed at the first base or knee contact, ours beside the "
            "paper's Table IV (mean ± std over the runs; each run lasts until the "
            "fall or 130 s).\n",
            table4(summary),
            "",
        ]
    if name == "table5":
        return [
            "SOLO12 on the foam-like terrain (kp 1000, kd 20: our choice of "
            f"damping), relative change of SC+SP {AGAINST_STAR} beside the paper's "
            "Table V (which comes from hardware experiments).\n",
            table5(summary),
            "",
        ]
    return []


def experiment_section(name: str) -> str:
    """The section of one paper experiment (results/<name>/): the command, its table
    beside the paper's, the absolute values, the generated table and the plots."""
    path = ROOT / "results" / name / "summary.json"
    if not path.is_file():
        return (
            f"## {name}\n\nNot run yet in this revision "
            f"(`sbip experiment {name} --runs 3 --out results/{name}`).\n"
        )
    summary = json.loads(path.read_text())
    section = [
        f"## {name}\n",
        f"Command: `sbip experiment {name} --runs 3 --out results/{name}`\n",
        *_paper_table(name, summary),
        "Absolute values, mean ± std over the runs:\n",
        absolute(summary),
        "",
        "<details><summary>generated table</summary>\n",
        summary_markdown(name, summary),
        "</details>\n",
    ]
    for png in sorted((ROOT / "results" / name).glob("*.png")):
        section.append(f"![{png.stem}](../results/{name}/{png.name})\n")
    return "\n".join(section)


def results_md() -> str:
    """The text of docs/RESULTS.md."""
    parts = [Path(ROOT / "docs" / "results_intro.md").read_text()]
    parts += [experiment_section(name) for name in ("table3", "fig8", "table4", "table5")]
    parts += ablations()
    parts += envelopes()
    parts += state_estimator()
    discussion = Path(ROOT / "docs" / "results_discussion.md").read_text()
    discussion = re.sub(r"<!--.*?-->\n*", "", discussion, flags=re.S)  # notes for its editors
    parts.append(expand_figures(discussion))
    return "\n\n".join(parts)
