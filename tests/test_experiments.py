"""Experiment bookkeeping (run plans, the relative-change summary) and one short
experiment through the CLI with real stacks."""

import csv
import math
from pathlib import Path

import pytest

from sbip.experiments.definitions import plan_runs
from sbip.experiments.runs import failure_reason
from sbip.experiments.summary import strongest, summarise
from sbip.experiments.tables import markdown_table, relative_text
from sbip.recording.mcap_io import recorded_config
from sbip.testing import run_sbip


def test_plans_have_the_papers_configurations():
    t3 = plan_runs("table3", 3)
    assert {(r.robot, r.terrain) for r in t3} == {
        ("anymal_c", "rigid"),
        ("anymal_c", "soft_anymal"),
        ("solo12", "rigid"),
        ("solo12", "soft_solo"),
    }
    assert {r.combo for r in t3} == {"RC+RP", "RC+RPcp", "SC+SP"} and {r.vx for r in t3} == {0.15}
    assert len(t3) == 2 * 2 * 3 * 3
    # The two baselines differ only by the ground RP plans on.
    rp, cp = (next(r for r in t3 if r.combo == c and r.seed == 0) for c in ("RC+RP", "RC+RPcp"))
    assert cp.flags()[-2:] == ["--rigid-ground", "stance_feet"]
    assert cp.flags()[:-2] == rp.flags()
    f8 = plan_runs("fig8", 3)
    assert len(f8) == 2 * 5 * 3 and {r.vx for r in f8} == {0.2}
    t4 = plan_runs("table4", 1)
    assert all(r.ramp_step == 0.1 and "--stop-on-fall" in r.flags() for r in t4)
    t5 = plan_runs("table5", 3)
    assert {r.incline_deg for r in t5} == {0.0, 5.0, 10.0} and {r.robot for r in t5} == {"solo12"}
    assert len({r.name for r in t3 + f8 + t5}) == len(t3 + f8 + t5)  # one file per run
    with pytest.raises(ValueError, match="unknown experiment"):
        plan_runs("table9", 1)


