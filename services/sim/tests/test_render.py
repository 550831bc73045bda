"""Offscreen rendering writes an animated GIF of the run."""

from __future__ import annotations

import pytest
from sbip_sim.emulator import Emulator

from sbip.config import resolve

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
