"""Run the fault suite (tests/faults, real processes) and print fault | expected | observed.

Usage: .venv/bin/python tools/fault_table.py [pytest args, e.g. -k recorder]
Exit code: pytest's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "faults.jsonl"
        env = dict(os.environ, SBIP_FAULT_REPORT=str(report))
        code = subprocess.call(
            [sys.executable, "-m", "pytest", "-q", str(ROOT / "tests" / "faults"), *argv],
            env=env,
            cwd=ROOT,
        )
        rows = (
            [json.loads(line) for line in report.read_text().splitlines()]
            if report.exists()
            else []
        )
    print()
    print("| fault | expected | observed |")
    print("|---|---|---|")
    for row in rows:
        print(f"| {row['fault']} | {row['expected']} | {row['observed']} |")
    if not rows:
        print("| (no fault test reported) | | |")
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
