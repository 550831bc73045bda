"""Hostile payloads against a real recorder process over real Zenoh."""

import signal
import time

import msgpack

from sbip.recording.mcap_io import read_messages, read_metadata
from sbip.runtime.bus import Bus, BusSettings
from sbip.testing import cmd_vel_payload as cmd_vel
from sbip.testing import start_recorder, wait_alive


def test_oversize_and_impossible_stamps_never_stop_the_recorder(tmp_path, base_port, fault_report):
    proc, path = start_recorder(tmp_path, base_port)
    bus = Bus(BusSettings("sbip", (), (f"tcp/127.0.0.1:{base_port + 4}",)), "tester")
    try:
        wait_alive(bus, "recorder")
        t0 = time.perf_counter()
        bus.publish("planner/plan", b"\0" * (50 * 2**20))  # dropped by Zenoh itself
        sent = 0
        for i in range(20):
            bus.publish("operator/cmd_vel", cmd_vel(i))
            sent += 1
        # A header stamp no int64 holds (the 1e30 that used to kill the recorder).
        bad = msgpack.unpackb(cmd_vel(99), raw=False)
        bad["header"]["stamp"] = 1e30
        bus.publish("operator/cmd_vel", msgpack.packb(bad, use_bin_type=True))
        time.sleep(1.5)
        elapsed = time.perf_counter() - t0
        assert proc.poll() is None, "the recorder died"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    finally:
        bus.close()
        proc.kill()
    assert proc.returncode == 0
    recorded = list(read_messages(path))
    keys = [m.key for m in recorded]
    assert keys.count("operator/cmd_vel") == sent + 1  # the bad-stamp one is kept...
    assert "planner/plan" not in keys  # Zenoh dropped it before any callback
    meta = read_metadata(path)["recording"]
    assert meta["bad_stamps"] == "1"  # ...at its receive time, and counted
    fault_report(
        "50 MB payload on planner/plan, stamp 1e30 on cmd_vel, to a running recorder",
        "recorder lives, oversize never recorded, bad stamp recorded at receive time and counted",
        f"recorder alive after {elapsed:.2f} s, {keys.count('operator/cmd_vel')} cmd_vel "
        f"recorded, no 50 MB record, bad_stamps = {meta['bad_stamps']}",
    )
