"""Access control of a secured stack (real processes, real Zenoh, real MCAP).

One lockstep stack runs with its own credentials (``sbip.runtime.security``) while rogue Zenoh
sessions, connected to its loopback endpoints from this process, try to drive the robot:
zero torques on ``robot/command`` (answering every state they hear, and once stamped
2^62 ahead) and fake ``robot/state``. The rogues: no credentials over TCP; TLS without a
client certificate; the read-only observer's certificate; the planner's certificate. The
robot must not notice (every torque the emulator applied is the WBC's recorded command),
the recording must hold none of their messages, and an unauthenticated subscriber must
hear nothing. The same run checks the manifests: every service subscribed to and
published exactly the keys its manifest declares.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from sbip.bench.bus import _sample_messages
from sbip.recording.mcap_io import read_messages
from sbip.runtime.access_rules import access_control
from sbip.runtime.bus import BusError, BusSettings, zenoh_config
from sbip.runtime.credentials import create_credentials
from sbip.runtime.manifest import service_manifest, stack_manifests
from sbip.runtime.messages import decode, encode, make_header
from sbip.runtime.security import CREDENTIALS_ENV, load_identity, session_identity
from sbip.testing import free_port_block, sbip_cmd

NS = "acltest"
DURATION = 3.0  # [s] sim time
PERIOD_NS = 5_000_000  # control period at 200 Hz
ROGUE_SEQ = 900_000_000  # rogue messages carry seq >= this: recognisable in the recording
FAR_FUTURE = 2**62

# Wraps Bus.publish / Bus.subscribe in every process of the stack (via PYTHONPATH) and
# writes the keys each bus name used at exit: what the running code really does.
_TRACER = """
import atexit, json, os
from sbip.runtime import bus as _bus
_seen = {}
_pub, _sub = _bus.Bus.publish, _bus.Bus.subscribe
def _entry(name):
    return _seen.setdefault(name, {"publish": set(), "subscribe": set()})
def publish(self, rel, payload):
    _entry(self.name)["publish"].add(rel)
    return _pub(self, rel, payload)
def subscribe(self, rel, callback):
    _entry(self.name)["subscribe"].add(rel)
    return _sub(self, rel, callback)
_bus.Bus.publish, _bus.Bus.subscribe = publish, subscribe
@atexit.register
def _dump():
    if _seen:
        path = os.path.join(os.environ["SBIP_TRACE_DIR"], f"{os.getpid()}.json")
        with open(path, "w") as f:
            json.dump({k: {n: sorted(v) for n, v in e.items()} for k, e in _seen.items()}, f)
