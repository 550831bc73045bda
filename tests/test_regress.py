"""Replay regression checks: every service re-run on every golden recording.

The goldens (``tests/golden/*.mcap``, made by ``tools/make_goldens.sh``) are 2 s lockstep
runs of the whole stack. Lockstep is deterministic, so each service's core fed the
recorded inputs must give back the recorded outputs; a deliberate parameter change must be
caught and located (key, field, first diverging stamp).
"""

import json
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sbip.analysis.compare import compare_recordings
from sbip.config.layers import ConfigError
from sbip.recording.mcap_io import read_messages, read_metadata, recorded_config
from sbip.regress.config import Tolerances, load_tolerances, parse_set
from sbip.regress.live import run_live
from sbip.regress.offline import regress_targets, run_regress
from sbip.runtime.due import seconds_to_ns
from sbip.testing import run_sbip

GOLDEN_DIR = Path(__file__).parent / "golden"
GOLDENS = {
    "anymal_soft": ("anymal_c", "soft", 2000.0, 100.0),
    "anymal_rigid": ("anymal_c", "rigid", 1.0e6, 100.0),
    "solo12_soft": ("solo12", "soft", 400.0, 15.0),
    "solo12_rigid": ("solo12", "rigid", 1.0e6, 100.0),
}
SERVICES = ("wbc", "planner", "estimator")
# 2 s of lockstep: states at 0, 5 ms, ..., 2 s (200 Hz), plans at 0, 10 ms, ..., 2 s.
TICKS = {"wbc": 401, "estimator": 401, "planner": 201}
OUTPUT = {"wbc": "robot/command", "planner": "planner/plan", "estimator": "estimator/terrain"}
STACK_KEYS = {
    "robot/state",
    "robot/command",
    "sim/truth",
    "clock",
    "planner/plan",
    "estimator/terrain",
}


def golden(name: str) -> Path:
    return GOLDEN_DIR / f"{name}.mcap"


@pytest.fixture(scope="module")
def tolerances() -> Tolerances:
    return load_tolerances()


def test_regress_entry_points_installed():
    assert set(SERVICES) <= set(regress_targets())


@pytest.mark.parametrize("service", SERVICES)
@pytest.mark.parametrize("name", sorted(GOLDENS))
def test_regress_service_reproduces_golden(name, service, tolerances):
    result = run_regress(golden(name), service, tolerances)
    worst = max(f.max_abs for f in result.fields)
    print(f"{name} {service}: {result.compared} outputs, max |err| {worst:.3g}")
    assert result.ok, [f.as_dict() for f in result.failures] + result.notes
    assert result.ticks == result.compared == TICKS[service]
    assert {f.key for f in result.fields} == {OUTPUT[service]}
    # Same code, same inputs: within round-off, which config/regress_tolerances.toml
    # bounds (1e-9 for every field but tau, which another CPU rounds differently).


def test_regress_cli_reports_wbc_gain_change():
    # A 10 % base position gain change. The first tick (t = 0) holds the pose measured at
    # that tick, so its base error is zero and the gain cannot matter there: the first
    # diverging stamp is the second tick, 5 ms.
    out = run_sbip(
        "regress",
        str(golden("anymal_soft")),
        "--service",
        "wbc",
        "--set",
        "wbc.base_linear_kp=110.0",
        "--max-ticks",
        "40",
        timeout=300,
    )
    assert out.returncode == 1, out.stdout + out.stderr
    assert "MISMATCH robot/command field tau" in out.stdout
    assert "first diverging stamp 0.005 s (5000000 ns)" in out.stdout
    out = run_sbip(
        "regress",
        str(golden("anymal_soft")),
        "--service",
        "wbc",
        "--set",
        "wbc.base_linear_kp=110.0",
        "--max-ticks",
        "40",
        "--json",
        timeout=300,
    )
    report = json.loads(out.stdout)
    assert not report["ok"]
    first = report["first_failure"]
    assert (first["key"], first["field"], first["first_fail_stamp"]) == (
        "robot/command",
        "tau",
        5_000_000,
    )
    assert first["max_abs"] > 1e-3
    assert report["overrides"] == {"wbc": {"base_linear_kp": 110.0}}


