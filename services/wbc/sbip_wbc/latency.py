"""The realtime WBC's estimate of its state-to-actuation delay, the horizon of its state
prediction (``wbc.latency_*`` in config/stack.toml)."""

from __future__ import annotations

import math
from typing import Any


class LatencyEstimator:
    """State-to-actuation delay for the realtime state prediction.

    Filtered (exponentially, weight ``weight`` per sample, the first sample taken as is)
    and clamped to [0, ``max_s``]; ``fallback`` until a sample arrives. Samples are the
    emulator's measured state->command latency (``sim/status`` latency_p50_us, which
    includes both transports) or, for ``source="own"``, the WBC's own state-receive to
    command-publish time plus ``transport`` [s]. Non-positive and non-finite samples are
    ignored (an emulator that does not measure reports 0).
    """

    def __init__(
        self,
        fallback: float,
        max_s: float,
        weight: float,
        source: str,
        transport: float = 0.0,
    ) -> None:
        if source not in ("emulator", "own", "fixed"):
            raise ValueError(f"wbc.latency_source must be emulator, own or fixed, got {source!r}")
        if not (max_s >= 0.0 and 0.0 < weight <= 1.0 and transport >= 0.0):
            raise ValueError("need wbc.latency_max >= 0, 0 < latency_filter <= 1, transport >= 0")
        self.fallback = min(max(float(fallback), 0.0), max_s)
        self.max_s = float(max_s)
        self.weight = float(weight)
        self.source = source
        self.transport = float(transport)
        self.filtered: float | None = None
        self.samples = 0

    @classmethod
    def from_config(cls, wcfg: dict[str, Any]) -> LatencyEstimator:
        """The estimator of the ``wbc`` config section (realtime; the defaults are in
        config/stack.toml)."""
        return cls(
            float(wcfg["state_prediction_realtime"]),
            float(wcfg["latency_max"]),
            float(wcfg["latency_filter"]),
            str(wcfg["latency_source"]),
            float(wcfg["latency_transport"]),
        )

    def _add(self, sample: float) -> None:
        if not (math.isfinite(sample) and sample > 0.0):
            return
        self.samples += 1
        f = self.filtered
        self.filtered = sample if f is None else f + self.weight * (sample - f)

    def add_emulator(self, latency_s: float) -> None:
        """A measured state->command latency of the emulator [s]."""
        if self.source == "emulator":
            self._add(latency_s)

    def add_own(self, receive_to_publish_s: float) -> None:
        """The WBC's own time from state receive to command publish [s]."""
        if self.source == "own":
            self._add(receive_to_publish_s + self.transport)

    @property
    def value(self) -> float:
        """The prediction horizon [s]."""
        if self.filtered is None:
            return self.fallback
        return min(max(self.filtered, 0.0), self.max_s)
