"""Offscreen rendering of a run to an animated GIF (Pillow) or MP4 (ffmpeg on PATH).

Headless: MuJoCo renders through EGL (``MUJOCO_GL=egl``, set by ``sbip_sim`` unless the
environment chooses another backend). A camera tracks the base.

What the emulator computes but MuJoCo does not draw is added to each frame as user geoms
in the ``mjvScene`` (config ``[view]``, the same values as the Foxglove scene): the
undeformed terrain surface drawn semi-transparent (``surface_alpha``) so that a foot
sinking below it stays visible, a red segment from the surface down to each sinking
foot, the terrain force on each foot as an arrow (``force_scale`` m/N) and the planned
footholds (the latest ``planner/plan`` the sim heard, when it renders) as discs.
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
        view = emulator.cfg["view"]
        self.force_scale = float(view["force_scale"])
        self.surface_alpha = float(view["surface_alpha"])
        self.foot_radius = float(emulator.cfg["robot"]["foot_radius"])
        self.floor_geom = emulator.sim_model.floor_geom
        # A mirror under a see-through floor doubles every foot: no reflection (materials
        # are drawn only, the physics never reads them).
        material = int(model.geom_matid[self.floor_geom])
        if material >= 0:
            model.mat_reflectance[material] = 0.0
        self.footholds: np.ndarray | None = None  # [nf, 3] of the latest plan, if any

    def on_plan(self, plan: dict[str, Any]) -> None:
        """Keep the footholds of a decoded ``planner/plan`` for the next frames."""
        self.footholds = np.array(plan["footholds"], dtype=float)

    def _add_geom(
        self, scene: Any, kind: int, rgba: tuple, size=(0, 0, 0), pos=(0, 0, 0), mat=None
    ):
        if scene.ngeom >= scene.maxgeom:
            return None
        geom = scene.geoms[scene.ngeom]
        mat = np.eye(3) if mat is None else mat
        mujoco.mjv_initGeom(
            geom,
            kind,
            np.asarray(size, float),
            np.asarray(pos, float),
            np.asarray(mat, float).ravel(),
            np.asarray(rgba, np.float32),
        )
        # Not a model geom: the slot may hold a stale one's identity from an earlier frame.
        geom.objtype = mujoco.mjtObj.mjOBJ_UNKNOWN
        geom.objid = -1
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        scene.ngeom += 1
        return geom

    def decorate(self, scene: Any, emulator: Any) -> None:
        """Add the surface, sinks, forces and footholds to a frame's scene (see above)."""
        from sbip.foxglove.scene import FOOT_COLOURS

        for i in range(scene.ngeom):
            g = scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid == self.floor_geom:
                g.rgba[3] = self.surface_alpha
        truth = emulator.truth()
        n = emulator.normal
        for f, (centre, force, depth) in enumerate(
            zip(truth["foot_positions"], truth["contact_forces"], truth["penetration"], strict=True)
        ):
            lowest = centre - self.foot_radius * n
            colour = (*FOOT_COLOURS[f % len(FOOT_COLOURS)], 1.0)
            if depth > 0.0:
                g = self._add_geom(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, (0.9, 0.1, 0.1, 1.0))
                if g is not None:
                    mujoco.mjv_connector(
                        g, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.004, lowest + depth * n, lowest
                    )
            if np.linalg.norm(force) > 1e-6:
                g = self._add_geom(scene, mujoco.mjtGeom.mjGEOM_ARROW, colour)
                if g is not None:
                    mujoco.mjv_connector(
                        g,
                        mujoco.mjtGeom.mjGEOM_ARROW,
                        0.01,
                        lowest,
                        lowest + self.force_scale * force,
                    )
        if self.footholds is not None:
            z_to_n = np.zeros(9)
            quat = np.zeros(4)
            mujoco.mju_quatZ2Vec(quat, n)
            mujoco.mju_quat2Mat(z_to_n, quat)
            r = self.foot_radius
            for f, hold in enumerate(self.footholds):
                colour = (*FOOT_COLOURS[f % len(FOOT_COLOURS)], 0.9)
                self._add_geom(
                    scene,
                    mujoco.mjtGeom.mjGEOM_CYLINDER,
                    colour,
                    (r, 0.002, 0.0),  # mjv_initGeom takes model sizes: radius, half height
                    hold,
                    z_to_n.reshape(3, 3),
                )

    def capture(self, emulator: Any) -> None:
        """Render a frame if one is due at the emulator's time."""
        if emulator.time_ns < self.next_ns:
            return
        self.next_ns += self.period_ns
        self.renderer.update_scene(emulator.data, self.camera)
        self.decorate(self.renderer.scene, emulator)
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