def test_regress_reports_planner_step_height_change(tolerances):
    # h_step bar 0.05 -> 0.06 m on rigid ground (RP: no sink term): every plan's
    # step_height is off by exactly 0.01 from the first one, and the swing foot
    # trajectories from walking onset (command.start_time = 1 s), the swing apex by 0.01 m.
    path = golden("solo12_rigid")
    start = recorded_config(path)["command"]["start_time"]
    result = run_regress(path, "planner", tolerances, parse_set(["planner.step_height=0.06"]))
    assert not result.ok
    failed = {f.field: f for f in result.failures}
    assert set(failed) == {"step_height", "foot_positions", "foot_velocities", "foot_accelerations"}
    assert failed["step_height"].first_fail_stamp == 0
    assert failed["step_height"].failed == TICKS["planner"]
    assert failed["step_height"].max_abs == pytest.approx(0.01, abs=1e-12)
    assert failed["foot_positions"].first_fail_stamp == seconds_to_ns(start)
    assert failed["foot_positions"].max_abs == pytest.approx(0.01, abs=1e-9)
    ok = {f.field for f in result.fields if f.ok}
    assert {"base_position", "contact", "footholds", "zmp", "t"} <= ok


def test_regress_reports_estimator_change(tolerances):
    # A shorter RLS memory changes the online kp, kd estimate, not the filtered plane.
    overrides = parse_set(["estimator.rls_forgetting=0.99"])
    result = run_regress(golden("anymal_soft"), "estimator", tolerances, overrides, max_ticks=100)
    failed = {f.field for f in result.failures}
    assert {"kp_est", "kd_est"} <= failed
    assert not failed & {"plane", "normal", "filtered_points", "penetration", "contact"}


