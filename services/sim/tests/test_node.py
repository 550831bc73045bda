"""The emulator as a real process on a real Zenoh bus, driven by a test 'wbc' peer."""

from __future__ import annotations

import queue
import re
import subprocess
import threading
import time

import msgpack
import numpy as np
import pytest
from sbip_sim.emulator import Emulator

from sbip.config.layers import resolve
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.messages import decode, encode, make_header
from sbip.testing import free_port_block, sbip_cmd

ROBOT, TERRAIN = "solo12", "soft_solo"


@pytest.fixture
def base_port() -> int:
    return free_port_block()


class FakeWbc:
    """A peer on the wbc endpoint that records the sim's outputs and can answer states."""

    def __init__(self, namespace: str, base_port: int) -> None:
        listen = (f"tcp/127.0.0.1:{base_port + 3}",)
        connect = (f"tcp/127.0.0.1:{base_port}",)
        self.bus = Bus(BusSettings(namespace, listen, connect), "wbc")
        self.states: queue.Queue = queue.Queue()
        self.lock = threading.Lock()
        self.received: dict[str, list] = {"robot/state": [], "sim/truth": [], "clock": []}
        self.status: list[dict] = []
        for key, kind in (
            ("robot/state", "robot_state"),
            ("sim/truth", "sim_truth"),
            ("clock", "clock"),
        ):
            self.bus.subscribe(key, self._make_handler(key, kind))
        self.bus.subscribe("sim/status", self._on_status)
        self.bus.announce()

    def _make_handler(self, key: str, kind: str):
        def on(rel: str, payload: bytes, t_recv: int) -> None:
            msg = decode(kind, payload)
            with self.lock:
                self.received[key].append(msg)
            if key == "robot/state":
                self.states.put(msg)

        return on

    def _on_status(self, rel: str, payload: bytes, t_recv: int) -> None:
        with self.lock:
            self.status.append(decode("status", payload))

    def command(self, fields: dict, input_stamp: int, seq: int) -> None:
        msg = {"header": make_header("robot_command", input_stamp, seq, input_stamp), **fields}
        self.bus.publish("robot/command", encode("robot_command", msg))

    def close(self) -> None:
        self.bus.close()


