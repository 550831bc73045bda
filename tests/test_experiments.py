"""Experiment bookkeeping: run plans and the relative-change summary (no runs here)."""

import math

import pytest

from sbip.experiments import markdown_table, plan_runs, summarise


def test_plans_have_the_papers_configurations():
    t3 = plan_runs("table3", 3)
    assert len(t3) == 2 * 2 * 2 * 3
    assert {(r.robot, r.terrain) for r in t3} == {
        ("anymal_c", "rigid"),
        ("anymal_c", "soft_anymal"),
        ("solo12", "rigid"),
        ("solo12", "soft_solo"),
    }
    assert {r.combo for r in t3} == {"RC+RP", "SC+SP"} and {r.vx for r in t3} == {0.15}
    f8 = plan_runs("fig8", 3)
    assert len(f8) == 2 * 4 * 3 and {r.vx for r in f8} == {0.2}
    t4 = plan_runs("table4", 1)
    assert all(r.ramp_step == 0.1 and "--stop-on-fall" in r.flags() for r in t4)
    t5 = plan_runs("table5", 3)
    assert {r.incline_deg for r in t5} == {0.0, 5.0, 10.0} and {r.robot for r in t5} == {"solo12"}
    assert len({r.name for r in t3 + f8 + t5}) == len(t3 + f8 + t5)  # one file per run
    with pytest.raises(ValueError, match="unknown experiment"):
        plan_runs("table9", 1)


def row(combo, seed, h, cot):
    return {
        "robot": "anymal_c",
        "terrain": "soft_anymal",
        "incline_deg": 0.0,
        "combo": combo,
        "seed": seed,
        "h_rmse": h,
        "cot_paper": cot,
    }


def test_summary_mean_std_and_relative_change_against_rcrp():
    rows = [
        row("RC+RP", 0, 0.10, 2.0),
        row("RC+RP", 1, 0.14, 2.0),
        row("SC+SP", 0, 0.09, 3.0),
        row("SC+SP", 1, 0.09, 1.0),
    ]
    summary = {e["combo"]: e for e in summarise(rows)}
    assert summary["RC+RP"]["h_rmse_mean"] == pytest.approx(0.12)
    assert summary["RC+RP"]["h_rmse_std"] == pytest.approx(0.02)
    # (KPI_SCSP - KPI_RCRP) / KPI_RCRP, the paper's Table III definition.
    assert summary["SC+SP"]["h_rmse_rel"] == pytest.approx((0.09 - 0.12) / 0.12)
    assert summary["SC+SP"]["cot_paper_rel"] == pytest.approx(0.0)
    assert summary["RC+RP"]["h_rmse_rel"] == pytest.approx(0.0)
    assert math.isnan(summary["SC+SP"]["slip_mean"])  # KPI missing from the rows
    table = markdown_table(list(summary.values()), ("h_rmse",))
    assert "-25 %" in table
