"""``sbip experiment NAME``: the paper's experiments, run on the distributed stack.

Every run is a real ``sbip up`` (separate processes over Zenoh, lockstep, recorded); the
KPIs come from its MCAP alone. The command in named steps: check the flags, plan the runs
(``sbip.experiments.definitions``; an envelope's from its grid,
``sbip.experiments.envelope``), run them (``sbip.experiments.runs``, locally or on a Dask
cluster, ``sbip.experiments.cluster``), summarise them (``sbip.experiments.summary``:
relative changes against RC+RP*, the stronger baseline on each KPI) and write the outputs
(``sbip.experiments.tables``). ``--rescore`` redoes the last two from the recordings.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sbip.bench.context import RunContext
from sbip.experiments.definitions import RunSpec, plan_runs
from sbip.experiments.runs import report_failed, run_local, score
from sbip.experiments.tables import read_runs, write_outputs

# An envelope's name and grid (sbip.experiments.envelope.plan), None for a paper experiment.
Grid = tuple[str, Any] | None


class _RefusedError(Exception):
    """A command line the experiment refuses (exit status 2); the message says why."""


def parser() -> argparse.ArgumentParser:
    """The command line of ``sbip experiment``."""
    p = argparse.ArgumentParser(
        prog="sbip experiment",
        description=__doc__.split("\n\n")[0],
        epilog="example: sbip experiment table3 --runs 3 --out results/table3 "
        "(also: sbip experiment state_estimator --help)",
    )
    p.add_argument("name", choices=("table3", "fig8", "table4", "table5", "envelope"))
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="runs per configuration (seeds 0..; default 3, an envelope's from its grid)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default results/NAME, results/envelope_GRID for an envelope)",
    )
    p.add_argument("--robot", default=None, help="envelope: the robot (its grid by default)")
    p.add_argument(
        "--grid",
        default=None,
        help="envelope: the table of --grid-file to run (default: the robot's name)",
    )
    p.add_argument(
        "--grid-file",
        default=None,
        help="envelope: the grid file (default config/experiments/envelope.toml)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=max(1, (os.cpu_count() or 2) // 2),
        help="runs in parallel (each stack uses about 1.5 cores)",
    )
    p.add_argument("--duration", type=float, default=None, help="override run length [s]")
    p.add_argument("--timeout", type=float, default=1800.0, help="per run [s wall]")
    p.add_argument(
        "--resume", action="store_true", help="keep the runs whose recording finished in --out"
    )
    p.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask cluster: its scheduler (tcp://host:8786), or local:N for N local "
        "workers; recordings and KPIs come back to --out (docs/deployment.md)",
    )
    p.add_argument(
        "--rescore",
        action="store_true",
        help="recompute KPIs and outputs from the MCAPs already in --out",
    )
    p.add_argument(
        "--combos",
        default=None,
        help="comma-separated subset of the combinations to run, e.g. RC+RP,SC+SP",
    )
    p.add_argument(
        "--config",
        default=None,
        help="TOML file layered into every run (an ablation); use with its own --out",
    )
    return p


def _layered_config(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``sbip up`` flags that layer ``--config`` into every run (checked first with
    ``--runs`` and ``--jobs``)."""
    if (args.runs is not None and args.runs < 1) or args.jobs < 1:
        raise _RefusedError("sbip experiment: --runs and --jobs must be >= 1")
    if args.config is None:
        return ()
    if not Path(args.config).is_file():
        raise _RefusedError(f"sbip experiment: no config file {args.config}")
    return ("--config", str(Path(args.config).resolve()))


def _plan_envelope(args: argparse.Namespace) -> tuple[list[RunSpec], Path, Grid]:
    """The runs of an envelope's grid (``--grid``, else the robot's), its output folder."""
    from sbip.experiments.envelope import plan

    grid_name = args.grid or args.robot
    if grid_name is None:
        raise _RefusedError("sbip experiment envelope: give --robot or --grid")
    try:
        g, specs = plan(grid_name, args.runs, args.duration, args.grid_file)
    except ValueError as exc:
        raise _RefusedError(f"sbip experiment envelope: {exc}") from exc
    if args.robot is not None and specs[0].robot != args.robot:
        raise _RefusedError(f"sbip experiment envelope: grid {grid_name!r} is for {specs[0].robot}")
    return specs, Path(args.out or f"results/envelope_{grid_name}"), (grid_name, g)