def start_sim(namespace: str, base_port: int, *flags: str) -> subprocess.Popen:
    return subprocess.Popen(
        sbip_cmd(
            "service",
            "sim",
            "--robot",
            ROBOT,
            "--terrain",
            TERRAIN,
            "--namespace",
            namespace,
            "--base-port",
            str(base_port),
            *flags,
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def hold_fields(emulator: Emulator, k: int) -> dict:
    fields = emulator.hold_command()
    fields["tau"] = np.full(12, 0.05 * np.sin(0.1 * k))  # differs every tick
    return fields


def test_lockstep_run_matches_the_in_process_emulator(base_port):
    namespace, duration, bad_tick = "simtest_lockstep", 0.25, 10
    wbc = FakeWbc(namespace, base_port)
    sim = start_sim(namespace, base_port, "--duration", str(duration), "--wait-for", "wbc")
    reference = Emulator(resolve(ROBOT, TERRAIN))
    sent = []
    try:
        n_ticks = round(duration * reference.control_hz)
        for k in range(n_ticks + 1):
            state = wbc.states.get(timeout=60)
            stamp = state["header"]["stamp"]
            assert stamp == k * 5_000_000
            if k == n_ticks:
                break
            if k == bad_tick:  # NaN torques: rejected at the boundary, answered in safe mode
                header = make_header("robot_command", stamp, k, stamp)
                nan = np.full(12, np.nan)
                payload = msgpack.packb(
                    {
                        "header": header,
                        "tau": {"dtype": "<f8", "shape": [12], "data": nan.tobytes()},
                    },
                    use_bin_type=True,
                )
                wbc.bus.publish("robot/command", payload)
                sent.append(None)
            else:
                fields = hold_fields(reference, k)
                wbc.command(fields, stamp, k)
                sent.append(fields)
        out, _ = sim.communicate(timeout=60)
        assert sim.returncode == 0, out
        time.sleep(0.3)
    finally:
        if sim.poll() is None:
            sim.kill()
        wbc.close()
    with wbc.lock:
        states = list(wbc.received["robot/state"])
        truths = list(wbc.received["sim/truth"])
        clocks = list(wbc.received["clock"])
        status = list(wbc.status)
    stamps = [k * 5_000_000 for k in range(n_ticks + 1)]
    assert [s["header"]["stamp"] for s in states] == stamps
    assert [t["header"]["stamp"] for t in truths] == stamps
    assert [c["header"]["stamp"] for c in clocks] == stamps
    assert clocks[0]["dt"] == pytest.approx(0.005)
    safe = [t["safe_mode"] for t in truths]
    assert safe[bad_tick + 1] and sum(safe) == 1
    # The same commands in process give the same states, bit for bit.
    for k, fields in enumerate(sent):
        for key in ("q", "v", "imu_linear_acceleration", "tau_measured"):
            assert states[k][key].tobytes() == reference.state()[key].tobytes(), (k, key)
        reference.step_control(fields)
    assert states[-1]["q"].tobytes() == reference.state()["q"].tobytes()
    final = [s for s in status if not s["alive"]]
    assert final and final[-1]["state"] == "done"
    assert final[-1]["rejected"].get("robot/command") == 1
    assert final[-1]["published"]["robot/state"] == n_ticks + 1


def test_decimated_truth_reports_every_period_since_the_last(base_port, tmp_path):
    # sim.truth_every = 4: truth at ticks 0, 4, 8, ... and with the last state; its latched
    # tau_clamped covers the four periods since the one before (a clamp at tick 5 is in the
    # truth of tick 8, not in the one of tick 12). States and clock stay at every tick.
    namespace, duration, clamp_tick = "simtest_truth_every", 0.07, 5
    config = tmp_path / "truth.toml"
    config.write_text("[sim]\ntruth_every = 4\n")
    wbc = FakeWbc(namespace, base_port)
    sim = start_sim(
        namespace,
        base_port,
        "--duration",
        str(duration),
        "--wait-for",
        "wbc",
        "--config",
        str(config),
    )
    reference = Emulator(resolve(ROBOT, TERRAIN))
    try:
        n_ticks = round(duration * reference.control_hz)
        for k in range(n_ticks + 1):
            stamp = wbc.states.get(timeout=60)["header"]["stamp"]
            if k == n_ticks:
                break
            fields = reference.hold_command()
            if k == clamp_tick:  # above the drive limit (below 10x it): clamped, not refused
                limit = float(resolve(ROBOT, TERRAIN)["robot"]["torque_limit"])
                fields["tau"] = np.full(12, 2.0 * limit)
            wbc.command(fields, stamp, k)
        out, _ = sim.communicate(timeout=60)
        assert sim.returncode == 0, out
        time.sleep(0.3)
    finally:
        if sim.poll() is None:
            sim.kill()
        wbc.close()
    with wbc.lock:
        states = list(wbc.received["robot/state"])
        truths = list(wbc.received["sim/truth"])
        clocks = list(wbc.received["clock"])
    period = 5_000_000
    assert len(states) == len(clocks) == n_ticks + 1
    assert [t["header"]["stamp"] // period for t in truths] == [0, 4, 8, 12, 14]
    assert [t["tau_clamped"] for t in truths] == [False, False, True, False, False]


def test_realtime_holds_the_last_command_then_times_out(base_port):
    namespace = "simtest_realtime"
    wbc = FakeWbc(namespace, base_port)
    sim = start_sim(
        namespace, base_port, "--mode", "realtime", "--duration", "2.0", "--wait-for", "wbc"
    )
    emulator = Emulator(resolve(ROBOT, TERRAIN))
    try:
        first = wbc.states.get(timeout=60)
        t_start = time.monotonic()
        k, commanded_until = 0, None
        while time.monotonic() - t_start < 0.8:
            try:
                state = wbc.states.get(timeout=0.05)
            except queue.Empty:
                continue
            wbc.command(emulator.hold_command(), state["header"]["stamp"], k)
            commanded_until = state["header"]["stamp"]
            k += 1
        out, _ = sim.communicate(timeout=60)
        assert sim.returncode == 0, out
        time.sleep(0.3)
    finally:
        if sim.poll() is None:
            sim.kill()
        wbc.close()
    assert first["header"]["stamp"] == 0
    with wbc.lock:
        truths = list(wbc.received["sim/truth"])
        status = list(wbc.status)
    assert k > 10 and commanded_until is not None
    stamps = [t["header"]["stamp"] for t in truths]
    assert stamps == sorted(stamps) and stamps[-1] == 2_000_000_000
    during = [
        t["safe_mode"] for t in truths if 50_000_000 < t["header"]["stamp"] <= commanded_until
    ]
    after = [t["safe_mode"] for t in truths if t["header"]["stamp"] > commanded_until + 100_000_000]
    assert during and not all(during)  # commands were applied
    assert after and all(after)  # stale command: joint damping
    final = [s for s in status if not s["alive"]]
    assert final and "safe mode" in final[-1]["note"] and "old" in final[-1]["note"]
    # The emulator woke for the commands (it sleeps to the next state's deadline or to a
    # command's arrival, whichever comes first), not only at the states' deadlines.
    woken = re.search(r"(\d+) wake-ups on a command", final[-1]["note"])
    assert woken and int(woken.group(1)) >= k // 2, final[-1]["note"]


def test_lockstep_without_commands_exits_with_timeout(base_port, tmp_path):
    user = tmp_path / "short_wait.toml"
    user.write_text("[timeouts]\nlockstep_wait = 1.0\n")
    sim = start_sim("simtest_timeout", base_port, "--duration", "1.0", "--config", str(user))
    out, _ = sim.communicate(timeout=60)
    assert sim.returncode == 3, out
    assert "no robot/command" in out


@pytest.mark.parametrize(
    ("mode", "waits"),
    [("lockstep", "startup_lockstep = 1.5\nstartup = 600.0"), ("realtime", "startup = 1.5")],
)
def test_the_robot_waits_for_the_services_as_long_as_its_mode_allows(
    base_port, tmp_path, mode, waits
):
    """The liveliness wait is timeouts.startup_lockstep in lockstep (room for a cold numba
    build: nothing moves meanwhile) and timeouts.startup in realtime; then exit 3."""
    user = tmp_path / "waits.toml"
    user.write_text(f"[timeouts]\n{waits}\n")
    sim = start_sim(
        f"simtest_wait_{mode}", base_port, "--mode", mode, "--wait-for", "ghost",
        "--config", str(user),
    )  # fmt: skip
    out, _ = sim.communicate(timeout=60)
    assert sim.returncode == 3, out
    assert "services not up after 2 s: ['ghost']" in out  # 1.5 s, printed %.0f
