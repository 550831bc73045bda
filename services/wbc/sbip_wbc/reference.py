"""The WBC's reference at its own tick time, interpolated from the planner's sampled plan.

Pure: plan fields (arrays) and a time in, a ``Reference``, the stance flags and the
force-modulation scale out. Positions, velocities and accelerations are interpolated
linearly between samples; the quaternion is interpolated and renormalised (samples are
one control period apart, so the chord error is negligible); the angular acceleration is
the slope of the sampled angular velocity. Contact flags are those of
the sample at or before ``t`` (contact switches are instantaneous in the gait).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sbip_wbc.controller_types import Reference
from sbip_wbc.plan_kernel import all_stance, plan_sample


def _bracket(ts: np.ndarray, t: float) -> tuple[int, float]:
    # Scalar min/max: np.clip on scalars costs microseconds per call.
    if len(ts) == 1:
        return 0, 0.0
    i = min(max(int(np.searchsorted(ts, t, side="right")) - 1, 0), len(ts) - 2)
    span = float(ts[i + 1] - ts[i])
    a = min(max((t - float(ts[i])) / span, 0.0), 1.0) if span > 0 else 0.0
    return i, a


def _lerp(values: np.ndarray, i: int, a: float) -> np.ndarray:
    if len(values) == 1:
        return np.array(values[0], dtype=float)
    return (1.0 - a) * values[i] + a * values[i + 1]


def contact_flags_at(plan: dict[str, Any], t: float) -> np.ndarray:
    """Planned stance flags at ``t`` (sample at or before t; the first before the plan)."""
    ts = plan["t"]
    i = min(max(int(np.searchsorted(ts, t + 1e-9, side="right")) - 1, 0), len(ts) - 1)
    return np.asarray(plan["contact"][i], dtype=bool)


def phase_at(plan: dict[str, Any], t: float) -> float:
    """The plan's step phase at ``t`` in [0, 1] (interpolated between samples)."""
    i, a = _bracket(plan["t"], t)
    return float(_lerp(plan["phase"], i, a))


def with_early_touchdowns(
    planned: np.ndarray,
    phase: float,
    depth: np.ndarray,
    latched: np.ndarray,
    phase_min: float,
    depth_min: float,
) -> np.ndarray:
    """Stance flags with early touchdowns: planned stance, or a swing foot that has reached
    the ground late in its swing.

    A planned swing foot whose step phase is at least ``phase_min`` and whose depth below
    the undeformed ground exceeds ``depth_min`` [m] is in stance from then until its planned
    touchdown (``latched`` [4] bool keeps that across ticks and is updated in place). Without
    this the swing task keeps driving a landed foot towards its target below the surface,
    and the ground force it meets is in no level of the controller.
    """
    latched &= ~planned  # a planned touchdown ends the early one
    if phase >= phase_min:
        latched |= ~planned & (depth > depth_min)
    return planned | latched


def force_scale(
    plan: dict[str, Any], t: float, contact: np.ndarray, fade_time: float, swing_duration: float
) -> np.ndarray | None:
    """Force-modulation factor (50) in [0, 1] per foot: ramps near touchdown and lift-off.

    In the trot every stance lasts one step of ``swing_duration`` and the plan's ``phase``
    is the step's phase, so the time since touchdown is ``phase * T_s`` and the time to
    lift-off is ``(1 - phase) * T_s``. None when the fade is off.
    """
    if fade_time <= 0.0:
        return None
    phase = phase_at(plan, t)
    since = phase * swing_duration
    until = (1.0 - phase) * swing_duration
    walking = not np.all(plan["contact"])  # standing: no fade
    s = min(since, until) / fade_time if walking else 1.0
    return np.where(contact, np.clip(s, 0.0, 1.0), 0.0)


def reference_at(plan: dict[str, Any], t: float) -> Reference:
    """The base and swing-foot reference of the plan at ``t`` (world frame).

    The base angular acceleration (not a plan field) is the slope of the angular velocity
    between the two samples around ``t``; quaternions are taken on one hemisphere.
    """
    i, a = _bracket(plan["t"], t)
    quats = plan["base_orientation"]
    if len(quats) > 1 and quats[i] @ quats[i + 1] < 0.0:
        quat = (1.0 - a) * quats[i] - a * quats[i + 1]
    else:
        quat = _lerp(quats, i, a)
    w = plan["base_angular_velocity"]
    ts = plan["t"]
    if len(ts) > 1 and ts[i + 1] > ts[i]:
        w_dot = (w[i + 1] - w[i]) / (ts[i + 1] - ts[i])
    else:
        w_dot = np.zeros(3)
    return Reference(
        base_position=_lerp(plan["base_position"], i, a),
        base_velocity=_lerp(plan["base_velocity"], i, a),
        base_acceleration=_lerp(plan["base_acceleration"], i, a),
        base_orientation=quat / np.linalg.norm(quat),
        base_angular_velocity=_lerp(w, i, a),
        base_angular_acceleration=np.asarray(w_dot, dtype=float),
        foot_positions=_lerp(plan["foot_positions"], i, a),
        foot_velocities=_lerp(plan["foot_velocities"], i, a),
        foot_accelerations=_lerp(plan["foot_accelerations"], i, a),
    )


