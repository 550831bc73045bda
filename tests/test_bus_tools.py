"""sbip echo, hz, topics, pub and teleop as real processes against a real Zenoh session
of the test (which plays the stack: it listens, publishes, and stands in for the planner).
"""

import os
import pty
import select
import subprocess
import threading
import time

import pytest

from sbip.cli.bus_tools import rate_stats
from sbip.cli.main import main
from sbip.cli.teleop import Command, TeleopLimits, apply_key, split_keys
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.messages import decode, encode, make_header
from sbip.testing import ByStamp, free_port_block, sbip_cmd


@pytest.fixture
def stack():
    """A session listening on a free port in a namespace of its own, announced as the
    planner (what sbip pub waits for)."""
    port = free_port_block(2)
    ns = f"tools{port}"
    bus = Bus(BusSettings(ns, (f"tcp/127.0.0.1:{port}",), ()), "planner")
    bus.announce()
    flags = ["--namespace", ns, "--connect", f"tcp/127.0.0.1:{port}"]
    yield bus, flags
    bus.close()


def cmd_vel(seq: int, stamp: int, vx: float = 0.1) -> bytes:
    return encode(
        "cmd_vel",
        {"header": make_header("cmd_vel", stamp, seq), "vx": vx, "vy": 0.0, "yaw_rate": 0.0},
    )


def clock(stamp: int, seq: int) -> bytes:
    return encode("clock", {"header": make_header("clock", stamp, seq), "dt": 0.005})


