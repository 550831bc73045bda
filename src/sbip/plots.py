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

from sbip.mcap_io import read_messages  # noqa: E402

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