# The plan fields of plan_kernel.plan_sample, in its argument order.
_FIELDS = (
    "t",
    "base_position",
    "base_velocity",
    "base_acceleration",
    "base_orientation",
    "base_angular_velocity",
    "foot_positions",
    "foot_velocities",
    "foot_accelerations",
    "phase",
    "contact",
)


def _c_array(a: Any, dtype: type) -> np.ndarray:
    """``a`` if it is a C-ordered array of ``dtype`` (read-only or not), else a copy."""
    if type(a) is np.ndarray and a.dtype == dtype and a.flags.c_contiguous:
        return a
    return np.array(a, dtype=dtype, order="C")


class PlanCursor:
    """:func:`reference_at`, :func:`phase_at`, :func:`contact_flags_at` and
    :func:`force_scale` of one plan at one time, with the per-plan work done once per plan
    (the WBC ticks a plan several times: whether it walks) and the per-tick work in one
    compiled call (:func:`sbip_wbc.plan_kernel.plan_sample`: the bracket, the linear
    interpolation of every field computed as in ``_lerp``, the quaternion, the slope of
    the angular velocity, the phase, the contact flags). The same values as the
    functions, bit for bit.
    """

    def __init__(self) -> None:
        self._plan: dict[str, Any] | None = None
        self._walking = False
        self._phase = 0.0
        self._row = np.zeros(48)
        self._quat = np.zeros(4)
        self._w_dot = np.zeros(3)
        self._flags = np.zeros(4, dtype=bool)

    def at(self, plan: dict[str, Any], t: float) -> None:
        """Point the cursor at ``plan`` (its fields checked on its first use) and time
        ``t`` [s]."""
        if plan is not self._plan:
            # The kernel reads the fields where they are (a decoded plan's are C-ordered
            # float64 and bool); any other array is copied once per plan.
            self._arrays = tuple(
                _c_array(plan[f], np.bool_ if f == "contact" else np.float64) for f in _FIELDS
            )
            self._walking = not all_stance(self._arrays[-1])
            self._plan = plan
        # Fresh outputs per tick: a Reference handed out earlier stays valid.
        self._row, self._quat, self._w_dot = np.empty(48), np.empty(4), np.empty(3)
        self._flags = np.empty(4, dtype=np.bool_)
        self._phase = plan_sample(
            *self._arrays, float(t), self._row, self._quat, self._w_dot, self._flags
        )
        # np.linalg.norm of a vector is sqrt(x . x) (BLAS ddot): the same bits, in place.
        self._quat /= np.sqrt(self._quat.dot(self._quat))

    def reference(self) -> Reference:
        """:func:`reference_at` of the plan at the cursor's time."""
        row = self._row
        return Reference(
            base_position=row[0:3],
            base_velocity=row[3:6],
            base_acceleration=row[6:9],
            base_orientation=self._quat,
            base_angular_velocity=row[9:12],
            base_angular_acceleration=self._w_dot,
            foot_positions=row[12:24].reshape(4, 3),
            foot_velocities=row[24:36].reshape(4, 3),
            foot_accelerations=row[36:48].reshape(4, 3),
        )

    def phase(self) -> float:
        """:func:`phase_at` of the plan at the cursor's time."""
        return self._phase

    def contact(self) -> np.ndarray:
        """:func:`contact_flags_at` of the plan at the cursor's time (a fresh array)."""
        return self._flags

    def force_scale(
        self, contact: np.ndarray, fade_time: float, swing_duration: float
    ) -> np.ndarray | None:
        """:func:`force_scale` of the plan at the cursor's time."""
        if fade_time <= 0.0:
            return None
        phase = self._phase
        since = phase * swing_duration
        until = (1.0 - phase) * swing_duration
        s = min(since, until) / fade_time if self._walking else 1.0
        return np.where(contact, min(max(s, 0.0), 1.0), 0.0)


def measured_history(
    ground: np.ndarray,
    feet: np.ndarray,
    foot_velocities: np.ndarray,
    radius: float,
    dt: float,
    seed1: np.ndarray,
    seed2: np.ndarray,
    depth: bool = True,
) -> None:
    """The desired-penetration history (56)-(57) a foot touching down starts from, as
    measured (``wbc.history_init = "measured"``), written to ``seed1`` (delta_{k-1}) and
    ``seed2`` (delta_{k-2}) [4]: delta_{k-1} is the depth of its sphere below the undeformed
    ground ``ground`` (a, b, c of z = a x + b y + c; 0 above it), delta_{k-2} that depth
    one tick earlier had it sunk at its current rate -n'v. So (56) starts at the foot's
    measured sinking rate, not at rest (the paper's zero history). ``depth=False``
    (``"rate"``): delta_{k-1} = 0, the rate alone (a depth below a plane fitted to the
    start pose is off by its fit's millimetres, kp times that on stiff ground)."""
    a, b, c = ground
    norm = math.sqrt(1.0 + a * a + b * b)
    n = np.array([-a, -b, 1.0]) / norm
    above = (feet[:, 2] - a * feet[:, 0] - b * feet[:, 1] - c) / norm
    np.maximum(radius - above, 0.0, out=seed1)
    if not depth:
        seed1[:] = 0.0
    np.subtract(seed1, -dt * (foot_velocities @ n), out=seed2)
