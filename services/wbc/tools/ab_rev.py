"""CPU-time A/B of the WBC tick: a git revision of ``sbip_wbc`` against the working tree,
in ONE process (the load of a shared machine falls on both alike).

The revision's package is written to a temporary directory under the name
``sbip_wbc_rev`` (its imports renamed), and ``bench.run_case`` of both is alternated in
chunks (A B B A A B ...). Prints thread-CPU p50 per tick, "rest" (tick - hqp - codec) and
the HQP's time. The revision's numba kernels compile on first use (minutes; cached in the
directory, which ``--dir`` keeps between runs).

    .venv/bin/python services/wbc/tools/ab_rev.py 79e67f6 --chunks 10 --ticks 200

``--out FILE`` also writes the medians as JSON with the machine facts
(``sbip.bench.context``) and the revision's full commit, for a document to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

PKG = "services/wbc/sbip_wbc"


def _export(rev: str, root: Path) -> None:
    """Write ``rev``'s sbip_wbc as ``root/sbip_wbc_rev`` (imports renamed)."""
    dst = root / "sbip_wbc_rev"
    dst.mkdir(parents=True, exist_ok=True)
    names = subprocess.run(
        ["git", "ls-tree", "--name-only", f"{rev}:{PKG}"], capture_output=True, text=True,
        check=True,
    ).stdout.split()  # fmt: skip
    for name in names:
        if not name.endswith(".py"):
            continue
        src = subprocess.run(
            ["git", "show", f"{rev}:{PKG}/{name}"], capture_output=True, text=True, check=True
        ).stdout
        text = re.sub(r"\bsbip_wbc\b", "sbip_wbc_rev", src)
        path = dst / name
        if not path.is_file() or path.read_text() != text:  # keep numba's cache valid
            path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="git revision of the 'old' side")
    parser.add_argument("--chunks", type=int, default=10)
    parser.add_argument("--ticks", type=int, default=200, help="ticks per chunk and side")
    parser.add_argument(
        "--cases", default="soft/trot,rigid/trot,soft/stand,rigid/stand", help="kind/gait,..."
    )
    parser.add_argument("--dir", help="where to write the revision's package (kept)")
    parser.add_argument("--out", metavar="FILE", help="also write the medians as JSON to FILE")
    args = parser.parse_args(argv)
    from sbip.bench.context import RunContext

    argv_shown = argv if argv is not None else sys.argv[1:]
    ctx = RunContext(" ".join(["python services/wbc/tools/ab_rev.py", *argv_shown]))
    commit = subprocess.run(
        ["git", "rev-parse", args.rev], capture_output=True, text=True, check=True
    ).stdout.strip()
    report: dict = {}
    root = Path(args.dir or tempfile.mkdtemp(prefix="sbip_wbc_rev_"))
    _export(args.rev, root)
    sys.path.insert(0, str(root))
    import sbip_wbc.bench as new_bench
    import sbip_wbc_rev.bench as old_bench

    from sbip.config.layers import resolve
    from sbip.model.robot_model import build_robot_model

    # As `sbip bench wbc`: no early touchdowns (the bench's plant has no terrain).
    cfg = resolve("anymal_c", overrides={"wbc": {"early_contact_phase": 1.0}})
    robot = build_robot_model(cfg["robot"])
    sides = (("old", old_bench), ("new", new_bench))
    for case in args.cases.split(","):
        kind, gait = case.split("/")
        res = {label: {"cpu": [], "rest": [], "hqp": []} for label, _ in sides}
        for _, bench in sides:  # compile / load the kernels outside the timing
            bench.run_case(cfg, robot, kind, gait, 20, 0.15)
        for c in range(args.chunks):
            for label, bench in sides if c % 2 == 0 else sides[::-1]:
                raw = bench.run_case(cfg, robot, kind, gait, args.ticks, 0.15, raw=True)["_raw"]
                res[label]["cpu"] += raw["cpu"]
                res[label]["hqp"] += raw["hqp"]
                rest = np.array(raw["tick"]) - np.array(raw["hqp"]) - np.array(raw["codec"])
                res[label]["rest"] += rest.tolist()
        for key in ("cpu", "rest", "hqp"):
            o = float(np.median(res["old"][key])) * 1e6
            n = float(np.median(res["new"][key])) * 1e6
            for label, value in (("old", o), ("new", n)):
                report.setdefault(case, {}).setdefault(label, {})[f"{key}_p50_us"] = value
            print(f"{case:11s} {key:4s} p50 {args.rev} {o:6.0f} -> new {n:6.0f} us "
                  f"({(n - o) / o * 100:+5.1f} %)", flush=True)  # fmt: skip
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; package in {root}")
    if args.out:
        out = {
            "bench": "wbc_ab_rev",
            "context": ctx.context(),
            "rev": args.rev,
            "rev_commit": commit,
            "chunks": args.chunks,
            "ticks_per_chunk": args.ticks,
            "cases": report,
        }
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
