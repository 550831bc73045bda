"""What ``sbip up``'s fork server loads once (:mod:`sbip.runtime.forkserver`), imported
after the run's service modules: the ``sbip`` command, numba's registries and the numba
kernels of every service package already imported (``sbip warmup``'s list), so each
service forked from the server starts with them in memory.

Nothing here may open a session, a file it keeps or a thread: a fork copies memory only.
A kernel that fails to load is left to its service, which then loads it as a spawned
service would and reports what fails.
"""

from __future__ import annotations

import gc
import os
import sys

import setproctitle

import sbip.cli.main  # noqa: F401  (every forked service runs through it)
from sbip.runtime.warmup import WARM_UPS, warm_all


def preload() -> None:
    """Name the server (ps); warm the imported service packages' kernels; freeze them."""
    setproctitle.setproctitle(f"sbip fork server of sbip up {os.getppid()}")
    imported = [t for t in WARM_UPS if t.partition(".")[0] in sys.modules]
    warm_all(imported)
    # What is loaded now stays: out of the collector for good, so a forked service's
    # start-up collection (sbip.runtime.realtime) scans only what the service made itself.
    gc.collect()
    gc.freeze()


preload()
