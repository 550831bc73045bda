"""Benchmarks write their figures with the machine facts (sbip.bench.context).

Cost: a few seconds plus one 150-tick estimator benchmark (~5-10 s on 2 idle cores)."""

from __future__ import annotations

import json
import os
import subprocess
from importlib.metadata import version

import numpy as np

from sbip.bench.context import BenchContext, context_line
from sbip.testing import sbip_cmd


def test_context_holds_the_machine_the_versions_and_the_commit():
    ctx = BenchContext("wbc", ["--ticks", "5"])
    report = ctx.report({"cases": {"a": 1}})
    c = report["context"]
    assert report["bench"] == "wbc" and report["cases"] == {"a": 1}
    assert c["command"] == "sbip bench wbc --ticks 5"
    assert c["cores"] == os.cpu_count() and c["cpu_model"] and c["cpu_model"] != "unknown"
    assert len(c["load_start"]) == 3 and len(c["load_end"]) == 3
    assert c["libraries"]["numpy"] == np.__version__
    assert c["libraries"]["eclipse-zenoh"] == version("eclipse-zenoh")
    assert set(c["libraries"]) >= {"numpy", "mujoco", "pin", "piqp", "numba", "eclipse-zenoh"}
    head = subprocess.run(
        ["git", "-C", os.path.dirname(__file__), "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
    )
    if head.returncode == 0:  # a source checkout
        assert c["git"]["commit"] == head.stdout.strip()
        assert isinstance(c["git"]["dirty"], bool)
    assert c["date_utc"].endswith("Z") and c["date_utc"][:2] == "20"
    line = context_line(c)
    assert c["cpu_model"] in line and c["date_utc"] in line


def test_a_real_benchmark_writes_its_figures_with_the_context(tmp_path):
    out = tmp_path / "bench" / "estimator.json"
    res = subprocess.run(
        sbip_cmd("bench", "estimator", "--robot", "anymal_c", "--ticks", "150", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["bench"] == "estimator" and report["ticks"] == 150
    assert report["context"]["command"].endswith("--ticks 150 --out " + str(out))
    tick = report["cases"]["anymal_c"]["tick"]
    assert 0 < tick["p50_us"] <= tick["p99_us"] <= tick["max_us"]
    assert "estimator benchmark" in res.stdout  # without --json the table is still printed


def test_time_ticks_alternates_the_order_and_skips_the_warm_up():
    """Each input goes to every labelled function, A B then B A, and the figures count
    the ticks after ``skip`` only (with one tick left, its p50 is its max)."""
    from sbip.bench.context import time_ticks

    calls, seen = [], []

    def make(label):
        def tick(i):
            calls.append((label, i))
            return i * 10

        return tick

    out = time_ticks(
        {"a": make("a"), "b": make("b")},
        [(i,) for i in range(6)],
        skip=5,
        on_output=lambda label, value: seen.append((label, value)),
    )
    assert calls[:4] == [("a", 0), ("b", 0), ("b", 1), ("a", 1)]
    assert len(calls) == 12 and seen == [(label, i * 10) for label, i in calls]
    for label in ("a", "b"):
        assert set(out[label]) == {"tick", "tick_cpu"}
        for q in out[label].values():
            assert q["p50_us"] == q["p99_us"] == q["max_us"]  # one tick after the skip
