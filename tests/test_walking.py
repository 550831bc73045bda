"""The robots trot: the real stack (sim, estimator, planner, wbc, recorder as processes over
Zenoh, lockstep) for a few seconds, scored from the recording alone."""

import pytest

from sbip.kpi_mcap import kpis_from_mcap
from sbip.testing import run_sbip

WALKS = [
    # robot, terrain flags, wbc, planner
    ("anymal_c", ["--kp", "2000", "--kd", "100"], "soft", "soft"),
    ("anymal_c", ["--terrain", "rigid"], "rigid", "rigid"),
    ("anymal_c", ["--terrain", "rigid"], "soft", "soft"),
    ("solo12", ["--terrain", "rigid"], "soft", "soft"),
    ("solo12", ["--terrain", "rigid"], "rigid", "rigid"),
    ("solo12", ["--kp", "400", "--kd", "15"], "soft", "soft"),
]


@pytest.mark.parametrize(
    "robot, terrain, wbc, planner", WALKS, ids=[f"{w[0]}-{w[1][-1]}-{w[2]}{w[3]}" for w in WALKS]
)
def test_trot_without_falling(tmp_path, base_port, robot, terrain, wbc, planner):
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
        "0.15",
        "--start-time",
        "0.5",
        "--duration",
        "4",
        "--record",
        str(path),
        "--base-port",
        str(base_port),
        "--no-kpi",
    )
    assert out.returncode == 0, out.stdout + out.stderr
    k = kpis_from_mcap(path)
    assert k["fell"] == 0.0, f"fell at {k['fall_time']} s"
    assert k["t_end"] == pytest.approx(4.0)
    # It walks forward: at least a third of the commanded distance over the window.
    assert k["progress"] > 0.15 * (4.0 - 0.5) / 3, k
    assert k["h_rmse"] < 0.3 and k["l_rmse"] < 0.3, k


@pytest.mark.parametrize("robot, kp", [("anymal_c", 2000.0), ("solo12", 400.0)])
def test_estimated_sink_of_a_standing_robot_matches_the_emulator(tmp_path, base_port, robot, kp):
    """delta_avg of the estimator equals the known sink m g / (4 kp) within 10 %."""
    from sbip.config import resolve
    from sbip.mcap_io import read_messages
    from sbip.robot_model import build_robot_model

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
    assert est["delta_avg"] == pytest.approx(sink, rel=0.10)
    assert truth["penetration"].mean() == pytest.approx(sink, rel=0.05)
