"""The lockstep due-input rule, in one place.

A consumer ticking at robot time ``t`` uses the output of a producer with period ``P``
and configured latency ``L`` that is stamped ``floor((t - L) / P) * P``: the latest output
at least ``L`` old. Waiting for exactly that stamp makes a run independent of machine
speed. If the producer skipped that stamp (a newer one exists), the newest older one is
used; before ``t >= L`` there is none.

Used by the service node (``ServiceNode.input_at``), the emulator's command wait (the
command answering the state it published: period = the control period, latency 0) and
regress (``regress._Stream.due``), so that a replay picks what the live service picked.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

NS_PER_S = 1_000_000_000


def seconds_to_ns(seconds: float) -> int:
    """Exact integer nanoseconds of a period or latency given in seconds."""
    return int(round(seconds * NS_PER_S))


class Due(Enum):
    """What the rule says about the messages at hand."""

    NONE = "none"  # nothing is due yet (t < L): the consumer runs without the input
    EXACT = "exact"  # the due stamp is here
    OLDER = "older"  # its producer skipped the due stamp: the newest older one (or none)
    WAIT = "wait"  # nothing at or after the due stamp yet: wait for it
    BEHIND = "behind"  # newer stamps only, the due one is older than all kept ones


@dataclass(frozen=True)
class Choice:
    stamp: int | None
    due: Due


@dataclass(frozen=True)
class DueInput:
    """The rule for one input: its producer's period and the consumer's latency [ns]."""

    period_ns: int
    latency_ns: int

    @classmethod
    def from_seconds(cls, period: float, latency: float) -> DueInput:
        return cls(seconds_to_ns(period), seconds_to_ns(latency))

    def stamp(self, t_ns: int) -> int | None:
        """The stamp due at ``t_ns`` (None before the first)."""
        ready = t_ns - self.latency_ns
        if ready < 0:
            return None
        return (ready // self.period_ns) * self.period_ns

    def choose(self, t_ns: int, stamps: Sequence[int]) -> Choice:
        """What to use at ``t_ns`` among the sorted ``stamps`` received so far."""
        stamp = self.stamp(t_ns)
        if stamp is None:
            return Choice(None, Due.NONE)
        i = bisect.bisect_left(stamps, stamp)
        if i < len(stamps) and stamps[i] == stamp:
            return Choice(stamp, Due.EXACT)
        if i == len(stamps):
            return Choice(stamp, Due.WAIT)
        if i == 0:
            return Choice(stamp, Due.BEHIND)
        return Choice(stamps[i - 1], Due.OLDER)


def due_stamp(t_ns: int, period_ns: int, latency_ns: int) -> int | None:
    """Stamp of the producer output a consumer uses at ``t_ns`` (None before the first)."""
    return DueInput(period_ns, latency_ns).stamp(t_ns)
