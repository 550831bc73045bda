"""``sbip experiment envelope``: the grid file, the cell runs' flags, and a 2x1 grid of
short real runs end to end (two stacks, ~1 min on a loaded 2-core machine)."""

import csv
import json
import math

import matplotlib.image
import pytest

from sbip.experiments.envelope import goal_check, load_grid, plan
from sbip.recording.mcap_io import recorded_config
from sbip.testing import run_sbip

GRID = """
[tiny]
robot = "anymal_c"
kp = [1500.0, 3000.0]
kd = [100.0]
incline_deg = [0.0]
heading_deg = [0.0]
speed = [0.2]
combos = ["SC+SP"]
runs = 1
duration = 1.0

[tiny.goal]
kp_min = 1000.0
kd_min = 40.0
speed = 0.2
l_rmse_max = 0.06
l_rmse_incline_deg = 5.0
"""


def test_the_shipped_grids_load_and_plan():
    robot, grid = load_grid("anymal_c")
    assert robot == "anymal_c" and min(grid.kp) == 800.0 and max(grid.kp) == 4000.0
    _, specs = plan("anymal_c")
    n = len(grid.kp) * len(grid.kd) * len(grid.incline_deg) * len(grid.heading_deg)
    assert len(specs) == n * len(grid.speed) * len(grid.combos) * grid.runs
    assert len({s.name for s in specs}) == len(specs)  # one recording per run
    assert load_grid("solo12")[0] == "solo12"


def test_a_cell_run_sets_its_terrain_and_command_heading(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text(GRID.replace("heading_deg = [0.0]", "heading_deg = [90.0]"))
    _, specs = plan("tiny", path=path)
    flags = specs[0].flags()
    assert "--terrain" not in flags  # the robot's soft preset, with this cell's kp and kd
    value = {flags[i]: flags[i + 1] for i in range(len(flags) - 1) if flags[i].startswith("--")}
    assert (value["--kp"], value["--kd"]) == ("1500", "100")
    assert abs(float(value["--vx"])) < 1e-9 and float(value["--vy"]) == pytest.approx(0.2)


def test_bad_grids_are_refused_with_one_line(tmp_path):
    path = tmp_path / "grid.toml"
    for text, message in (
        (GRID.replace("runs = 1", "runs = 1\nrate = 3"), "unknown field"),
        (GRID.replace('["SC+SP"]', '["XX+YY"]'), r"XX\+YY"),
        (GRID.replace("kd = [100.0]", "kd = []"), "every axis"),
    ):
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_grid("tiny", path)
    with pytest.raises(ValueError, match="no grid 'nope'"):
        load_grid("nope", path)


def test_goal_counts_a_fall_and_a_missing_cell():
    _, grid = load_grid("anymal_c")

    def e(falls, l_rmse=0.04):
        return {"falls": falls, "runs": 1, "l_rmse_mean": l_rmse}

    cells = {
        (800.0, 100.0, 0.0, 0.0, 0.2, "SC+SP"): e(1),  # below kp_min: not in the goal
        (1000.0, 40.0, 0.0, 0.0, 0.2, "SC+SP"): e(0),
        (2000.0, 100.0, 0.0, 0.0, 0.2, "SC+SP"): e(1),
        (2000.0, 100.0, 0.0, 0.0, 0.2, "RC+RP"): e(1),  # not SC+SP
        (2000.0, 100.0, 5.0, 45.0, 0.2, "SC+SP"): e(0, l_rmse=0.07),
    }
    g = goal_check(grid, cells)
    assert (g["walk"], g["walk_cells"]) == ("not met", 2)
    assert g["walk_failing"] == [
        {"kp": 2000.0, "kd": 100.0, "heading_deg": 0.0, "falls": 1, "runs": 1}
    ]
    assert g["l_rmse"] == "not met" and g["l_rmse_failing"][0]["heading_deg"] == 45.0
    del cells[(2000.0, 100.0, 0.0, 0.0, 0.2, "SC+SP")]
    del cells[(2000.0, 100.0, 5.0, 45.0, 0.2, "SC+SP")]
    g = goal_check(grid, cells)
    assert (g["walk"], g["l_rmse"]) == ("met", "not run")


def test_envelope_2x1_grid_end_to_end(tmp_path):
    """Two 1 s cells (kp 1500 and 3000) with real stacks: runs.csv, the summary, the
    maps' matrices (1 kd x 2 kp) and the PNG; a second call resumes both runs."""
    path = tmp_path / "grid.toml"
    path.write_text(GRID)
    out = tmp_path / "out"
    args = ("experiment", "envelope", "--grid", "tiny", "--grid-file", str(path))
    res = run_sbip(*args, "--robot", "anymal_c", "--out", str(out), "--jobs", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted(float(r["kp"]) for r in rows) == [1500.0, 3000.0]
    for r in rows:
        cfg = recorded_config(r["mcap"])
        assert cfg["terrain"]["kp"] == float(r["kp"]) and cfg["terrain"]["kd"] == 100.0
        assert cfg["command"]["vx"] == pytest.approx(0.2) and cfg["command"]["vy"] == 0.0
        assert float(r["h_rmse"]) > 0.0  # scored from the recording
    env = json.loads((out / "envelope.json").read_text())
    assert env["axes"] == ["kp", "kd"] and env["kp"] == [1500.0, 3000.0] and env["kd"] == [100.0]
    (sl,) = env["slices"]
    mats = sl["combos"]["SC+SP"]
    assert mats["runs"] == [[1, 1]] and len(mats["falls"][0]) == 2
    assert mats["h_rmse_base"] == [[None, None]]  # no baseline in this grid: no change
    assert all(h is not None and 0.0 < h < 1.0 for h in mats["h_rmse"][0])
    assert env["goal"]["walk_cells"] == 2 and env["goal"]["l_rmse"] == "not run"
    summary = json.loads((out / "summary.json").read_text())
    assert {e["terrain"] for e in summary} == {"kp1500-kd100-h0-v0.2", "kp3000-kd100-h0-v0.2"}
    image = matplotlib.image.imread(out / "envelope.png")
    assert image.shape[0] > 100 and image.shape[1] > 3 * image.shape[0] / 2  # 1 row, 3 panels
    again = run_sbip(*args, "--out", str(out), "--resume", "--jobs", "2", timeout=120)
    assert again.returncode == 0, again.stderr
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert all(r["resumed"] == "True" and math.isnan(float(r["wall_s"])) for r in rows)
    bad = run_sbip(*args, "--robot", "solo12", "--out", str(out))
    assert bad.returncode == 2 and "is for anymal_c" in bad.stderr
