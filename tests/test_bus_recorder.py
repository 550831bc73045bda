"""Real Zenoh sessions between real processes; real MCAP files read back with mcap."""

import contextlib
import json
import signal
import subprocess
import time

import numpy as np
import pytest
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader

from sbip.recording.mcap_io import read_messages
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.messages import encode, make_header
from sbip.testing import cmd_vel_payload as cmd_vel
from sbip.testing import sbip_cmd, start_recorder, wait_alive


@contextlib.contextmanager
def recording(tmp_path, base_port, *flags):
    """A recorder process (namespace sbip, ``flags`` for ``sbip service recorder``) and a
    tester bus connected to it, once the recorder is up: (process, path, bus). At exit the
    bus closes and a recorder still running is killed."""
    proc, path = start_recorder(tmp_path, base_port, "sbip", *flags)
    bus = Bus(BusSettings("sbip", (), (f"tcp/127.0.0.1:{base_port + 4}",)), "tester")
    try:
        wait_alive(bus, "recorder")
        yield proc, path, bus
    finally:
        bus.close()
        if proc.poll() is None:
            proc.kill()


def final_wbc_status(cmd_vel_published: int) -> bytes:
    """The final status a wbc that published ``cmd_vel_published`` operator/cmd_vel
    messages sends (the recorder's end marker and count check)."""
    from sbip.runtime.tick_stats import TickStats

    final = {
        "header": make_header("status", time.time_ns(), 0),
        "service": "wbc", "alive": False, "mode": "realtime", "state": "done",
        "ticks": 0, "deadline_misses": 0, "rejected": {}, "subscribed": {}, "note": "",
        "published": {"operator/cmd_vel": cmd_vel_published, "wbc/status": 1}, "cpu_s": 0.0,
        **TickStats().summary(),
    }  # fmt: skip
    return encode("status", final)


def test_namespaces_do_not_see_each_other(base_port):
    # Both stacks' publishers are peers of one Zenoh network (the echo tool connects to
    # both); only the namespace keeps them apart.
    ep_b, ep_a = f"tcp/127.0.0.1:{base_port}", f"tcp/127.0.0.1:{base_port + 1}"
    pub = Bus(BusSettings("stack_b", (ep_b,), (ep_a,)), "pub")
    pub_a = Bus(BusSettings("stack_a", (ep_a,), (ep_b,)), "pub_a")
    echo = subprocess.Popen(
        sbip_cmd(
            "echo",
            "operator/cmd_vel",
            "--namespace",
            "stack_a",
            "--connect",
            f"{ep_a},{ep_b}",
            "-n",
            "1",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(2.0)  # echo process connects and subscribes
        for i in range(20):
            pub.publish("operator/cmd_vel", cmd_vel(i, vx=9.0))  # other stack: never seen
        time.sleep(0.3)
        deadline = time.time() + 10
        while echo.poll() is None and time.time() < deadline:
            pub_a.publish("operator/cmd_vel", cmd_vel(0, vx=0.5))
            time.sleep(0.1)
        out, err = echo.communicate(timeout=10)
    finally:
        echo.kill()
        pub.close()
        pub_a.close()
    lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert lines, err
    assert all(line["vx"] == 0.5 for line in lines)


def test_recorder_clean_shutdown_writes_summary(tmp_path, base_port):
    with recording(tmp_path, base_port) as (proc, path, bus):
        for i in range(500):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        bus.publish("operator/cmd_vel", b"garbage that is not msgpack")
        bus.publish(
            "robot/state",
            encode(
                "robot_state",
                {
                    "header": make_header("robot_state", 7, 0),
                    "robot": "anymal_c",
                    "q": np.zeros(19),
                    "v": np.zeros(18),
                    "imu_angular_velocity": np.zeros(3),
                    "imu_linear_acceleration": np.zeros(3),
                    "imu_orientation": np.array([0, 0, 0, 1.0]),
                    "tau_measured": np.zeros(12),
                },
            ),
        )
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert proc.returncode == 0, proc.stdout.read()
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 501
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"operator/cmd_vel", "robot/state"}
        for channel in topics.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"]
            assert channel.message_encoding == "msgpack"
        stamps = [m.publish_time for _, c, m in reader.iter_messages(topics=["operator/cmd_vel"])]
        assert stamps == [i * 1000 for i in range(500)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["recording"]["counts"])["operator/cmd_vel"] == 500
        assert meta["recording"]["rejected"] == "1"
        assert json.loads(meta["config"]["json"])["robot"]["name"] == "anymal_c"


def test_recorder_drains_in_batches_with_receive_times_of_arrival(tmp_path, base_port):
    # The recorder's writer takes what waits every recorder.drain_period (here 0.4 s):
    # messages 50 ms apart land in one batch, yet each keeps the time it arrived, and a
    # burst larger than a batch is written whole and in order.
    config = tmp_path / "drain.toml"
    config.write_text("[recorder]\ndrain_period = 0.4\n")
    proc, path = start_recorder(tmp_path, base_port, "sbip", "--config", str(config))
    bus = Bus(BusSettings("sbip", (), (f"tcp/127.0.0.1:{base_port + 4}",)), "tester")
    try:
        wait_alive(bus, "recorder")
        sent = []
        for i in range(8):
            sent.append(time.time_ns())
            bus.publish("operator/cmd_vel", cmd_vel(i))
            time.sleep(0.05)
        for i in range(8, 2008):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    finally:
        bus.close()
        proc.kill()
    assert proc.returncode == 0, proc.stdout.read()
    recs = list(read_messages(path, {"operator/cmd_vel"}))
    assert [r.stamp for r in recs] == [i * 1000 for i in range(2008)]
    gaps_ms = np.diff([r.log_time for r in recs[:8]]) / 1e6
    # Sent 50 ms apart (give or take the sender's sleep and the bus' jitter): stamps taken
    # when a batch is written would be 0 apart within a batch.
    assert np.median(gaps_ms) > 25.0, gaps_ms
    received_after_send = np.array([r.log_time for r in recs[:8]]) - np.array(sent)
    assert np.all(received_after_send >= 0) and np.all(received_after_send < 1e9)


def test_recorder_writes_the_tail_that_arrives_after_its_stop(tmp_path, base_port):
    """The stop reaches the recorder while a lagging link still delivers (a recorder
    starved under --rt was seconds behind): bursts 0.3 s apart after the SIGINT, then the
    publisher's final status. The recorder writes on until that status is in
    (recorder.stop_quiet_s), so nothing sent is lost; it used to close at the first empty
    drain (10 ms) and lose the bursts."""
    with recording(tmp_path, base_port, "--expect", "wbc") as (proc, path, bus):
        for i in range(100):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        for burst in range(3):
            time.sleep(0.3)
            for i in range(100 + 50 * burst, 150 + 50 * burst):
                bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(0.3)
        bus.publish("wbc/status", final_wbc_status(cmd_vel_published=250))
        proc.wait(timeout=20)
    assert proc.returncode == 0, proc.stdout.read()
    assert [r.stamp for r in read_messages(path, {"operator/cmd_vel"})] == [
        i * 1000 for i in range(250)
    ]
    with path.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["recording"]["final_status_missing"]) == []
    assert json.loads(meta["recording"]["gaps"]) == []


