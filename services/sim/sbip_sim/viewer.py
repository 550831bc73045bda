"""``--viewer``: MuJoCo's interactive viewer on the emulator's own model and data.

The passive viewer (``mujoco.viewer.launch_passive``) runs its window in a thread of its
own; each published tick syncs it, so it shows exactly what the controllers are sent.
It needs a display (X11 or Wayland); offscreen video is ``--render FILE``.
"""

from __future__ import annotations

import os
from typing import Any


def viewer_problem() -> str | None:
    """Why the viewer cannot open here (None if it can try)."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset); use --render FILE.gif"
    return None


class Viewer:
    """The passive viewer, with the renderer protocol of ``SimNode`` (capture, close)."""

    def __init__(self, emulator: Any) -> None:
        problem = viewer_problem()
        if problem:
            raise ValueError(f"--viewer: {problem}")
        import mujoco.viewer

        self.handle = mujoco.viewer.launch_passive(emulator.model, emulator.data)

    def capture(self, emulator: Any) -> None:
        if self.handle.is_running():
            self.handle.sync()

    def close(self) -> None:
        self.handle.close()


class Outputs:
    """Several renderers (a video and the viewer) behind the one ``SimNode`` slot."""

    def __init__(self, *sinks: Any) -> None:
        self.sinks = [s for s in sinks if s is not None]

    def capture(self, emulator: Any) -> None:
        for sink in self.sinks:
            sink.capture(emulator)

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()
