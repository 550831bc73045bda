"""Add the contact-plane baseline (RC+RPcp) of an experiment from its ablation runs.

.venv/bin/python tools/import_baseline_runs.py table3   # results/ablation_rp_stance_feet_table3

Before RC+RPcp was a combination of every experiment, the same runs were made as an
ablation (``--combos RC+RP --config config/ablations/rp_stance_feet.toml``: the same
``planner.rigid_ground = "stance_feet"`` the combination sets). This takes the RC+RP rows
of ``results/ablation_rp_stance_feet_NAME/runs.csv``, renames them RC+RPcp, puts them in
``results/NAME/runs.csv`` (replacing any RC+RPcp rows there) and rewrites the summaries
from the rows alone (the MCAPs are not committed: no rescoring, the plots stay). The
source's ``context.json`` is kept beside as ``context_RCRPcp.json``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from sbip.experiments.paper import read_runs, write_tables

ROOT = Path(__file__).resolve().parent.parent
ABLATION = "config/ablations/rp_stance_feet.toml"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("name", choices=("table3", "fig8", "table4", "table5"))
    args = p.parse_args(argv)
    dest = ROOT / "results" / args.name
    src = ROOT / "results" / f"ablation_rp_stance_feet_{args.name}"
    for folder in (dest, src):
        if not (folder / "runs.csv").is_file():
            print(f"import_baseline_runs: no {folder / 'runs.csv'}", file=sys.stderr)
            return 2
    imported = []
    for r in read_runs(src / "runs.csv"):
        if r["combo"] != "RC+RP":
            continue
        r["combo"] = "RC+RPcp"
        r["name"] = r["name"].replace("-RCRP-", "-RCRPcp-")
        imported.append(r)
    if not imported:
        print(f"import_baseline_runs: no RC+RP row in {src / 'runs.csv'}", file=sys.stderr)
        return 2
    rows = [r for r in read_runs(dest / "runs.csv") if r["combo"] != "RC+RPcp"] + imported
    rows.sort(key=lambda r: r["name"])
    write_tables(args.name, rows, dest)
    if (src / "context.json").is_file():
        shutil.copyfile(src / "context.json", dest / "context_RCRPcp.json")
    print(f"import_baseline_runs: {len(imported)} RC+RPcp rows from {src.name} into {dest.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
