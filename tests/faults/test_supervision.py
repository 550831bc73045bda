"""Faults of whole stacks (real processes, real Zenoh, real MCAP): what dies, what goes on.

- a controller killed in realtime: the robot stays in its safe mode until the run ends,
  ``sbip up`` names the dead service once and exits non-zero;
- a controller killed in lockstep: the run ends (the clock needs it), named;
- the recorder killed: restarted into the next segment, the robot goes on, the gap is
  reported, and every segment reads with the standard indexed reader;
- a busy port: one line naming the port and ``--base-port``.
"""

import socket
import subprocess
import time

from mcap.reader import make_reader

from sbip.recording.mcap_io import read_messages
from sbip.recording.segments import segment_path
from sbip.testing import (
    decoded_messages,
    kill_matching,
    sbip_cmd,
    start_stack,
    wait_recorded_states,
)


def test_realtime_dead_wbc_leaves_the_robot_in_safe_mode_until_the_end(
    tmp_path, base_port, fault_report
):
    path = tmp_path / "rt.mcap"
    proc = start_stack(path, base_port, "--mode", "realtime", "--duration", "8")
    try:
        wait_recorded_states(path, 400)  # 2 s of robot time at 200 Hz
        killed = kill_matching(f"service wbc.*--base-port {base_port}")
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode != 0
    assert err.count("wbc died") == 1, err
    states = [m.stamp for m in read_messages(path, {"robot/state"})]
    assert states[-1] >= 7.9e9  # the backend ran to --duration without its controller
    status = decoded_messages(path, "sim/status")
    late = [msg for t, msg in status if t > killed + 300_000_000 and msg["alive"]]
    assert late and all(msg["state"] == "safe_mode" for msg in late), [m["state"] for m in late]
    truth = decoded_messages(path, "sim/truth")
    assert truth[-1][1]["safe_mode"]
    first_safe = next(t for t, m in truth if t > killed and m["safe_mode"])
    fault_report(
        "WBC SIGKILLed mid-run (realtime)",
        "robot damped within the command timeout, backend runs to --duration, named once, exit != 0",
        f"safe mode {(first_safe - killed) / 1e6:.0f} ms after the kill (sim/truth receive time), "
        f"states to t = {states[-1] / 1e9:.2f} s, 'wbc died' x{err.count('wbc died')}, "
        f"exit {proc.returncode}",
    )


def test_lockstep_dead_controller_ends_the_run_and_is_named(tmp_path, base_port, fault_report):
    path = tmp_path / "ls.mcap"
    proc = start_stack(path, base_port, "--duration", "60")
    try:
        wait_recorded_states(path, 200)
        kill_matching(f"service planner.*--base-port {base_port}")
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode != 0
    assert err.count("planner died") == 1, err
    kept = sum(1 for _ in read_messages(path, {"robot/state"}))
    assert kept >= 200  # kept, readable
    fault_report(
        "planner SIGKILLed mid-run (lockstep)",
        "run ends (the clock needs every controller), named once, exit != 0, recording readable",
        f"'planner died' x{err.count('planner died')}, exit {proc.returncode}, {kept} states kept",
    )


def test_dead_recorder_restarts_into_a_segment_and_the_robot_goes_on(
    tmp_path, base_port, fault_report
):
    path = tmp_path / "seg.mcap"
    proc = start_stack(path, base_port, "--mode", "realtime", "--duration", "8")
    try:
        wait_recorded_states(path, 400)
        # The recording one, not its warm spare (whose command line ends in --standby).
        kill_matching(f"service recorder .*--base-port {base_port} .*--expect [^ ]*$")
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode != 0
    assert "recorder died" in err and "recording gaps:" in err, err
    first, second = path, segment_path(path, 1)
    assert second.is_file()
    for segment in (first, second):  # both complete files after the launcher's recover
        with segment.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            assert sum(1 for _ in reader.iter_messages(topics=["robot/state"])) > 0
    after = [m for m in read_messages(second, {"robot/state"})]
    assert after[-1].stamp >= 7.9e9  # the robot never stopped
    # The gap: nothing recorded between the last message of one segment and the first of
    # the next (the spare takes over without an interpreter start-up).
    last = max(m.log_time for m in read_messages(first))
    gap_ms = (min(m.log_time for m in read_messages(second)) - last) / 1e6
    assert 0 < gap_ms < 5000, gap_ms
    assert f"{gap_ms:.0f} ms" in err
    fault_report(
        "recorder SIGKILLed mid-run (realtime)",
        "spare records the next segment within 1 s, robot goes on, gap reported, exit != 0",
        f"gap {gap_ms:.0f} ms, states to t = {after[-1].stamp / 1e9:.2f} s in {second.name}, "
        f"both segments read by the indexed reader, exit {proc.returncode}",
    )


def test_busy_port_is_one_line_naming_it_and_the_flag(tmp_path, base_port, fault_report):
    with socket.socket() as s:
        s.bind(("127.0.0.1", base_port))  # the sim's port of this stack
        s.listen()
        proc = start_stack(tmp_path / "busy.mcap", base_port, "--duration", "1")
        out, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    lines = [ln for ln in err.splitlines() if f"port {base_port}" in ln]
    assert lines and "--base-port" in lines[0], err
    assert "Traceback" not in err
    fault_report(
        "the sim's port already taken",
        "one line naming the port and --base-port, no traceback, exit != 0",
        f"exit {proc.returncode}: {lines[0][:120]}",
    )


def test_hand_started_service_exits_when_the_backend_leaves(tmp_path, base_port, fault_report):
    # A planner started by hand (lockstep) waits for the estimator, which never comes; the
    # backend publishes a few states and leaves: the planner ends with the run, exit 0.
    from sbip.runtime.bus import Bus, BusSettings
    from sbip.testing import standing_state_payload, stop_process

    planner = subprocess.Popen(
        sbip_cmd("service", "planner", "--base-port", str(base_port)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sim = Bus(
        BusSettings("sbip", (f"tcp/127.0.0.1:{base_port}",), (f"tcp/127.0.0.1:{base_port + 2}",)),
        "sim",
    )
    try:
        assert sim.wait_for_peers(["planner"], 60.0)
        sim.announce()
        time.sleep(0.5)
        for k in range(5):
            sim.publish("robot/state", standing_state_payload(k * 5_000_000))
        time.sleep(3.0)  # the planner says what it waits for after 2 s
        sim.close()  # the backend leaves: its liveliness token goes with its session
        code = planner.wait(timeout=30)
        out = planner.stdout.read()
    finally:
        if planner.poll() is None:
            out = stop_process(planner)
        sim.close()
    assert code == 0, out
    assert "the backend 'sim' has left" in out
    assert "waiting for estimator/terrain" in out and "from the estimator" in out
    fault_report(
        "hand-started planner, estimator never started, backend leaves",
        "planner names the input it waits for and exits with the run",
        f"exit {code}, log: 'waiting for estimator/terrain ... from the estimator'",
    )