def test_recorder_sigkill_leaves_readable_file(tmp_path, base_port):
    with recording(tmp_path, base_port) as (proc, path, bus):
        for i in range(300):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(1.5)  # longer than the recorder's flush period
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    # The file has no summary or footer: the streaming reader yields every flushed chunk
    # and then reports the cut-off end.
    stamps = []
    with path.open("rb") as f:
        with pytest.raises(EndOfFile):
            for _, _, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                stamps.append(message.publish_time)
    assert stamps == [i * 1000 for i in range(300)]
    # Our own reader (used by kpi, replay, regress) reads it without the caller catching.
    assert [m.stamp for m in read_messages(path)] == stamps


def test_bad_flags_fail_before_start():
    out = subprocess.run(sbip_cmd("up", "--robot", "nope"), capture_output=True, text=True)
    assert out.returncode == 2 and "known robots" in out.stderr
    out = subprocess.run(sbip_cmd("up", "--incline-deg", "80"), capture_output=True, text=True)
    assert out.returncode == 2 and "incline" in out.stderr
    out = subprocess.run(sbip_cmd("service", "nope"), capture_output=True, text=True)
    assert out.returncode == 2 and "installed" in out.stderr


def test_recover_makes_a_cut_recording_readable_by_the_indexed_reader(tmp_path, base_port):
    with recording(tmp_path, base_port) as (proc, path, bus):
        for i in range(200):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(1.0)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    with path.open("rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())  # what a user meets without recover
    out = tmp_path / "fixed.mcap"
    done = subprocess.run(
        sbip_cmd("recover", str(path), str(out)), capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert "200 messages" in done.stdout and "cut" in done.stdout
    with out.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        stamps = [m.publish_time for _, _, m in reader.iter_messages()]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert stamps == [i * 1000 for i in range(200)]
    assert json.loads(meta["config"]["json"])["robot"]["name"] == "anymal_c"


@pytest.mark.parametrize("content", [None, b"not an mcap file at all", b""])
def test_recover_refuses_missing_or_foreign_files(tmp_path, content):
    src = tmp_path / "in.mcap"
    if content is not None:
        src.write_bytes(content)
    done = subprocess.run(
        sbip_cmd("recover", str(src), str(tmp_path / "out.mcap")),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "sbip recover:" in done.stderr and not (tmp_path / "out.mcap").exists()


def test_realtime_recording_names_the_messages_it_missed(tmp_path, base_port):
    """A publisher's final status counts more messages than reached the recorder: in
    realtime the recorder still exits 0, and the file's count check (what ``sbip up``
    prints after a realtime run) names the key, recorded vs counted."""
    from sbip.recording.segments import missed_messages

    flags = ("--mode", "realtime", "--expect", "wbc")
    with recording(tmp_path, base_port, *flags) as (proc, path, bus):
        for i in range(40):
            bus.publish("operator/cmd_vel", cmd_vel(i))
        time.sleep(0.5)
        bus.publish("wbc/status", final_wbc_status(cmd_vel_published=45))
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert proc.returncode == 0, proc.stdout.read()
    assert missed_messages(path) == ["operator/cmd_vel: recorded 40, publishers counted 45"]
    assert missed_messages(tmp_path / "absent.mcap") == []
