"""Compiled plan interpolation (numba): :class:`sbip_wbc.reference.PlanCursor`'s per-tick
work in one call.

The bracket of ``t`` in the plan's times, the linear interpolation of the packed fields,
the quaternion (one hemisphere), the slope of the angular velocity, the step phase and the
planned contact flags at ``t``; and the early-touchdown flags (:func:`early_contact`).
Each value is computed with the same operations as
:func:`sbip_wbc.reference.reference_at` and its helpers (``(1 - a) v_i + a v_{i+1}``), so
they are equal bit for bit. The quaternion is left unnormalised: its norm is numpy's
(BLAS ``ddot``, whose summation order a loop would not reproduce), see ``PlanCursor``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _search_right(ts: np.ndarray, t: float) -> int:
    """``np.searchsorted(ts, t, side="right")``: the number of ts <= t (ts ascending)."""
    lo, hi = 0, ts.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if ts[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def plan_sample(
    ts: np.ndarray,
    packed: np.ndarray,
    quats: np.ndarray,
    w: np.ndarray,
    phase: np.ndarray,
    contact: np.ndarray,
    t: float,
    row: np.ndarray,
    quat: np.ndarray,
    w_dot: np.ndarray,
    flags: np.ndarray,
) -> float:
    """Write the plan at ``t`` into ``row`` [48] (the packed linear fields), ``quat`` [4]
    (interpolated, not normalised), ``w_dot`` [3] and ``flags`` [4] (the stance flags of the sample at or before
    ``t + 1e-9``); return the phase."""
    k = ts.shape[0]
    if k == 1:
        i, a = 0, 0.0
    else:
        i = min(max(_search_right(ts, t) - 1, 0), k - 2)
        span = ts[i + 1] - ts[i]
        a = min(max((t - ts[i]) / span, 0.0), 1.0) if span > 0 else 0.0
    if k == 1:
        for c in range(row.shape[0]):
            row[c] = packed[0, c]
        for c in range(4):
            quat[c] = quats[0, c]
        ph = phase[0]
    else:
        b = 1.0 - a
        for c in range(row.shape[0]):
            row[c] = b * packed[i, c] + a * packed[i + 1, c]
        dot = 0.0
        for c in range(4):
            dot += quats[i, c] * quats[i + 1, c]
        if dot < 0.0:  # the other hemisphere: -q is the same rotation
            for c in range(4):
                quat[c] = b * quats[i, c] - a * quats[i + 1, c]
        else:
            for c in range(4):
                quat[c] = b * quats[i, c] + a * quats[i + 1, c]
        ph = b * phase[i] + a * phase[i + 1]
    if k > 1 and ts[i + 1] > ts[i]:
        dt = ts[i + 1] - ts[i]
        for c in range(3):
            w_dot[c] = (w[i + 1, c] - w[i, c]) / dt
    else:
        for c in range(3):
            w_dot[c] = 0.0
    j = min(max(_search_right(ts, t + 1e-9) - 1, 0), k - 1)
    for c in range(4):
        flags[c] = contact[j, c]
    return ph


def warm_up() -> None:
    """Compile (or load) the kernel with the types of a decoded plan."""
    k = 3
    ts = np.array([0.0, 0.01, 0.02])
    row, quat, w_dot, flags = np.empty(48), np.empty(4), np.empty(3), np.empty(4, np.bool_)
    quats = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (k, 1))
    plan_sample(
        ts, np.zeros((k, 48)), quats, np.zeros((k, 3)), np.zeros(k), np.ones((k, 4), np.bool_),
        0.005, row, quat, w_dot, flags,
    )  # fmt: skip
    early_contact(
        flags, 0.6, np.zeros(3), np.zeros((4, 3)), 0.02, np.zeros(4, np.bool_), 0.5, 0.001,
        np.empty(4, np.bool_),
    )  # fmt: skip


@njit(cache=True)
def early_contact(
    planned: np.ndarray,
    phase: float,
    ground: np.ndarray,
    feet: np.ndarray,
    radius: float,
    latched: np.ndarray,
    phase_min: float,
    depth_min: float,
    out: np.ndarray,
) -> None:
    """:func:`sbip_wbc.reference.with_early_touchdowns` with the depth of
    :func:`sbip.plane.sphere_depth` (the feet [4, 3] below the plane ``ground``), in one
    call: ``latched`` is updated in place, the stance flags are written to ``out``."""
    a, b, c = ground[0], ground[1], ground[2]
    norm = math.sqrt(1.0 + a * a + b * b)
    for f in range(4):
        if planned[f]:
            latched[f] = False  # a planned touchdown ends the early one
        elif phase >= phase_min:
            depth = radius - (feet[f, 2] - a * feet[f, 0] - b * feet[f, 1] - c) / norm
            if depth > depth_min:
                latched[f] = True
        out[f] = planned[f] or latched[f]
