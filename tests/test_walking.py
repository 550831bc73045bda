"""The robots trot: the real stack (sim, estimator, planner, wbc, recorder as processes over
Zenoh, lockstep) for a few seconds, scored from the recording alone."""

from pathlib import Path

import numpy as np
import pytest

from sbip.analysis.kpi import compute_kpis
from sbip.analysis.kpi_mcap import kpis_from_mcap
from sbip.recording.mcap_io import read_messages
from sbip.testing import run_sbip

GOLDEN = Path(__file__).parent / "golden"

# Measured (lockstep, so every run of a configuration scores the same; 0.15 m/s from 0.5 to
# 4 s): h_RMSE, l_RMSE [m/s] and progress along the command [m]. Command x time is 0.525 m.
WALKS = [
    # robot, terrain flags, wbc, planner, (h_rmse, l_rmse, progress) measured
    ("anymal_c", ["--kp", "2000", "--kd", "100"], "soft", "soft", (0.0535, 0.0396, 0.497)),
    ("anymal_c", ["--terrain", "rigid"], "rigid", "rigid", (0.0604, 0.0302, 0.363)),
    ("anymal_c", ["--terrain", "rigid"], "soft", "soft", (0.0606, 0.0322, 0.362)),
    ("solo12", ["--terrain", "rigid"], "soft", "soft", (0.0551, 0.0697, 0.430)),
    ("solo12", ["--terrain", "rigid"], "rigid", "rigid", (0.0555, 0.0694, 0.425)),
    ("solo12", ["--kp", "400", "--kd", "15"], "soft", "soft", (0.0542, 0.0686, 0.433)),
]
VX, START, END = 0.15, 0.5, 4.0
# Bounds close to what the runs achieve: a robot that stands under this command scores
# h_RMSE = VX = 0.15 > 2 x 0.061, progress 0 (measured with --vx 0: |v| < 1e-4 m/s); one
# that drifts sideways at more than twice the measured lateral RMSE, or falls (RC+RP on
# kp 2000: h_RMSE 0.50, l_RMSE 0.36), fails too.
RMSE_FACTOR = 2.0
PROGRESS_FACTOR = 0.8


@pytest.mark.parametrize("robot, golden", [("anymal_c", "anymal_soft"), ("solo12", "solo12_soft")])
def test_walking_bounds_fail_a_standing_robot(robot, golden):
    """The first second of a golden, where the robot stands, scored against the walking
    command: it fails every bound of that robot's walks."""
    truths = [
        m.decode()
        for m in read_messages(GOLDEN / f"{golden}.mcap", {"sim/truth"})
        if m.stamp < 1_000_000_000
    ]
    t = np.array([m["header"]["stamp"] for m in truths]) / 1e9
    n = len(t)
    k = compute_kpis(
        t,
        np.array([m["base_velocity"] for m in truths]),
        np.full(n, VX),
        np.zeros(n),
        np.zeros((n, 4, 3)),
        np.zeros((n, 4), bool),
        np.zeros((n, 12)),
        np.zeros((n, 12)),
        1.0,
        base_quaternion=np.array([m["base_quaternion"] for m in truths]),
        t_start=0.0,
    )
    assert k["h_rmse"] == pytest.approx(VX, abs=0.005)
    for walk_robot, *_, (h, _lateral, progress) in WALKS:
        if walk_robot == robot:
            assert k["h_rmse"] > RMSE_FACTOR * h
            # Progress over the 3.5 s of a walk at the standing rate: far below the bound.
            assert k["progress"] / k["duration"] * (END - START) < PROGRESS_FACTOR * progress


@pytest.mark.parametrize(
    "robot, terrain, wbc, planner, achieved",
    WALKS,
    ids=[f"{w[0]}-{w[1][-1]}-{w[2]}{w[3]}" for w in WALKS],
)
def test_trot_without_falling(tmp_path, base_port, robot, terrain, wbc, planner, achieved):
    path = tmp_path / "walk.mcap"
    out = run_sbip(
        "up",
        "--robot",
        robot,
        *terrain,
        "--wbc",
        wbc,
        "--planner",
        planner,
        "--vx",
        str(VX),
        "--start-time",
        str(START),
        "--duration",
        str(END),
        "--record",
        str(path),
        "--base-port",
        str(base_port),
        "--no-kpi",
    )
    assert out.returncode == 0, out.stdout + out.stderr
    k = kpis_from_mcap(path)
    assert k["fell"] == 0.0, f"fell at {k['fall_time']} s"
    assert k["t_end"] == pytest.approx(END)
    h, lateral, progress = achieved
    assert k["h_rmse"] <= RMSE_FACTOR * h, k
    assert k["l_rmse"] <= RMSE_FACTOR * lateral, k
    assert k["progress"] >= PROGRESS_FACTOR * progress, k
    # Not faster than commanded either (a runaway): progress at most the command's.
    assert k["progress"] <= 1.1 * VX * (END - START), k


@pytest.mark.parametrize("robot, kp", [("anymal_c", 2000.0), ("solo12", 400.0)])
def test_estimated_sink_of_a_standing_robot_matches_the_emulator(tmp_path, base_port, robot, kp):
    """delta_avg of the estimator equals the known sink m g / (4 kp) within 1 %."""
    from sbip.config.layers import resolve
    from sbip.model.robot_model import build_robot_model
    from sbip.recording.mcap_io import read_messages

    path = tmp_path / "stand.mcap"
    out = run_sbip(
        "up",
        "--robot",
        robot,
        "--kp",
        str(kp),
        "--vx",
        "0",
        "--duration",
        "3",
        "--record",
        str(path),
        "--base-port",
        str(base_port),
        "--no-kpi",
    )
    assert out.returncode == 0, out.stdout + out.stderr
    mass = build_robot_model(resolve(robot)["robot"]).mass
    sink = mass * 9.81 / (4 * kp)
    last = [
        m.decode()
        for m in read_messages(path, {"estimator/terrain", "sim/truth"})
        if m.stamp == 3_000_000_000
    ]
    est = next(m for m in last if "delta_avg" in m)
    truth = next(m for m in last if "penetration" in m and "base_contact" in m)
    # Measured at 3 s: the emulator's feet within 5e-5 of the static sink (the robot still
    # settles: exact at rest), the estimator's within 0.12 % (ANYmal C; SOLO12 1e-6): its
    # filter (23) lags the settling.
    assert truth["penetration"].mean() == pytest.approx(sink, rel=1e-3)
    assert est["delta_avg"] == pytest.approx(sink, rel=0.01)
