"""What the generated results docs read: the experiments' summaries and contexts in
``results/<name>/``, the benchmark files in ``results/bench/``, the terrain presets; and
the names the text gives robots and machines."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from sbip.bench.context import context_line

# The repository: results/, docs/, config/ and the READMEs the generator writes.
ROOT = Path(__file__).resolve().parents[3]
ROBOTS = {"anymal_c": "ANYmal C", "solo12": "SOLO12"}


def load_summary(name: str) -> list[dict] | None:
    """The entries of ``results/<name>/summary.json`` (None: not run)."""
    path = ROOT / "results" / name / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def run_context(name: str) -> dict:
    """``results/<name>/context.json``: date, commit, machine, command ({}: not recorded)."""
    path = ROOT / "results" / name / "context.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def terrain_label(terrain: str, incline: float) -> str:
    """``soft_anymal (kp 2000, kd 100) at 5 deg``: a terrain preset named with its values."""
    presets = tomllib.loads((ROOT / "config" / "terrains" / "presets.toml").read_text())
    p = presets.get(terrain, {})
    label = (
        "rigid ground"
        if terrain == "rigid"
        else f"{terrain} (kp {p.get('kp', 0):g}, kd {p.get('kd', 0):g})"
    )
    return label + (f" at {incline:g} deg" if incline else "")


def bench_reports() -> dict[str, dict]:
    """results/bench/*.json by file stem (``sbip bench ... --out``)."""
    folder = ROOT / "results" / "bench"
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}


def machine(ctx: dict) -> str:
    """The machine, load, date and commit of a run's context, as every figure quotes it."""
    return context_line(ctx)