def _plan(args: argparse.Namespace) -> tuple[list[RunSpec], Path, Grid]:
    """Every run of the experiment named, its output folder and (an envelope) its grid."""
    if args.name == "envelope":
        return _plan_envelope(args)
    if args.robot or args.grid or args.grid_file:
        raise _RefusedError("sbip experiment: --robot/--grid/--grid-file are for envelope")
    specs = plan_runs(args.name, args.runs or 3, args.duration)
    return specs, Path(args.out or f"results/{args.name}"), None


def _chosen_combos(args: argparse.Namespace, specs: list[RunSpec]) -> list[RunSpec]:
    """The runs of the ``--combos`` subset (all without it)."""
    if args.combos is None:
        return specs
    wanted = {c.strip() for c in args.combos.split(",") if c.strip()}
    known = {s.combo for s in specs}
    if not wanted or not wanted <= known:
        raise _RefusedError(
            f"sbip experiment: --combos {args.combos!r}: {args.name} has {sorted(known)}"
        )
    return [s for s in specs if s.combo in wanted]


def _collect(results: Iterable[dict[str, Any]], total: int) -> list[dict[str, Any]]:
    """The rows of the runs as they finish, with a progress bar on stderr."""
    rows: list[dict[str, Any]] = []
    with tqdm(total=total, unit="run", file=sys.stderr, disable=None) as bar:
        for row in results:
            rows.append(row)
            bar.set_postfix_str(f"last {row['name']}, exit {row['exit']}")
            bar.update()
    return rows


def _write(name: str, rows: list[dict[str, Any]], out_dir: Path, grid: Grid) -> None:
    """The experiment's tables and plots, and an envelope's maps."""
    summary = write_outputs(name, rows, out_dir)
    if grid is not None:
        from sbip.experiments.envelope import write_envelope

        write_envelope(*grid, rows, summary, out_dir)


def rescore(name: str, out_dir: Path, grid: Grid = None) -> int:
    """Recompute every run's KPIs from its recording and rewrite the outputs (``grid``:
    the name and grid of an envelope, whose maps are rewritten too)."""
    rows = read_runs(out_dir / "runs.csv")
    for r in rows:
        r.pop("error", None)
        r.update(score(r["mcap"]))
    _write(name, rows, out_dir, grid)
    print((out_dir / "summary.md").read_text())
    return report_failed(rows)


def main(argv: list[str] | None = None) -> int:
    args_in = sys.argv[1:] if argv is None else argv
    if args_in[:1] == ["state_estimator"]:  # its own flags: sbip.experiments.state_estimator
        from sbip.experiments.state_estimator import main as state_main

        return state_main(args_in[1:])
    args = parser().parse_args(argv)
    try:
        extra = _layered_config(args)
        specs, out_dir, grid = _plan(args)
        if args.rescore:
            return rescore(args.name, out_dir, grid)
        specs = _chosen_combos(args, specs)
    except _RefusedError as exc:
        print(exc, file=sys.stderr)
        return 2
    t0 = time.monotonic()
    context = RunContext(" ".join(["sbip", "experiment", *args_in]))
    from sbip.experiments.cluster import ClusterError, run_on_cluster

    if args.cluster is not None:
        results = run_on_cluster(args.cluster, specs, out_dir, args.timeout, args.resume, extra)
    else:
        results = run_local(specs, out_dir, args.timeout, args.resume, extra, args.jobs)
    try:
        rows = _collect(results, len(specs))
    except ClusterError as exc:  # raised before any run is submitted
        print(f"sbip experiment: {exc}", file=sys.stderr)
        return 2
    rows.sort(key=lambda r: r["name"])
    _write(args.name, rows, out_dir, grid)
    context.write(out_dir / "context.json")  # machine, load, versions, commit, date
    print((out_dir / "summary.md").read_text())
    print(
        f"sbip experiment: {len(rows)} runs in {time.monotonic() - t0:.0f} s; outputs in {out_dir}"
    )
    return report_failed(rows)
