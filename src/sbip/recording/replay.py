"""``sbip replay FILE``: publish a recording back onto Zenoh with its original timing.

Timing follows the recorded stamps (publish time: sim or robot time), scaled by
``--rate`` (2 = twice as fast, 0 = as fast as possible). The recorded ``clock`` is
republished with the rest, so services can run against it. ``--remap`` puts the messages
under another namespace (recordings store keys relative to the namespace).

Status messages (``*/status``) are stamped with wall time, not sim time: each is placed on
the sim timeline at the stamp of the last sim-stamped message recorded before it, so it
plays where it was heard (and ``--start``/``--end`` treat it the same way).
"""

from __future__ import annotations

import argparse
import fnmatch
import math
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbip.cli.args import endpoint_list
from sbip.config.layers import resolve, startup_timeout
from sbip.recording.mcap_io import (
    Recorded,
    RecordingError,
    add_allow_truncated,
    open_recording,
    read_messages,
    recording_exit,
)
from sbip.runtime.bus import Bus, bus_settings


def is_wall_stamped(key: str) -> bool:
    """Status keys carry wall-clock stamps; every other key carries sim (robot) time."""
    return key.endswith("/status")


def timeline(messages: list[Recorded]) -> list[int]:
    """Sim-time position [ns] of each message (messages in recorded order).

    A sim-stamped message sits at its stamp; a wall-stamped one (status) at the stamp of
    the last sim-stamped message recorded before it (the first sim stamp if none).
    """
    first = next((m.stamp for m in messages if not is_wall_stamped(m.key)), 0)
    out, last = [], first
    for m in messages:
        if not is_wall_stamped(m.key):
            last = m.stamp
        out.append(m.stamp if not is_wall_stamped(m.key) else last)
    return out


def select(
    messages: list[Recorded],
    topics: list[str] | None,
    exclude: list[str] | None,
    start: float,
    end: float | None,
) -> list[Recorded]:
    """Messages whose key matches ``topics`` (glob) and not ``exclude``, in the
    window [start, end] seconds after the first stamp, ordered by sim-time position
    (recorded order among equal positions); ``messages`` in recorded order. Each returned
    message's ``stamp`` is its position on the sim timeline (see ``timeline``)."""
    if not messages:
        return []
    order = sorted(range(len(messages)), key=lambda i: messages[i].log_time)
    messages = [messages[i] for i in order]
    positions = timeline(messages)
    t0 = min(positions)
    out = []
    for m, pos in zip(messages, positions, strict=True):
        rel = (pos - t0) / 1e9
        if rel < start or (end is not None and rel > end):
            continue
        if topics and not any(fnmatch.fnmatch(m.key, p) for p in topics):
            continue
        if exclude and any(fnmatch.fnmatch(m.key, p) for p in exclude):
            continue
        out.append(Recorded(m.key, m.payload, m.log_time, pos))
    # Stable: messages of one position keep their recorded order (state before command).
    out.sort(key=lambda m: m.stamp)
    return out


@dataclass(frozen=True)
class PlayStats:
    """One pass of a replay: messages sent, recording span and wall time [s]."""

    messages: int
    span: float
    wall: float

    def line(self) -> str:
        speed = self.span / self.wall if self.wall > 0 else math.inf
        return (
            f"replay: {self.messages} messages, {self.span:.3f} s of recording in "
            f"{self.wall:.3f} s wall (x{speed:.2f})"
        )


def play(bus: Bus, messages: list[Recorded], rate: float, progress: bool = True) -> PlayStats:
    """Publish ``messages`` (ordered by ``select``) at ``rate``; return what was sent."""
    if not messages:
        return PlayStats(0, 0.0, 0.0)
    t0_rec = messages[0].stamp
    span = (messages[-1].stamp - t0_rec) / 1e9
    t0_wall = time.monotonic()
    last_print = 0.0
    for i, m in enumerate(messages):
        if rate > 0:
            due = t0_wall + (m.stamp - t0_rec) / 1e9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        bus.publish(m.key, m.payload)
        now = time.monotonic()
        if progress and (now - last_print > 0.5 or i == len(messages) - 1):
            pos = (m.stamp - t0_rec) / 1e9
            wall = now - t0_wall
            print(
                f"\rreplay: {pos:7.2f} / {span:.2f} s  ({i + 1} msgs, "
                f"x{pos / wall if wall > 0 else 0:.2f})",
                end="",
                file=sys.stderr,
                flush=True,
            )
            last_print = now
    wall = time.monotonic() - t0_wall
    if progress:
        print(file=sys.stderr)
    return PlayStats(len(messages), span, wall)


