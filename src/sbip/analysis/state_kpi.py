"""Scores of a state estimate against the emulator's ground truth, from an MCAP alone.

Each ``state/estimate`` is matched to the ``sim/truth`` of the robot state it answers
(``header.input_stamp`` = the truth's stamp). Scores:

- ``velocity_rmse``: RMSE of the base velocity error norm [m/s] (world), over the run;
- ``height_error``: |z_est - z_true| [m] at the last matched tick;
- ``yaw_drift_deg``: |yaw_est - yaw_true| [deg] at the last matched tick;
- ``nees_mean``: mean normalised estimation error squared of the velocity (3 dof) with
  the published covariance, and ``nees_in_bounds``: the fraction of windows whose mean
  NEES lies in the two-sided 95 % chi-square interval of its window (``window`` ticks).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sbip.recording.mcap_io import read_messages


def _yaw(q_xyzw: np.ndarray) -> float:
    x, y, z, w = q_xyzw
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def matched_pairs(path: str | Path) -> list[tuple[dict, dict]]:
    """(estimate, truth) of every estimate whose truth is recorded, in stamp order."""
    truth: dict[int, dict] = {}
    estimates: list[dict] = []
    for rec in read_messages(path, {"state/estimate", "sim/truth"}):
        msg = rec.decode()
        if rec.key == "sim/truth":
            truth[msg["header"]["stamp"]] = msg
        else:
            estimates.append(msg)
    estimates.sort(key=lambda m: m["header"]["input_stamp"])
    return [
        (e, truth[e["header"]["input_stamp"]])
        for e in estimates
        if e["header"]["input_stamp"] in truth
    ]


def chi2_mean_bounds(dof: int, samples: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the mean of ``samples`` chi-square(dof) draws (the sum is
    chi-square(dof x samples)), by the Wilson-Hilferty approximation."""
    from statistics import NormalDist

    k = dof * samples
    z = NormalDist().inv_cdf(0.5 + level / 2)

    def quantile(zz: float) -> float:
        return k * (1 - 2 / (9 * k) + zz * np.sqrt(2 / (9 * k))) ** 3

    return quantile(-z) / samples, quantile(z) / samples


def score_state(path: str | Path, skip_s: float = 0.0, window: int = 20) -> dict[str, Any]:
    """The scores above for one recording; ``skip_s`` [s] of start left out of the RMSE
    and NEES (the filter's initial transient)."""
    pairs = matched_pairs(path)
    if not pairs:
        raise ValueError(
            f"{path}: no state/estimate matched to sim/truth (was the state service running?)"
        )
    t = np.array([e["header"]["input_stamp"] for e, _ in pairs]) / 1e9
    ev = np.array([e["base_velocity"] - tr["base_velocity"] for e, tr in pairs])
    keep = t >= skip_s
    rmse = float(np.sqrt(np.mean(np.sum(ev[keep] ** 2, axis=1))))
    nees = np.array(
        [
            float(d @ np.linalg.solve(e["covariance"][6:9, 6:9], d))
            for (e, _), d in zip(pairs, ev, strict=True)
        ]
    )[keep]
    n_win = len(nees) // window
    lo, hi = chi2_mean_bounds(3, window)
    means = nees[: n_win * window].reshape(n_win, window).mean(axis=1) if n_win else np.array([])
    last_e, last_t = pairs[-1]
    yaw_err = _yaw(last_e["base_quaternion"]) - _yaw(last_t["base_quaternion"])
    yaw_err = (yaw_err + np.pi) % (2 * np.pi) - np.pi
    return {
        "ticks": len(pairs),
        "duration": float(t[-1]),
        "velocity_rmse": rmse,
        "velocity_rmse_xyz": np.sqrt(np.mean(ev[keep] ** 2, axis=0)).tolist(),
        "height_error": float(abs(last_e["base_position"][2] - last_t["base_position"][2])),
        "yaw_drift_deg": float(abs(np.degrees(yaw_err))),
        "nees_mean": float(nees.mean()),
        "nees_window_bounds": [lo, hi],
        "nees_in_bounds": float(np.mean((means >= lo) & (means <= hi))) if n_win else float("nan"),
        "fell": bool(any(tr["base_contact"] for _, tr in pairs)),
    }