def row(combo, seed, h, cot, fell=0.0, fall_time=math.nan):
    return {
        "exit": 0,
        "robot": "anymal_c",
        "terrain": "soft_anymal",
        "incline_deg": 0.0,
        "combo": combo,
        "seed": seed,
        "h_rmse": h,
        "cot_paper": cot,
        "fell": fell,
        "fall_time": fall_time,
        "fall_source": "truth",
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
    assert "-25 % vs RC+RP" in table


def test_relative_change_is_against_the_stronger_baseline_on_each_kpi():
    """RC+RP (undeformed plane) and RC+RPcp (contact plane): each wins one KPI, and a
    baseline that fell is passed over, for every KPI but the fall ones."""
    rows = [
        row("RC+RP", 0, 0.10, 2.0),
        row("RC+RP", 1, 0.10, 2.0),
        row("RC+RPcp", 0, 0.05, 1.0),
        row("RC+RPcp", 1, 0.05, 1.0),
        row("SC+SP", 0, 0.06, 4.0),
        row("SC+SP", 1, 0.06, 4.0),
    ]
    by = {e["combo"]: e for e in summarise(rows)}
    sc, rp, cp = by["SC+SP"], by["RC+RP"], by["RC+RPcp"]
    # h_rmse: lower is better, RC+RPcp wins; cot_paper (progress per torque^2): higher
    # is better, RC+RP wins.
    assert strongest([rp, cp], "h_rmse") is cp and strongest([rp, cp], "cot_paper") is rp
    assert (sc["h_rmse_base"], sc["cot_paper_base"]) == ("RC+RPcp", "RC+RP")
    assert sc["h_rmse_rel"] == pytest.approx((0.06 - 0.05) / 0.05)
    assert sc["cot_paper_rel"] == pytest.approx((4.0 - 2.0) / 2.0)
    assert relative_text(sc, [rp, cp], "h_rmse") == "+20 % vs RC+RPcp"
    assert relative_text(sc, [rp, cp], "cot_paper") == "+100 % vs RC+RP"
    # A KPI with no better direction takes the h_rmse pick; a tie goes to the paper's RC+RP.
    assert strongest([rp, cp], "mean_speed") is cp
    assert strongest([cp, dict(rp, h_rmse_mean=0.05)], "h_rmse")["combo"] == "RC+RP"
    table = markdown_table(list(by.values()), ("h_rmse", "cot_paper"))
    sc_line = next(line for line in table.splitlines() if "SC+SP" in line)
    assert "(+20 % vs RC+RPcp)" in sc_line and "(+100 % vs RC+RP)" in sc_line
    assert "vs" not in next(line for line in table.splitlines() if "RC+RPcp" in line)
    # RC+RPcp falls in one run: RC+RP is the only one compared on h_rmse, and for the
    # fall time the one that stood longer.
    rows[2].update(fell=1.0, fall_time=2.0)
    rows[0].update(fell=1.0, fall_time=1.0)
    rows[1].update(fell=1.0, fall_time=1.0)
    rows[3].update(fell=1.0, fall_time=4.0)
    by = {e["combo"]: e for e in summarise(rows)}
    sc, bases = by["SC+SP"], [by["RC+RP"], by["RC+RPcp"]]
    assert strongest(bases, "fall_time")["combo"] == "RC+RPcp"  # 3 s against 1 s
    assert relative_text(sc, bases, "h_rmse") == "n/a (RC+RP fell 2/2; RC+RPcp fell 2/2)"
    rows[0].update(fell=0.0)
    rows[1].update(fell=0.0)
    by = {e["combo"]: e for e in summarise(rows)}
    sc, bases = by["SC+SP"], [by["RC+RP"], by["RC+RPcp"]]
    assert strongest(bases, "h_rmse")["combo"] == "RC+RP"
    assert relative_text(sc, bases, "h_rmse") == "-40 % vs RC+RP"


def test_no_relative_change_against_a_baseline_that_fell():
    """RC+RP fell in 2 of 3 runs: its mean RMSE averages walks with falls, so SC+SP's
    change against it is n/a with the fall count; fall KPIs are still compared."""
    rows = [
        row("RC+RP", 0, 0.70, 2.0, fell=1.0, fall_time=1.6),
        row("RC+RP", 1, 0.60, 2.0, fell=1.0, fall_time=1.8),
        row("RC+RP", 2, 0.05, 2.0),
        row("SC+SP", 0, 0.04, 1.0),
        row("SC+SP", 1, 0.04, 1.0, fell=1.0, fall_time=3.4),
        row("SC+SP", 2, 0.04, 1.0),
    ]
    summary = summarise(rows)
    by = {e["combo"]: e for e in summary}
    sc, rc = by["SC+SP"], by["RC+RP"]
    assert (rc["falls"], sc["falls"]) == (2, 1)
    assert math.isnan(sc["h_rmse_rel"]) and math.isnan(sc["cot_paper_rel"])
    assert sc["fall_time_rel"] == pytest.approx((3.4 - 1.7) / 1.7)
    assert relative_text(sc, rc, "h_rmse") == "n/a (baseline fell 2/3)"
    assert relative_text(sc, rc, "fall_time") == "+100 % vs RC+RP"
    table = markdown_table(summary, ("h_rmse", "fall_time", "fell"))
    sc_line = next(line for line in table.splitlines() if "SC+SP" in line)
    assert "| 0.04 ± 0 (n/a (baseline fell 2/3)) | 3.4 ± 0 (+100 % vs RC+RP) | 1/3 |" in sc_line
    assert "| 2/3 |" in table and "| 1/3 |" in table
    # A summary written before the fall counts existed: fell_mean x runs.
    old = {k: v for k, v in rc.items() if k not in ("falls", "falls_unknown")}
    assert relative_text(sc, old, "l_rmse") == "n/a (baseline fell 2/3)"
    # A baseline whose falls are unknown (no sim/truth, no robot model) is not compared.
    rows[2]["fell"] = math.nan
    rows[0]["fell"] = rows[1]["fell"] = 0.0
    by = {e["combo"]: e for e in summarise(rows)}
    assert relative_text(by["SC+SP"], by["RC+RP"], "h_rmse") == "n/a (baseline falls unknown)"
    # A baseline that walked every run: a percentage.
    rows[2]["fell"] = 0.0
    by = {e["combo"]: e for e in summarise(rows)}
    assert relative_text(by["SC+SP"], by["RC+RP"], "h_rmse") == "-91 % vs RC+RP"


def service_log_tails(logs: Path, lines: int = 15) -> str:
    """The last lines of every service log under ``logs`` (why a run failed, in the
    assertion message: CI keeps no temporary files)."""
    tails = []
    for log in sorted(logs.glob("*/*.log")):
        tail = log.read_text(errors="replace").splitlines()[-lines:]
        tails.append(f"\n--- {log.relative_to(logs)}\n" + "\n".join(tail))
    return "".join(tails)


def test_a_failed_runs_reason_is_sbip_ups_list_of_failures():
    stderr = (
        "sbip up: wbc died (exit 1): ValueError: boom\n"
        "sbip up: failed: wbc (exit 1), recorder (exit 4: lockstep gap)\n"
        "sbip up: service logs in /tmp/x/logs/run\n"
    )
    assert failure_reason(stderr) == (
        "sbip up: failed: wbc (exit 1), recorder (exit 4: lockstep gap) "
        "(service logs in /tmp/x/logs/run)"
    )
    assert failure_reason("Traceback\nKeyError: 'x'\n") == "KeyError: 'x'"
    assert failure_reason("") == ""


def test_an_ablation_experiment_runs_its_subset_with_its_config(tmp_path):
    """table3, RC+RP only, 1 s runs, with RP planning on the stance feet: four real stacks."""
    ablation = tmp_path / "rp_stance_feet.toml"
    ablation.write_text('[planner]\nrigid_ground = "stance_feet"\n')
    out = tmp_path / "out"
    args = ("experiment", "table3", "--runs", "1", "--duration", "1", "--out", str(out))
    res = run_sbip(*args, "--combos", "RC+RP", "--config", str(ablation), "--jobs", "2")
    assert res.returncode == 0, res.stdout + res.stderr + service_log_tails(out / "logs")
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert len(rows) == 4 and {r["combo"] for r in rows} == {"RC+RP"}
    assert all(r["exit"] == "0" for r in rows)
    for r in rows:
        cfg = recorded_config(r["mcap"])
        assert cfg["planner"]["rigid_ground"] == "stance_feet"
        assert cfg["robot"]["name"] == r["robot"] and cfg["terrain"]["kp"] > 0
    assert (out / "summary.md").is_file()
    # Bad subsets and missing files are refused before anything runs.
    bad = run_sbip(*args, "--combos", "XX+YY")
    assert bad.returncode == 2 and "RC+RP" in bad.stderr
    missing = run_sbip(*args, "--config", str(tmp_path / "nope.toml"))
    assert missing.returncode == 2 and "no config file" in missing.stderr


def test_failed_runs_are_listed_not_averaged_and_make_the_exit_non_zero(tmp_path):
    """Runs whose stack refuses its config (sbip up exits 2): each is listed, none counts."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[terrain]\nkp = -5.0\n")
    out = tmp_path / "out"
    res = run_sbip(
        "experiment", "fig8", "--runs", "1", "--duration", "0.5", "--out", str(out),
        "--combos", "SC+SP", "--config", str(bad), "--jobs", "2",
    )  # fmt: skip
    assert res.returncode == 1, res.stdout + res.stderr
    assert res.stderr.count("FAILED anymal_c-fig8_t") == 2  # two terrains, one run each
    assert "terrain.kp: Expected `float` > 0.0" in res.stderr and "2 of 2 runs failed" in res.stderr
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["runs"], r["failed"]) for r in summary] == [("0", "1")] * 2


def test_summary_counts_only_valid_runs():
    rows = [row("RC+RP", 0, 0.10, 2.0), row("RC+RP", 1, 0.50, 2.0), row("RC+RP", 2, 0.14, 2.0)]
    for r, (code, error) in zip(rows, [(0, ""), (1, "wbc died"), (0, "")], strict=True):
        r.update(exit=code, error=error, name=f"run{r['seed']}")
    rows[2]["error"] = "run.mcap ends at 5.09 s, truncated"
    (entry,) = summarise(rows)
    assert entry["runs"] == 1 and entry["failed"] == 2
    assert entry["h_rmse_mean"] == pytest.approx(0.10)  # the failed runs' 0.50, 0.14 left out
    assert "1 (2 failed)" in markdown_table([entry], ("h_rmse",))
