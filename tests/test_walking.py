"""The robots trot: the real stack (sim, estimator, planner, wbc, recorder as processes over
Zenoh, lockstep) for a few seconds, scored from the recording alone."""

import pytest

from sbip.kpi_mcap import kpis_from_mcap
from sbip.testing import run_sbip

WALKS = [
    # robot, terrain flags, wbc, planner
    ("anymal_c", ["--kp", "2000", "--kd", "100"], "soft", "soft"),
    ("anymal_c", ["--terrain", "rigid"], "rigid", "rigid"),
    ("solo12", ["--terrain", "rigid"], "soft", "soft"),
    ("solo12", ["--terrain", "rigid"], "rigid", "rigid"),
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
