"""Offscreen rendering of a run to an animated GIF (Pillow) or MP4 (ffmpeg on PATH).

Headless: MuJoCo renders through EGL (``MUJOCO_GL=egl``, set by ``sbip_sim`` unless the
environment chooses another backend). A camera tracks the base.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import mujoco
import numpy as np


class Recorder:
    """Collects frames of an emulator run and writes them on ``close()``.

    Args:
        path: output file, ``.gif`` or ``.mp4``.
        emulator: the emulator whose model is drawn.
        fps: frames per second of sim time.
        width, height: frame size [px].
    """

    def __init__(
        self,
        path: str | Path,
        emulator: Any,
        fps: float = 25.0,
        width: int = 480,
        height: int = 360,
    ) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".gif", ".mp4"):
            raise ValueError(f"--render: use a .gif or .mp4 file name, got {self.path.name!r}")
        if suffix == ".mp4" and shutil.which("ffmpeg") is None:
            raise ValueError("--render to .mp4 needs ffmpeg on PATH; use a .gif file instead")
        self.fps = float(fps)
        self.period_ns = round(1e9 / self.fps)
        self.next_ns = 0
        model = emulator.model
        width = min(width, model.vis.global_.offwidth)
        height = min(height, model.vis.global_.offheight)
        self.renderer = mujoco.Renderer(model, height, width)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = emulator.sim_model.base_body
        length = float(emulator.cfg["robot"]["base_box"][0])
        self.camera.distance = 3.0 * length
        self.camera.elevation = -20.0
        self.camera.azimuth = 120.0
        self.frames: list[Any] = []

    def capture(self, emulator: Any) -> None:
        """Render a frame if one is due at the emulator's time."""
        if emulator.time_ns < self.next_ns:
            return
        self.next_ns += self.period_ns
        self.renderer.update_scene(emulator.data, self.camera)
        pixels = self.renderer.render()
        if self.path.suffix.lower() == ".gif":
            from PIL import Image

            self.frames.append(Image.fromarray(pixels).quantize(colors=128))
        else:
            self.frames.append(np.array(pixels))

    def close(self) -> None:
        """Write the file (nothing if no frame was captured)."""
        self.renderer.close()
        if not self.frames:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix.lower() == ".gif":
            first, *rest = self.frames
            first.save(
                self.path,
                save_all=True,
                append_images=rest,
                duration=round(1000 / self.fps),
                loop=0,
            )
        else:
            height, width, _ = self.frames[0].shape
            cmd = [
                "ffmpeg",
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-s",
                f"{width}x{height}",
                "-r",
                f"{self.fps}",
                "-i",
                "-",
                "-pix_fmt",
                "yuv420p",
                str(self.path),
            ]
            subprocess.run(cmd, input=b"".join(f.tobytes() for f in self.frames), check=True)
        self.frames.clear()