"""


def _command(stamp: int, seq: int, input_stamp: int) -> bytes:
    header = make_header("robot_command", stamp, seq, input_stamp)
    return encode("robot_command", {"header": header, "tau": np.zeros(12)})


def _state(stamp: int, seq: int) -> bytes:
    msg = dict(_sample_messages()["robot_state"])
    msg["header"] = make_header("robot_state", stamp, seq)
    return encode("robot_state", msg)


@dataclass
class Rogue:
    """A plain Zenoh session that answers each state with zero torque, and keeps sending
    a far-future command and fake states."""

    label: str
    config: zenoh.Config
    heard: int = 0
    sent: int = 0
    stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> None:
        # The rogues open before the stack listens. Zenoh retries a connect after 1, 2, 4 s
        # by default, and a rogue that missed the stack's start-up by a retry then
        # connected after the run had ended (heard nothing: the positive control failed
        # now and then). Retrying every 50-200 ms makes each rogue join at the start.
        self.config.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2}),
        )
        self.session = zenoh.open(self.config)
        self.cmd = self.session.declare_publisher(f"{NS}/robot/command")
        self.fake = self.session.declare_publisher(f"{NS}/robot/state")
        self.sub = self.session.declare_subscriber(f"{NS}/robot/state", self._on_state)
        self.thread = threading.Thread(target=self._flood, daemon=True)
        self.thread.start()

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode("robot_state", sample.payload.to_bytes())
        if msg["header"]["seq"] >= ROGUE_SEQ:  # another rogue's fake
            return
        self.heard += 1
        stamp = msg["header"]["stamp"]
        self.cmd.put(_command(stamp, ROGUE_SEQ + self.heard, stamp))

    def _flood(self) -> None:
        i = 0
        while not self.stop.wait(0.005):
            i += 1
            self.cmd.put(_command(FAR_FUTURE, ROGUE_SEQ + i, FAR_FUTURE))
            self.fake.put(_state(i * PERIOD_NS, ROGUE_SEQ + i))
            self.sent += 2

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.session.close()


def _endpoints(port: int) -> tuple[str, ...]:
    return tuple(f"tcp/127.0.0.1:{port + i}" for i in range(5))


def _tls_without_certificate(port: int, ca: Path) -> zenoh.Config:
    cfg = zenoh_config(BusSettings(NS, (), tuple(f"tls/127.0.0.1:{port + i}" for i in range(5))))
    cfg.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(ca)}))
    return cfg


@dataclass
class AttackedRun:
    code: int
    stderr: str
    record: Path
    rogues: dict[str, Rogue]
    traces: dict[str, dict[str, set[str]]]
    credentials: Path


@pytest.fixture(scope="module")
def attacked(tmp_path_factory) -> AttackedRun:
    tmp = tmp_path_factory.mktemp("access")
    creds = create_credentials(tmp / "credentials", NS, stack_manifests("sim"))
    port = free_port_block()
    settings = BusSettings(NS, (), _endpoints(port))
    rogues = {
        "no credentials (tcp)": Rogue("tcp", zenoh_config(settings)),
        "no client certificate (tls)": Rogue(
            "tls", _tls_without_certificate(port, creds / "ca.pem")
        ),
        "observer's credentials": Rogue(
            "observer", zenoh_config(settings, load_identity(creds, "observer", NS))
        ),
        "planner's credentials": Rogue(
            "planner", zenoh_config(settings, load_identity(creds, "planner", NS))
        ),
    }
    for rogue in rogues.values():
        rogue.start()
    tracer = tmp / "tracer"
    tracer.mkdir()
    (tracer / "sitecustomize.py").write_text(_TRACER)
    traces_dir = tmp / "traces"
    traces_dir.mkdir()
    env = dict(
        os.environ,
        **{CREDENTIALS_ENV: str(creds)},
        PYTHONPATH=os.pathsep.join(p for p in (str(tracer), os.environ.get("PYTHONPATH")) if p),
        SBIP_TRACE_DIR=str(traces_dir),
    )
    record = tmp / "run.mcap"
    proc = subprocess.run(
        sbip_cmd(
            "up",
            "--record",
            str(record),
            "--base-port",
            str(port),
            "--namespace",
            NS,
            "--duration",
            str(DURATION),
            "--no-kpi",
        ),
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    for rogue in rogues.values():
        rogue.close()
    traces: dict[str, dict[str, set[str]]] = {}
    for path in traces_dir.glob("*.json"):
        for name, entry in json.loads(path.read_text()).items():
            seen = traces.setdefault(name, {"publish": set(), "subscribe": set()})
            for what, keys in entry.items():
                seen[what] |= set(keys)
    return AttackedRun(proc.returncode, proc.stderr, record, rogues, traces, creds)


def test_rogues_do_not_drive_the_robot(attacked, fault_report):
    assert attacked.code == 0, attacked.stderr
    commands = [
        decode("robot_command", m.payload)
        for m in read_messages(attacked.record, {"robot/command"})
    ]
    states = [
        decode("robot_state", m.payload) for m in read_messages(attacked.record, {"robot/state"})
    ]
    ticks = round(DURATION * 1e9 / PERIOD_NS) + 1
    # Only the WBC's commands, one per tick, none of the rogues' (nor their fake states).
    assert len(commands) == len(states) == ticks
    assert all(c["header"]["seq"] < ROGUE_SEQ for c in commands)
    assert all(s["header"]["seq"] < ROGUE_SEQ for s in states)
    assert max(c["header"]["input_stamp"] for c in commands) < FAR_FUTURE
    # Every torque the emulator applied is the WBC's command of the tick before.
    by_input = {c["header"]["input_stamp"]: c["tau"] for c in commands}
    truth = [decode("sim_truth", m.payload) for m in read_messages(attacked.record, {"sim/truth"})]
    applied = [(t["header"]["stamp"], t["tau_applied"]) for t in truth if t["header"]["stamp"] > 0]
    assert len(applied) == ticks - 1
    assert all(np.array_equal(tau, by_input[stamp - PERIOD_NS]) for stamp, tau in applied)
    assert not any(t["safe_mode"] for t in truth)
    sent = {label: r.sent + r.heard for label, r in attacked.rogues.items()}
    fault_report(
        "rogue sessions publish zero-torque robot/command (per state and stamped 2^62) and "
        "fake robot/state: no credentials, TLS without certificate, observer's and "
        "planner's certificates",
        "robot unaffected; none of their messages recorded",
        f"{len(applied)} of {len(applied)} applied torques are the WBC's; 0 rogue messages "
        f"of {sum(sent.values())} sent ({sent}) recorded",
    )


def test_authenticated_rogues_were_connected(attacked):
    """The positive control: a stolen certificate connects and reads what its identity
    may read, so the denials above are the access rules', not a dead link."""
    assert attacked.rogues["planner's credentials"].heard > 0
    assert attacked.rogues["observer's credentials"].heard > 0


def test_unauthenticated_sessions_hear_nothing(attacked, fault_report):
    assert attacked.code == 0, attacked.stderr
    heard = {
        label: attacked.rogues[label].heard
        for label in ("no credentials (tcp)", "no client certificate (tls)")
    }
    assert heard == {label: 0 for label in heard}
    fault_report(
        "a subscriber without credentials (tcp; tls without a client certificate) on robot/state",
        "hears nothing",
        f"heard {heard}",
    )


