"""``sbip experiment envelope``: where each controller walks, over a grid of terrains.

The grid (kp x kd x incline x heading x speed, the combinations, seeds and run length) is
a table of ``config/experiments/envelope.toml``; every cell is a real ``sbip up`` run of
``sbip.experiments.runs`` (resumable the same way), scored from its recording. Outputs beside
the experiments' usual ones: ``envelope.json`` (per cell and combination: runs, falls,
h/l RMSE; the goal and whether it is met) and one heat map PNG per slice of the grid.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import msgspec

from sbip.experiments.definitions import COMBOS, RunSpec
from sbip.paths import data_dir

DIMS = ("kp", "kd", "incline_deg", "heading_deg", "speed")
# Per slice and combination, matrices [y][x] of these (envelope.json).
MATRICES = (
    "runs",
    "falls",
    "h_rmse",
    "l_rmse",
    "h_rmse_rel",
    "h_rmse_base",
    "l_rmse_rel",
    "l_rmse_base",
)
GRID_FILE = "experiments/envelope.toml"  # under config/


class Goal(msgspec.Struct, forbid_unknown_fields=True):
    """Issue 18's goals for SC+SP on this grid."""

    kp_min: float  # SC+SP walks every run on kp >= kp_min ...
    kd_min: float  # ... with kd >= kd_min ...
    speed: float  # ... at this speed, on flat ground
    l_rmse_max: float  # lateral velocity RMSE at most this ...
    l_rmse_incline_deg: float  # ... on this slope, at every heading


class Grid(msgspec.Struct, forbid_unknown_fields=True):
    """One table of the grid file."""

    kp: list[float]
    kd: list[float]
    incline_deg: list[float]
    heading_deg: list[float]
    speed: list[float]
    combos: list[str]
    runs: int
    duration: float
    goal: Goal
    robot: str | None = None  # default: the table's name


