"""Print the cost of one estimator tick (p50, p99, max); the same as
``sbip bench estimator`` (see :mod:`sbip_estimator.bench`).

Run: .venv/bin/python services/estimator/benchmarks/bench_core.py [--compare] [--json]
"""

from __future__ import annotations

from sbip_estimator.bench import main

if __name__ == "__main__":
    raise SystemExit(main())
