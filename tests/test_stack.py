"""The whole stack as real processes over real Zenoh, recorded to real MCAP files."""

import json
from collections import Counter

from mcap.reader import make_reader

from sbip.recording.mcap_io import read_messages, read_metadata, recorded_config
from sbip.runtime.manifest import service_manifest
from sbip.testing import run_sbip

STACK_KEYS = {
    "robot/state",
    "sim/truth",
    "clock",
    "robot/command",
    "planner/plan",
    "estimator/terrain",
    "sim/status",
    "wbc/status",
    "planner/status",
    "estimator/status",
}


def up(tmp_path, base_port, name, *flags, duration="1.0"):
    path = tmp_path / f"{name}.mcap"
    out = run_sbip(
        "up",
        "--duration",
        duration,
        "--record",
        str(path),
        "--base-port",
        str(base_port),
        "--no-kpi",
        *flags,
        timeout=600,
    )
    return out, path


def test_up_records_every_key_with_counts_matching_publishers(tmp_path, base_port):
    out, path = up(tmp_path, base_port, "run", "--robot", "anymal_c", duration="2.0")
    assert out.returncode == 0, out.stdout + out.stderr
    with path.open("rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert STACK_KEYS <= topics, topics
    for channel in summary.channels.values():
        assert summary.schemas[channel.schema_id].data, channel.topic
    meta = read_metadata(path)["recording"]
    assert json.loads(meta["gaps"]) == []
    assert json.loads(meta["final_status_missing"]) == []
    counts = Counter(m.key for m in read_messages(path))
    # 2 s at 200 Hz: states at t = 0, 5 ms, ..., 2 s; one command per state.
    assert counts["robot/state"] == counts["robot/command"] == counts["sim/truth"] == 401
    assert counts["planner/plan"] == 201
    # The publishers' final status counts equal what the file holds.
    finals, final_status = {}, {}
    cfg = recorded_config(path)
    for m in read_messages(
        path, {"sim/status", "wbc/status", "planner/status", "estimator/status"}
    ):
        msg = m.decode()
        if not msg["alive"]:
            finals[msg["service"]] = msg["published"]
            final_status[msg["service"]] = msg
    assert set(finals) == {"sim", "wbc", "planner", "estimator"}
    for published in finals.values():
        for key, n in published.items():
            if not key.endswith("/status"):
                assert counts[key] == n, key
    # The manifests are the contract: each service published exactly its declared outputs
    # (and status), subscribed to every input this config reads and to nothing undeclared.
    for name, msg in final_status.items():
        manifest = service_manifest(name)
        assert set(msg["published"]) == set(manifest.writes), name
        reads = {p.key for p in manifest.inputs if p.required and p.active(cfg)}
        assert reads <= set(msg["subscribed"]) <= set(manifest.reads), name
        assert all(msg["subscribed"][k] > 0 for k in reads - {"operator/cmd_vel"}), name
    declared = {k for m in map(service_manifest, finals) for k in m.writes}
    assert topics <= declared, topics - declared


def test_lockstep_runs_are_identical(tmp_path, base_port):
    payloads = []
    for i in range(2):
        out, path = up(
            tmp_path,
            base_port + 20 * i,
            f"det{i}",
            "--robot",
            "solo12",
            "--vx",
            "0.1",
            "--start-time",
            "0.2",
            duration="1.0",
        )
        assert out.returncode == 0, out.stdout + out.stderr
        runs = {}
        for m in read_messages(path):
            if not m.key.endswith("/status"):
                runs.setdefault(m.key, []).append(m.payload)
        payloads.append(runs)
    a, b = payloads
    assert a.keys() == b.keys()
    for key in a:
        assert len(a[key]) == len(b[key]), key
        assert a[key] == b[key], f"{key} differs between two lockstep runs"
