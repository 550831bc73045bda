"""A backend without motion capture (``backend.base_measured = false``, docs/hardware.md):
the whole stack (sim, state, estimator, planner, wbc, recorder as processes, lockstep) with
``--state-source estimate`` walks on the emulator in that mode, scored from ``sim/truth``;
with ``--state-source mocap`` it refuses to start. Emulator only (a hardware adapter would
have to walk): ~1-3 min on an idle 2-core machine, most of it the 4 s walk.
"""

from __future__ import annotations

import numpy as np
import pytest
from conformance_harness import EMULATOR_NAMES, Setup

from sbip.analysis.kpi_mcap import kpis_from_mcap
from sbip.recording.mcap_io import read_messages
from sbip.testing import rewrite_without, run_sbip

NO_MOCAP = "[backend]\nbase_measured = false\n"
VX, START, END = 0.15, 0.5, 4.0
# Measured (lockstep: every run scores the same), ANYmal C SC+SP, kp 2000, kd 100, fed by
# state/estimate from a backend without motion capture: h_RMSE, l_RMSE [m/s], progress [m]
# over 0.5-4 s (with motion capture, tests/test_walking.py: 0.0535, 0.0396, 0.497). The
# bounds fail a robot that stands (h_RMSE = VX = 0.15 > 0.108, progress 0; see
# tests/test_walking.py) or falls.
MEASURED_H_RMSE, MEASURED_L_RMSE, MEASURED_PROGRESS = 0.0542, 0.0405, 0.502
RMSE_FACTOR, PROGRESS_FACTOR = 2.0, 0.8


@pytest.fixture()
def emulator(setup: Setup) -> Setup:
    if setup.backend not in EMULATOR_NAMES:
        pytest.skip("a walking stack on the emulator only")
    return setup


@pytest.fixture()
def no_mocap(tmp_path):
    path = tmp_path / "no_mocap.toml"
    path.write_text(NO_MOCAP)
    return path


def test_mocap_source_without_motion_capture_is_refused(emulator, tmp_path, no_mocap) -> None:
    record = tmp_path / "never.mcap"
    out = run_sbip(
        "up", "--robot", "anymal_c", "--config", str(no_mocap), "--state-source", "mocap",
        "--duration", "1", "--record", str(record), timeout=120,
    )  # fmt: skip
    assert out.returncode != 0
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "base_measured" in lines[0] and "estimate" in lines[0], out.stderr
    assert not record.exists()


def test_stack_walks_on_the_estimate_without_motion_capture(
    emulator, tmp_path, base_port, no_mocap
) -> None:
    path = tmp_path / "walk.mcap"
    out = run_sbip(
        "up", "--robot", "anymal_c", "--kp", "2000", "--kd", "100", "--config", str(no_mocap),
        "--state-source", "estimate", "--vx", str(VX), "--start-time", str(START),
        "--duration", str(END), "--record", str(path), "--base-port", str(base_port),
        "--no-kpi",
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    # The backend left the base out: every robot/state has placeholders there, while the
    # IMU orientation is a real reading (the base pitches and rolls while trotting).
    states = [m.decode() for m in read_messages(path, {"robot/state"})]
    assert len(states) == round(END * 200) + 1
    q = np.array([s["q"] for s in states])
    v = np.array([s["v"] for s in states])
    assert not q[:, 0:3].any() and not v[:, 0:6].any()
    assert np.array_equal(q[:, 3:7], np.array([s["imu_orientation"] for s in states]))
    assert np.ptp(q[:, 3:6], axis=0).max() > 1e-3
    # Scored from sim/truth (the recording's ground truth, not robot/state).
    k = kpis_from_mcap(path)
    assert k["fell"] == 0.0, f"fell at {k['fall_time']} s"
    assert k["t_end"] == pytest.approx(END)
    assert k["h_rmse"] <= RMSE_FACTOR * MEASURED_H_RMSE, k
    assert k["l_rmse"] <= RMSE_FACTOR * MEASURED_L_RMSE, k
    assert k["progress"] >= PROGRESS_FACTOR * MEASURED_PROGRESS, k
    assert k["progress"] <= 1.1 * VX * (END - START), k
    # What a robot without motion capture records (no sim/truth): scored from the
    # estimate, not the placeholders (those would give no progress and no tilt).
    bare = tmp_path / "no_truth.mcap"
    rewrite_without(path, bare, {"sim/truth"})
    e = kpis_from_mcap(bare)
    assert e["source"] == "state/estimate" and e["fall_source"] == "estimate", e
    assert e["fell"] == 0.0
    assert e["progress"] == pytest.approx(k["progress"], rel=0.1), (e, k)
    assert e["h_rmse"] == pytest.approx(k["h_rmse"], rel=0.25), (e, k)
    assert e["l_rmse"] == pytest.approx(k["l_rmse"], rel=0.25), (e, k)