def load_grid(name: str, path: Path | None = None) -> tuple[str, Grid]:
    """The robot and grid of table ``name`` (ValueError with one line if bad)."""
    path = path or data_dir("config") / GRID_FILE
    try:
        tables = msgspec.toml.decode(Path(path).read_bytes())
    except (OSError, msgspec.DecodeError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if name not in tables:
        raise ValueError(f"{path}: no grid {name!r}; grids: {', '.join(sorted(tables))}")
    try:
        grid = msgspec.convert(tables[name], Grid)
    except msgspec.ValidationError as exc:
        raise ValueError(f"{path} [{name}]: {exc}") from None
    unknown = sorted(set(grid.combos) - set(COMBOS))
    if unknown or not grid.combos:
        raise ValueError(f"{path} [{name}]: combos {unknown or '[]'}; known: {sorted(COMBOS)}")
    if any(not getattr(grid, d) for d in DIMS) or grid.runs < 1 or grid.duration <= 0:
        raise ValueError(f"{path} [{name}]: every axis needs a value; runs >= 1, duration > 0")
    return grid.robot or name, grid


def cell_label(kp: float, kd: float, heading_deg: float, speed: float) -> str:
    """The scenario name of a cell (the summaries' ``terrain``; the incline is apart)."""
    return f"kp{kp:g}-kd{kd:g}-h{heading_deg:g}-v{speed:g}"


@dataclass(frozen=True)
class EnvelopeSpec(RunSpec):
    """A run of one grid cell: the robot's soft preset with this kp, kd and command."""

    kp: float = 0.0
    kd: float = 0.0
    heading_deg: float = 0.0
    speed: float = 0.0

    def flags(self) -> list[str]:
        out = super().flags()
        i = out.index("--terrain")
        del out[i : i + 2]  # the cell label is no preset: the robot's soft one, kp/kd below
        h = math.radians(self.heading_deg)
        out[out.index("--vx") + 1] = f"{self.speed * math.cos(h):.6g}"
        return out + [
            "--vy",
            f"{self.speed * math.sin(h):.6g}",
            "--kp",
            f"{self.kp:g}",
            "--kd",
            f"{self.kd:g}",
        ]


def plan(
    grid_name: str,
    runs: int | None = None,
    duration: float | None = None,
    path: Path | None = None,
) -> tuple[Grid, list[EnvelopeSpec]]:
    """The grid and every run of it (``runs``, ``duration``: overrides of the file's)."""
    robot, grid = load_grid(grid_name, path)
    specs = []
    for kp, kd, inc, head, v in product(*(getattr(grid, d) for d in DIMS)):
        for combo in grid.combos:
            for seed in range(runs or grid.runs):
                specs.append(
                    EnvelopeSpec(
                        "envelope",
                        robot,
                        cell_label(kp, kd, head, v),
                        combo,
                        seed,
                        v,
                        duration or grid.duration,
                        incline_deg=inc,
                        kp=kp,
                        kd=kd,
                        heading_deg=head,
                        speed=v,
                    )
                )
    return grid, specs


def _cells(summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> dict[tuple, dict]:
    """Summary entries by (kp, kd, incline, heading, speed, combo)."""
    params = {r["terrain"]: (r["kp"], r["kd"], r["heading_deg"], r["speed"]) for r in rows}
    out = {}
    for e in summary:
        kp, kd, head, v = params[e["terrain"]]
        out[(kp, kd, e["incline_deg"], head, v, e["combo"])] = e
    return out


def map_axes(grid: Grid) -> tuple[str, str]:
    """The two axes of the heat maps: the grid's two longest dimensions (x, y)."""
    ranked = sorted(DIMS, key=lambda d: -len(getattr(grid, d)))  # stable: DIMS order
    return ranked[0], ranked[1]


def envelope_tables(
    grid_name: str, grid: Grid, rows: list[dict[str, Any]], summary: list[dict[str, Any]]
) -> dict[str, Any]:
    """The content of envelope.json: per slice of the grid, per combination, matrices
    [y][x] of runs, falls, mean h/l RMSE (NaN where a cell has no valid run) and their
    change against RC+RP* with the baseline it was (``MATRICES``), and the goal with the
    cells that miss it."""
    cells = _cells(summary, rows)
    x, y = map_axes(grid)
    rest = [d for d in DIMS if d not in (x, y)]
    slices = []
    for fixed in product(*(getattr(grid, d) for d in rest)):
        where = dict(zip(rest, fixed, strict=True))
        combos = {}
        for combo in grid.combos:
            mats: dict[str, list[list[Any]]] = {k: [] for k in MATRICES}
            for yv in getattr(grid, y):
                line: dict[str, list[Any]] = {k: [] for k in mats}
                for xv in getattr(grid, x):
                    p = {**where, x: xv, y: yv}
                    e = cells.get((*(p[d] for d in DIMS), combo))
                    line["runs"].append(e["runs"] if e else 0)
                    line["falls"].append(float(e["falls"]) if e else math.nan)
                    line["h_rmse"].append(e["h_rmse_mean"] if e else math.nan)
                    line["l_rmse"].append(e["l_rmse_mean"] if e else math.nan)
                    for k in ("h_rmse", "l_rmse"):  # against RC+RP* (sbip.experiments.summary)
                        line[f"{k}_rel"].append(e[f"{k}_rel"] if e else math.nan)
                        line[f"{k}_base"].append(e[f"{k}_base"] if e else None)
                for k in mats:
                    mats[k].append(line[k])
            combos[combo] = mats
        slices.append({"fixed": where, "combos": combos})
    return {
        "grid": grid_name,
        "robot": rows[0]["robot"] if rows else None,
        "duration": grid.duration,
        "axes": [x, y],
        x: getattr(grid, x),
        y: getattr(grid, y),
        "slices": slices,
        "goal": goal_check(grid, cells),
    }


def goal_check(grid: Grid, cells: dict[tuple, dict]) -> dict[str, Any]:
    """Issue 18's goals for SC+SP, on the cells that were run: ``walk`` (every run walks
    on kp >= kp_min, kd >= kd_min, flat, at the goal speed) and ``l_rmse`` (at most
    l_rmse_max on the goal slope at every heading); each met / not met / not run, with the
    cells that miss it."""
    g = grid.goal
    walk, lat = [], []
    for (kp, kd, inc, head, v, combo), e in cells.items():
        if combo != "SC+SP":
            continue
        if kp >= g.kp_min and kd >= g.kd_min and inc == 0.0 and math.isclose(v, g.speed):
            walk.append(({"kp": kp, "kd": kd, "heading_deg": head}, e["falls"], e["runs"]))
        if math.isclose(inc, g.l_rmse_incline_deg) and math.isclose(v, g.speed):
            lat.append(({"kp": kp, "kd": kd, "heading_deg": head}, e["l_rmse_mean"], e["falls"]))

    def verdict(cells_in: list, failing: list) -> str:
        return "not run" if not cells_in else ("met" if not failing else "not met")

    walk_fail = [dict(c, falls=f, runs=n) for c, f, n in walk if f != 0 or n == 0]
    lat_fail = [
        dict(c, l_rmse=r, falls=f)
        for c, r, f in lat
        if f != 0 or not (r <= g.l_rmse_max)  # NaN misses
    ]
    return {
        **msgspec.to_builtins(g),
        "duration": grid.duration,
        "walk": verdict(walk, walk_fail),
        "walk_cells": len(walk),
        "walk_failing": walk_fail,
        "l_rmse": verdict(lat, lat_fail),
        "l_rmse_cells": len(lat),
        "l_rmse_failing": lat_fail,
    }


def _json_safe(obj: Any) -> Any:
    """``obj`` with NaN as null (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and math.isnan(obj):
        return None
    return obj


def write_envelope(
    grid_name: str, grid: Grid, rows: list[dict[str, Any]], summary: list[dict], out_dir: Path
) -> dict[str, Any]:
    """envelope.json and the heat maps (``envelope.png``, or one per slice)."""
    tables = envelope_tables(grid_name, grid, rows, summary)
    (out_dir / "envelope.json").write_text(json.dumps(_json_safe(tables), indent=1))
    from sbip.analysis.plots import envelope_heatmaps

    envelope_heatmaps(tables, out_dir)
    return tables