class Publishing:
    """Publish cmd_vel (and clock) every ``period`` s from a thread until stopped."""

    def __init__(self, bus: Bus, period: float) -> None:
        self.bus, self.period, self.stop = bus, period, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.is_set():
            stamp = seq * 5_000_000  # 200 Hz in robot time
            self.bus.publish("operator/cmd_vel", cmd_vel(seq, stamp))
            self.bus.publish("clock", clock(stamp, seq))
            seq += 1
            time.sleep(self.period)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def run(args, timeout=60):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(sbip_cmd(*args), capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.parametrize("n", [1, 3])
def test_echo_prints_exactly_n_messages(stack, n):
    bus, flags = stack
    with Publishing(bus, 0.001):  # ~1 kHz: many messages arrive while the first prints
        out = run(["echo", "operator/cmd_vel", "-n", str(n), *flags])
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == n and all('"vx": 0.1' in line for line in lines)
    assert "waiting for publishers" in out.stderr


def test_echo_says_it_waits_and_fails_when_nothing_arrives(stack):
    bus, flags = stack
    out = run(["echo", "robot/state", "-n", "1", "--timeout", "1", *flags])
    assert out.returncode == 1 and out.stdout == ""
    assert f"waiting for publishers on {bus.key('robot/state')}" in out.stderr
    assert "0 of 1 messages" in out.stderr


def test_hz_reports_rate_min_max_std_and_robot_time_rate(stack):
    bus, flags = stack
    with Publishing(bus, 0.01):
        out = run(["hz", "operator/cmd_vel", "--count", "2", "--window", "0.7", *flags])
    assert out.returncode == 0, out.stderr
    last = out.stdout.strip().splitlines()[-1]
    assert "average rate" in last and "min" in last and "max" in last and "std dev" in last
    # The publisher stamps 5 ms apart: 200 Hz in robot time, whatever the wall rate.
    assert "(robot time 200.0 Hz)" in last
    wall = float(last.split("average rate ")[1].split(" Hz")[0])
    assert 20 < wall < 110  # one message per >= 10 ms sleep, on a loaded machine


def test_rate_stats_of_known_intervals():
    s = rate_stats([0.0, 0.1, 0.3, 0.4], [0, 10_000_000, 20_000_000, 30_000_000])
    assert s["rate"] == pytest.approx(1 / (0.4 / 3))
    assert s["min"] == pytest.approx(0.1) and s["max"] == pytest.approx(0.2)
    assert s["std"] == pytest.approx(0.0471404, rel=1e-5)
    assert s["robot_rate"] == pytest.approx(100.0)


def test_topics_lists_keys_with_types(stack):
    bus, flags = stack
    with Publishing(bus, 0.01):
        out = run(["topics", "--seconds", "1.5", *flags])
    assert out.returncode == 0, out.stderr
    assert "planner" in out.stdout.splitlines()[0]  # the liveliness token
    rows = {line.split()[0]: line.split()[1:] for line in out.stdout.splitlines()[1:]}
    assert rows[bus.key("operator/cmd_vel")][:2] == ["cmd_vel", "v1"]
    assert rows[bus.key("clock")][:2] == ["clock", "v1"]


def test_pub_once_sends_a_validated_command_stamped_in_robot_time(stack):
    bus, flags = stack
    got = ByStamp("cmd_vel")
    bus.subscribe("operator/cmd_vel", got)
    stop = threading.Event()

    def tick():  # the sim's clock at 1.5 s of robot time
        seq = 0
        while not stop.is_set():
            bus.publish("clock", clock(1_500_000_000, seq))
            seq += 1
            time.sleep(0.02)

    t = threading.Thread(target=tick, daemon=True)
    t.start()
    try:
        out = run(
            [
                "pub",
                "operator/cmd_vel",
                "--vx",
                "0.2",
                "--vy",
                "-0.1",
                "--yaw-rate",
                "0.3",
                "--once",
                *flags,
            ]
        )
    finally:
        stop.set()
        t.join()
    assert out.returncode == 0, out.stderr
    assert got.wait(1, timeout=5) == 1
    ((stamp, msg),) = got.messages.items()
    assert (msg["vx"], msg["vy"], msg["yaw_rate"]) == (0.2, -0.1, 0.3)
    # Stamped with the robot time it heard (0 if the clock had not reached it yet).
    assert stamp in (0, 1_500_000_000)


def test_pub_refuses_bad_values_and_waits_for_the_planner(stack, capsys):
    _, flags = stack
    assert main(["pub", "operator/cmd_vel", "--vx", "nan", "--once", *flags]) == 2
    assert "finite" in capsys.readouterr().err
    with pytest.raises(SystemExit) as other:  # the operator may write operator/cmd_vel only
        main(["pub", "robot/command", "--once", *flags])
    assert other.value.code == 2
    lonely = ["pub", "operator/cmd_vel", "--once", "--wait-for", "nobody", "--wait", "1"]
    assert main([*lonely, *flags]) == 1
    assert "nobody not up" in capsys.readouterr().err


def test_teleop_keys_drive_the_command_over_a_real_terminal(stack):
    bus, flags = stack
    received: list[dict] = []
    bus.subscribe("operator/cmd_vel", lambda k, p, t: received.append(decode("cmd_vel", p)))
    fd, child_tty = pty.openpty()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        sbip_cmd("teleop", "--rate", "20", *flags),
        stdin=child_tty,
        stdout=child_tty,
        stderr=child_tty,
        env=env,
    )
    os.close(child_tty)
    try:
        out = b""
        deadline = time.monotonic() + 60
        while b"Esc quit" not in out and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.5)[0]:
                out += os.read(fd, 4096)
        assert b"Esc quit" in out, out
        os.write(fd, b"ww")
        os.write(fd, b"\x1b[C")  # right arrow: -vy
        os.write(fd, b"q")
        time.sleep(1.0)
        os.write(fd, b"\x1b")  # quit
        status = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(fd)
    assert status == 0
    time.sleep(0.3)
    moving = [(m["vx"], m["vy"], m["yaw_rate"]) for m in received]
    assert (0.1, -0.05, 0.1) in moving  # two w, one right arrow, one q
    assert moving[-1] == (0.0, 0.0, 0.0)  # the zero command on exit


def test_teleop_core_maps_keys_to_a_clipped_command():
    lim = TeleopLimits(step=0.1, yaw_step=0.2, max_vx=0.25, max_vy=0.1, max_yaw_rate=0.3)
    cmd = Command()
    for key in ["w", "w", "w", "w", "a", "a", "e", "e", "x", "s", "\x1b[D", "q"]:
        cmd = apply_key(cmd, key, lim)
        if key == "w":
            assert cmd.vx <= 0.25
    assert cmd == Command(vx=-0.1, vy=0.1, yaw_rate=0.2)  # x stopped all, then s, left, q
    assert apply_key(cmd, "z", lim) == cmd  # unknown key: unchanged
    assert apply_key(cmd, "\x03", lim) is None and apply_key(cmd, "\x1b", lim) is None
    assert split_keys("w\x1b[Ax\x1b") == ["w", "\x1b[A", "x", "\x1b"]
    four = Command()
    for _ in range(4):
        four = apply_key(four, "w", lim)
    assert four.vx == 0.25  # clipped at max_vx
