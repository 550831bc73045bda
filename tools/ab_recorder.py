"""The recorder's CPU per message, a commit's code against this tree's, alternately.

Each round runs ``sbip.bench.bus.recorder_figures`` (a real recorder process, N
robot_state messages published as fast as the bus takes them, the recorder's own CPU
time divided by the messages it recorded) once with REV's ``src`` on ``PYTHONPATH`` and
once with this tree's, in alternating order, so both sides see the same load.

Example:
    .venv/bin/python tools/ab_recorder.py 3427f23 --rounds 3 --out results/bench/recorder_ab.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIGURES = "from sbip.bench.bus import recorder_figures; import json; print(json.dumps(recorder_figures({n})))"


def _extract(rev: str, into: Path) -> Path:
    """REV's src, schemas and config (what a recorder reads) under ``into``."""
    data = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "src", "schemas", "config"],
        check=True,
        capture_output=True,
    ).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def _run(src: Path, code: str) -> dict:
    """The JSON that ``code`` prints last, run in a fresh interpreter on ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1] if out.stderr else "failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def alternate(rev: str, rounds: int, code: str) -> dict[str, list[dict]]:
    """Run ``code`` on REV's src ("before") and this tree's ("after"), alternately, one of
    each per round: the JSON each run printed, per side in round order."""
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="sbip-ab-") as tmp:
        trees = {"before": _extract(rev, Path(tmp)), "after": ROOT / "src"}
        for r in range(rounds):
            for side in ("before", "after") if r % 2 == 0 else ("after", "before"):
                runs[side].append(_run(trees[side], code))
                print(side, json.dumps(runs[side][-1])[:200], file=sys.stderr, flush=True)
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the commit whose recorder is 'before'")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--n", type=int, default=10000, help="messages per run")
    parser.add_argument("--out", default=None, help="write the JSON report here")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    from sbip.bench.context import BenchContext

    ctx_argv = sys.argv[1:] if argv is None else argv
    ctx = BenchContext("recorder_ab", ctx_argv)
    runs = alternate(args.rev, args.rounds, FIGURES.format(n=args.n))
    cases = {
        side: {
            "cpu_per_message_us": statistics.median(r["cpu_per_message_us"] for r in rs),
            "cpu_per_message_us_all": [r["cpu_per_message_us"] for r in rs],
            "recorded": [r["recorded"] for r in rs],
            "published": args.n,
        }
        for side, rs in runs.items()
    }
    figures = {"rev": args.rev, "rounds": args.rounds, "cases": cases}
    report = ctx.tool_report(figures, "tools/ab_recorder.py", ctx_argv, args.out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
