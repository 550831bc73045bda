"""``sbip info FILE``: what a recording holds, like ``ros2 bag info``.

Robot-time duration and span, per channel the message type, count, rate, encoding and
schema, whether the file is closed (footer, summary and indexes written) or truncated
(and where it ends), the scenario from the recorded configuration and the recorder's own
counts. Rates of sim-stamped keys are in robot time; status keys are stamped with wall
time, so theirs are per wall second (marked ``wall``).

Exit codes: 0, 2 not a readable recording, 3 truncated (unless ``--allow-truncated``;
the report is printed either way).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sbip.recording.mcap_io import (
    RecordingError,
    TruncatedRecordingError,
    add_allow_truncated,
    check_recording,
    is_sim_stamped,
    iter_records,
    read_metadata,
    recording_exit,
)


@dataclass
class ChannelInfo:
    """One channel: its key, message type, encoding, schema and message timing."""

    topic: str
    type: str
    encoding: str
    schema: str
    schema_version: int | None
    count: int = 0
    first_ns: int | None = None  # stamp: robot time, or wall time for status keys
    last_ns: int | None = None

    @property
    def robot_time(self) -> bool:
        return is_sim_stamped(self.topic)

    @property
    def rate_hz(self) -> float | None:
        """Messages per second between the first and last stamp (None below 2 messages)."""
        if self.count < 2 or self.last_ns == self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


def _schema_version(schema: Any) -> int | None:
    try:
        return json.loads(schema.data).get("x-version")
    except (ValueError, AttributeError):
        return None


def scan(path: str | Path) -> dict[str, ChannelInfo]:
    """Per-key statistics of every message of a recording (read up to a cut)."""
    channels: dict[int, ChannelInfo] = {}
    for schema, channel, message in iter_records(path):
        info = channels.get(channel.id)
        if info is None:
            info = channels[channel.id] = ChannelInfo(
                topic=channel.topic,
                type=channel.metadata.get("type", "?"),
                encoding=channel.message_encoding,
                schema=f"{schema.name} ({schema.encoding})" if schema else "none",
                schema_version=_schema_version(schema) if schema else None,
            )
        stamp = message.publish_time
        info.count += 1
        info.first_ns = stamp if info.first_ns is None else min(info.first_ns, stamp)
        info.last_ns = stamp if info.last_ns is None else max(info.last_ns, stamp)
    return {c.topic: c for c in sorted(channels.values(), key=lambda c: c.topic)}


def scenario(cfg: dict[str, Any] | None) -> str:
    """One line: robot, terrain, controllers, mode, duration and command of a run."""
    if cfg is None:
        return "not recorded (no config metadata)"
    t, cmd = cfg["terrain"], cfg["command"]
    line = (
        f"{cfg['robot']['name']} on {t['name']} (kp {t['kp']:g} N/m, kd {t['kd']:g} N s/m, "
        f"mu {t['mu']:g}, incline {t['incline_deg']:g} deg); planner {cfg['planner']['kind']}, "
        f"wbc {cfg['wbc']['kind']}; {cfg['mode']}, {cfg['duration']:g} s; command vx "
        f"{cmd['vx']:g} vy {cmd['vy']:g} m/s, yaw rate {cmd['yaw_rate']:g} rad/s from "
        f"{cmd['start_time']:g} s"
    )
    if cmd.get("ramp_step"):
        line += f", +{cmd['ramp_step']:g} m/s every {cmd['ramp_period']:g} s"
    return line + f"; seed {cfg['sim'].get('seed', 0)}"


def describe(path: str | Path) -> dict[str, Any]:
    """The report of ``sbip info`` as data (RecordingError if not a recording)."""
    status = check_recording(path)
    channels = scan(path)
    meta = read_metadata(path)
    cfg = json.loads(meta["config"]["json"]) if "config" in meta else None
    robot = [c for c in channels.values() if c.robot_time and c.count]
    start = min((c.first_ns for c in robot), default=None)
    end = max((c.last_ns for c in robot), default=None)
    return {
        "file": str(path),
        "size_bytes": Path(path).stat().st_size,
        "closed": status.closed,
        "end_s": None if end is None else end / 1e9,
        "start_s": None if start is None else start / 1e9,
        "duration_s": None if start is None else (end - start) / 1e9,
        "messages": sum(c.count for c in channels.values()),
        "scenario": scenario(cfg),
        "recording": meta.get("recording"),
        "segment": meta.get("segment", {}).get("index"),
        "channels": [
            {**asdict(c), "rate_hz": c.rate_hz, "robot_time": c.robot_time}
            for c in channels.values()
        ],
    }


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return f"{n} B"


def format_info(r: dict[str, Any]) -> str:
    """The human-readable report."""
    if r["closed"]:
        state = "closed (footer, summary and indexes written)"
    else:
        end = f"ends at {r['end_s']:.2f} s" if r["end_s"] is not None else "holds no message"
        state = f"truncated: {end} (no footer; 'sbip recover IN OUT' makes it whole)"
    span = (
        f"{r['duration_s']:.3f} s (robot time {r['start_s']:.3f} .. {r['end_s']:.3f} s)"
        if r["duration_s"] is not None
        else "-"
    )
    lines = [
        f"File:       {r['file']}",
        f"Size:       {_size(r['size_bytes'])}",
        f"State:      {state}",
        f"Duration:   {span}",
        f"Messages:   {r['messages']}",
        f"Scenario:   {r['scenario']}",
    ]
    rec = r["recording"]
    if rec:
        lines.append(
            f"Recorder:   segment {r['segment'] or 0}; rejected {rec.get('rejected', '?')}, "
            f"oversize {rec.get('oversize', '?')}, dropped {rec.get('dropped_queue_full', '?')}, "
            f"missed (recorded vs publishers' counts) {rec.get('gaps', '?')}"
        )
    lines.append("Channels:")
    width = max([len(c["topic"]) for c in r["channels"]] + [5])
    lines.append(
        f"  {'topic':<{width}}  {'type':<16} {'count':>7} {'rate [Hz]':>14}  "
        f"{'encoding':<8}  schema"
    )
    for c in r["channels"]:
        rate = "-" if c["rate_hz"] is None else f"{c['rate_hz']:.1f}"
        rate += "" if c["robot_time"] else " wall"
        version = f" v{c['schema_version']}" if c["schema_version"] is not None else ""
        lines.append(
            f"  {c['topic']:<{width}}  {c['type']:<16} {c['count']:>7} {rate:>14}  "
            f"{c['encoding']:<8}  {c['schema']}{version}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``sbip info FILE [--json] [--allow-truncated]``."""
    p = argparse.ArgumentParser(
        prog="sbip info",
        description="What a recording holds: duration (robot time), channels with type, "
        "count, rate, encoding and schema, closed or truncated, the scenario.",
        epilog="example: sbip info tests/golden/anymal_soft.mcap",
    )
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--json", action="store_true", help="print JSON")
    add_allow_truncated(p)
    args = p.parse_args(argv)
    try:
        report = describe(args.file)
    except RecordingError as exc:
        return recording_exit("sbip info", exc)
    print(json.dumps(report, sort_keys=True) if args.json else format_info(report))
    if not report["closed"] and not args.allow_truncated:
        exc = TruncatedRecordingError(Path(args.file), report["end_s"])
        print(f"sbip info: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0
