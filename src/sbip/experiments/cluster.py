"""``sbip experiment ... --cluster ADDRESS``: every run of a sweep on a Dask worker.

Each run is one Dask task: the worker runs the whole stack (``sbip up``, its own
namespace ``exp/<run>`` and a free block of ports on that worker's host) in a temporary
folder, scores the recording there, and returns the row of KPIs with the MCAP's bytes and
the service logs; this side writes them into ``--out`` as a local run would. Nothing
needs a shared file system. A worker that dies mid-run loses only its task, which the
scheduler gives to another worker (Dask's own rescheduling); one row is kept per run
(``as_completed`` yields each task once). ``--resume`` reads ``--out`` here, before
anything is submitted. ``local:N`` starts a Dask LocalCluster of N single-threaded worker
processes (for tests and one big machine). Why Dask and not Ray: docs/decisions.md.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import shutil
import signal
import socket
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sbip.experiments.definitions import RunSpec
from sbip.experiments.runs import resumed_row, run_one

_PR_SET_PDEATHSIG = 1


class ClusterError(RuntimeError):
    """The cluster cannot be reached or started."""


def _stop_with_worker() -> None:
    """In the ``sbip up`` child: SIGINT when the worker process dies, so that a killed
    worker's stack stops cleanly instead of running on as an orphan (Linux only)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGINT))
    except (OSError, AttributeError):
        pass


def run_remote(spec: RunSpec, timeout: float, extra: tuple[str, ...]) -> dict[str, Any]:
    """One run on a worker: the row, the recording's bytes and the logs (the task)."""
    tmp = Path(tempfile.mkdtemp(prefix="sbip-run-"))
    try:
        row = run_one(spec, tmp, timeout, False, extra, preexec_fn=_stop_with_worker)
        mcap = tmp / "runs" / f"{spec.name}.mcap"
        logs = tmp / "logs" / spec.name
        return {
            "row": row,
            "mcap": mcap.read_bytes() if mcap.is_file() else None,
            # The logs only: the run's credentials folder stays on the worker (deleted).
            "logs": {p.name: p.read_bytes() for p in sorted(logs.glob("*.log"))},
            "worker": f"{socket.gethostname()}:{os.getpid()}",
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _store(result: dict[str, Any], out_dir: Path) -> dict[str, Any]:
    """Write a task's recording and logs into ``out_dir``; the row, pointing at them."""
    row = dict(result["row"])
    mcap = out_dir / "runs" / f"{row['name']}.mcap"
    mcap.parent.mkdir(parents=True, exist_ok=True)
    if result["mcap"] is not None:
        partial = mcap.with_name(mcap.name + ".part")
        partial.write_bytes(result["mcap"])
        os.replace(partial, mcap)  # a cut transfer never looks like a finished run
    logs = out_dir / "logs" / row["name"]
    logs.mkdir(parents=True, exist_ok=True)
    for name, data in result["logs"].items():
        (logs / name).write_bytes(data)
    row["mcap"] = str(mcap)
    row["worker"] = result["worker"]
    return row


def _failed_row(spec: RunSpec, out_dir: Path, exc: BaseException) -> dict[str, Any]:
    """The row of a run the cluster could not finish (counted, not lost)."""
    row = {**asdict(spec), "name": spec.name, "exit": -1, "wall_s": math.nan}
    row.pop("extra")
    row["mcap"] = str(out_dir / "runs" / f"{spec.name}.mcap")
    row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return row


def _connect(address: str):
    """A Dask client of ``address`` (and the LocalCluster it started, or None)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ClusterError("--cluster needs Dask: pip install 'distributed'") from None
    if address.startswith("local:"):
        try:
            n = int(address.split(":", 1)[1])
        except ValueError:
            n = 0
        if n < 1:
            raise ClusterError(f"--cluster {address!r}: use local:N with N >= 1 workers")
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,  # one stack per worker at a time
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        return Client(cluster), cluster
    try:
        return Client(address, timeout="20s"), None
    except (OSError, TimeoutError, ValueError) as exc:
        line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ClusterError(f"cannot reach the Dask scheduler {address!r}: {line}") from None


def run_on_cluster(
    address: str,
    specs: list[RunSpec],
    out_dir: Path,
    timeout: float,
    resume: bool,
    extra: tuple[str, ...],
) -> Iterator[dict[str, Any]]:
    """Rows of ``specs`` run on the cluster at ``address``, as they finish."""
    pending = []
    for spec in specs:
        row = resumed_row(spec, out_dir) if resume else None
        if row is not None:
            yield row
        else:
            pending.append(spec)
    if not pending:
        return
    from dask.distributed import as_completed

    client, cluster = _connect(address)
    sweep = uuid.uuid4().hex[:8]
    try:
        futures = {
            client.submit(
                run_remote, s, timeout, extra, key=f"sbip-{sweep}-{s.name}", pure=False
            ): s
            for s in pending
        }
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:  # e.g. KilledWorker: its workers died 3 times
                yield _failed_row(futures[fut], out_dir, exc)
            else:
                yield _store(result, out_dir)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
