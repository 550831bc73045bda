"""Offscreen rendering writes an animated GIF of the run."""

from __future__ import annotations

import pytest
from sbip_sim.emulator import Emulator

from sbip.config.layers import resolve

PIL = pytest.importorskip("PIL.Image")


def test_render_gif(tmp_path):
    from sbip_sim.render import Recorder

    emulator = Emulator(resolve("solo12", "soft_solo"))
    path = tmp_path / "run.gif"
    try:
        recorder = Recorder(path, emulator, fps=20.0, width=160, height=120)
    except Exception as exc:  # no OpenGL (EGL) on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    hold = emulator.hold_command()
    for _ in range(40):  # 0.2 s at 200 Hz: frames at 0, 50, ..., 150 ms
        recorder.capture(emulator)
        emulator.step_control(hold)
    recorder.close()
    image = PIL.open(path)
    assert image.n_frames == 4
    assert image.size == (160, 120)
    # Not a blank frame: the scene has the floor and the robot.
    colours = image.convert("RGB").getcolors(maxcolors=100000)
    assert colours is not None and len(colours) > 10
    with pytest.raises(ValueError, match="gif"):
        Recorder(tmp_path / "run.avi", emulator)


def test_render_draws_surface_sinks_forces_and_footholds(tmp_path):
    """The frame's scene holds what the emulator computes: the floor semi-transparent,
    one arrow per loaded foot of the force's length, one red segment per sinking foot as
    long as its penetration, and a disc per planned foothold."""
    import mujoco
    import numpy as np
    from sbip_sim.render import Recorder

    cfg = resolve("solo12", "soft_solo")
    emulator = Emulator(cfg)
    try:
        recorder = Recorder(tmp_path / "run.gif", emulator, fps=20.0, width=160, height=120)
    except Exception as exc:  # no OpenGL (EGL) on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    hold = emulator.hold_command()
    for _ in range(60):  # 0.3 s standing on soft ground: every foot loaded and sunk
        emulator.step_control(hold)
    footholds = np.array(
        [[0.2, 0.15, 0.0], [0.2, -0.15, 0.0], [-0.2, 0.15, 0.0], [-0.2, -0.15, 0.0]]
    )
    recorder.on_plan({"footholds": footholds})
    recorder.capture(emulator)
    scene = recorder.renderer.scene
    # Copies (type, objtype, objid, size, pos, alpha): the scene's geoms are views.
    geoms = [
        (
            int(g.type),
            int(g.objtype),
            int(g.objid),
            np.array(g.size),
            np.array(g.pos),
            float(g.rgba[3]),
        )
        for g in (scene.geoms[i] for i in range(scene.ngeom))
    ]
    truth = emulator.truth()
    floor = [
        g for g in geoms if g[1] == int(mujoco.mjtObj.mjOBJ_GEOM) and g[2] == recorder.floor_geom
    ]
    assert floor and floor[0][5] == pytest.approx(cfg["view"]["surface_alpha"])
    user = [g for g in geoms if g[1] == int(mujoco.mjtObj.mjOBJ_UNKNOWN)]
    arrows = [g for g in user if g[0] == int(mujoco.mjtGeom.mjGEOM_ARROW)]
    sinks = [g for g in user if g[0] == int(mujoco.mjtGeom.mjGEOM_CAPSULE)]
    discs = [g for g in user if g[0] == int(mujoco.mjtGeom.mjGEOM_CYLINDER)]
    forces = np.linalg.norm(truth["contact_forces"], axis=1)
    assert len(arrows) == int((forces > 1e-6).sum()) == 4, [g[:3] for g in user]
    # mjv_connector: an arrow's size[2] is its length, a capsule's its half length.
    np.testing.assert_allclose(
        sorted(g[3][2] for g in arrows), sorted(forces * cfg["view"]["force_scale"]), rtol=1e-5
    )
    depth = truth["penetration"]
    assert len(sinks) == int((depth > 0).sum()) == 4 and depth.min() > 0.005  # 400 N/m
    np.testing.assert_allclose(sorted(2 * g[3][2] for g in sinks), sorted(depth), rtol=1e-4)
    np.testing.assert_allclose(sorted(g[4][0] for g in discs), sorted(footholds[:, 0]), atol=1e-6)
    assert all(g[3][2] < 0.01 < g[3][0] for g in discs)  # flat discs: half height 2 mm
    recorder.close()
