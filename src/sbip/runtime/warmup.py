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


def warm_all(
    targets: tuple[str, ...] | list[str] = WARM_UPS,
) -> list[tuple[str, float | Exception]]:
    """Warm the kernels of ``targets`` (every installed service's): (target, seconds or
    the error) each, in order; a service that is not installed is left out."""
    done: list[tuple[str, float | Exception]] = []
    for target in targets:
        module, _, func = target.partition(":")
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue  # that service is not installed here
        try:
            getattr(mod, func)()
        except Exception as exc:  # every kernel that does not build is reported
            done.append((target, exc))
            continue
        done.append((target, time.perf_counter() - t0))
    return done


def main(argv: list[str] | None = None) -> int:
    """Warm every installed service's kernels; exit 1 if one fails."""
    failed = 0
    for target, result in warm_all():
        if isinstance(result, Exception):
            print(f"sbip warmup: {target} failed: {result}", file=sys.stderr)
            failed += 1
        else:
            print(f"sbip warmup: {target.partition(':')[0]} ready in {result:.1f} s")
    return 1 if failed else 0