def test_regress_tolerance_file_is_applied(tmp_path):
    loose = tmp_path / "loose.toml"
    loose.write_text('[default]\natol = 1e-9\n\n["robot/command"]\ntau = { atol = 1e3 }\n')
    args = ("--service", "wbc", "--set", "wbc.base_linear_kp=110.0", "--max-ticks", "20")
    out = run_sbip("regress", str(golden("anymal_rigid")), *args, "--tolerances", str(loose))
    assert out.returncode == 0, out.stdout + out.stderr
    strict = tmp_path / "strict.toml"
    strict.write_text("[default]\natol = 0.0\nrtol = 0.0\n")
    out = run_sbip(
        "regress", str(golden("anymal_rigid")), "--service", "wbc", "--max-ticks", "20",
        "--tolerances", str(strict),
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr  # exact reproduction passes atol 0


def test_regress_rejects_bad_arguments(tmp_path):
    path = str(golden("solo12_rigid"))
    out = run_sbip("regress", path, "--service", "planner", "--set", "planner.step_hight=0.06")
    assert out.returncode == 2 and "planner.step_hight" in out.stderr
    out = run_sbip("regress", path, "--service", "sim")
    assert out.returncode == 2 and "no regress entry point" in out.stderr
    out = run_sbip("regress", str(tmp_path / "none.mcap"), "--service", "wbc")
    assert out.returncode == 2 and "not found" in out.stderr
    with pytest.raises(ConfigError):
        parse_set(["wbc"])
    assert parse_set(["wbc.swing_kp=[1, 2, 3]", "wbc.kind=rigid", "a.b.c=true"]) == {
        "wbc": {"swing_kp": [1, 2, 3], "kind": "rigid"},
        "a": {"b": {"c": True}},
    }


def test_regress_live_service_process_reproduces_golden(tolerances):
    # The distributed path: `sbip service wbc` against `sbip replay` of the recorded
    # states, plans and terrain estimates, compared on what it publishes.
    result = run_live(golden("solo12_rigid"), "wbc", tolerances, rate=1.0)
    assert result.ok, [f.as_dict() for f in result.failures] + result.notes
    assert result.compared == TICKS["wbc"]


@pytest.mark.parametrize("name", sorted(GOLDENS))
def test_regress_golden_is_valid_mcap(name):
    path = golden(name)
    robot, kind, kp, kd = GOLDENS[name]
    assert path.stat().st_size < 1_000_000
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        # Reading every message checks every chunk's CRC.
        counted = Counter(channel.topic for _, channel, _ in reader.iter_messages())
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == sum(counted.values())
    topics = {c.topic for c in summary.channels.values()}
    assert STACK_KEYS <= topics
    for channel in summary.channels.values():
        assert channel.message_encoding == "msgpack"
        assert summary.schemas[channel.schema_id].encoding == "jsonschema"
    assert counted == Counter(m.key for m in read_messages(path))
    assert counted["robot/state"] == counted["robot/command"] == 401
    assert counted["planner/plan"] == 201
    meta = read_metadata(path)
    assert json.loads(meta["recording"]["gaps"]) == []
    cfg = recorded_config(path)
    assert cfg["mode"] == "lockstep" and cfg["duration"] == 2.0
    assert (cfg["robot"]["name"], cfg["planner"]["kind"], cfg["wbc"]["kind"]) == (
        robot,
        kind,
        kind,
    )
    assert (cfg["terrain"]["kp"], cfg["terrain"]["kd"]) == (kp, kd)


def test_regress_goldens_are_not_git_ignored():
    root = GOLDEN_DIR.parent.parent
    try:
        out = subprocess.run(
            ["git", "check-ignore", *(str(golden(n)) for n in GOLDENS)],
            cwd=root,
            capture_output=True,
            text=True,
        )
    except FileNotFoundError:
        pytest.skip("git not installed")
    if out.returncode == 128:
        pytest.skip("not a git checkout")
    assert out.returncode == 1 and out.stdout == "", out.stdout  # 1: none is ignored


def test_compare_golden_with_itself_is_identical():
    path = golden("solo12_rigid")
    report = compare_recordings(path, path)
    assert report["identical"]
    assert all(c["a"] == c["b"] for c in report["counts"].values())
    assert all(f["max_abs"] == 0.0 for f in report["fields"])
    assert report["kpis"]["h_rmse"]["b_minus_a"] == 0.0


def test_compare_deltas_match_direct_computation():
    a, b = golden("solo12_soft"), golden("solo12_rigid")
    report = compare_recordings(a, b, kpis=True)
    assert not report["identical"]
    tau = {}
    for path in (a, b):
        tau[path] = {m.stamp: m.decode()["tau"] for m in read_messages(path, {"robot/command"})}
    common = sorted(set(tau[a]) & set(tau[b]))
    diff = np.abs(np.array([tau[b][s] - tau[a][s] for s in common]))
    entry = next(f for f in report["fields"] if (f["key"], f["field"]) == ("robot/command", "tau"))
    assert entry["messages"] == len(common) == 401
    assert entry["max_abs"] == pytest.approx(diff.max(), rel=1e-12)
    assert entry["mean_abs"] == pytest.approx(diff.mean(), rel=1e-12)
    assert report["kpis"]["terrain_kp"] == {"a": 400.0, "b": 1.0e6, "b_minus_a": 1.0e6 - 400.0}
    out = run_sbip("compare", str(a), str(b), "--json", "--no-kpi")
    assert out.returncode == 1, out.stderr  # the recordings differ
    assert json.loads(out.stdout)["counts"]["robot/state"] == {"a": 401, "b": 401}


def test_regress_mirrors_node_on_bad_and_missing_messages(tmp_path, tolerances):
    # A copy of a golden with the command at 50 ms dropped and the plan at 100 ms made
    # invalid (a NaN: the node rejects it at the boundary, so at the ticks that want it
    # the newest older plan is used, as for a skipped stamp).
    import msgpack

    from sbip.recording.recorder import McapSink
    from sbip.runtime.messages import _pack_default

    src = golden("solo12_rigid")
    dst = tmp_path / "edited.mcap"
    sink = McapSink(dst, metadata={"config": read_metadata(src)["config"]})
    for m in read_messages(src):
        payload = m.payload
        if m.key == "robot/command" and m.stamp == 50_000_000:
            continue
        if m.key == "planner/plan" and m.stamp == 100_000_000:
            msg = m.decode()
            msg["base_position"] = msg["base_position"].copy()
            msg["base_position"][0, 0] = np.nan
            payload = msgpack.packb(msg, default=_pack_default, use_bin_type=True)
        sink.write(m.key, payload, m.log_time)
    sink.close()
    result = run_regress(dst, "wbc", tolerances, max_ticks=40)
    assert result.missing_recorded == [50_000_000]
    assert any("planner/plan" in n and "left out" in n for n in result.notes), result.notes
    assert result.compared == 39 and not result.ok
    # The planner itself sees its output at 100 ms as unrecorded.
    result = run_regress(dst, "planner", tolerances, max_ticks=20)
    assert result.missing_recorded == [100_000_000]


def test_compare_field_delta_rules():
    from sbip.analysis.compare import field_delta

    d, scale = field_delta(np.array([1.0, -2.0]), np.array([1.5, -2.0]))
    assert d.tolist() == [0.5, 0.0] and scale.tolist() == [1.0, 2.0]
    assert field_delta(np.array([True, False]), np.array([True, True]))[0].tolist() == [0, 1]
    assert field_delta("soft", "rigid")[0].tolist() == [np.inf]
    assert field_delta("soft", "soft")[0].tolist() == [0.0]
    assert field_delta(np.zeros(3), np.zeros(4))[0].tolist() == [np.inf]
    assert field_delta(None, None)[0].size == 0
    assert field_delta(None, 1.0)[0].tolist() == [np.inf]


def test_regress_fills_config_keys_added_after_recording(tmp_path, tolerances):
    # A recording made before wbc.sigma existed: today's default fills it (noted), the
    # recorded values win everywhere else, and the run still reproduces.
    from sbip.recording.recorder import McapSink

    src = golden("solo12_rigid")
    cfg = recorded_config(src)
    del cfg["wbc"]["sigma"]
    dst = tmp_path / "old_config.mcap"
    sink = McapSink(dst, metadata={"config": {"json": json.dumps(cfg)}})
    for m in read_messages(src, {"robot/state", "robot/command", "planner/plan", "clock"}):
        sink.write(m.key, m.payload, m.log_time)
    for m in read_messages(src, {"estimator/terrain"}):
        sink.write(m.key, m.payload, m.log_time)
    sink.close()
    result = run_regress(dst, "wbc", tolerances, max_ticks=10)
    assert result.ok, result.notes
    assert any("wbc.sigma" in n for n in result.notes)


@pytest.mark.parametrize("service", ("state", *SERVICES))
def test_regress_reproduces_the_state_estimate_golden(service, tolerances):
    """anymal_soft_state: noise on, controllers fed by state/estimate (--state-source
    estimate). The state service reproduces its estimates, and each controller its
    outputs from the recorded estimates written over the base fields, as its node does."""
    result = run_regress(golden("anymal_soft_state"), service, tolerances)
    assert result.ok, [f.as_dict() for f in result.failures] + result.notes
    assert result.ticks == result.compared == TICKS.get(service, 401)
    assert max(f.max_abs for f in result.fields) <= 1e-9


def test_a_key_retired_since_the_recording_is_ignored_with_a_note(tmp_path, tolerances):
    """A recorded config was valid when it was recorded: a key today's schema lacks was
    retired since, so regress drops it (and says so) instead of refusing the file."""
    from sbip.regress.config import recording_config
    from sbip.testing import rewrite_without

    src = golden("anymal_soft")
    cfg = recorded_config(src)
    cfg["sim"]["a_retired_key"] = 3
    old = tmp_path / "old.mcap"
    rewrite_without(src, old, set(), config=cfg)
    notes: list[str] = []
    resolved = recording_config(old, {}, notes)
    assert "a_retired_key" not in resolved["sim"]
    retired = [n for n in notes if n.startswith("retired since the recording, ignored: ")]
    assert len(retired) == 1 and "sim.a_retired_key" in retired[0].split(": ")[1].split(", ")
    result = run_regress(old, "wbc", tolerances)
    assert result.ok, [f.as_dict() for f in result.failures] + result.notes
