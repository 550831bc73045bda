"""``sbip warmup``: compile (or load) every installed service's numba kernels once.

numba caches compiled kernels on disk next to their sources (``cache=True``); the first
compile of a fresh install takes tens of seconds, which must not land in a service's
start-up (or a test's time-out). ``scripts/setup.sh`` and the container images run this
once after installing; later starts load the cache in about a second.
"""

from __future__ import annotations

import importlib
import sys
import time

# Each service's warm-up entry: ``module:function`` (a service that is not installed is
# skipped, so a container with one service warms only its own).
WARM_UPS = (
    "sbip_sim.kernels:warm_up",
    "sbip_planner.kernels:warm_up",
    "sbip_wbc.node:warm_up",
    "sbip_state.kernels:warm_up",
)


def main(argv: list[str] | None = None) -> int:
    """Warm every installed service's kernels; exit 1 if one fails."""
    failed = 0
    for target in WARM_UPS:
        module, _, func = target.partition(":")
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue  # that service is not installed here
        try:
            getattr(mod, func)()
        except Exception as exc:  # report every kernel that does not build, then fail
            print(f"sbip warmup: {target} failed: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"sbip warmup: {module} ready in {time.perf_counter() - t0:.1f} s")
    return 1 if failed else 0
