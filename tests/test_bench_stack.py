"""``sbip bench stack`` on the real stack: what it counts, not how fast this machine is.

Cost: one 2 s lockstep and one 3 s realtime ANYmal C run (~15 s each on 2 idle cores)."""

from __future__ import annotations

import json
import subprocess

from sbip.testing import sbip_cmd


def bench(tmp_path, base_port: int, *flags: str) -> dict:
    out = tmp_path / "stack.json"
    res = subprocess.run(
        sbip_cmd("bench", "stack", "--robot", "anymal_c", "--base-port", str(base_port),
                 "--out", str(out), *flags),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return json.loads(out.read_text())


def test_lockstep_counts_every_tick_and_times_commands_on_the_recorders_clock(tmp_path, base_port):
    f = bench(tmp_path, base_port, "--mode", "lockstep", "--duration", "2")
    assert f["duration_s"] == 2.0 and not f["fell"]
    sim, wbc = f["services"]["sim"], f["services"]["wbc"]
    # Lockstep: the sim steps once per command, the wbc answers every state.
    assert sim["ticks"] == sim["expected"] == 400
    assert wbc["ticks"] in (400, 401) and f["services"]["planner"]["expected"] == 200
    assert f["commands_matched"] >= 400
    lat = f["state_to_command_us"]
    assert f["state_to_command_source"] == "recorder receive times"
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert f["services"]["recorder"]["cpu_s"] > 0


def test_realtime_takes_the_latency_the_backend_measured_and_records_to_the_end(
    tmp_path, base_port
):
    """The recorder lags the robot under load, so realtime latency is the backend's own
    (positive, its clock); the recording still covers the whole run (its tail lands after
    the stop), so the span and the expected counts are the run's."""
    f = bench(tmp_path, base_port, "--mode", "realtime", "--duration", "3")
    assert f["state_to_command_source"] == "backend"
    lat = f["state_to_command_us"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert f["duration_s"] >= 2.95  # the last state, at 3 s, was recorded
    sim = f["services"]["sim"]
    assert sim["expected"] == 600 and sim["ticks"] >= 590  # the backend's last status
