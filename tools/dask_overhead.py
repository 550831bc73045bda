"""Task overhead of a local Dask cluster (2 worker processes): the figures in
docs/decisions.md (issue 17). Run: python tools/dask_overhead.py"""

import logging
import time


def f(x):
    return x


def g():
    return b"x" * 5_000_000


if __name__ == "__main__":
    t0 = time.monotonic()
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    c = Client(cluster)
    print(f"import + start 2 workers {time.monotonic() - t0:.1f} s")
    c.submit(f, 0, pure=False).result()
    ts = []
    for i in range(100):
        a = time.perf_counter()
        c.submit(f, i, pure=False).result()
        ts.append(time.perf_counter() - a)
    ts.sort()
    print(f"one task round trip p50 {ts[50] * 1e3:.1f} ms p99 {ts[98] * 1e3:.1f} ms")
    a = time.perf_counter()
    c.gather([c.submit(f, i, pure=False) for i in range(1000)])
    print(f"1000 tasks: {(time.perf_counter() - a):.2f} ms/task")
    a = time.perf_counter()
    c.submit(g, pure=False).result()
    print(f"5 MB result {1e3 * (time.perf_counter() - a):.0f} ms")
    c.close()
    cluster.close()
