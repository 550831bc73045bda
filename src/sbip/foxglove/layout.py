"""The Foxglove layout shipped as ``docs/foxglove-layout.json`` (built with foxglove-sdk's
``foxglove.layouts``): the 3D scene following the base, and plots of heading and lateral
velocity against the command, the feet's normal contact forces and the WBC's tick time.

``python -m sbip.foxglove.layout docs/foxglove-layout.json`` rewrites the file; a test
checks that the file is what this module builds and that every topic it names is one the
scene publishes.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from sbip.foxglove.scene import VELOCITY_TOPIC
from sbip.foxglove.scene_values import FOOT_COLOURS, FRAME_BASE

SCENE_TOPICS = (
    "/scene/robot",
    "/scene/terrain",
    "/scene/contacts",
    "/scene/plan",
    "/scene/terrain_estimate",
)


def _hex(rgb: tuple[float, ...]) -> str:
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb[:3])


def build_layout(feet: list[str]) -> Any:
    """The layout for a robot with ``feet`` (config order)."""
    import foxglove.layouts as fl

    def series(value: str, label: str, color: str | None = None) -> Any:
        return fl.PlotSeries(value=value, label=label, color=color, timestamp_method="receiveTime")

    def plot(title: str, paths: list, y_label: str) -> Any:
        return fl.PlotPanel(
            title=title, config=fl.PlotConfig(paths=paths, y_axis_label=y_label, show_legend=True)
        )

    scene = fl.ThreeDeePanel(
        title="robot, terrain, contact forces, plan",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME_BASE,
            topics={t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in SCENE_TOPICS},
        ),
    )
    velocity = plot(
        "heading / lateral velocity vs command",
        [
            series(f"{VELOCITY_TOPIC}.heading", "heading v", "#4e98e2"),
            series(f"{VELOCITY_TOPIC}.cmd_vx", "command vx", "#a0c8f0"),
            series(f"{VELOCITY_TOPIC}.lateral", "lateral v", "#e2794e"),
            series(f"{VELOCITY_TOPIC}.cmd_vy", "command vy", "#f0bca0"),
        ],
        "m/s",
    )
    forces = plot(
        "normal contact force per foot (sim/truth)",
        [
            series(f"/sim/truth.contact_forces[{f}][2]", name, _hex(FOOT_COLOURS[f % 4]))
            for f, name in enumerate(feet)
        ],
        "N",
    )
    tick = plot(
        "WBC tick time",
        [
            series("/wbc/status.tick_p50_us", "p50"),
            series("/wbc/status.tick_p99_us", "p99"),
            series("/wbc/status.tick_max_us", "max"),
        ],
        "us",
    )
    plots = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=p) for p in (velocity, forces, tick)],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=scene),
                fl.SplitItem(proportion=2, content=plots),
            ],
        )
    )


def layout_json(robot: str = "anymal_c") -> str:
    """The shipped layout as text (ANYmal C's foot names in the legend; the plots index
    feet by position, so the layout serves SOLO12 as well)."""
    import json

    from sbip.config.layers import resolve

    cfg = resolve(robot)
    layout = build_layout(list(cfg["robot"]["feet"]))
    return json.dumps(json.loads(layout.to_json()), indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m sbip.foxglove.layout OUT.json", file=sys.stderr)
        return 2
    Path(argv[0]).write_text(layout_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
