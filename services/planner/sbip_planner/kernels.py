"""Compiled kernels of the plan sampling (numba, cached on disk).

Only element-wise float arithmetic in the same order as the Python reference
(:func:`sbip_planner.trajectory.evaluate_swing`); numba compiles without fast-math, so
LLVM neither fuses multiply-adds nor reorders, and the values are bit-identical (tested).
Matrix products stay in numpy, whose BLAS kernels round differently from plain loops.

:func:`warm_up` compiles or loads the kernels; the planner calls it at construction so
that the first control tick does not pay it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sbip_planner.trajectory import (
    SWING_FX,
    SWING_FY,
    SWING_HX,
    SWING_HY,
    SWING_SIZE,
    SWING_T_END,
    SWING_T_H_END,
    SWING_T_NOW,
    SWING_T_V1,
    SWING_V0,
    SWING_V1,
)


@njit(cache=True)
def _evaluate(r, t, pos, vel, acc):  # pragma: no cover - compiled
    t_now = r[SWING_T_NOW]
    t = min(max(t, t_now), r[SWING_T_END])
    if t >= r[SWING_T_H_END]:
        pos[0] = r[SWING_FX]
        pos[1] = r[SWING_FY]
        vel[0] = 0.0
        vel[1] = 0.0
        acc[0] = 0.0
        acc[1] = 0.0
    else:
        s = t - t_now
        for i in range(2):
            o = SWING_HX if i == 0 else SWING_HY
            c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
            pos[i] = c0 + s * (c1 + s * (c2 + s * c3))
            vel[i] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
            acc[i] = 2.0 * c2 + 6.0 * s * c3
    if t >= r[SWING_T_V1]:
        o = SWING_V1
        s = t - r[SWING_T_V1]
    else:
        o = SWING_V0
        s = t - t_now
    c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
    pos[2] = c0 + s * (c1 + s * (c2 + s * c3))
    vel[2] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
    acc[2] = 2.0 * c2 + 6.0 * s * c3


@njit(cache=True)
def sample_feet(
    ts, later, contact, stance_now, stance_later, swing_now, swing_later, fp, fv, fa
):  # pragma: no cover - compiled
    """Feet of every plan sample.

    Sample ``k`` lies in the current footstep (``later[k]`` false) or a later one. A foot
    in contact stands on ``stance_now[f]`` / ``stance_later[f]`` at rest; a swinging foot
    follows the packed swing ``swing_now[f]`` / ``swing_later[f]`` (``SWING_*`` layout).
    """
    n, nf = contact.shape
    for k in range(n):
        for f in range(nf):
            if contact[k, f]:
                src = stance_later if later[k] else stance_now
                for i in range(3):
                    fp[k, f, i] = src[f, i]
                    fv[k, f, i] = 0.0
                    fa[k, f, i] = 0.0
            else:
                r = swing_later[f] if later[k] else swing_now[f]
                _evaluate(r, ts[k], fp[k, f], fv[k, f], fa[k, f])


@njit(cache=True)
def schedule(
    ts,
    swing_duration,
    eps,
    has_start,
    start,
    has_stop,
    stop,
    contact_rows,
    k,
    stepping,
    contact,
    phase,
):  # pragma: no cover - compiled
    """:meth:`sbip_planner.gait.TrotGait.schedule` compiled (the same float operations).

    ``has_start`` / ``has_stop``: the gait's start / stop index is set (``start``,
    ``stop``); ``contact_rows[i]``: the contact flags while ``pairs[i]`` swings.
    """
    n, nf = contact.shape
    for i in range(n):
        x = ts[i] / swing_duration
        fl = math.floor(x + eps)
        k[i] = fl
        phase[i] = min(max(x - fl, 0.0), 1.0 - 1e-12)
        on = has_start and fl >= start and (not has_stop or fl < stop)
        stepping[i] = on
        row = (fl - start) % 2 if on else 0
        for f in range(nf):
            contact[i, f] = contact_rows[row, f] if on else True


@njit(cache=True)
def pendulum_flows(taus, w, duration, flows, b):  # pragma: no cover - compiled
    """Constant-omega flows ``A(tau)`` (m, 2, 2) and ``B(tau)`` (m, 2) of each ``tau``: the
    arithmetic of ``lip._pendulum_flow`` and ``StepModel.matrices`` (libm cosh, sinh)."""
    for i in range(taus.shape[0]):
        tau = min(max(taus[i], 0.0), duration)
        ch = math.cosh(w * tau)
        sh = math.sinh(w * tau)
        flows[i, 0, 0] = ch
        flows[i, 0, 1] = sh / w if w > 1e-12 else tau
        flows[i, 1, 0] = w * sh
        flows[i, 1, 1] = ch
        b[i, 0] = 1.0 - ch
        b[i, 1] = -(w * sh)


@njit(cache=True)
def fill_base(
    ts,
    stepping,
    s,
    u,
    w2,
    fp,
    t,
    t_end,
    yaw_cmd,
    yaw_rate,
    ground,
    h_com,
    z_axis,
    level,
    bp,
    bv,
    ba,
    quat,
    omega,
    yaw,
):  # pragma: no cover - compiled
    """Base samples from the pendulum states ``s`` (m, 2, 2) of the stepping samples.

    Stepping sample ``i`` (in order): position and velocity from ``s[i]``, acceleration
    ``omega^2 (x - u)``, yaw turning at ``yaw_rate``. Standing samples: over the mean of the
    feet, at rest, yaw held after ``t_end``. Heights follow the plane ``ground``; with
    ``level`` the orientation is the yaw about world z (else left to the caller).
    """
    n, nf = fp.shape[0], fp.shape[1]
    i = 0
    for k in range(n):
        if stepping[k]:
            for a in range(2):
                bp[k, a] = s[i, a, 0]
                bv[k, a] = s[i, a, 1]
                ba[k, a] = w2[i] * (s[i, a, 0] - u[i, a])
            yaw[k] = yaw_cmd + yaw_rate * (ts[k] - t)
            for a in range(3):
                omega[k, a] = yaw_rate * z_axis[a]
            i += 1
        else:
            for a in range(2):
                acc = fp[k, 0, a]
                for f in range(1, nf):
                    acc += fp[k, f, a]
                bp[k, a] = acc / nf
                bv[k, a] = 0.0
                ba[k, a] = 0.0
            yaw[k] = yaw_cmd + yaw_rate * max(min(ts[k], t_end) - t, 0.0)
            for a in range(3):
                omega[k, a] = 0.0
        bp[k, 2] = ground[0] * bp[k, 0] + ground[1] * bp[k, 1] + ground[2] + h_com
        bv[k, 2] = ground[0] * bv[k, 0] + ground[1] * bv[k, 1]
        ba[k, 2] = ground[0] * ba[k, 0] + ground[1] * ba[k, 1]
        if level:
            quat[k, 0] = 0.0
            quat[k, 1] = 0.0
            quat[k, 2] = math.sin(0.5 * yaw[k])
            quat[k, 3] = math.cos(0.5 * yaw[k])


@njit(cache=True)
def evaluate_swing_compiled(r, t, pos, vel, acc):  # pragma: no cover - compiled
    """:func:`sbip_planner.trajectory.evaluate_swing`, compiled."""
    _evaluate(r, t, pos, vel, acc)


def warm_up(n_samples: int = 2, n_feet: int = 4) -> None:
    """Compile (first run) or load (cached) the kernels with the planner's argument types."""
    ts = np.zeros(n_samples)
    later = np.zeros(n_samples, dtype=np.bool_)
    contact = np.zeros((n_samples, n_feet), dtype=np.bool_)
    stance = np.zeros((n_feet, 3))
    swing = np.zeros((n_feet, SWING_SIZE))
    swing[:, SWING_T_V1] = np.inf
    out = np.zeros((n_samples, n_feet, 3))
    sample_feet(ts, later, contact, stance, stance, swing, swing, out, out.copy(), out.copy())
    v = np.zeros(3)
    evaluate_swing_compiled(swing[0], 0.0, v, v.copy(), v.copy())
    schedule(
        ts, 0.2, 1e-9, True, 0, False, 0, np.ones((2, n_feet), dtype=np.bool_),
        np.empty(n_samples, dtype=np.int64), later.copy(), contact.copy(), ts.copy(),
    )  # fmt: skip
    pendulum_flows(ts, 1.0, 1.0, np.empty((n_samples, 2, 2)), np.empty((n_samples, 2)))
    m = n_samples
    fill_base(
        ts, later, np.zeros((m, 2, 2)), np.zeros((m, 2)), np.zeros(m), out,
        0.0, 0.0, 0.0, 0.0, np.zeros(3), 0.0, np.zeros(3), True,
        np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 4)),
        np.zeros((m, 3)), np.zeros(m),
    )  # fmt: skip
