"""``sbip export --foxglove IN.mcap OUT.mcap``: a recording Foxglove opens as it is.

The output holds the scene of ``sbip.foxglove.scene`` (robot links on ``/tf`` from
Pinocchio forward kinematics, meshes, terrain surface, contact forces and sinks, plan,
estimated plane) in Foxglove's well-known schemas (protobuf, foxglove-sdk's), and every
recorded message as JSON with a JSON schema (``/<key>``). Log time is robot time (the
header stamp; a status message, stamped in wall time, sits at the robot time it was
recorded at, as in ``sbip replay``), so the first message is at about 0 s.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError

from sbip.recording.mcap_io import (
    RecordingError,
    add_allow_truncated,
    open_recording,
    read_messages,
    recorded_config,
    recording_exit,
)


def export_config(recorded: dict[str, Any] | None, robot: str | None) -> dict[str, Any]:
    """The run's configuration, with today's defaults for what it does not hold (e.g. an
    older recording without ``[view]``)."""
    from sbip.config.layers import ConfigError, deep_merge, resolve

    if recorded is None:
        if robot is None:
            raise ConfigError("the recording holds no config metadata: pass --robot NAME")
        return resolve(robot)
    name = robot or recorded.get("robot", {}).get("name", "anymal_c")
    return deep_merge(resolve(name), recorded)


def export(src: str | Path, dst: str | Path, robot: str | None = None) -> dict[str, int]:
    """Write the Foxglove file ``dst`` from the recording ``src``; per-topic counts.

    Raises ValueError (nothing written) if ``src`` holds no robot state.
    """
    import foxglove

    from sbip.foxglove.io import FoxgloveChannels, load_link_visuals
    from sbip.foxglove.scene import SceneBuilder
    from sbip.model.robot_model import build_robot_model
    from sbip.recording.replay import select
    from sbip.runtime.messages import MessageError

    try:
        messages = select(list(read_messages(src)), None, None, 0.0, None)
    except (McapError, struct.error, EOFError, ValueError) as exc:
        raise ValueError(f"{src}: not a readable MCAP recording ({exc})") from None
    if not any(m.key == "robot/state" for m in messages):
        raise ValueError(f"{src}: no robot/state messages: not a stack recording (or empty)")
    cfg = export_config(recorded_config(src), robot)
    robot_model = build_robot_model(cfg["robot"])
    builder = SceneBuilder(cfg, robot_model.model, load_link_visuals(robot_model))
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".partial")
    context = foxglove.Context()
    writer = foxglove.open_mcap(str(tmp), allow_overwrite=True, context=context)
    channels = FoxgloveChannels(context)
    rejected = 0
    try:
        for m in messages:
            try:
                msg = m.decode()
            except MessageError:
                rejected += 1
                continue
            for out in builder.on_message(m.key, msg, m.stamp):
                channels.log(out)
    finally:
        writer.close()
    os.replace(tmp, dst)
    return {**channels.counts, "rejected": rejected}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="sbip export",
        description="Convert a recording for another tool. --foxglove: Foxglove's well-known "
        "schemas (3D scene: robot, terrain, contact forces, plan) and every message as JSON, "
        "log time on robot time.",
        epilog="example: sbip export --foxglove run.mcap run.foxglove.mcap  (then open it in "
        "Foxglove with docs/foxglove-layout.json)",
    )
    p.add_argument("--foxglove", action="store_true", required=True, help="export for Foxglove")
    p.add_argument("input", help="a recording (sbip up --record)")
    p.add_argument("output", help="the Foxglove MCAP file to write")
    p.add_argument("--robot", default=None, help="robot config, if the recording holds none")
    add_allow_truncated(p)
    args = p.parse_args(argv)
    src, dst = Path(args.input), Path(args.output)
    try:
        open_recording(src, args.allow_truncated, prog="sbip export")
    except RecordingError as exc:
        return recording_exit("sbip export", exc)
    if src.resolve() == dst.resolve():
        print("sbip export: the output must be another file than the input", file=sys.stderr)
        return 2
    try:
        counts = export(src, dst, args.robot)
    except ValueError as exc:  # also ConfigError
        print(f"sbip export: {exc}", file=sys.stderr)
        return 2
    total = sum(v for k, v in counts.items() if k != "rejected")
    print(
        f"sbip export: {dst}: {total} messages on {len(counts) - 1} topics"
        + (
            f" ({counts['rejected']} invalid recorded messages left out)"
            if counts["rejected"]
            else ""
        ),
        flush=True,
    )
    return 0
