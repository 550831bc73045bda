"""PNG plots of the experiments: the Fig. 8 bar chart and analogues of Figs. 4, 5 and 6.

Figs. 4-5 of the paper show the commanded left-front joint torques and contact forces of
ANYmal C in four conditions; ours plot the torques applied by the emulator
(``sim/truth.tau_applied``) and the terrain forces it computed (``sim/truth.contact_forces``)
of the first foot in config order (LF for ANYmal C), from the seed-0 runs. Fig. 6 shows the
base position relative to the centre of the support polygon (the mean of the stance feet).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sbip.recording.mcap_io import read_messages  # noqa: E402

FIG8_KPIS = (
    ("h_rmse", "heading RMSE [m/s]"),
    ("l_rmse", "lateral RMSE [m/s]"),
    ("slip", "slip [m]"),
    ("cot_paper", "CoT (63) as printed (higher better)"),
)


def truth_series(mcap: str | Path) -> dict[str, np.ndarray]:
    """Time series of sim/truth fields of one recording."""
    rows = [m.decode() for m in read_messages(mcap, {"sim/truth"})]
    if not rows:
        return {}
    out = {"t": np.array([r["header"]["stamp"] for r in rows]) / 1e9}
    for key in ("tau_applied", "contact_forces", "foot_positions", "contact", "base_position"):
        out[key] = np.array([r[key] for r in rows])
    return out


def fig8_bars(summary: list[dict[str, Any]], path: Path) -> None:
    terrains = sorted({e["terrain"] for e in summary})
    combos = ["RC+RP", "SC+RP", "RC+SP", "SC+SP"]
    fig, axes = plt.subplots(1, len(FIG8_KPIS), figsize=(4 * len(FIG8_KPIS), 3.5))
    width = 0.8 / len(combos)
    for ax, (kpi, label) in zip(axes, FIG8_KPIS, strict=True):
        for j, combo in enumerate(combos):
            means, stds = [], []
            for terrain in terrains:
                e = next(
                    (e for e in summary if e["terrain"] == terrain and e["combo"] == combo), None
                )
                means.append(e[f"{kpi}_mean"] if e else math.nan)
                stds.append(e[f"{kpi}_std"] if e else 0.0)
            x = np.arange(len(terrains)) + (j - 1.5) * width
            ax.bar(x, means, width, yerr=stds, label=combo, capsize=2)
        ax.set_xticks(np.arange(len(terrains)), terrains)
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def four_conditions(rows: list[dict[str, Any]], robot: str) -> list[tuple[str, dict]]:
    """The seed-0 runs of (RC+RP, SC+SP) x (rigid, soft) of ``robot``."""
    picked = []
    for terrain_kind in ("rigid", "soft"):
        for combo in ("RC+RP", "SC+SP"):
            for r in rows:
                soft = r["terrain"] != "rigid"
                if (
                    r["robot"] == robot
                    and r["combo"] == combo
                    and r["seed"] == 0
                    and soft == (terrain_kind == "soft")
                ):
                    picked.append((f"{combo}, {terrain_kind}", r))
                    break
    return picked


def fig4_fig5(rows: list[dict[str, Any]], robot: str, out_dir: Path) -> None:
    picked = four_conditions(rows, robot)
    if not picked:
        return
    series = [(label, truth_series(r["mcap"])) for label, r in picked]
    for fname, key, labels, ylabel in (
        ("fig4_torques.png", "tau_applied", ("HAA", "HFE", "KFE"), "joint torque [N m]"),
        ("fig5_forces.png", "contact_forces", ("x", "y", "z"), "contact force [N]"),
    ):
        fig, axes = plt.subplots(len(series), 1, figsize=(8, 2.2 * len(series)), sharex=True)
        for ax, (label, s) in zip(np.atleast_1d(axes), series, strict=True):
            if not s:
                continue
            data = s[key][:, :3] if key == "tau_applied" else s[key][:, 0, :]
            for i, name in enumerate(labels):
                ax.plot(s["t"], data[:, i], lw=0.8, label=name)
            ax.set_title(f"{robot} first leg, {label}", fontsize=9)
            ax.set_ylabel(ylabel, fontsize=8)
        np.atleast_1d(axes)[0].legend(fontsize=7, ncol=3)
        np.atleast_1d(axes)[-1].set_xlabel("t [s]")
        fig.tight_layout()
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)


def fig6_support(rows: list[dict[str, Any]], robot: str, out_dir: Path) -> None:
    picked = [(lab, r) for lab, r in four_conditions(rows, robot) if lab.endswith("soft")]
    if not picked:
        return
    fig, axes = plt.subplots(1, len(picked), figsize=(4 * len(picked), 4), sharey=True)
    for ax, (label, r) in zip(np.atleast_1d(axes), picked, strict=True):
        s = truth_series(r["mcap"])
        if not s:
            continue
        c = s["contact"].astype(float)
        n = np.maximum(c.sum(axis=1, keepdims=True), 1.0)
        centre = (s["foot_positions"][:, :, :2] * c[:, :, None]).sum(axis=1) / n
        rel = s["base_position"][:, :2] - centre
        ax.scatter(rel[:, 0], rel[:, 1], s=1, alpha=0.4)
        ax.set_title(
            f"{label}: mean ({rel[:, 0].mean():+.3f}, {rel[:, 1].mean():+.3f}) m", fontsize=9
        )
        ax.set_xlabel("x base - support centre [m]")
        ax.set_aspect("equal", adjustable="datalim")
    np.atleast_1d(axes)[0].set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(out_dir / "fig6_support_polygon.png", dpi=110)
    plt.close(fig)


def experiment_plots(name: str, rows: list[dict], summary: list[dict], out_dir: Path) -> None:
    """Write the PNGs of one experiment into ``out_dir``."""
    if name == "fig8":
        fig8_bars(summary, out_dir / "fig8.png")
    if name == "table3":
        fig4_fig5(rows, "anymal_c", out_dir)
        fig6_support(rows, "anymal_c", out_dir)


ENVELOPE_PANELS = (
    ("falls", "runs that fell", "Reds"),
    ("h_rmse", "heading RMSE [m/s] (walked)", "viridis"),
    ("l_rmse", "lateral RMSE [m/s] (walked)", "viridis"),
)


def envelope_png_name(fixed: dict[str, float], slices: int) -> str:
    """``envelope.png`` for a grid of one slice, else one name per slice."""
    if slices == 1:
        return "envelope.png"
    return (
        "envelope-" + "-".join(f"{k.removesuffix('_deg')}{v:g}" for k, v in fixed.items()) + ".png"
    )


def envelope_heatmaps(tables: dict[str, Any], out_dir: Path) -> list[Path]:
    """One PNG per slice of an envelope (``sbip.experiments.envelope.envelope_tables``): a row per
    combination, panels walk/fall (the runs that fell of the runs) and h/l RMSE of the
    cells that walked every run (blank where a run fell), over its two grid axes."""
    x_name, y_name = tables["axes"]
    xs, ys = tables[x_name], tables[y_name]
    paths = []
    for sl in tables["slices"]:
        combos = sl["combos"]
        # One RMSE colour scale per slice, over the cells that walked, so combos compare.
        walked_values = [
            v
            for m in combos.values()
            for key in ("h_rmse", "l_rmse")
            for row_v, row_f, row_n in zip(m[key], m["falls"], m["runs"], strict=True)
            for v, f, n in zip(row_v, row_f, row_n, strict=True)
            if n and f == 0 and v is not None and math.isfinite(v)
        ]
        vmax = max(walked_values, default=0.1)
        fig, axes = plt.subplots(
            len(combos),
            len(ENVELOPE_PANELS),
            figsize=(3.2 * len(ENVELOPE_PANELS) + 0.8, 2.4 * len(combos) + 0.8),
            squeeze=False,
        )
        for i, (combo, mats) in enumerate(combos.items()):
            runs = np.array(mats["runs"], float)
            falls = np.array(mats["falls"], float)
            walked = (falls == 0) & (runs > 0)
            for j, (key, label, cmap) in enumerate(ENVELOPE_PANELS):
                ax = axes[i][j]
                data = np.array(mats[key], float)
                if key == "falls":
                    shown = np.where(runs > 0, falls / np.maximum(runs, 1), np.nan)
                    im = ax.imshow(shown, cmap=cmap, vmin=0, vmax=1, origin="lower", aspect="auto")
                else:
                    shown = np.where(walked, data, np.nan)
                    im = ax.imshow(
                        shown, cmap=cmap, vmin=0, vmax=vmax, origin="lower", aspect="auto"
                    )
                for (r, c), v in np.ndenumerate(data):
                    if key == "falls" and runs[r, c] > 0:
                        text = f"{falls[r, c]:.0f}/{runs[r, c]:.0f}"
                    elif key != "falls" and walked[r, c] and math.isfinite(v):
                        text = f"{v:.3f}"
                    else:
                        text = "fell" if runs[r, c] > 0 and key != "falls" else ""
                    dark = key == "falls" and runs[r, c] > 0 and falls[r, c] / runs[r, c] > 0.5
                    color = "white" if dark else "black"
                    ax.text(c, r, text, ha="center", va="center", fontsize=7, color=color)
                ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], fontsize=7)
                ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys], fontsize=7)
                ax.set_xlabel(x_name, fontsize=8)
                ax.set_ylabel(y_name, fontsize=8)
                ax.set_title(f"{combo}: {label}", fontsize=8)
                fig.colorbar(im, ax=ax, shrink=0.8)
        fixed = ", ".join(f"{k} {v:g}" for k, v in sl["fixed"].items())
        fig.suptitle(
            f"{tables['robot']} envelope ({tables['duration']:g} s runs; {fixed})", fontsize=9
        )
        fig.tight_layout()
        path = out_dir / envelope_png_name(sl["fixed"], len(tables["slices"]))
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths
