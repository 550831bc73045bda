"""``sbip bench bus``: codec cost, one-hop latency between two processes, recorder rate.

- encode / decode: time per message of ``robot_state``, ``robot_command`` and a full
  ``plan`` in this process: encode validated (a node's first message of a key, and any
  message it did not build itself) and trusted (the rest), decode always validated.
- one hop: a child process echoes ``bench/ping`` back on ``bench/pong`` over real Zenoh
  (loopback TCP); one hop = round trip / 2. ``--secure``: the same hop open and secured
  (mutual TLS and access rules, as ``sbip up`` runs by default), interleaved A B A B.
- recorder: a real recorder process; messages are published as fast as the BLOCK QoS
  allows and the recorder's own final counts give the rate it recorded at.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sbip.bench.context import BenchContext, add_output_args, emit
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.messages import decode, encode, make_header
from sbip.runtime.processes import free_port_block, sbip_cmd


def _sample_messages() -> dict[str, dict]:
    k = 40
    return {
        "robot_state": {
            "header": make_header("robot_state", 5_000_000, 1),
            "robot": "anymal_c",
            "q": np.zeros(19),
            "v": np.zeros(18),
            "imu_angular_velocity": np.zeros(3),
            "imu_linear_acceleration": np.zeros(3),
            "imu_orientation": np.array([0, 0, 0, 1.0]),
            "tau_measured": np.zeros(12),
        },
        "robot_command": {
            "header": make_header("robot_command", 5_000_000, 1, 5_000_000),
            "tau": np.zeros(12),
        },
        "plan": {
            "header": make_header("plan", 0, 0, 0),
            "kind": "soft",
            "t": np.arange(k) * 0.005,
            "base_position": np.zeros((k, 3)),
            "base_velocity": np.zeros((k, 3)),
            "base_acceleration": np.zeros((k, 3)),
            "base_orientation": np.tile([0, 0, 0, 1.0], (k, 1)),
            "base_angular_velocity": np.zeros((k, 3)),
            "foot_positions": np.zeros((k, 4, 3)),
            "foot_velocities": np.zeros((k, 4, 3)),
            "foot_accelerations": np.zeros((k, 4, 3)),
            "contact": np.ones((k, 4), bool),
            "phase": np.zeros(k),
            "footholds": np.zeros((4, 3)),
            "zmp": np.zeros((4, 2)),
            "step_height": 0.1,
            "base_height": 0.5,
            "cmd_vel": np.zeros(3),
        },
    }


def codec_figures(n: int) -> dict[str, dict[str, float]]:
    out = {}
    for name, msg in _sample_messages().items():
        t0 = time.perf_counter()
        for _ in range(n):
            payload = encode(name, msg)
        t1 = time.perf_counter()
        for _ in range(n):
            encode(name, msg, trusted=True)
        t2 = time.perf_counter()
        for _ in range(n):
            decode(name, payload)
        t3 = time.perf_counter()
        out[name] = {
            "bytes": len(payload),
            "encode_us": (t1 - t0) / n * 1e6,
            "encode_trusted_us": (t2 - t1) / n * 1e6,
            "decode_us": (t3 - t2) / n * 1e6,
        }
    return out


def _echo(ep_self: str, ep_other: str) -> None:
    echo(BusSettings("bench", (ep_self,), (ep_other,)), "echo", "bench/ping", "bench/pong")


def echo(settings: BusSettings, name: str, ping_key: str, pong_key: str) -> None:
    """Publish every payload received on ``ping_key`` back on ``pong_key`` until SIGTERM."""
    signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM, signal.SIGINT])
    bus = Bus(settings, name)
    bus.subscribe(ping_key, lambda k, p, t: bus.publish(pong_key, p))
    bus.announce()
    signal.sigwait([signal.SIGTERM, signal.SIGINT])
    bus.close()


def ping_hops(bus: Bus, peer: str, n: int, ping_key: str, pong_key: str) -> np.ndarray:
    """One-hop latencies [us] (round trip / 2) of ``n`` pings answered by ``peer``."""
    got = threading.Event()
    bus.subscribe(pong_key, lambda k, p, t: got.set())
    if not bus.wait_for_peers([peer], 30.0):
        raise RuntimeError(f"{peer} did not come up")
    payload = encode("robot_command", _sample_messages()["robot_command"])
    rtts = []
    for i in range(n + 20):
        got.clear()
        t0 = time.perf_counter()
        bus.publish(ping_key, payload)
        if not got.wait(2.0):
            continue
        if i >= 20:  # warm-up
            rtts.append(time.perf_counter() - t0)
    return np.array(rtts) / 2 * 1e6


def _bench_credentials(directory: Path) -> Path:
    """Credentials of the two bench identities (``bench`` pings, ``echo`` pongs)."""
    from sbip.runtime.credentials import create_credentials
    from sbip.runtime.manifest import Manifest, Port

    manifests = {
        "bench": Manifest("bench", (Port("bench/pong"),), (Port("bench/ping"),)),
        "echo": Manifest("echo", (Port("bench/ping"),), (Port("bench/pong"),)),
    }
    return create_credentials(directory, "bench", manifests)


def latency_figures(n: int, credentials: Path | None = None) -> dict[str, float]:
    """One-hop latency; with ``credentials`` both processes run secured."""
    from sbip.runtime.security import CREDENTIALS_ENV

    port = free_port_block()
    ep_a, ep_b = f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{port + 1}"
    env = {k: v for k, v in os.environ.items() if k != CREDENTIALS_ENV}
    if credentials is not None:
        env[CREDENTIALS_ENV] = str(credentials)
    child = subprocess.Popen(
        [sys.executable, "-c", f"from sbip.bench.bus import _echo; _echo({ep_b!r}, {ep_a!r})"],
        env=env,
    )
    saved = os.environ.pop(CREDENTIALS_ENV, None)
    try:
        if credentials is not None:
            os.environ[CREDENTIALS_ENV] = str(credentials)
        bus = Bus(BusSettings("bench", (ep_a,), (ep_b,)), "bench")
    finally:
        os.environ.pop(CREDENTIALS_ENV, None)
        if saved is not None:
            os.environ[CREDENTIALS_ENV] = saved
    try:
        hop = ping_hops(bus, "echo", n, "bench/ping", "bench/pong")
    finally:
        child.send_signal(signal.SIGTERM)
        child.wait(10)
        bus.close()
    return {**_hop_summary(hop), "_hops": hop.tolist()}


def _hop_summary(hop: np.ndarray) -> dict[str, float]:
    return {
        "samples": len(hop),
        "one_hop_p50_us": float(np.percentile(hop, 50)),
        "one_hop_p99_us": float(np.percentile(hop, 99)),
        "one_hop_max_us": float(hop.max()),
    }


def secure_latency_figures(n: int, rounds: int = 4) -> dict[str, dict[str, float]]:
    """One hop open and secured, in alternating rounds (A B A B) so that the machine's
    load falls on both alike; figures over all rounds of each."""
    hops: dict[str, list[float]] = {"open": [], "secured": []}
    with tempfile.TemporaryDirectory() as tmp:
        credentials = _bench_credentials(Path(tmp) / "credentials")
        for _ in range(rounds):
            for name, creds in (("open", None), ("secured", credentials)):
                fig = latency_figures(max(1, n // rounds), creds)
                hops[name] += fig.pop("_hops")
    out = {name: _hop_summary(np.array(values)) for name, values in hops.items()}
    out["cost_p50_us"] = out["secured"]["one_hop_p50_us"] - out["open"]["one_hop_p50_us"]
    out["cost_p99_us"] = out["secured"]["one_hop_p99_us"] - out["open"]["one_hop_p99_us"]
    return out


def recorder_figures(n: int) -> dict[str, float]:
    port = free_port_block()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = subprocess.Popen(
            sbip_cmd(
                "service",
                "recorder",
                "--record",
                str(path),
                "--base-port",
                str(port),
                "--namespace",
                "benchrec",
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        bus = Bus(BusSettings("benchrec", (), (f"tcp/127.0.0.1:{port + 4}",)), "bench")
        try:
            if not bus.wait_for_peers(["recorder"], 30.0):
                raise RuntimeError("recorder did not come up")
            time.sleep(0.3)
            msg = _sample_messages()["robot_state"]
            payloads = [
                encode(
                    "robot_state", {**msg, "header": make_header("robot_state", i * 5_000_000, i)}
                )
                for i in range(n)
            ]
            t0 = time.perf_counter()
            for p in payloads:
                bus.publish("robot/state", p)
            t_pub = time.perf_counter() - t0
            time.sleep(1.0)
        finally:
            bus.close()
            rec.send_signal(signal.SIGINT)
            rec.wait(30)
        from sbip.recording.mcap_io import read_messages, read_metadata

        recorded = [m.log_time for m in read_messages(path)]
        cpu_s = float(read_metadata(path).get("recording", {}).get("cpu_s", "nan"))
    span = (max(recorded) - min(recorded)) / 1e9 if len(recorded) > 1 else float("nan")
    return {
        "published": n,
        "recorded": len(recorded),
        "publish_rate_hz": n / t_pub,
        "recorded_rate_hz": len(recorded) / span if span > 0 else float("nan"),
        "cpu_per_message_us": cpu_s / len(recorded) * 1e6 if recorded else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sbip bench bus", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=2000, help="messages per figure")
    add_output_args(p)
    p.add_argument(
        "--secure",
        action="store_true",
        help="one hop open vs secured (mutual TLS + access rules), interleaved; nothing else",
    )
    p.add_argument(
        "--hop",
        choices=("echo", "ping"),
        default=None,
        help="one hop between two hosts on a stack's bus ([bus], SBIP_BUS_MODE, "
        "SBIP_CONNECT, SBIP_CREDENTIALS): 'echo' on one (as the backend: answers "
        "robot/command on robot/state), then 'ping' on the other (as the wbc); no stack "
        "may be running in that namespace",
    )
    p.add_argument("--namespace", default=None, help="with --hop: the stack's namespace")
    args = p.parse_args(argv)
    ctx = BenchContext("bus", argv)
    if args.hop is not None:
        return _hop_role(args.hop, args.n, args.namespace, ctx, args)
    if args.secure:
        figures = {"secure": secure_latency_figures(args.n), "cpus": os.cpu_count()}
        if emit(ctx, figures, args):
            return 0
        sec = figures["secure"]
        for name in ("open", "secured"):
            f = sec[name]
            print(
                f"one hop {name:<8} p50 {f['one_hop_p50_us']:6.0f} us, p99 "
                f"{f['one_hop_p99_us']:6.0f} us, max {f['one_hop_max_us']:6.0f} us "
                f"({f['samples']} samples)"
            )
        print(
            f"cost of mutual TLS + access rules: p50 {sec['cost_p50_us']:+.0f} us, "
            f"p99 {sec['cost_p99_us']:+.0f} us per hop (interleaved rounds; load "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
        )
        return 0
    figures = {
        "codec": codec_figures(args.n),
        "latency": {k: v for k, v in latency_figures(args.n // 2).items() if not k.startswith("_")},
        "recorder": recorder_figures(args.n * 5),
        "cpus": os.cpu_count(),
    }
    if emit(ctx, figures, args):
        return 0
    for name, f in figures["codec"].items():
        print(
            f"codec {name:<14} {f['bytes']:6d} B  encode {f['encode_us']:6.1f} us "
            f"(trusted {f['encode_trusted_us']:5.1f})  decode {f['decode_us']:6.1f} us"
        )
    lat = figures["latency"]
    print(
        f"one hop (2 processes, loopback TCP): p50 {lat['one_hop_p50_us']:.0f} us, "
        f"p99 {lat['one_hop_p99_us']:.0f} us, max {lat['one_hop_max_us']:.0f} us "
        f"({lat['samples']} samples)"
    )
    rec = figures["recorder"]
    print(
        f"recorder: {rec['recorded']}/{rec['published']} recorded at "
        f"{rec['recorded_rate_hz']:.0f} msg/s (publisher {rec['publish_rate_hz']:.0f} msg/s), "
        f"recorder CPU {rec['cpu_per_message_us']:.0f} us per message"
    )
    return 0


def _hop_role(
    role: str, n: int, namespace: str | None, ctx: BenchContext, args: argparse.Namespace
) -> int:
    """``--hop echo|ping``: the two ends of a hop across hosts, with the stack's rights
    (the echo is the backend ``sim``, the pinger the ``wbc``: the rules let them)."""
    from sbip.config.layers import resolve
    from sbip.runtime.bus import bus_settings

    cfg = resolve("anymal_c", None, None, {})
    # Like a tool: no listening endpoint of its own (client mode: through the router).
    settings = bus_settings(cfg["bus"], None, namespace, None, None)
    if role == "echo":
        echo(settings, "sim", "robot/command", "robot/state")
        return 0
    bus = Bus(settings, "wbc")
    try:
        summary = _hop_summary(ping_hops(bus, "sim", n, "robot/command", "robot/state"))
    finally:
        bus.close()
    if not emit(ctx, {"hop": summary, "mode": settings.mode}, args):
        print(
            f"one hop ({settings.mode} mode, {', '.join(settings.connect)}): p50 "
            f"{summary['one_hop_p50_us']:.0f} us, p99 {summary['one_hop_p99_us']:.0f} us, "
            f"max {summary['one_hop_max_us']:.0f} us ({summary['samples']} samples, load "
            f"{os.getloadavg()[0]:.1f})"
        )
    return 0
