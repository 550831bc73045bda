"""Tick-time and latency statistics of a service over a sliding window: what a node's
``<service>/status`` reports (``sbip.runtime.node``)."""

from __future__ import annotations

import collections

import numpy as np


class TickStats:
    """Tick-time and latency statistics over a sliding window."""

    def __init__(self, window: int = 4000) -> None:
        self.ticks = 0
        self.deadline_misses = 0
        self._tick_us: collections.deque = collections.deque(maxlen=window)
        self._lat_us: collections.deque = collections.deque(maxlen=window)

    def add(
        self,
        tick_s: float,
        period_s: float,
        latency_s: float | None = None,
        count_overrun: bool = True,
    ) -> None:
        """Add one tick of ``tick_s`` [s]; a tick longer than ``period_s`` is a deadline miss
        unless ``count_overrun`` is False (the caller counts missed periods itself)."""
        self.ticks += 1
        self._tick_us.append(tick_s * 1e6)
        if latency_s is not None:
            self._lat_us.append(latency_s * 1e6)
        if count_overrun and tick_s > period_s:
            self.deadline_misses += 1

    @staticmethod
    def _pct(values: collections.deque, q: float) -> float:
        return float(np.percentile(np.fromiter(values, float), q)) if values else 0.0

    def summary(self) -> dict[str, float]:
        return {
            "tick_p50_us": self._pct(self._tick_us, 50),
            "tick_p99_us": self._pct(self._tick_us, 99),
            "tick_max_us": max(self._tick_us, default=0.0),
            "latency_p50_us": self._pct(self._lat_us, 50),
            "latency_p99_us": self._pct(self._lat_us, 99),
            "latency_max_us": max(self._lat_us, default=0.0),
        }