def main(argv: list[str] | None = None) -> int:
    """``sbip replay FILE [flags]``; the exit code."""
    args = _parser().parse_args(argv)
    if args.rate < 0:
        print("sbip replay: --rate must be >= 0", file=sys.stderr)
        return 2
    if args.wait_viewer and args.foxglove is None:
        print("sbip replay: --wait-viewer needs --foxglove", file=sys.stderr)
        return 2
    path = Path(args.file)
    try:
        open_recording(path, args.allow_truncated, prog="sbip replay")
        messages = select(
            list(read_messages(path)), args.topics, args.exclude, args.start, args.end
        )
    except RecordingError as exc:
        return recording_exit("sbip replay", exc)
    if not messages:
        print(f"sbip replay: no messages of {path} selected", file=sys.stderr)
        return 1
    cfg = resolve(
        "anymal_c", overrides={"bus": {"base_port": args.base_port}} if args.base_port else None
    )
    listen = endpoint_list(args.listen) or []
    viewer_link = None
    if args.foxglove is not None:  # the bridge connects to a loopback port of ours
        from sbip.runtime.processes import free_port_block

        viewer_link = f"tcp/127.0.0.1:{free_port_block(1)}"
        listen = [*listen, viewer_link]
    try:
        settings = bus_settings(cfg["bus"], None, args.remap, listen, endpoint_list(args.connect))
    except ValueError as exc:
        print(f"sbip replay: {exc}", file=sys.stderr)
        return 2
    bus = Bus(settings, "replay")
    bus.announce()
    return _play_session(bus, messages, args, cfg, path, viewer_link, settings.namespace)


def _parser() -> argparse.ArgumentParser:
    """The flags of ``sbip replay``."""
    p = argparse.ArgumentParser(
        prog="sbip replay",
        description=__doc__.split("\n\n")[0],
        epilog="example: sbip replay run.mcap --rate 2 --topics 'robot/*' --remap replay1",
    )
    p.add_argument("file")
    p.add_argument("--rate", type=float, default=1.0, help="time scale; 0 = as fast as possible")
    p.add_argument("--topics", nargs="*", default=None, help="key globs to play (default all)")
    p.add_argument("--exclude", nargs="*", default=None, help="key globs to leave out")
    p.add_argument("--start", type=float, default=0.0, help="offset [s] from the first stamp")
    p.add_argument("--end", type=float, default=None, help="end offset [s]")
    p.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    p.add_argument("--remap", default=None, help="namespace to publish under")
    p.add_argument("--connect", default=None, help="comma-separated endpoints")
    p.add_argument("--listen", default=None, help="comma-separated endpoints to listen on")
    p.add_argument("--base-port", type=int, default=None)
    p.add_argument("--wait-for", default="", help="services to wait for before playing")
    p.add_argument("--linger", type=float, default=0.3, help="[s] wait after the last message")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=-1,
        default=None,
        metavar="PORT",
        help="also watch it in Foxglove: run the bridge (sbip foxglove) on this WebSocket port "
        "(default config [foxglove] port) and play once it is up",
    )
    p.add_argument(
        "--wait-viewer",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="with --foxglove: play once a viewer has subscribed (at most SECONDS)",
    )
    add_allow_truncated(p)
    return p


def _play_session(
    bus: Bus,
    messages: list[Recorded],
    args: argparse.Namespace,
    cfg: dict[str, Any],
    path: Path,
    viewer_link: str | None,
    namespace: str,
) -> int:
    """Wait for the viewer (``--foxglove``) and the ``--wait-for`` services, play (again
    with ``--loop``), then close the session and stop the viewer; the exit code."""
    viewer = None
    try:
        if viewer_link is not None:
            port = int(cfg["foxglove"]["port"]) if args.foxglove < 0 else args.foxglove
            from sbip.recording.mcap_io import recorded_config

            robot = (recorded_config(path) or {}).get("robot", {}).get("name", "anymal_c")
            viewer = _start_viewer(port, namespace, viewer_link, robot, args.wait_viewer)
            if not bus.wait_for_peers(["foxglove"], cfg["timeouts"]["startup"] + args.wait_viewer):
                print("sbip replay: the Foxglove bridge did not come up", file=sys.stderr)
                return 1
        wait = endpoint_list(args.wait_for)
        # The services' own wait (a lockstep service may build its kernels cold first).
        if wait and not bus.wait_for_peers(wait, startup_timeout(cfg)):
            print(f"sbip replay: {wait} not up", file=sys.stderr)
            return 1
        time.sleep(0.3)
        while True:
            stats = play(bus, messages, args.rate, progress=not args.quiet)
            print(stats.line(), file=sys.stderr, flush=True)
            if not args.loop:
                break
        # Let the last samples leave before the session closes.
        time.sleep(args.linger)
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
        if viewer is not None:
            viewer.send_signal(signal.SIGINT)
            try:
                viewer.wait(timeout=10)
            except subprocess.TimeoutExpired:
                viewer.kill()
    return 0


def _start_viewer(
    port: int, namespace: str, link: str, robot: str, wait_viewer: float
) -> subprocess.Popen:
    """``sbip foxglove`` for ``robot`` on ``namespace``, connected to the replay's ``link``
    (announcing itself once a viewer subscribed, with ``wait_viewer`` > 0)."""
    cmd = [sys.executable, "-m", "sbip", "foxglove", "--port", str(port), "--robot", robot]
    cmd += ["--wait-viewer", f"{wait_viewer:g}"]
    return subprocess.Popen([*cmd, "--namespace", namespace, "--connect", link])
