"""Running an experiment's runs: each a real ``sbip up`` (separate processes over Zenoh,
lockstep, recorded), scored from its MCAP alone; resumable from the recordings already
in the output folder."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sbip.experiments.definitions import RUN_FIELDS, RunSpec
from sbip.experiments.summary import is_valid
from sbip.recording.mcap_io import open_recording, read_metadata
from sbip.runtime.processes import free_port_block


def resumed_row(spec: RunSpec, out_dir: Path) -> dict[str, Any] | None:
    """The row of a run that finished earlier in ``out_dir`` (None: run it again)."""
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    mcap = out_dir / "runs" / f"{spec.name}.mcap"
    # The recorder writes its summary metadata on a clean stop.
    if not (mcap.is_file() and "recording" in read_metadata(mcap)):
        return None
    row = {
        **asdict(spec),
        "name": spec.name,
        "mcap": str(mcap),
        "exit": 0,
        "wall_s": math.nan,
        "resumed": True,
    }
    row.pop("extra")
    try:
        k = kpis_from_mcap(mcap)
        row.update({key: v for key, v in k.items() if key in RUN_FIELDS})
    except ValueError as exc:
        k, row["error"] = {}, str(exc)
    # A run stopped early (Ctrl-C) also has a clean file: keep only complete ones.
    if k and (k["t_end"] >= spec.duration - 0.01 or k["fell"] == 1.0):
        return row
    return None


def run_one(
    spec: RunSpec,
    out_dir: Path,
    timeout: float,
    resume: bool = False,
    extra_args: tuple[str, ...] = (),
    preexec_fn: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run one configuration with ``sbip up`` (plus ``extra_args``) and score its recording
    (``preexec_fn``: run in the ``sbip up`` child before it starts)."""

    mcap = out_dir / "runs" / f"{spec.name}.mcap"
    mcap.parent.mkdir(parents=True, exist_ok=True)
    if resume:
        row = resumed_row(spec, out_dir)
        if row is not None:
            return row
    port = free_port_block()
    cmd = [
        sys.executable,
        "-m",
        "sbip",
        "up",
        *spec.flags(),
        *extra_args,
        "--record",
        str(mcap),
        "--base-port",
        str(port),
        "--namespace",
        f"exp/{spec.name}",
        "--no-kpi",
        "--log-dir",
        str(out_dir / "logs" / spec.name),
    ]
    t0 = time.monotonic()
    proc = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        preexec_fn=preexec_fn,
    )
    row: dict[str, Any] = {
        **asdict(spec),
        "name": spec.name,
        "mcap": str(mcap),
        "exit": proc.returncode,
        "wall_s": time.monotonic() - t0,
    }
    row.pop("extra")
    row.update(score(mcap))
    if proc.returncode != 0:
        row["error"] = (row.get("error", "") + " " + proc.stderr[-2000:]).strip()
    return row


def score(mcap: Path | str) -> dict[str, Any]:
    """The KPIs of one run's recording, or ``error`` when it cannot be scored (missing,
    corrupt, truncated: the shared rules of ``sbip.recording.mcap_io``)."""
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    try:
        open_recording(mcap)
        return {k: v for k, v in kpis_from_mcap(mcap).items() if k in RUN_FIELDS}
    except ValueError as exc:  # RecordingError, or not a stack recording
        return {"error": str(exc)}


def run_local(
    specs: list[RunSpec],
    out_dir: Path,
    timeout: float,
    resume: bool,
    extra: tuple[str, ...],
    jobs: int,
) -> Iterator[dict[str, Any]]:
    """Rows of ``specs`` run as local processes, ``jobs`` at a time, as they finish."""
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_one, s, out_dir, timeout, resume, extra) for s in specs]
        for fut in as_completed(futures):
            yield fut.result()


def failure_reason(error: str) -> str:
    """The line of a failed run's stderr that says why: ``sbip up``'s list of failures (its
    last line only points at the logs), else the last line."""
    lines = [ln.strip() for ln in error.strip().splitlines() if ln.strip()]
    said = [ln for ln in lines if ln.startswith("sbip up: failed:")]
    reason = said[-1] if said else (lines[-1] if lines else "")
    logs = [ln for ln in lines if ln.startswith("sbip up: service logs in ")]
    if said and logs:
        reason += f" ({logs[-1].removeprefix('sbip up: ')})"
    return reason[:400]


def report_failed(rows: list[dict[str, Any]]) -> int:
    """List the runs that failed (exit, unreadable or truncated recording) on stderr; the
    exit code of the experiment: 1 if any did."""
    failed = [r for r in rows if not is_valid(r)]
    for r in failed:
        reason = failure_reason(r.get("error") or "")
        print(
            f"sbip experiment: FAILED {r['name']} (exit {r['exit']})"
            + (f": {reason}" if reason else ""),
            file=sys.stderr,
        )
    if failed:
        print(
            f"sbip experiment: {len(failed)} of {len(rows)} runs failed; the summary counts "
            "only the valid ones",
            file=sys.stderr,
        )
    return 1 if failed else 0
