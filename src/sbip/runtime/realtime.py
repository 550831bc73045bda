"""Real-time discipline of a service process: garbage collection, CPU affinity, priority.

- Garbage collection never runs inside a tick: after start-up every object alive is
  frozen out of the collector (``gc.freeze``) and automatic collection is disabled; the
  node collects the youngest generation only when a tick leaves idle time
  (``GcScheduler.idle``). Reference counting still frees almost everything at once; the
  idle collections catch the rare cycles.
- ``--rt`` asks the kernel for the service's CPU set and a SCHED_FIFO priority (config
  ``[realtime]``). Where the OS refuses (no privilege, no such CPU), the service runs on as
  before and says why in its status note.
"""

from __future__ import annotations

import gc
import os
from typing import Any


class GcScheduler:
    """Collects the youngest generation when idle, at most every ``every`` ticks.

    Args:
        every: ticks between idle collections (0: never collect; the collector is still
            disabled and frozen).
        budget_s: least idle time [s] before the next deadline that a collection may use.
    """

    def __init__(self, every: int, budget_s: float) -> None:
        self.every = int(every)
        self.budget_s = float(budget_s)
        self.collections = 0
        self._ticks = 0

    def start(self) -> None:
        """After start-up: collect once, freeze the survivors, stop automatic collection."""
        gc.collect()
        gc.freeze()
        gc.disable()

    def idle(self, time_left_s: float) -> None:
        """Call after a tick with the time left before the next deadline [s]."""
        self._ticks += 1
        if self.every <= 0 or self._ticks < self.every or time_left_s < self.budget_s:
            return
        self._ticks = 0
        gc.collect(0)
        self.collections += 1


def apply_rt(service: str, rt_cfg: dict[str, Any]) -> str:
    """Pin ``service`` to its CPUs and raise it to SCHED_FIFO as ``rt_cfg`` says.

    Returns a one-line note of what was applied or refused (for the status note).
    """
    notes = []
    cpus = rt_cfg["cpus"].get(service)
    if cpus is not None:
        wanted = {int(c) for c in cpus}
        try:
            os.sched_setaffinity(0, wanted)
            notes.append(f"cpus {sorted(wanted)}")
        except (OSError, ValueError) as exc:
            notes.append(f"cpus {sorted(wanted)} refused ({exc.__class__.__name__}: {exc})")
    priority = rt_cfg["priority"].get(service)
    if priority is not None and int(priority) > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            notes.append(f"SCHED_FIFO {int(priority)}")
        except (OSError, AttributeError) as exc:
            notes.append(
                f"SCHED_FIFO {int(priority)} refused ({exc.__class__.__name__}); SCHED_OTHER"
            )
    return "rt: " + (", ".join(notes) if notes else "nothing configured")
