"""``sbip experiment --cluster``: a sweep on a Dask cluster of 2 local workers equals the
same sweep with ``--jobs 1`` byte for byte, survives a worker killed mid-run, and resumes.

Cost: ~60-90 s wall on 2 idle cores (2 runs of 1 s three times over, plus the cluster's
start-up; the resumed sweep runs nothing).
"""

from __future__ import annotations

import csv
import signal
import subprocess
import time

import psutil
import pytest

from sbip.testing import sbip_cmd

pytest.importorskip("distributed")

SWEEP = ("experiment", "fig8", "--runs", "1", "--combos", "SC+SP", "--duration", "1")
SUMMARIES = ("summary.csv", "summary.json", "summary.md")


def _rows(out) -> list[dict]:
    with (out / "runs.csv").open() as f:
        return list(csv.DictReader(f))


def _kill_a_worker_mid_run(proc: subprocess.Popen, timeout: float = 300.0) -> int:
    """SIGKILL the Dask worker process whose ``sbip up`` has run for 2 s; its pid."""
    seen: dict[int, float] = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        for child in psutil.Process(proc.pid).children(recursive=True):
            try:
                if "up" not in child.cmdline()[3:4]:  # python -m sbip up ...
                    continue
                first = seen.setdefault(child.pid, time.monotonic())
                if time.monotonic() - first > 2.0:
                    worker = child.parent()
                    worker.send_signal(signal.SIGKILL)
                    return worker.pid
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.2)
    raise AssertionError("no run was seen on a worker")


def test_cluster_sweep_equals_jobs_1_survives_a_killed_worker_and_resumes(tmp_path):
    ref = subprocess.run(
        sbip_cmd(*SWEEP, "--jobs", "1", "--out", str(tmp_path / "jobs1")),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ref.returncode == 0, ref.stderr[-2000:]

    out = tmp_path / "cluster"
    proc = subprocess.Popen(
        sbip_cmd(*SWEEP, "--cluster", "local:2", "--out", str(out)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    killed = _kill_a_worker_mid_run(proc)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-2000:]
    rows = _rows(out)
    # None lost, none counted twice, every run complete and from a live worker.
    assert sorted(r["name"] for r in rows) == sorted(r["name"] for r in _rows(tmp_path / "jobs1"))
    assert all(r["exit"] == "0" for r in rows)
    assert all(not r["worker"].endswith(f":{killed}") for r in rows), (killed, rows)
    for name in SUMMARIES:
        assert (out / name).read_bytes() == (tmp_path / "jobs1" / name).read_bytes(), name
    for r in rows:
        assert (out / "runs" / f"{r['name']}.mcap").is_file()
        assert (out / "logs" / r["name"] / "sim.log").is_file()

    again = subprocess.run(
        sbip_cmd(*SWEEP, "--cluster", "local:2", "--resume", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 0, again.stderr[-2000:]
    resumed = _rows(out)
    assert len(resumed) == len(rows) and all(r["resumed"] == "True" for r in resumed)
    for name in SUMMARIES:
        assert (out / name).read_bytes() == (tmp_path / "jobs1" / name).read_bytes(), name


def test_a_bad_cluster_address_is_one_line_and_exit_2(tmp_path):
    for address in ("local:0", "local:x"):
        proc = subprocess.run(
            sbip_cmd(*SWEEP, "--cluster", address, "--out", str(tmp_path / "bad")),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.strip().count("\n") == 0, proc.stderr
        assert "use local:N" in proc.stderr
