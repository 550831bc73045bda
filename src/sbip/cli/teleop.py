"""``sbip teleop``: drive the robot from the keyboard (raw terminal, no curses).

The core is :func:`apply_key`, keys in and a velocity command out, without a terminal;
:func:`run` reads the keys of a raw tty, publishes the command as the ``operator``
identity at ``--rate`` and a zero command on exit.

Keys: ``w``/``s`` or up/down: heading velocity; ``a``/``d`` or left/right: lateral
velocity; ``q``/``e``: yaw rate (left/right); space or ``x``: stop; ``Esc``, ``Ctrl-C``
or ``Ctrl-D``: stop and quit.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import termios
import time
import tty
from dataclasses import dataclass, replace

# Escape sequences of the arrow keys, mapped onto the letter keys.
ARROWS = {"\x1b[A": "w", "\x1b[B": "s", "\x1b[D": "a", "\x1b[C": "d"}
QUIT = {"\x1b", "\x03", "\x04"}


@dataclass(frozen=True)
class TeleopLimits:
    """Increments per key press and symmetric limits of the command."""

    step: float = 0.05  # [m/s] per press
    yaw_step: float = 0.1  # [rad/s] per press
    max_vx: float = 0.6  # [m/s]
    max_vy: float = 0.3  # [m/s]
    max_yaw_rate: float = 0.8  # [rad/s]


@dataclass(frozen=True)
class Command:
    """The operator's velocity command in the heading frame."""

    vx: float = 0.0
    vy: float = 0.0
    yaw_rate: float = 0.0


def _clip(value: float, limit: float) -> float:
    # Rounded to the step grid: repeated presses give 0.15, not 0.15000000000000002.
    return round(max(-limit, min(limit, value)), 9)


def apply_key(cmd: Command, key: str, limits: TeleopLimits) -> Command | None:
    """The command after one key (None: quit). Unknown keys change nothing."""
    key = ARROWS.get(key, key)
    if key in QUIT:
        return None
    lim = limits
    if key == "w":
        return replace(cmd, vx=_clip(cmd.vx + lim.step, lim.max_vx))
    if key == "s":
        return replace(cmd, vx=_clip(cmd.vx - lim.step, lim.max_vx))
    if key == "a":  # +y is to the robot's left
        return replace(cmd, vy=_clip(cmd.vy + lim.step, lim.max_vy))
    if key == "d":
        return replace(cmd, vy=_clip(cmd.vy - lim.step, lim.max_vy))
    if key == "q":  # counter-clockwise, about +z
        return replace(cmd, yaw_rate=_clip(cmd.yaw_rate + lim.yaw_step, lim.max_yaw_rate))
    if key == "e":
        return replace(cmd, yaw_rate=_clip(cmd.yaw_rate - lim.yaw_step, lim.max_yaw_rate))
    if key in (" ", "x"):
        return Command()
    return cmd


def split_keys(data: str) -> list[str]:
    """Keys in a chunk read from the terminal (arrow escape sequences kept whole)."""
    keys, i = [], 0
    while i < len(data):
        seq = data[i : i + 3]
        if seq in ARROWS:
            keys.append(seq)
            i += 3
        else:
            keys.append(data[i])
            i += 1
    return keys


def _status(cmd: Command) -> str:
    return (
        f"\rvx {cmd.vx:+.2f} m/s  vy {cmd.vy:+.2f} m/s  yaw rate {cmd.yaw_rate:+.2f} rad/s  "
        "(w/s a/d q/e, space stop, Esc quit) "
    )


def run(argv: list[str]) -> int:
    """``sbip teleop``: exit 0 on quit, 1 if the planner is not up, 2 without a terminal."""
    from sbip.cli.bus_tools import add_operator_flags, operator_session

    d = TeleopLimits()
    p = argparse.ArgumentParser(
        prog="sbip teleop",
        description="Drive the robot from the keyboard: " + __doc__.split("Keys: ")[1].strip(),
    )
    p.add_argument("--rate", type=float, default=10.0, help="[Hz] command publication rate")
    p.add_argument("--step", type=float, default=d.step, help="[m/s] per key press")
    p.add_argument("--yaw-step", type=float, default=d.yaw_step, help="[rad/s] per key press")
    p.add_argument("--max-vx", type=float, default=d.max_vx, help="[m/s]")
    p.add_argument("--max-vy", type=float, default=d.max_vy, help="[m/s]")
    p.add_argument("--max-yaw-rate", type=float, default=d.max_yaw_rate, help="[rad/s]")
    add_operator_flags(p)
    args = p.parse_args(argv)
    if not os.isatty(sys.stdin.fileno()):
        print("sbip teleop: needs a terminal (use 'sbip pub' from scripts)", file=sys.stderr)
        return 2
    limits = TeleopLimits(args.step, args.yaw_step, args.max_vx, args.max_vy, args.max_yaw_rate)
    session = operator_session(args, "sbip teleop")
    if session is None:
        return 1
    bus, pub = session
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    cmd: Command | None = Command()
    period = 1.0 / args.rate
    try:
        tty.setcbreak(fd)  # keys arrive one by one, unechoed; output keeps its newlines
        next_send = time.monotonic()
        sys.stdout.write(_status(cmd))
        sys.stdout.flush()
        while cmd is not None:
            ready, _, _ = select.select([fd], [], [], max(0.0, next_send - time.monotonic()))
            if ready:
                data = os.read(fd, 64).decode(errors="ignore")
                for key in split_keys(data) if data else ["\x04"]:
                    cmd = apply_key(cmd, key, limits)
                    if cmd is None:
                        break
                if cmd is not None:
                    sys.stdout.write(_status(cmd))
                    sys.stdout.flush()
            if cmd is not None and time.monotonic() >= next_send:
                pub.send(cmd.vx, cmd.vy, cmd.yaw_rate)
                next_send += period
    except KeyboardInterrupt:
        pass
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        pub.send(0.0, 0.0, 0.0)  # leave the robot standing
        time.sleep(0.2)
        bus.close()
        print("\nsbip teleop: stopped (zero command sent)")
    return 0
