"""Tools against a running stack, as a ROS 2 user expects them: ``sbip topics``, ``echo``,
``hz`` and ``pub``.

Read-only tools connect as the ``observer`` identity of a secured stack (set
``SBIP_CREDENTIALS`` to the run's credentials folder, printed by ``sbip up``); ``sbip pub``
and ``sbip teleop`` as ``operator``, which may write ``operator/cmd_vel`` only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sbip.cli.args import endpoint_list

OPERATOR_KEY = "operator/cmd_vel"


def add_bus_flags(p: argparse.ArgumentParser) -> None:
    """Where the tool finds the stack."""
    p.add_argument("--namespace", default=None, help="the stack's key prefix (env SBIP_NAMESPACE)")
    p.add_argument("--connect", default=None, help="comma-separated endpoints (env SBIP_CONNECT)")
    p.add_argument("--base-port", type=int, default=None, help="first port of the stack")


def tool_bus(args: argparse.Namespace, name: str):
    """A session that listens nowhere and connects to every service of the stack."""
    from sbip.config.layers import resolve
    from sbip.runtime.bus import Bus, bus_settings

    overrides = {"bus": {"base_port": args.base_port}} if args.base_port else None
    cfg = resolve("anymal_c", overrides=overrides)
    settings = bus_settings(cfg["bus"], None, args.namespace, [], endpoint_list(args.connect))
    return Bus(settings, name)


def _parse(prog: str, argv: list[str], extra: Callable[[argparse.ArgumentParser], None]):
    p = argparse.ArgumentParser(prog=prog)
    extra(p)
    add_bus_flags(p)
    return p.parse_args(argv)


def key_type(key: str) -> str:
    """``type vN`` of a key relative to the namespace, ``?`` for a key with no schema."""
    from sbip.runtime.messages import MessageError, load_schema, type_for_key

    try:
        msg_type = type_for_key(key)
    except MessageError:
        return "?"
    return f"{msg_type} v{load_schema(msg_type).version}"


# ---- topics ---------------------------------------------------------------------------
def cmd_topics(argv: list[str]) -> int:
    """``sbip topics [--seconds S]``: live services, and each key with its type and rate."""
    args = _parse(
        "sbip topics",
        argv,
        lambda p: p.add_argument("--seconds", type=float, default=1.0, help="listen this long"),
    )
    bus = tool_bus(args, "sbip-topics")
    counts: dict[str, int] = {}
    lock = threading.Lock()

    def on(key: str, payload: bytes, t: int) -> None:
        with lock:
            counts[key] = counts.get(key, 0) + 1

    try:
        bus.subscribe("**", on)
        time.sleep(args.seconds)
        print("services up: " + (", ".join(bus.alive_services()) or "none"))
        with lock:
            keys = sorted(k for k in counts if not k.startswith("alive/"))
        if not keys:
            print(f"no traffic on {bus.key('**')} in {args.seconds:g} s")
        width = max([len(bus.key(k)) for k in keys] + [3])
        for key in keys:
            rate = counts[key] / args.seconds
            print(f"{bus.key(key):<{width}}  {key_type(key):<20} {rate:8.1f} Hz")
    finally:
        bus.close()
    return 0


# ---- echo -----------------------------------------------------------------------------
class Echo:
    """Bus callback that prints decoded messages, exactly ``n`` of them if ``n`` > 0
    (Zenoh calls back from several threads: the count is taken under a lock)."""

    def __init__(self, n: int, out: Any = None) -> None:
        self.n = n
        self.seen = 0
        self.out = out or sys.stdout
        self.done = threading.Event()
        self._lock = threading.Lock()

    def __call__(self, key: str, payload: bytes, t: int) -> None:
        from sbip.runtime.messages import MessageError, decode_any

        with self._lock:
            if self.n and self.seen >= self.n:
                return
            try:
                msg = decode_any(key, payload)
                line = json.dumps({k: _plain(v) for k, v in msg.items()}, default=str)
            except MessageError as exc:
                line = f"# rejected: {exc}"
            print(line, file=self.out, flush=True)
            self.seen += 1
            if self.n and self.seen >= self.n:
                self.done.set()


def _plain(value: Any) -> Any:
    return value.round(4).tolist() if isinstance(value, np.ndarray) else value


def cmd_echo(argv: list[str]) -> int:
    """``sbip echo KEY [-n N] [--timeout S]``: exit 0, or 1 if fewer than N arrived."""

    def extra(p: argparse.ArgumentParser) -> None:
        p.add_argument("key", help="key relative to the namespace, e.g. robot/state")
        p.add_argument("-n", type=int, default=0, help="print exactly n messages, then stop")
        p.add_argument("--timeout", type=float, default=None, help="[s] give up after this")

    args = _parse("sbip echo", argv, extra)
    if args.n < 0:
        print("sbip echo: -n must be >= 0", file=sys.stderr)
        return 2
    bus = tool_bus(args, "sbip-echo")
    echo = Echo(args.n)
    print(
        f"sbip echo: waiting for publishers on {bus.key(args.key)} ...", file=sys.stderr, flush=True
    )
    try:
        bus.subscribe(args.key, echo)
        echo.done.wait(args.timeout)
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    if args.n and echo.seen < args.n:
        print(
            f"sbip echo: {echo.seen} of {args.n} messages on {bus.key(args.key)}", file=sys.stderr
        )
        return 1
    return 0


# ---- hz -------------------------------------------------------------------------------
def rate_stats(recv_s: list[float], stamps_ns: list[int]) -> dict[str, float]:
    """Rate of a window of messages, like ``ros2 topic hz``: the mean rate and min, max and
    std of the intervals between receive times [s]; the rate in robot time from the
    header stamps (sim-stamped keys), NaN when not measurable."""
    n = len(recv_s)
    out = {"n": float(n), "rate": math.nan, "min": math.nan, "max": math.nan, "std": math.nan}
    if n >= 2:
        dt = np.diff(np.asarray(recv_s, dtype=float))
        out.update(
            rate=1.0 / float(dt.mean()) if dt.mean() > 0 else math.inf,
            min=float(dt.min()),
            max=float(dt.max()),
            std=float(dt.std()),
        )
    stamps = sorted(s for s in stamps_ns if s is not None)
    span = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) >= 2 else 0.0
    out["robot_rate"] = (len(stamps) - 1) / span if span > 0 else math.nan
    return out


def format_rate(key: str, s: dict[str, float]) -> str:
    if s["n"] < 2:
        return f"{key}: {int(s['n'])} messages in the window"
    robot = f" (robot time {s['robot_rate']:.1f} Hz)" if math.isfinite(s["robot_rate"]) else ""
    return (
        f"{key}: average rate {s['rate']:.1f} Hz{robot}  min {1e3 * s['min']:.2f} ms  "
        f"max {1e3 * s['max']:.2f} ms  std dev {1e3 * s['std']:.3f} ms  window {int(s['n'])}"
    )


def cmd_hz(argv: list[str]) -> int:
    """``sbip hz KEY [--window S] [--count N]``."""
    from sbip.recording.mcap_io import is_sim_stamped
    from sbip.runtime.messages import peek_header

    def extra(p: argparse.ArgumentParser) -> None:
        p.add_argument("key")
        p.add_argument("--window", type=float, default=1.0, help="report every [s]")
        p.add_argument("--count", type=int, default=0, help="stop after this many reports")

    args = _parse("sbip hz", argv, extra)
    bus = tool_bus(args, "sbip-hz")
    lock = threading.Lock()
    recv: list[float] = []
    stamps: list[int | None] = []

    def on(key: str, payload: bytes, t: int) -> None:
        header = peek_header(payload) if is_sim_stamped(key) else None
        with lock:
            recv.append(t / 1e9)
            stamps.append(header[0] if header else None)

    print(
        f"sbip hz: waiting for publishers on {bus.key(args.key)} ...", file=sys.stderr, flush=True
    )
    reports = 0
    try:
        bus.subscribe(args.key, on)
        while not args.count or reports < args.count:
            time.sleep(args.window)
            with lock:
                window, window_stamps = recv[:], stamps[:]
                recv.clear()
                stamps.clear()
            print(format_rate(bus.key(args.key), rate_stats(window, window_stamps)), flush=True)
            reports += 1
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    return 0


# ---- pub ------------------------------------------------------------------------------
class RobotClock:
    """The latest ``clock`` stamp heard [ns robot time]: operator commands are stamped in
    robot time like every other message (0 before the first tick)."""

    def __init__(self) -> None:
        self.stamp = 0

    def __call__(self, key: str, payload: bytes, t: int) -> None:
        from sbip.runtime.messages import peek_header

        header = peek_header(payload)
        if header is not None and header[0] is not None:
            self.stamp = max(self.stamp, header[0])


class CmdVelPublisher:
    """Publishes ``operator/cmd_vel`` as the operator identity, stamped in robot time."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self.clock = RobotClock()
        self.seq = 0
        bus.subscribe("clock", self.clock)

    def send(self, vx: float, vy: float, yaw_rate: float) -> None:
        """Validate and publish one command (MessageError if a value is not finite)."""
        from sbip.runtime.messages import encode, make_header

        msg = {
            "header": make_header("cmd_vel", self.clock.stamp, self.seq),
            "vx": float(vx),
            "vy": float(vy),
            "yaw_rate": float(yaw_rate),
        }
        self.bus.publish(OPERATOR_KEY, encode("cmd_vel", msg))
        self.seq += 1


