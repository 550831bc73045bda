"""``sbip replay`` of a golden recording into a recorder process under another namespace."""

import re
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from sbip.recording.mcap_io import Recorded, read_messages
from sbip.recording.replay import select, timeline
from sbip.testing import run_sbip, sbip_cmd

GOLDEN = Path(__file__).parent / "golden" / "solo12_rigid.mcap"
SUMMARY = re.compile(r"replay: (\d+) messages, ([\d.]+) s of recording in ([\d.]+) s wall")


def counts(path: Path) -> Counter:
    return Counter(m.key for m in read_messages(path))


def replay_into_recorder(tmp_path: Path, base_port: int, name: str, *flags: str):
    """Replay GOLDEN under namespace ``name`` while a recorder records that namespace.

    Returns (recorded counts, replay process result, replay wall time [s])."""
    out = tmp_path / f"{name}.mcap"
    recorder = subprocess.Popen(
        sbip_cmd(
            "service",
            "recorder",
            "--record",
            str(out),
            "--namespace",
            name,
            "--base-port",
            str(base_port),
        ),  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        t0 = time.monotonic()
        replay = run_sbip(
            "replay", str(GOLDEN), "--remap", name, "--base-port", str(base_port),
            "--wait-for", "recorder", "--quiet", *flags,
            timeout=120,
        )  # fmt: skip
        wall = time.monotonic() - t0
    finally:
        recorder.send_signal(signal.SIGINT)
        log, _ = recorder.communicate(timeout=30)
    assert replay.returncode == 0, replay.stderr
    assert recorder.returncode == 0, log
    return counts(out), replay, wall


def test_replay_as_fast_as_possible_rerecords_every_message(tmp_path, base_port):
    original = counts(GOLDEN)
    got, replay, _ = replay_into_recorder(tmp_path, base_port, "replay-fast", "--rate", "0")
    assert got == original
    # Same payloads: the copy is the same recording.
    first = {(m.key, m.stamp): m.payload for m in read_messages(GOLDEN, {"robot/command"})}
    again = {
        (m.key, m.stamp): m.payload
        for m in read_messages(tmp_path / "replay-fast.mcap", {"robot/command"})
    }
    assert again == first


def test_replay_rate_two_takes_half_the_span_and_filters_topics(tmp_path, base_port):
    original = counts(GOLDEN)
    selected = {"robot/state", "robot/command", "planner/plan"}
    got, replay, wall = replay_into_recorder(
        tmp_path, base_port, "replay-rate2", "--rate", "2", "--topics", "robot/*", "planner/plan"
    )
    assert got == {k: original[k] for k in selected}
    n, span, play_wall = SUMMARY.search(replay.stderr).groups()
    n, span, play_wall = int(n), float(span), float(play_wall)
    assert n == sum(original[k] for k in selected)
    print(
        f"\nreplay --rate 2 of {span:.3f} s: {play_wall:.3f} s playing "
        f"(ideal {span / 2:.3f} s), {wall:.2f} s for the whole command"
    )
    assert span == pytest.approx(2.0)
    # Loose: the machine is shared.
    assert abs(play_wall - span / 2) <= 0.4 * span / 2


def test_replay_exclude_leaves_keys_out(tmp_path, base_port):
    original = counts(GOLDEN)
    got, _, _ = replay_into_recorder(
        tmp_path, base_port, "replay-excl", "--rate", "0", "--exclude", "sim/*", "*/status"
    )
    kept = {k: n for k, n in original.items() if not k.startswith("sim/") and "/status" not in k}
    assert got == kept
    assert "clock" in got and "sim/truth" not in got


def test_replay_places_wall_stamped_status_on_the_sim_timeline():
    # Status stamps are wall time (~1.8e18 ns): played by stamp they would come ~57 years
    # late. Each sits at the sim stamp of the message recorded before it.
    msgs = [
        Recorded("wbc/status", b"", 10, 1_800_000_000_000_000_000),
        Recorded("robot/state", b"", 11, 0),
        Recorded("robot/command", b"", 12, 0),
        Recorded("sim/status", b"", 13, 1_800_000_000_100_000_000),
        Recorded("robot/state", b"", 14, 5_000_000),
        Recorded("planner/status", b"", 15, 1_800_000_000_200_000_000),
    ]
    assert timeline(msgs) == [0, 0, 0, 0, 5_000_000, 5_000_000]
    out = select(msgs, None, None, 0.0, None)
    assert [(m.key, m.stamp) for m in out] == [
        ("wbc/status", 0),
        ("robot/state", 0),
        ("robot/command", 0),
        ("sim/status", 0),
        ("robot/state", 5_000_000),
        ("planner/status", 5_000_000),
    ]
    assert [m.key for m in select(msgs, None, None, 0.004, None)] == [
        "robot/state",
        "planner/status",
    ]


def test_replay_window_selects_by_sim_time():
    msgs = list(read_messages(GOLDEN))
    out = select(msgs, ["robot/state"], None, 0.5, 1.0)
    stamps = [m.stamp for m in out]
    assert stamps == list(range(500_000_000, 1_000_000_001, 5_000_000))
    span = max(m.stamp for m in select(msgs, None, None, 0.0, None))
    assert span == 2_000_000_000  # statuses no longer stretch the span


def test_replay_reports_empty_selection():
    out = run_sbip("replay", str(GOLDEN), "--topics", "no/such/key", "--connect", "")
    assert out.returncode == 1 and "no messages" in out.stderr
