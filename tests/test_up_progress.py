"""sbip up on a terminal: the progress bar (robot time, real-time factor, distance, a fall)
and --render passed through to the sim. The bar's numbers are checked on a golden
recording's sim/truth, the terminal behaviour on a real 1 s stack in a pseudo-terminal."""

import fcntl
import os
import pty
import re
import select
import struct
import subprocess
import termios
from pathlib import Path

import numpy as np
import pytest

from sbip.recording.mcap_io import read_messages
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.progress import RunProgress, open_progress
from sbip.testing import sbip_cmd

GOLDEN = Path(__file__).parent / "golden" / "anymal_soft.mcap"


def test_bar_shows_robot_time_distance_and_no_fall_of_a_golden_run(capsys):
    truths = [m for m in read_messages(GOLDEN, {"sim/truth"})]
    decoded = [m.decode() for m in (truths[0], truths[-1])]
    walked = float(
        np.linalg.norm(decoded[1]["base_position"][:2] - decoded[0]["base_position"][:2])
    )
    bus = Bus(BusSettings("progress-test", (), ()), "observer")
    bar = RunProgress(2.0, bus, enabled=True)
    bar._on_truth("sim/truth", truths[0].payload, 0)
    bar.update()
    for m in truths[1:]:
        bar._on_truth("sim/truth", m.payload, 0)
    bar.update()
    assert bar.bar.n == pytest.approx(truths[-1].stamp / 1e9)
    assert bar.fall_s is None
    assert f"{walked:.2f} m" in bar.bar.postfix and "real time" in bar.bar.postfix
    bar.close()


def test_no_bar_without_a_terminal():
    # Under pytest stderr is captured, as in CI or a pipe: the bar stays off.
    assert open_progress({"bus": {}, "duration": 1.0}, os.environ) is None
    assert open_progress({"bus": {}, "duration": 1.0}, os.environ, enabled=False) is None


def test_up_draws_the_bar_on_a_terminal_and_renders_the_video(tmp_path, base_port):
    """A real 1 s lockstep stack on a pseudo-terminal (its cost: one short stack run)."""
    video = tmp_path / "run.gif"
    fd, child_tty = pty.openpty()
    # A terminal of 120 columns (a fresh pty reports 0, and tqdm then draws nothing).
    fcntl.ioctl(child_tty, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
    proc = subprocess.Popen(
        sbip_cmd(
            "up", "--duration", "1", "--base-port", str(base_port), "--namespace",
            f"progress{base_port}", "--record", str(tmp_path / "run.mcap"), "--render",
            str(video), "--no-kpi",
        ),
        stdin=child_tty, stdout=child_tty, stderr=child_tty,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    os.close(child_tty)
    out = b""
    try:
        while True:
            if select.select([fd], [], [], 1.0)[0]:
                try:
                    chunk = os.read(fd, 4096)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(fd)
    text = out.decode(errors="replace")
    assert code == 0, text[-3000:]
    assert re.search(r"robot time 1\.00/1\.00 s \|.*\|, x\d+\.\d\d real time, \d\.\d\d m", text), (
        text
    )
    from PIL import Image

    with Image.open(video) as gif:  # 25 frames per robot second (config sim.render_fps)
        assert gif.n_frames >= 20
