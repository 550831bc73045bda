"""MuJoCo hardware emulator service."""

import os

# Offscreen rendering (``--render``) is headless: EGL unless the user chose a backend.
# MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
