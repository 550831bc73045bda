"""Progress of ``sbip up`` on a terminal: robot time, real-time factor, distance, a fall.

A read-only session (the ``observer`` identity of a secured stack) listens to
``sim/truth``; its callback only peeks at the stamp and the fall flags (compiled msgpack
skipping, no arrays built), and the bar decodes the latest message a few times a second.
The bar is tqdm's, on stderr, and off when stderr is not a terminal.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping
from typing import Any

import msgspec
from tqdm import tqdm


class _Header(msgspec.Struct):
    stamp: int


class _Fall(msgspec.Struct):
    header: _Header
    base_contact: bool
    leg_contact: bool


_PEEK = msgspec.msgpack.Decoder(_Fall)


class RunProgress:
    """A tqdm bar over the run's robot time, fed by ``sim/truth``.

    Args:
        duration: the run's length [s robot time] (the bar's total).
        bus: a session of the stack to subscribe with (closed by :meth:`close`).
        enabled: None: only on a terminal (tqdm's rule); False: off.
    """

    def __init__(self, duration: float, bus: Any, enabled: bool | None = None) -> None:
        self.bus = bus
        self.bar = tqdm(
            total=round(float(duration), 3),
            unit="s",
            desc="robot time",
            file=sys.stderr,
            disable=None if enabled is None else not enabled,
            bar_format="{desc} {n:.2f}/{total:.2f} s |{bar}|{postfix}",  # postfix: ", x0.9 real time, ..."
            mininterval=0.25,
        )
        self.latest: bytes | None = None
        self.fall_s: float | None = None
        self._start: tuple[float, float] | None = None  # (robot s, wall s) of the first
        self._origin = None  # base xy at the first message decoded
        bus.subscribe("sim/truth", self._on_truth)

    def _on_truth(self, key: str, payload: bytes, t_recv: int) -> None:
        self.latest = payload
        if self.fall_s is None:
            try:
                msg = _PEEK.decode(payload)
            except (msgspec.DecodeError, msgspec.ValidationError):
                return
            if msg.base_contact or msg.leg_contact:
                self.fall_s = msg.header.stamp / 1e9

    def update(self) -> None:
        """Redraw from the latest message (call it often: tqdm limits the redraw rate)."""
        from sbip.runtime.messages import MessageError, decode

        payload = self.latest
        if payload is None or self.bar.disable:
            return
        try:
            msg = decode("sim_truth", payload)
        except MessageError:
            return
        t = msg["header"]["stamp"] / 1e9
        now = time.monotonic()
        xy = msg["base_position"][:2]
        if self._start is None:
            self._start, self._origin = (t, now), xy.copy()
        wall = now - self._start[1]
        rtf = (t - self._start[0]) / wall if wall > 0 else math.nan
        distance = float(((xy - self._origin) ** 2).sum() ** 0.5)
        fell = f", FELL at {self.fall_s:.2f} s" if self.fall_s is not None else ""
        self.bar.set_postfix_str(f"x{rtf:.2f} real time, {distance:.2f} m{fell}", refresh=False)
        self.bar.update(round(t - self.bar.n, 3))

    def close(self) -> None:
        self.update()
        self.bar.close()
        self.bus.close()


def open_progress(
    cfg: dict[str, Any], environ: Mapping[str, str], enabled: bool | None = None
) -> RunProgress | None:
    """The progress bar of a stack started with ``cfg`` and processes' ``environ`` (its
    credentials), or None when it would not show (not a terminal, or ``enabled`` False)."""
    if enabled is False or (enabled is None and not sys.stderr.isatty()):
        return None
    from sbip.runtime.bus import Bus, BusError, bus_settings

    try:
        settings = bus_settings(cfg["bus"], None, environ.get("SBIP_NAMESPACE"), [])
        bus = Bus(settings, "observer", environ)
    except (BusError, ValueError) as exc:
        print(f"sbip up: no progress bar ({exc})", file=sys.stderr)
        return None
    return RunProgress(float(cfg["duration"]), bus, enabled)