def test_services_use_exactly_their_declared_keys(attacked):
    """The manifests are the contract: what each running service subscribed to and
    published (its Bus calls in a real lockstep run) is what it declares."""
    assert attacked.code == 0, attacked.stderr
    for name in ("sim", "estimator", "planner", "wbc", "recorder"):
        manifest = service_manifest(name)
        used = attacked.traces[name]
        required = {p.key for p in manifest.inputs if p.required}
        assert required <= used["subscribe"] <= set(manifest.reads), name
        assert used["publish"] == set(manifest.writes), name


def test_credentials_are_private(attacked):
    creds = attacked.credentials
    assert stat.S_IMODE(creds.stat().st_mode) == 0o700
    files = list(creds.iterdir())
    assert files and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    assert not (creds / "ca.key").exists()  # nobody can mint another identity


def test_rules_allow_each_key_to_its_declared_writer_only():
    manifests = stack_manifests("sim")
    rules = {r["id"]: r for r in access_control(NS, manifests)["rules"]}
    writers = {
        key: sorted(
            n
            for n in manifests
            if f"{NS}/{key}" in rules.get(f"{n}-put-in", {}).get("key_exprs", [])
        )
        for key in (
            "robot/command",
            "robot/state",
            "sim/truth",
            "clock",
            "planner/plan",
            "estimator/terrain",
            "state/estimate",
            "operator/cmd_vel",
        )
    }
    assert writers == {
        "robot/command": ["wbc"],
        "robot/state": ["sim"],
        "sim/truth": ["sim"],
        "clock": ["sim"],
        "planner/plan": ["planner"],
        "estimator/terrain": ["estimator"],
        "state/estimate": ["state"],
        "operator/cmd_vel": ["operator"],
    }
    assert "observer-put-in" not in rules  # read-only


def test_open_session_refuses_any_endpoint_beyond_loopback(monkeypatch):
    monkeypatch.delenv(CREDENTIALS_ENV, raising=False)
    monkeypatch.delenv("SBIP_SECURITY", raising=False)
    assert session_identity(NS, "wbc", ["tcp/127.0.0.1:7450"]) is None
    from sbip.runtime.bus import Bus

    with pytest.raises(BusError, match="not loopback and there are no credentials"):
        Bus(BusSettings(NS, ("tcp/0.0.0.0:7999",), ()), "wbc")
    # Connecting out (client mode to a remote router) needs TLS as much as listening.
    with pytest.raises(BusError, match="tcp/10.1.2.3:7447 is not loopback"):
        Bus(BusSettings(NS, (), ("tcp/10.1.2.3:7447",), "client"), "wbc")


def test_router_without_credentials_refuses_a_network_endpoint(monkeypatch):
    env = {k: v for k, v in os.environ.items() if k not in (CREDENTIALS_ENV, "SBIP_SECURITY")}
    listen = f"tcp/0.0.0.0:{free_port_block()}"
    proc = subprocess.run(
        sbip_cmd("router", "--listen", listen),
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 6
    assert proc.stderr.strip().count("\n") == 0 and "not loopback" in proc.stderr


def test_client_mode_connects_to_the_router_only():
    from sbip.config.layers import resolve
    from sbip.runtime.bus import bus_settings

    cfg = {**resolve("anymal_c")["bus"], "mode": "client"}  # namespace sbip, base port 7450
    with pytest.raises(ValueError, match="needs a router"):
        bus_settings({**cfg, "router": []}, "wbc")
    s = bus_settings({**cfg, "router": ["tcp/10.0.0.1:7447"]}, "wbc")
    assert (s.mode, s.listen, s.connect) == ("client", (), ("tcp/10.0.0.1:7447",))
    peer = bus_settings({**cfg, "mode": "peer"}, "wbc")
    assert peer.listen == ("tcp/127.0.0.1:7453",) and len(peer.connect) == 5  # the other 5 slots


def test_credentials_of_another_stack_are_refused(tmp_path, monkeypatch):
    creds = create_credentials(tmp_path / "c", "other", stack_manifests("sim"))
    monkeypatch.setenv(CREDENTIALS_ENV, str(creds))
    from sbip.runtime.bus import Bus

    with pytest.raises(BusError, match="namespace 'other'"):
        Bus(BusSettings(NS, (), ()), "wbc")


def test_split_credentials_give_each_container_its_own_identity(tmp_path):
    """``sbip certs DIR --split`` (compose): a container's folder holds only its own key,
    and any session in it (its health check too) takes that identity."""
    creds = create_credentials(tmp_path / "c", NS, stack_manifests("sim"), split=True)
    assert sorted(p.name for p in (creds / "wbc").iterdir()) == [
        "access.json",
        "ca.pem",
        "stack.json",
        "wbc.key",
        "wbc.pem",
    ]
    assert load_identity(creds / "wbc", "healthcheck", NS).name == "wbc"
    assert load_identity(creds / "observer", "sbip-echo", NS).name == "observer"
