"""The stack split across hosts: one Linux network namespace per service, joined by a
bridge, every service in client mode through ``sbip router``, mutual TLS (docs/deployment.md).

The namespaces, the bridge (in a namespace of its own, so the host's firewall never sees
the traffic), the veth pairs and the addresses are made here and removed at the end;
nothing leaves the machine. Needs root (CI runs as root: there it is never skipped).

Cost: ~90-120 s wall on 2 idle cores: a 10 s lockstep walk single-host and the same
across namespaces (~20 s each), a one-hop figure (~5 s), a 4 s realtime run and an 8 s
realtime run with one namespace's link down for 1 s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sbip.config.layers import resolve
from sbip.recording.mcap_io import read_messages
from sbip.runtime.launcher import run_stack
from sbip.runtime.security import create_credentials
from sbip.testing import free_port_block

IN_CI = bool(os.environ.get("CI"))
pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 and not IN_CI,
    reason="network namespaces need root (CI runs as root and never skips this)",
)

NS = "mh"  # the stack's Zenoh namespace
HOSTS = ("router", "sim", "estimator", "planner", "wbc", "recorder")
WALK = {"robot": "solo12", "duration": 10.0, "vx": 0.1, "start_time": 0.2}


def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


class Hosts:
    """One network namespace per host, each with an ``eth0`` on one bridge."""

    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.switch = f"sbip{tag}-sw"
        self.ns = {h: f"sbip{tag}-{h}" for h in HOSTS}
        # 10.<200..249>.<0..249>.0/24, from the pid: parallel runs do not share a subnet.
        prefix = f"10.{200 + tag % 50}.{tag // 50 % 250}"
        self.addr = {h: f"{prefix}.{i + 1}" for i, h in enumerate(HOSTS)}
        self.port = {h: f"v{i}" for i, h in enumerate(HOSTS)}  # the bridge side

    def create(self) -> None:
        _ip("netns", "add", self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for h in HOSTS:
            ns = self.ns[h]
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", self.port[h], "netns", self.switch, "type", "veth",
                "peer", "name", "eth0", "netns", ns)  # fmt: skip
            _ip("-n", self.switch, "link", "set", self.port[h], "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def remove(self) -> None:
        for ns in (*self.ns.values(), self.switch):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def link(self, host: str, up: bool) -> None:
        _ip("-n", self.ns[host], "link", "set", "eth0", "up" if up else "down")

    def run(self, host: str, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *cmd]


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    if shutil.which("ip") is None:
        pytest.fail("the 'ip' command (iproute2) is missing")
    hosts = Hosts()
    try:
        hosts.create()
    except RuntimeError as exc:
        hosts.remove()
        pytest.fail(f"cannot make network namespaces: {exc}")
    tmp = tmp_path_factory.mktemp("multihost")
    cfg = resolve("solo12", None, None, {"bus": {"namespace": NS}})
    from sbip.runtime.launcher import backend_service
    from sbip.runtime.manifest import stack_manifests

    creds = create_credentials(tmp / "credentials", NS, stack_manifests(backend_service(cfg)))
    port = free_port_block()
    endpoint = f"tcp/{hosts.addr['router']}:{port}"
    router = subprocess.Popen(
        hosts.run(
            "router",
            [sys.executable, "-m", "sbip", "router", "--namespace", NS, "--listen", endpoint],
        ),
        env=dict(os.environ, SBIP_CREDENTIALS=str(creds)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    line = router.stdout.readline()
    assert "mutual TLS" in line, line + router.stdout.read()
    hosts.env = {
        "SBIP_CREDENTIALS": str(creds),
        "SBIP_BUS_MODE": "client",
        "SBIP_CONNECT": endpoint,
    }
    hosts.tmp = tmp
    yield hosts
    router.send_signal(signal.SIGINT)
    try:
        router.wait(10)
    except subprocess.TimeoutExpired:
        router.kill()
    hosts.remove()


def _cfg(mode: str, duration: float) -> dict:
    return resolve(
        WALK["robot"],
        None,
        None,
        {
            "mode": mode,
            "duration": duration,
            "command": {"vx": WALK["vx"], "start_time": WALK["start_time"]},
            "bus": {"namespace": NS},
        },
    )


def _flags(mode: str, duration: float) -> list[str]:
    return [
        "--robot", WALK["robot"], "--vx", str(WALK["vx"]), "--start-time",
        str(WALK["start_time"]), "--mode", mode, "--duration", str(duration),
        "--namespace", NS,
    ]  # fmt: skip


def _across(net: Hosts, monkeypatch, name: str, mode: str, duration: float, during=None):
    """Run the stack with each service in its own namespace; ``during(t0)`` runs in a
    thread while it does. Returns (exit code, recording, wall seconds)."""
    import threading

    for k, v in net.env.items():
        monkeypatch.setenv(k, v)
    record = net.tmp / f"{name}.mcap"
    t0 = time.monotonic()
    worker = None
    if during is not None:
        worker = threading.Thread(target=during, args=(t0,), daemon=True)
        worker.start()
    code = run_stack(
        _cfg(mode, duration),
        _flags(mode, duration),
        str(record),
        log_dir=net.tmp / f"{name}.logs",
        quiet=True,
        wrap=lambda service, cmd: net.run(service, cmd),
    )
    if worker is not None:
        worker.join(30)
    return code, record, time.monotonic() - t0


def _payloads(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for m in read_messages(path):
        if not m.key.endswith("/status"):
            out.setdefault(m.key, []).append(m.payload)
    return out


def test_lockstep_walk_across_namespaces_equals_the_single_host_run(net, tmp_path, monkeypatch):
    # Single host: the default peer mesh on loopback, its own credentials (sbip up's).
    for k in net.env:
        monkeypatch.delenv(k, raising=False)
    single = tmp_path / "single.mcap"
    t0 = time.monotonic()
    code = run_stack(
        _cfg("lockstep", WALK["duration"]),
        [*_flags("lockstep", WALK["duration"]), "--base-port", str(free_port_block())],
        str(single),
        log_dir=tmp_path / "single.logs",
        quiet=True,
    )
    wall_single = time.monotonic() - t0
    assert code == 0
    code, across, wall_across = _across(net, monkeypatch, "walk", "lockstep", WALK["duration"])
    assert code == 0, (net.tmp / "walk.logs").as_posix()
    a, b = _payloads(single), _payloads(across)
    print(
        f"\nlockstep 10 s walk: single host {wall_single:.1f} s wall, across namespaces "
        f"through the router {wall_across:.1f} s wall (load {os.getloadavg()[0]:.1f})"
    )
    assert {"robot/state", "robot/command", "planner/plan", "estimator/terrain"} <= a.keys()
    assert a.keys() == b.keys()
    for key in a:
        assert len(a[key]) == len(b[key]), key
        assert a[key] == b[key], f"{key} differs between single host and across namespaces"
    assert len(a["robot/state"]) == int(WALK["duration"] * 200) + 1
    # It walked (a standing robot would pass the equality too).
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    k = kpis_from_mcap(across)
    assert k["distance"] > 0.5 * WALK["vx"] * (WALK["duration"] - WALK["start_time"])
    assert k["fell"] == 0.0


def test_one_hop_and_a_realtime_run_across_namespaces(net, monkeypatch):
    env = dict(os.environ, **net.env)
    bench = [sys.executable, "-m", "sbip", "bench", "bus", "--namespace", NS]
    echo = subprocess.Popen(net.run("sim", [*bench, "--hop", "echo"]), env=env)
    try:
        ping = subprocess.run(
            net.run("wbc", [*bench, "--hop", "ping", "--n", "1000", "--json"]),
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        echo.send_signal(signal.SIGTERM)
        echo.wait(10)
    assert ping.returncode == 0, ping.stderr
    hop = json.loads(ping.stdout)["hop"]
    print(
        f"\none hop wbc -> router -> sim namespace (mutual TLS): p50 "
        f"{hop['one_hop_p50_us']:.0f} us, p99 {hop['one_hop_p99_us']:.0f} us, max "
        f"{hop['one_hop_max_us']:.0f} us, {hop['samples']} samples "
        f"(load {os.getloadavg()[0]:.1f})"
    )
    assert hop["samples"] >= 990  # every ping answered (a 2 s wait each)

    code, record, wall = _across(net, monkeypatch, "realtime", "realtime", 4.0)
    assert code == 0
    states = [m for m in read_messages(record, {"robot/state"})]
    commands = [m for m in read_messages(record, {"robot/command"})]
    final = [m.decode() for m in read_messages(record, {"sim/status"})][-1]
    truth = [m.decode() for m in read_messages(record, {"sim/truth"})]
    safe = sum(t["safe_mode"] for t in truth)
    print(
        f"realtime 4 s across namespaces: {len(states)} states, {len(commands)} commands, "
        f"{safe} safe-mode ticks, deadline misses {final['deadline_misses']}, "
        f"{final['note']} ({wall:.1f} s wall)"
    )
    # Counts only, no timing: how many periods the controllers met is the machine's load
    # (printed above); that the loop closed across the router is not.
    assert len(states) > 0.8 * 4.0 * 200
    state_stamps = {m.decode()["header"]["stamp"] for m in states}
    answered = {m.decode()["header"]["input_stamp"] for m in commands}
    assert commands and answered <= state_stamps


def test_a_link_down_for_one_second_ends_in_safe_mode_not_a_hang(net, monkeypatch):
    marks: dict[str, int] = {}

    def cut(t0: float) -> None:
        # Once the walk runs (states recorded), take the wbc's link down for 1 s.
        path = net.tmp / "linkdown.mcap"
        while time.monotonic() - t0 < 60:
            if path.is_file() and sum(1 for _ in read_messages(path, {"robot/command"})) > 400:
                break
            time.sleep(0.2)
        marks["down"] = time.time_ns()
        net.link("wbc", up=False)
        time.sleep(1.0)
        net.link("wbc", up=True)
        marks["up"] = time.time_ns()

    code, record, wall = _across(net, monkeypatch, "linkdown", "realtime", 10.0, during=cut)
    assert "down" in marks, "the walk never reached 400 commands"
    # Not a hang: the backend ran to its duration and said so (the bound only catches a
    # stall; start-up on a loaded machine takes tens of seconds).
    assert wall < 240.0
    truth = [(m.log_time, m.decode()) for m in read_messages(record, {"sim/truth"})]
    during = [t for ts, t in truth if marks["down"] + 200_000_000 < ts < marks["up"]]
    statuses = [m.decode() for m in read_messages(record, {"sim/status"})]
    notes = [s["note"] for s in statuses if s["state"] == "safe_mode"]
    after = [t for ts, t in truth if ts > marks["up"] + 2_000_000_000]
    print(
        f"\nlink of the wbc's namespace down 1 s: exit {code}, {wall:.1f} s wall; "
        f"{sum(t['safe_mode'] for t in during)}/{len(during)} sim ticks in safe mode while "
        f"down; after: {sum(t['safe_mode'] for t in after)}/{len(after)} in safe mode; "
        f"sim/status said: {notes[0] if notes else 'nothing'}"
    )
    assert during and all(t["safe_mode"] for t in during)
    assert notes, "the backend's status never reported safe mode"
    assert statuses[-1]["state"] == "done" and not statuses[-1]["alive"]
    assert truth[-1][1]["header"]["stamp"] == 10_000_000_000  # the run reached its end
