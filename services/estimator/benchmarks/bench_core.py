"""Print the cost of one estimator step.

Run: .venv/bin/python services/estimator/benchmarks/bench_core.py
"""

from __future__ import annotations

import time

import numpy as np
from sbip_estimator.core import GRAVITY, EstimatorParams, TerrainEstimator

from sbip.config import resolve
from sbip.robot_model import build_robot_model


def main() -> None:
    for robot in ("anymal_c", "solo12"):
        cfg = resolve(robot)
        rm = build_robot_model(cfg["robot"])
        est = TerrainEstimator(EstimatorParams.from_config(cfg, rm.mass), rm)
        q, v = rm.q_standing.copy(), np.zeros(rm.model.nv)
        imu = np.array([0.0, 0.0, GRAVITY])
        pairs = [np.array([True, False, False, True]), np.array([False, True, True, False])]
        n = 4000
        times = np.empty(n)
        for k in range(n):
            q[2] = rm.q_standing[2] - 1e-5 * k
            t0 = time.perf_counter()
            est.step(q, v, imu, pairs[(k // 40) % 2])
            times[k] = time.perf_counter() - t0
        us = times[100:] * 1e6
        print(f"{robot}: step p50 {np.median(us):.0f} us, p99 {np.percentile(us, 99):.0f} us")


if __name__ == "__main__":
    main()
