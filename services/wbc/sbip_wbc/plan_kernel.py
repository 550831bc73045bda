"""Compiled plan interpolation (numba): :class:`sbip_wbc.reference.PlanCursor`'s per-tick
work in one call.

The bracket of ``t`` in the plan's times, the linear interpolation of the plan's fields (read where they are: no copies),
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
def _lerp_into(row: np.ndarray, r0: int, values: np.ndarray, i: int, a: float, b: float) -> None:
    """``row[r0:r0 + size] = b values[i] + a values[i + 1]`` (row-major over the sample)."""
    flat = values.reshape(values.shape[0], -1)
    for c in range(flat.shape[1]):
        row[r0 + c] = b * flat[i, c] + a * flat[i + 1, c]


@njit(cache=True)
def _copy_into(row: np.ndarray, r0: int, values: np.ndarray) -> None:
    flat = values.reshape(values.shape[0], -1)
    for c in range(flat.shape[1]):
        row[r0 + c] = flat[0, c]


@njit(cache=True)
def plan_sample(
    ts: np.ndarray,
    base_position: np.ndarray,
    base_velocity: np.ndarray,
    base_acceleration: np.ndarray,
    base_orientation: np.ndarray,
    base_angular_velocity: np.ndarray,
    foot_positions: np.ndarray,
    foot_velocities: np.ndarray,
    foot_accelerations: np.ndarray,
    phase: np.ndarray,
    contact: np.ndarray,
    t: float,
    row: np.ndarray,
    quat: np.ndarray,
    w_dot: np.ndarray,
    flags: np.ndarray,
) -> float:
    """Write the plan at ``t`` into ``row`` [48] (base position, velocity, acceleration,
    angular velocity [3] each, then foot positions, velocities, accelerations [4, 3] each,
    row-major), ``quat`` [4] (interpolated, not normalised), ``w_dot`` [3] and ``flags``
    [4] (the stance flags of the sample at or before ``t + 1e-9``); return the phase. The
    plan's fields as decoded (C-ordered; read-only or not)."""
    k = ts.shape[0]
    quats, w = base_orientation, base_angular_velocity
    i = 0
    if k == 1:
        _copy_into(row, 0, base_position)
        _copy_into(row, 3, base_velocity)
        _copy_into(row, 6, base_acceleration)
        _copy_into(row, 9, w)
        _copy_into(row, 12, foot_positions)
        _copy_into(row, 24, foot_velocities)
        _copy_into(row, 36, foot_accelerations)
        for c in range(4):
            quat[c] = quats[0, c]
        ph = phase[0]
    else:
        i = min(max(_search_right(ts, t) - 1, 0), k - 2)
        span = ts[i + 1] - ts[i]
        a = min(max((t - ts[i]) / span, 0.0), 1.0) if span > 0 else 0.0
        b = 1.0 - a
        _lerp_into(row, 0, base_position, i, a, b)
        _lerp_into(row, 3, base_velocity, i, a, b)
        _lerp_into(row, 6, base_acceleration, i, a, b)
        _lerp_into(row, 9, w, i, a, b)
        _lerp_into(row, 12, foot_positions, i, a, b)
        _lerp_into(row, 24, foot_velocities, i, a, b)
        _lerp_into(row, 36, foot_accelerations, i, a, b)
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


@njit(cache=True)
def all_stance(contact: np.ndarray) -> bool:
    """Every foot in stance in every sample (a standing plan: no force fade)."""
    for x in contact.flat:
        if not x:
            return False
    return True


def warm_up() -> None:
    """Compile (or load) the kernels with the types of a decoded plan (read-only arrays)
    and of a plan built in process (writable ones)."""
    k = 3
    fields = [
        np.array([0.0, 0.01, 0.02]),
        *(np.zeros((k, 3)) for _ in range(3)),
        np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (k, 1)),
        np.zeros((k, 3)),
        *(np.zeros((k, 4, 3)) for _ in range(3)),
        np.zeros(k),
        np.ones((k, 4), np.bool_),
    ]
    row, quat, w_dot, flags = np.empty(48), np.empty(4), np.empty(3), np.empty(4, np.bool_)
    for writable in (True, False):
        for f in fields:
            f.flags.writeable = writable
        plan_sample(*fields, 0.005, row, quat, w_dot, flags)
        all_stance(fields[-1])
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
    :func:`sbip.model.plane.sphere_depth` (the feet [4, 3] below the plane ``ground``), in one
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
