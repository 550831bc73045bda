"""Foxglove: the export of a recording and the live bridge, read by independent decoders.

- ``test_export_*``: ``sbip export --foxglove`` of a golden recording (ANYmal C, 2 s),
  read back with the mcap library; every Foxglove message is decoded with the protobuf
  schema the file embeds (Google's protobuf runtime, not the SDK that wrote it), and the
  transforms are checked against Pinocchio forward kinematics of the recorded joint
  angles and base pose; contact arrows and sinks against ``sim/truth``. ~15 s.
- ``test_live_stack_in_foxglove_client``: ``sbip up --foxglove PORT`` (SOLO12, 2 s
  lockstep) watched by Foxglove's own Node client (``@foxglove/ws-protocol``, installed
  by npm into a cache folder on first use): advertised channels, schemas, robot-time
  stamps, server time, transforms against forward kinematics. ~40-60 s.
- ``test_replay_in_foxglove_client``: ``sbip replay GOLDEN --foxglove PORT --wait-viewer``
  watched by the same client: every state of the file, in order, in robot time. ~20-40 s.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sbip.config.layers import resolve
from sbip.foxglove.scene import incline_normal, rotation_between, stl_bytes
from sbip.recording.mcap_io import read_messages
from sbip.testing import free_port_block, run_sbip, sbip_cmd

pin = pytest.importorskip("pinocchio")
pytest.importorskip("foxglove")
protobuf = pytest.importorskip("google.protobuf")

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden" / "anymal_soft.mcap"
NODE_DIR = ROOT / "tests" / "node"


# ---- independent decoding ---------------------------------------------------------------


def protobuf_class(schema_name: str, descriptor_set: bytes):
    """The message class of ``schema_name`` from a serialized FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(descriptor_set).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def reference_link_poses(robot: str):
    """Pinocchio model and data built here from the URDF, independent of the scene."""
    from sbip.paths import robots_share_dir

    urdf = robots_share_dir() / resolve(robot)["robot"]["urdf"]
    model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
    return model, model.createData()


def check_transforms(model, data, q: np.ndarray, transforms) -> int:
    """Assert each transform equals forward kinematics at ``q`` (``robot_base``: the
    free-flyer pose q[:7]); return how many."""
    pin.framesForwardKinematics(model, data, q)
    for tf in transforms:
        assert tf.parent_frame_id == "world"
        if tf.child_frame_id == "robot_base":
            r = tf.rotation
            np.testing.assert_allclose(
                [tf.translation.x, tf.translation.y, tf.translation.z], q[:3]
            )
            np.testing.assert_allclose(
                np.abs(np.dot([r.x, r.y, r.z, r.w], q[3:7])), 1.0, atol=1e-12
            )
            continue
        pose = data.oMf[model.getFrameId(tf.child_frame_id, pin.FrameType.BODY)]
        t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
        r = tf.rotation
        R = pin.Quaternion(r.w, r.x, r.y, r.z).toRotationMatrix()
        np.testing.assert_allclose(t, pose.translation, atol=1e-9, rtol=0)
        np.testing.assert_allclose(R, pose.rotation, atol=1e-9, rtol=0)
    return len(transforms)


# ---- pure parts ------------------------------------------------------------------------


