"""The state estimator on a recorded closed-loop run (tests/golden/anymal_soft_state.mcap:
ANYmal C, soft ground, sensor noise, controllers fed by the estimate), scored against the
emulator's truth from the recording alone. Cost: a few seconds (one 2 s MCAP decoded)."""

from __future__ import annotations

from pathlib import Path

from sbip.analysis.state_kpi import chi2_mean_bounds, score_state

GOLDEN = Path(__file__).parent / "golden" / "anymal_soft_state.mcap"
STEP = 0.2  # [s] ANYmal C swing duration: the estimate's errors decorrelate over a step


def test_recorded_estimate_is_accurate_and_consistent() -> None:
    s = score_state(GOLDEN)
    assert s["ticks"] == 401 and not s["fell"]
    assert s["velocity_rmse"] < 0.03  # issue target 0.05 m/s for ANYmal C
    assert s["height_error"] < 0.02 and s["yaw_drift_deg"] < 2.0
    # NEES of the velocity (3 dof) with the published covariance: the run's mean lies in
    # the 95 % interval of a mean of chi-square(3) over one sample per footstep.
    lo, hi = chi2_mean_bounds(3, int(round(s["duration"] / STEP)))
    assert lo <= s["nees_mean"] <= hi, (s["nees_mean"], lo, hi)


def test_chi2_interval_matches_known_quantiles() -> None:
    """Wilson-Hilferty against tabulated chi-square quantiles (30 dof: 16.79, 46.98)."""
    lo, hi = chi2_mean_bounds(3, 10)
    assert abs(lo * 10 - 16.791) < 0.05 and abs(hi * 10 - 46.979) < 0.1