def operator_session(args: argparse.Namespace, prog: str) -> tuple[Any, CmdVelPublisher] | None:
    """The operator's session and publisher, after the services of ``--wait-for`` are up
    (None, said on stderr, if they are not within ``--wait``)."""
    bus = tool_bus(args, "operator")
    wait = endpoint_list(args.wait_for) or []
    if wait:
        print(
            f"{prog}: waiting for {', '.join(wait)} on {bus.key('alive/*')} ...",
            file=sys.stderr,
            flush=True,
        )
        if not bus.wait_for_peers(wait, args.wait):
            print(f"{prog}: {', '.join(wait)} not up after {args.wait:g} s", file=sys.stderr)
            bus.close()
            return None
    return bus, CmdVelPublisher(bus)


def add_operator_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--wait-for",
        default="planner",
        help="services to wait for before sending (default planner, '' for none)",
    )
    p.add_argument("--wait", type=float, default=30.0, help="[s] how long to wait for them")
    add_bus_flags(p)


def cmd_pub(argv: list[str]) -> int:
    """``sbip pub operator/cmd_vel --vx V [--vy V] [--yaw-rate W] [--once | --rate HZ]``."""
    from sbip.runtime.messages import MessageError

    p = argparse.ArgumentParser(
        prog="sbip pub",
        description="Send a velocity command to the planner (as the operator identity, the "
        "only one that may write operator/cmd_vel). The planner keeps the latest one.",
        epilog="example: sbip pub operator/cmd_vel --vx 0.2 --yaw-rate 0.1 --once",
    )
    p.add_argument("key", choices=(OPERATOR_KEY,), help="the key to publish")
    p.add_argument("--vx", type=float, default=0.0, help="heading velocity [m/s]")
    p.add_argument("--vy", type=float, default=0.0, help="lateral velocity [m/s]")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="[rad/s]")
    when = p.add_mutually_exclusive_group()
    when.add_argument("--once", action="store_true", help="send one message and exit")
    when.add_argument("--rate", type=float, default=1.0, help="[Hz] repeat until Ctrl-C")
    p.add_argument("--count", type=int, default=0, help="with --rate: stop after this many")
    add_operator_flags(p)
    args = p.parse_args(argv)
    values = (args.vx, args.vy, args.yaw_rate)
    if not all(math.isfinite(v) for v in values) or args.rate <= 0:
        print("sbip pub: velocities must be finite and --rate > 0", file=sys.stderr)
        return 2
    session = operator_session(args, "sbip pub")
    if session is None:
        return 1
    bus, pub = session
    count = 1 if args.once else args.count
    try:
        while True:
            pub.send(*values)
            print(
                f"sbip pub: {bus.key(OPERATOR_KEY)} vx {args.vx:g} vy {args.vy:g} yaw rate "
                f"{args.yaw_rate:g} (seq {pub.seq - 1}, robot time {pub.clock.stamp / 1e9:.3f} s)",
                flush=True,
            )
            if count and pub.seq >= count:
                break
            time.sleep(1.0 / args.rate)
        time.sleep(0.2)  # let the last message leave before the session closes
    except MessageError as exc:
        print(f"sbip pub: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    return 0