def test_scene_geometry_helpers():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        q = rotation_between(a, b)
        R = pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix()
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    q = rotation_between([1, 0, 0], [-1, 0, 0])  # the degenerate half turn
    R = pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix()
    np.testing.assert_allclose(R @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    # The emulator's plane z = tan(t) x: its normal is orthogonal to a line on it.
    n = incline_normal(10.0)
    np.testing.assert_allclose(n @ [1.0, 0.0, math.tan(math.radians(10.0))], 0.0, atol=1e-15)
    # Binary STL: header, count, 50 bytes a triangle; the normal follows the winding.
    data = stl_bytes(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    assert len(data) == 84 + 50 and int.from_bytes(data[80:84], "little") == 1
    np.testing.assert_array_equal(np.frombuffer(data[84:96], "<f4"), [0, 0, 1])


def test_bridge_refuses_an_open_websocket_beyond_loopback(monkeypatch):
    from sbip.foxglove.bridge import check_host

    monkeypatch.delenv("SBIP_SECURITY", raising=False)
    assert check_host("127.0.0.1") is None and check_host("localhost") is None
    assert "no client authentication" in check_host("0.0.0.0")
    monkeypatch.setenv("SBIP_SECURITY", "off")
    assert check_host("0.0.0.0") is None


# ---- export ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "anymal.foxglove.mcap"
    result = run_sbip("export", "--foxglove", str(GOLDEN), str(out), timeout=300)
    assert result.returncode == 0, result.stderr
    return out


def _read_foxglove(path: Path) -> dict[str, list]:
    """topic -> [(log_time, decoded)] with each channel's embedded schema."""
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    classes: dict[int, object] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "protobuf":
                assert schema.encoding == "protobuf"
                if schema.id not in classes:
                    classes[schema.id] = protobuf_class(schema.name, schema.data)
                value = classes[schema.id].FromString(message.data)
            else:
                assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
                value = json.loads(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, value, schema))
    return out


def test_export_transforms_are_pinocchio_forward_kinematics(exported):
    topics = _read_foxglove(exported)
    states = {m.stamp: m.decode() for m in read_messages(GOLDEN, {"robot/state"})}
    model, data = reference_link_poses("anymal_c")
    bodies = {f.name for f in model.frames if f.type == pin.FrameType.BODY} - {"universe"}
    tfs = topics["/tf"]
    assert tfs[0][2].name == "foxglove.FrameTransforms"
    assert len(tfs) >= 0.9 * len(states) / 4  # 50 Hz of a 200 Hz state stream
    checked = 0
    for log_time, msg, _ in tfs:
        # Robot time: the log time is the state's stamp, and so is each transform's.
        assert log_time in states
        assert {tf.child_frame_id for tf in msg.transforms} == bodies | {"robot_base"}
        assert all(
            tf.timestamp.seconds * 10**9 + tf.timestamp.nanos == log_time for tf in msg.transforms
        )
        checked += check_transforms(model, data, states[log_time]["q"], msg.transforms)
    assert checked == len(tfs) * (len(bodies) + 1)
    # First message near robot time 0; every JSON state carries its stamp as log time.
    assert min(t for msgs in topics.values() for t, _, _ in msgs) < 10_000_000
    json_states = topics["/robot/state"]
    assert len(json_states) == len(states)
    for log_time, msg, _schema in json_states[:50]:
        assert msg["header"]["stamp"] == log_time
        np.testing.assert_array_equal(msg["q"], states[log_time]["q"])
    q_schema = json.loads(json_states[0][2].data)["properties"]["q"]
    assert q_schema["type"] == "array" and q_schema["items"]["type"] == "number"


def test_export_scene_shows_robot_terrain_forces_and_plan(exported):
    cfg = resolve("anymal_c")
    topics = _read_foxglove(exported)
    # Meshes: one entity per link with geometry, locked to the link, binary STL data.
    ((_, robot, _),) = topics["/scene/robot"]
    assert len(robot.entities) >= 30
    for entity in robot.entities:
        assert entity.frame_locked and entity.frame_id
        for model in entity.models:
            assert model.media_type == "model/stl"
            count = int.from_bytes(model.data[80:84], "little")
            assert count > 0 and len(model.data) == 84 + 50 * count
    # The undeformed surface: semi-transparent, its top face the plane z = 0 (no incline).
    ((_, terrain, _),) = topics["/scene/terrain"]
    cube = terrain.entities[0].cubes[0]
    assert cube.color.a == pytest.approx(cfg["view"]["surface_alpha"])
    assert cube.pose.position.z + cube.size.z / 2 == pytest.approx(0.0, abs=1e-12)
    # Contact arrows and sinks against the recorded truth at the same stamp.
    truths = {m.stamp: m.decode() for m in read_messages(GOLDEN, {"sim/truth"})}
    scale, radius = cfg["view"]["force_scale"], cfg["robot"]["foot_radius"]
    arrows = sinks = 0
    for log_time, update, _ in topics["/scene/contacts"]:
        truth = truths[log_time]
        entity = update.entities[0]
        loaded = [f for f in truth["contact_forces"] if np.linalg.norm(f) > 1e-6]
        assert len(entity.arrows) == len(loaded)
        for arrow, force in zip(entity.arrows, loaded, strict=True):
            length = arrow.shaft_length + arrow.head_length
            assert length == pytest.approx(np.linalg.norm(force) * scale, rel=1e-9)
            o = arrow.pose.orientation
            direction = pin.Quaternion(o.w, o.x, o.y, o.z).toRotationMatrix()[:, 0]
            np.testing.assert_allclose(direction, force / np.linalg.norm(force), atol=1e-9)
        sinking = [f for f, d in enumerate(truth["penetration"]) if d > 0]
        assert len(entity.lines) == len(sinking)
        for line, f in zip(entity.lines, sinking, strict=True):
            top, bottom = (np.array([p.x, p.y, p.z]) for p in line.points)
            assert np.linalg.norm(top - bottom) == pytest.approx(truth["penetration"][f], rel=1e-9)
            assert top[2] == pytest.approx(0.0, abs=1e-9)  # on the undeformed surface
            np.testing.assert_allclose(
                bottom, truth["foot_positions"][f] - [0, 0, radius], atol=1e-12
            )
        arrows += len(entity.arrows)
        sinks += len(entity.lines)
    assert arrows > 100 and sinks > 100  # soft ground: the stance feet sink
    # Plan: base path, ZMPs and footholds as in the plan message of that stamp.
    plans = {m.stamp: m.decode() for m in read_messages(GOLDEN, {"planner/plan"})}
    log_time, update, _ = topics["/scene/plan"][5]
    plan, entity = plans[log_time], update.entities[0]
    path = np.array([[p.x, p.y, p.z] for p in entity.lines[0].points])
    np.testing.assert_allclose(path, plan["base_position"], atol=1e-12)
    holds = np.array(
        [[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in entity.cylinders]
    )
    np.testing.assert_allclose(holds, plan["footholds"], atol=1e-12)
    zmp = np.array([[s.pose.position.x, s.pose.position.y] for s in entity.spheres])
    np.testing.assert_allclose(zmp, plan["zmp"], atol=1e-12)
    assert len(topics["/scene/terrain_estimate"]) > 10
    velocity = topics["/sbip/base_velocity"]
    assert len(velocity) == len(topics["/robot/state"])
    assert max(abs(m["cmd_vx"]) for _, m, _ in velocity) > 0.1  # the command reached the plot


def test_export_refuses_bad_input(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"abc")
    out = tmp_path / "out.mcap"
    result = run_sbip("export", "--foxglove", str(junk), str(out), timeout=120)
    assert result.returncode == 2 and "sbip export: " in result.stderr
    assert not out.exists() and len(result.stderr.strip().splitlines()) == 1


# ---- live --------------------------------------------------------------------------------


def node_client() -> Path:
    """The Node client in a cache folder with its npm packages (npm ci on first use)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the Foxglove client test")
    lock = (NODE_DIR / "package-lock.json").read_bytes()
    cache = Path(os.environ.get("SBIP_NODE_CACHE", Path.home() / ".cache" / "sbip" / "node"))
    target = cache / hashlib.sha1(lock).hexdigest()[:12]
    if not (target / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        target.mkdir(parents=True, exist_ok=True)
        for name in ("package.json", "package-lock.json"):
            shutil.copy(NODE_DIR / name, target / name)
        subprocess.run(
            [npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"],
            cwd=target,
            check=True,
            timeout=300,
        )
    shutil.copy(NODE_DIR / "foxglove_client.mjs", target / "foxglove_client.mjs")
    return target / "foxglove_client.mjs"


def test_live_stack_in_foxglove_client(tmp_path):
    script = node_client()
    base = free_port_block(10)
    port = base + 8
    record, seen = tmp_path / "run.mcap", tmp_path / "seen.json"
    client = subprocess.Popen(
        ["node", str(script), f"ws://127.0.0.1:{port}", str(seen), "240", "2000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    stack = subprocess.run(
        sbip_cmd(
            "up",
            "--robot",
            "solo12",
            "--duration",
            "2",
            "--record",
            str(record),
            "--base-port",
            str(base),
            "--foxglove",
            str(port),
            "--wait-viewer",
            "120",
            "--no-kpi",
        ),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert stack.returncode == 0, stack.stderr
    # The robot waited for the viewer (a 2 s lockstep run would be over before a client
    # that connects late on a loaded host subscribes).
    bridge_log = (record.with_suffix(".logs") / "foxglove.log").read_text()
    assert "a viewer subscribed; the robot may start" in bridge_log, bridge_log
    assert client.wait(timeout=60) == 0, client.stdout.read()
    got = json.loads(seen.read_text())
    assert not got["errors"], got["errors"]
    assert "time" in got["serverInfo"]["capabilities"]
    channels = {c["topic"]: c for c in got["channels"]}
    for topic in (
        "/tf",
        "/scene/robot",
        "/scene/terrain",
        "/scene/contacts",
        "/scene/plan",
        "/scene/terrain_estimate",
    ):
        assert channels[topic]["encoding"] == "protobuf", topic
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["/scene/contacts"]["schemaName"] == "foxglove.SceneUpdate"
    for key in (
        "robot/state",
        "robot/command",
        "sim/truth",
        "planner/plan",
        "estimator/terrain",
        "sbip/base_velocity",
    ):
        assert channels["/" + key]["encoding"] == "json", key
        assert channels["/" + key]["schemaEncoding"] == "jsonschema", key
    # JSON states: robot time as log time, every 5 ms, as the recording holds them.
    recorded = {m.stamp: m.decode() for m in read_messages(record, {"robot/state"})}
    states = {}
    for m in got["topics"]["/robot/state"]["messages"]:
        msg = json.loads(base64.b64decode(m["data"]))
        assert msg["header"]["stamp"] == int(m["log_time"])
        np.testing.assert_array_equal(msg["q"], recorded[int(m["log_time"])]["q"])
        states[int(m["log_time"])] = np.array(msg["q"])
    # Subscribed before the first state: it saw every one, but those the bridge dropped.
    dropped = int(re.search(r"(\d+) dropped \(queue full\)", bridge_log).group(1))
    assert len(states) >= len(recorded) - dropped > 0.8 * len(recorded), (len(states), dropped)
    # Transforms, decoded with the schema the server advertised, are FK of those states.
    tf = channels["/tf"]
    cls = protobuf_class(tf["schemaName"], base64.b64decode(tf["schema"]))
    model, data = reference_link_poses("solo12")
    checked = 0
    for m in got["topics"]["/tf"]["messages"]:
        if int(m["log_time"]) in states:
            msg = cls.FromString(base64.b64decode(m["data"]))
            checked += check_transforms(model, data, states[int(m["log_time"])], msg.transforms)
    assert checked >= 10 * 18  # SOLO12 has 17 links, and robot_base
    # The server clock follows robot time.
    times = [int(t) for t in got["times"]]
    assert times == sorted(times) and times[-1] == max(recorded)


def test_shipped_layout_is_built_from_the_scene_topics(exported):
    from sbip.foxglove.layout import layout_json

    shipped = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert shipped == layout_json(), (
        "regenerate: python -m sbip.foxglove.layout docs/foxglove-layout.json"
    )
    topics = _read_foxglove(exported)
    layout = json.loads(shipped)
    text = json.dumps(layout)
    import re

    named = set(re.findall(r'"(/[a-z_]+/[a-z_]+)', text))  # topics of plot paths and the scene
    assert named and named <= set(topics) | {"/wbc/status"}, named - set(topics)
    assert {"/sbip/base_velocity", "/sim/truth", "/wbc/status", "/scene/contacts"} <= named


def test_export_refuses_a_truncated_recording(tmp_path):
    cut = tmp_path / "cut.mcap"
    data = GOLDEN.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # no footer: what a killed recorder leaves
    out = tmp_path / "out.mcap"
    result = run_sbip("export", "--foxglove", str(cut), str(out), timeout=120)
    assert result.returncode == 3 and "truncated" in result.stderr, result.stderr
    assert not out.exists() and len(result.stderr.strip().splitlines()) == 1


def test_replay_in_foxglove_client(tmp_path):
    """``sbip replay FILE --foxglove PORT --wait-viewer S``: a recording played at twice
    its speed reaches a viewer that subscribed before the first message, every robot state
    in robot time, equal to the file's (but what the bridge reports it dropped)."""
    script = node_client()
    base = free_port_block(10)
    port = base + 8
    golden, seen = GOLDEN, tmp_path / "seen.json"
    client = subprocess.Popen(
        ["node", str(script), f"ws://127.0.0.1:{port}", str(seen), "120", "2000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    replay = subprocess.run(
        sbip_cmd(
            "replay",
            str(golden),
            "--rate",
            "2",
            "--quiet",
            "--base-port",
            str(base),
            "--foxglove",
            str(port),
            "--wait-viewer",
            "60",
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert replay.returncode == 0, replay.stderr
    assert client.wait(timeout=60) == 0, client.stdout.read()
    assert "a viewer subscribed; the robot may start" in replay.stdout, replay.stdout
    dropped = int(re.search(r"(\d+) dropped \(queue full\)", replay.stdout).group(1))
    got = json.loads(seen.read_text())
    assert not got["errors"], got["errors"]
    recorded = {m.stamp: m.decode()["q"] for m in read_messages(golden, {"robot/state"})}
    stamps = []
    for m in got["topics"]["/robot/state"]["messages"]:
        msg = json.loads(base64.b64decode(m["data"]))
        stamps.append(int(m["log_time"]))
        np.testing.assert_array_equal(msg["q"], recorded[stamps[-1]])
    assert stamps == sorted(stamps)
    assert len(stamps) >= len(recorded) - dropped, (len(stamps), dropped)
    assert len(stamps) > 0.8 * len(recorded), (len(stamps), dropped)
