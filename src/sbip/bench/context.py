"""The machine facts every benchmark writes beside its figures (one source for all of them).

A timing figure means little without the machine, its load and the code that produced it,
so every ``sbip bench ... --json`` (and ``--out FILE``) report is
``{"bench": NAME, "context": {...}, **figures}`` with ``context`` from :class:`BenchContext`:
CPU model, cores, load average at the start and at the end, Python and the versions of the
libraries that set the speed, the git commit (and whether the tree had changes), the
command and the start date in UTC. ``sbip experiment`` writes the same facts to its
``context.json``; ``tools/make_results.py`` quotes figures with them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

# The distributions whose versions a figure depends on (PyPI names).
LIBRARIES = ("numpy", "mujoco", "pin", "piqp", "numba", "eclipse-zenoh", "msgspec")

_SOURCE_ROOT = Path(__file__).resolve().parents[3]


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def library_versions() -> dict[str, str | None]:
    """Installed version of each of :data:`LIBRARIES` (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def git_state(root: Path = _SOURCE_ROOT) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the source checkout."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:  # an installed wheel or a container: no checkout
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status) if status is not None else None}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


class RunContext:
    """Started when a run starts; :meth:`context` closes it (load at the end, wall time)."""

    def __init__(self, command: str) -> None:
        self.command = command
        self.started = datetime.now(UTC)
        self._t0 = time.monotonic()
        self.load_start = _load()

    def context(self) -> dict[str, Any]:
        """The machine facts, the load now (the end) and the run's command and date."""
        return {
            "command": self.command,
            "date_utc": self.started.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "wall_s": round(time.monotonic() - self._t0, 2),
            "cpu_model": cpu_model(),
            "cores": os.cpu_count(),
            "load_start": self.load_start,
            "load_end": _load(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "libraries": library_versions(),
            "git": git_state(),
        }

    def write(self, path: Path) -> None:
        """Write :meth:`context` as JSON (an experiment's ``context.json``)."""
        path.write_text(json.dumps(self.context(), indent=2) + "\n")


class BenchContext(RunContext):
    """The context of ``sbip bench NAME ARGV``; :meth:`report` puts it beside the figures."""

    def __init__(self, bench: str, argv: list[str] | None) -> None:
        super().__init__(" ".join(["sbip", "bench", bench, *(argv if argv is not None else [])]))
        self.bench = bench

    def report(self, figures: dict[str, Any]) -> dict[str, Any]:
        """``{"bench", "context", **figures}``: the figures' keys are unchanged."""
        return {"bench": self.bench, "context": self.context(), **figures}

    def tool_report(
        self, figures: dict[str, Any], tool: str, argv: list[str], out: str | None
    ) -> dict[str, Any]:
        """:meth:`report` of a ``tools/`` script: the command is ``tool`` run with ``argv``;
        written as JSON to ``out`` when given."""
        report = self.report(figures)
        report["context"]["command"] = " ".join([f".venv/bin/python {tool}", *argv])
        if out:
            Path(out).write_text(json.dumps(report, indent=2) + "\n")
        return report


def quantiles_us(seconds: Any) -> dict[str, float]:
    """p50, p99 and max of durations in seconds, in microseconds: every benchmark's figures."""
    a = np.asarray(seconds, dtype=float) * 1e6
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def time_ticks(
    ticks: dict[str, Callable[..., Any]],
    inputs: Iterable[tuple[Any, ...]],
    skip: int,
    on_output: Callable[[str, Any], None] | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """Wall and thread-CPU time of each labelled per-tick function on the same inputs.

    Every input is given to every function, in turn A B, then B A, ... so that the load of
    a shared machine falls on all alike (one label: a plain loop). The first ``skip``
    ticks (caches, allocations) are not counted. ``on_output(label, output)`` sees each
    result. Returns ``{label: {"tick": quantiles_us, "tick_cpu": quantiles_us}}``."""
    labels = list(ticks)
    times: dict[str, dict[str, list[float]]] = {k: {"wall": [], "cpu": []} for k in labels}
    for i, args in enumerate(inputs):
        for label in labels if i % 2 == 0 else labels[::-1]:
            c0, w0 = time.thread_time(), time.perf_counter()
            out = ticks[label](*args)
            times[label]["wall"].append(time.perf_counter() - w0)
            times[label]["cpu"].append(time.thread_time() - c0)
            if on_output is not None:
                on_output(label, out)
    return {
        label: {
            "tick": quantiles_us(times[label]["wall"][skip:]),
            "tick_cpu": quantiles_us(times[label]["cpu"][skip:]),
        }
        for label in labels
    }


def add_output_args(parser: argparse.ArgumentParser) -> None:
    """``--json`` (print the report) and ``--out FILE`` (write it), for every benchmark."""
    parser.add_argument(
        "--json", action="store_true", help="print the figures as JSON, with the machine facts"
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="FILE",
        help="also write the JSON report (figures and machine facts) to FILE",
    )


def emit(ctx: BenchContext, figures: dict[str, Any], args: argparse.Namespace) -> bool:
    """Write ``--out`` and print ``--json``; True when JSON was printed (no table wanted)."""
    report = ctx.report(figures)
    text = json.dumps(report, indent=2, default=float)
    if getattr(args, "out", None):
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
        print(f"wrote {path}", file=sys.stderr)
    if getattr(args, "json", False):
        print(text)
        return True
    return False


def context_line(context: dict[str, Any]) -> str:
    """One line a document can quote a figure with: machine, load, date, commit."""
    load = context.get("load_start") or [float("nan")]
    load_end = context.get("load_end") or [float("nan")]
    commit = (context.get("git") or {}).get("commit") or "unknown"
    return (
        f"{context.get('cpu_model', 'unknown CPU')}, {context.get('cores')} cores, load "
        f"{load[0]:.1f} -> {load_end[0]:.1f} (1 min), {context.get('date_utc', '?')}, "
        f"commit {commit[:10]}"
    )
