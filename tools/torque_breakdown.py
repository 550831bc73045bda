"""Where a run's squared joint torque goes: stance or swing, time since touchdown, joint,
slow or fast.

For every run listed in FOLDER/runs.csv (an ``sbip experiment`` output whose MCAPs are
still there), from the emulator's ground truth (``sim/truth``: applied torques, foot
contact) after the first second: the share of sum tau^2 spent by legs in stance and in
swing, the stance share by time since that foot's touchdown, the share per joint kind
(hip abduction, hip flexion, knee), and the fast share (tau minus its 5-tick moving mean,
squared). Figures are averaged over the seeds of each terrain and combination. A folder
given as FOLDER=SUFFIX appends SUFFIX to its RP combinations' names (an ablation folder
run with ``config/ablations/rp_stance_feet.toml``: RC+RP there is RC+RPcp).

Example:
    .venv/bin/python tools/torque_breakdown.py results/fig8 \\
        results/ablation_rp_stance_feet_fig8=cp --out results/torque_breakdown_fig8.json
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BINS_S = (0.0, 0.03, 0.1, 0.2, float("inf"))  # time since touchdown [s]
JOINTS = ("HAA", "HFE", "KFE")


def run_figures(path: Path, skip_s: float = 1.0) -> dict[str, float]:
    """The shares of one recording's sum tau^2 (see the module docstring)."""
    from sbip.analysis.kpi_mcap import load_streams

    truths = load_streams(path)["truths"]
    t = np.array([m["header"]["stamp"] for m in truths]) * 1e-9
    tau = np.array([m["tau_applied"] for m in truths])
    contact = np.array([m["contact"] for m in truths])
    keep = t > skip_s
    per_leg = (tau.reshape(len(t), 4, 3) ** 2).sum(axis=2)
    since = np.full((len(t), 4), -1.0)
    for leg in range(4):
        start = None
        for i in range(len(t)):
            if contact[i, leg] and (i == 0 or not contact[i - 1, leg]):
                start = t[i]
            if contact[i, leg] and start is not None:
                since[i, leg] = t[i] - start
    total = per_leg[keep].sum()
    stance = keep[:, None] & (since >= 0)
    out = {
        "tau2_per_tick": float(total / keep.sum()),
        "stance_share": float(per_leg[stance].sum() / total),
        "swing_share": float(per_leg[keep[:, None] & ~contact].sum() / total),
    }
    for lo, hi in zip(BINS_S[:-1], BINS_S[1:], strict=True):
        sel = stance & (since >= lo) & (since < hi)
        name = f"stance_{lo * 1e3:.0f}_{'end' if hi == float('inf') else f'{hi * 1e3:.0f}'}_ms"
        out[name] = float(per_leg[sel].sum() / total)
    joints = (tau[keep].reshape(-1, 4, 3) ** 2).sum(axis=(0, 1)) / total
    out.update({f"joint_{j}_share": float(s) for j, s in zip(JOINTS, joints, strict=True)})
    kernel = np.ones(5) / 5.0
    slow = np.stack([np.convolve(tau[:, j], kernel, mode="same") for j in range(12)], axis=1)
    out["fast_share"] = float(((tau - slow)[keep] ** 2).sum() / (tau[keep] ** 2).sum())
    return out


def folder_figures(folder: Path, suffix: str) -> dict[str, dict[str, float]]:
    """Seed means per "robot/terrain/combo" of one experiment folder."""
    rows = list(csv.DictReader((folder / "runs.csv").open()))
    groups: dict[str, list[dict[str, float]]] = defaultdict(list)
    for row in rows:
        combo = row["combo"] + (suffix if row["combo"].endswith("+RP") else "")
        mcap = Path(row["mcap"])
        mcap = mcap if mcap.is_absolute() else ROOT / mcap
        if not mcap.is_file() or row["fell"] not in ("0", "0.0", "False"):
            continue  # no recording here, or a fall: its torques are not a gait's
        groups[f"{row['robot']}/{row['terrain']}/{combo}"].append(run_figures(mcap))
    return {
        key: {**{k: float(np.mean([r[k] for r in runs])) for k in runs[0]}, "runs": len(runs)}
        for key, runs in groups.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", help="experiment folders, FOLDER or FOLDER=SUFFIX")
    parser.add_argument("--out", default=None, help="write the JSON report here")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    from sbip.bench.context import BenchContext

    ctx_argv = sys.argv[1:] if argv is None else argv
    ctx = BenchContext("torque_breakdown", ctx_argv)
    cases: dict[str, dict[str, float]] = {}
    for spec in args.folders:
        folder, _, suffix = spec.partition("=")
        if not (Path(folder) / "runs.csv").is_file():
            parser.error(f"{folder}: no runs.csv (not an sbip experiment output)")
        cases.update(folder_figures(Path(folder), suffix))
    figures = {"cases": dict(sorted(cases.items()))}
    report = ctx.tool_report(figures, "tools/torque_breakdown.py", ctx_argv, args.out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
