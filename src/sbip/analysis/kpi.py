"""Key performance indicators of a run (paper Section VI-A, eqs. (60)-(63)), pure numpy.

Arrays in, numbers out: reading a recording and aligning its streams on one time base is
the caller's job. All arrays share the first axis (N samples at times ``t``).

What is computed over the window (from the first non-zero command, the robot stands
before, to the end; both ends configurable):

- ``h_rmse``, ``l_rmse`` (60)-(61): the measured base velocity projected on the heading
  and lateral directions of the base yaw, against the commanded vx, vy (which are given
  in that heading frame).
- ``slip`` (62): ``sum_f sum_i c_f,i |v_f,i,hor| dt_i`` [m] with the world-horizontal
  foot velocity; ``slip_per_m``: slip per metre travelled.
- ``cot_paper`` (63) as printed: ``sum_i v_hor,i . v_des,i / |v_des,i|`` over
  ``sum_i |tau_i|^2`` [m s^-1 N^-2 m^-2], i.e. progress per unit squared torque, higher
  is better (the inverse sense of a cost of transport). Samples whose command is zero are
  left out of both sums (the direction of a zero command is undefined).
- ``cot_mech``: the conventional mechanical cost of transport
  ``sum_i sum_j |tau_ij qdot_ij| dt_i / (m g d)`` (no energy recovered between joints),
  and ``cot_mech_net`` with ``|tau_i . qdot_i|`` (joints may exchange energy); both
  dimensionless, lower is better; ``d`` is the distance travelled.
- ``distance`` = ``sum_i |v_hor,i| dt_i`` (path length of the base) [m], ``progress`` =
  ``sum_i v_hor,i . v_des,i / |v_des,i| dt_i`` [m] along the command, ``mean_speed`` =
  distance / duration [m/s].

Over the whole recording: ``fell`` (1.0 if the base or a leg other than a foot ever
touched the ground, or a ``fallen`` flag was set, else 0.0; NaN when no fall flags are
given: unknown, never 0), ``fall_time`` [s] (first such sample, NaN if none) and
``cmd_speed_at_fall`` [m/s] (NaN if none; Table IV's "velocity reached"). ``fall_source``
names where the flags came from (``"truth"``: the emulator's contacts, ``"state"``: the
measured state, ``sbip.analysis.falls``; ``"estimate"``: the same on ``state/estimate`` for a
backend without motion capture; None: unknown).

Integrals use each sample's hold time ``dt_i = t_{i+1} - t_i`` (0 for the last sample),
so a quantity constant over ``[t_a, t_b]`` integrates to exactly ``value * (t_b - t_a)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sbip.analysis.rotations import yaw_from_quaternion

GRAVITY = 9.81  # [m/s^2]


def heading_lateral(
    base_velocity_world: np.ndarray, yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world velocities [N, 3] on the heading (cos, sin) and lateral (-sin, cos)
    directions of ``yaw`` [N]; return (v_h [N], v_l [N])."""
    v = np.asarray(base_velocity_world, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    return c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]


def rmse(values: np.ndarray, reference: np.ndarray) -> float:
    """Root mean square of ``values - reference`` (NaN for no samples)."""
    e = np.asarray(values, dtype=float) - np.asarray(reference, dtype=float)
    return float(np.sqrt(np.mean(e * e))) if e.size else math.nan


def hold_times(t: np.ndarray) -> np.ndarray:
    """Per-sample hold time ``t_{i+1} - t_i`` [N] (0 for the last sample)."""
    t = np.asarray(t, dtype=float)
    dt = np.zeros_like(t)
    dt[:-1] = np.diff(t)
    if np.any(dt < 0):
        raise ValueError("sample times must be non-decreasing")
    return dt


def command_start_time(
    t: np.ndarray, cmd_vx: np.ndarray, cmd_vy: np.ndarray, threshold: float = 1e-9
) -> float:
    """Time of the first sample whose commanded speed exceeds ``threshold`` (NaN if never)."""
    moving = np.hypot(cmd_vx, cmd_vy) > threshold
    return float(t[np.argmax(moving)]) if moving.any() else math.nan


def slip(foot_velocities: np.ndarray, foot_contact: np.ndarray, dt: np.ndarray) -> float:
    """Slip (62): ``sum_f sum_i c_f,i |v_f,i,hor| dt_i`` [m].

    Args:
        foot_velocities: [N, F, 3] world foot velocities.
        foot_contact: [N, F] contact flags.
        dt: [N] hold times.
    """
    speed = np.hypot(foot_velocities[..., 0], foot_velocities[..., 1])
    return float(np.sum(np.asarray(foot_contact, dtype=float) * speed * dt[:, None]))


def cot_paper(v_hor_along_cmd: np.ndarray, tau: np.ndarray) -> float:
    """CoT (63) as printed: ``sum_i v_hor,i . v_des,i / |v_des,i|`` / ``sum_i |tau_i|^2``.

    Args:
        v_hor_along_cmd: [n] horizontal base velocity projected on the command direction,
            only the samples with a non-zero command.
        tau: [n, J] joint torques of the same samples.
    """
    den = float(np.sum(np.asarray(tau, dtype=float) ** 2))
    return float(np.sum(v_hor_along_cmd)) / den if den > 0 else math.nan


def mechanical_energy(
    tau: np.ndarray, joint_velocities: np.ndarray, dt: np.ndarray, per_joint: bool = True
) -> float:
    """Mechanical energy [J]: ``sum_i sum_j |tau_ij qdot_ij| dt_i`` (``per_joint``), or
    ``sum_i |tau_i . qdot_i| dt_i`` (joints may exchange energy)."""
    power = np.asarray(tau, dtype=float) * np.asarray(joint_velocities, dtype=float)
    per_sample = np.abs(power).sum(axis=1) if per_joint else np.abs(power.sum(axis=1))
    return float(np.sum(per_sample * dt))


def first_contact_time(t: np.ndarray, *flags: np.ndarray | None) -> float:
    """Time of the first sample where any of ``flags`` [N] is true (NaN if none)."""
    hit = np.zeros(len(t), dtype=bool)
    for f in flags:
        if f is not None:
            hit |= np.asarray(f, dtype=bool)
    return float(t[np.argmax(hit)]) if hit.any() else math.nan


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else math.nan


def _check(name: str, array: np.ndarray, shape: tuple) -> np.ndarray:
    a = np.asarray(array)
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        raise ValueError(f"{name}: shape {a.shape}, expected {shape} (None: any)")
    return a


class _Samples(NamedTuple):
    """The per-sample inputs of :func:`compute_kpis`, checked, as float arrays (contacts bool)."""

    v: np.ndarray  # [N, 3] base velocity, world
    cmd_vx: np.ndarray  # [N]
    cmd_vy: np.ndarray  # [N]
    feet_v: np.ndarray  # [N, F, 3]
    feet_c: np.ndarray  # [N, F]
    tau: np.ndarray  # [N, J]
    qd: np.ndarray  # [N, J]
    yaw: np.ndarray  # [N]
    fall_known: bool  # any fall flags given


def _checked_samples(
    n: int,
    base_velocity_world: np.ndarray,
    cmd_vx: np.ndarray,
    cmd_vy: np.ndarray,
    foot_velocities: np.ndarray,
    foot_contact: np.ndarray,
    tau: np.ndarray,
    joint_velocities: np.ndarray,
    base_yaw: np.ndarray | None,
    base_quaternion: np.ndarray | None,
    fall_flags: dict[str, np.ndarray | None],
) -> _Samples:
    """The inputs with their shapes checked against ``n`` samples (the fall flags too);
    the yaw from ``base_quaternion`` when ``base_yaw`` is not given."""
    v = _check("base_velocity_world", base_velocity_world, (n, 3)).astype(float)
    cmd_vx = _check("cmd_vx", cmd_vx, (n,)).astype(float)
    cmd_vy = _check("cmd_vy", cmd_vy, (n,)).astype(float)
    feet_v = _check("foot_velocities", foot_velocities, (n, None, 3)).astype(float)
    feet_c = _check("foot_contact", foot_contact, (n, feet_v.shape[1])).astype(bool)
    tau = _check("tau", tau, (n, None)).astype(float)
    qd = _check("joint_velocities", joint_velocities, (n, tau.shape[1])).astype(float)
    if base_yaw is None:
        if base_quaternion is None:
            raise ValueError("give base_yaw or base_quaternion")
        base_yaw = yaw_from_quaternion(_check("base_quaternion", base_quaternion, (n, 4)))
    yaw = _check("base_yaw", base_yaw, (n,)).astype(float)
    for name, flags in fall_flags.items():
        if flags is not None:
            _check(name, flags, (n,))
    fall_known = any(flags is not None for flags in fall_flags.values())
    return _Samples(v, cmd_vx, cmd_vy, feet_v, feet_c, tau, qd, yaw, fall_known)


def _window(
    t: np.ndarray,
    s: _Samples,
    t_start: float | None,
    t_end: float | None,
    start_delay: float,
    command_threshold: float,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The samples scored (mask [N]), their hold times [n] and the window's ends [s]."""
    dt_all = hold_times(t)
    if t_start is None:
        t_start = command_start_time(t, s.cmd_vx, s.cmd_vy, command_threshold) + start_delay
        if math.isnan(t_start):
            raise ValueError("the command is zero throughout: give t_start")
    if t_end is None:
        t_end = float(t[-1])
    window = (t >= t_start) & (t <= t_end)
    if not window.any():
        raise ValueError(f"no samples in the window [{t_start}, {t_end}] s")
    dt = dt_all[window]
    # The last window sample holds until t_end, not beyond.
    idx = np.flatnonzero(window)
    dt[-1] = max(0.0, min(dt[-1], t_end - t[idx[-1]]))
    return window, dt, t_start, t_end


def _window_kpis(
    s: _Samples,
    window: np.ndarray,
    dt: np.ndarray,
    mass: float,
    gravity: float,
    command_threshold: float,
) -> dict[str, float]:
    """The KPIs of the window: tracking (60)-(61), slip (62), CoT (63), the mechanical
    costs, distance, progress, mean speed and duration."""
    v_w, yaw_w = s.v[window], s.yaw[window]
    vx_w, vy_w = s.cmd_vx[window], s.cmd_vy[window]
    v_h, v_l = heading_lateral(v_w, yaw_w)
    speed_cmd = np.hypot(vx_w, vy_w)
    moving = speed_cmd > command_threshold
    # v_hor . v_des / |v_des| in the heading frame (rotation keeps dot products).
    along = (v_h[moving] * vx_w[moving] + v_l[moving] * vy_w[moving]) / speed_cmd[moving]

    distance = float(np.sum(np.hypot(v_w[:, 0], v_w[:, 1]) * dt))
    duration = float(np.sum(dt))
    slip_m = slip(s.feet_v[window], s.feet_c[window], dt)
    weight_distance = mass * gravity * distance
    tau_w, qd_w = s.tau[window], s.qd[window]
    return {
        "h_rmse": rmse(v_h, vx_w),
        "l_rmse": rmse(v_l, vy_w),
        "slip": slip_m,
        "slip_per_m": _ratio(slip_m, distance),
        "cot_paper": cot_paper(along, tau_w[moving]),
        "cot_mech": _ratio(mechanical_energy(tau_w, qd_w, dt), weight_distance),
        "cot_mech_net": _ratio(mechanical_energy(tau_w, qd_w, dt, False), weight_distance),
        "distance": distance,
        "progress": float(np.sum(along * dt[moving])),
        "mean_speed": _ratio(distance, duration),
        "duration": duration,
    }


def _fall(
    t: np.ndarray, cmd_vx: np.ndarray, cmd_vy: np.ndarray, *flags: np.ndarray | None
) -> tuple[float, float]:
    """Time of the first fall flag [s] and the commanded speed then [m/s] (NaN: no fall)."""
    fall_time = first_contact_time(t, *flags)
    if math.isnan(fall_time):
        return fall_time, math.nan
    k = int(np.searchsorted(t, fall_time))
    return fall_time, float(np.hypot(cmd_vx[k], cmd_vy[k]))


def compute_kpis(
    t: np.ndarray,
    base_velocity_world: np.ndarray,
    cmd_vx: np.ndarray,
    cmd_vy: np.ndarray,
    foot_velocities: np.ndarray,
    foot_contact: np.ndarray,
    tau: np.ndarray,
    joint_velocities: np.ndarray,
    mass: float,
    *,
    base_yaw: np.ndarray | None = None,
    base_quaternion: np.ndarray | None = None,
    base_contact: np.ndarray | None = None,
    leg_contact: np.ndarray | None = None,
    fallen: np.ndarray | None = None,
    fall_source: str | None = None,
    t_start: float | None = None,
    t_end: float | None = None,
    start_delay: float = 0.0,
    command_threshold: float = 1e-9,
    gravity: float = GRAVITY,
) -> dict[str, float | str | None]:
    """All KPIs of one run (see the module docstring for the definitions).

    Args:
        t: [N] sample times [s], non-decreasing.
        base_velocity_world: [N, 3] base linear velocity, world frame [m/s].
        cmd_vx, cmd_vy: [N] commanded velocity in the heading frame [m/s].
        foot_velocities: [N, F, 3] world foot velocities [m/s].
        foot_contact: [N, F] foot contact flags.
        tau: [N, J] joint torques [N m].
        joint_velocities: [N, J] joint velocities [rad/s].
        mass: robot mass [kg].
        base_yaw: [N] base yaw [rad]; or give ``base_quaternion`` [N, 4] x y z w.
        base_contact, leg_contact: [N] flags of base / non-foot leg contact (falls).
        fallen: [N] flags of a fallen state from another detector (``sbip.analysis.falls``).
        fall_source: where the fall flags come from (returned as ``fall_source``).
        t_start: window start [s]; None: the first non-zero command (+ ``start_delay``).
        t_end: window end [s]; None: the last sample.
        start_delay: [s] added to the automatic start (e.g. to skip the gait start).
        command_threshold: [m/s] a command slower than this counts as zero.
        gravity: [m/s^2].

    Returns:
        Dict of floats: h_rmse, l_rmse, slip, slip_per_m, cot_paper, cot_mech,
        cot_mech_net, distance, progress, mean_speed, duration, t_start, t_end, n_samples,
        fell, fall_time, cmd_speed_at_fall (floats), fall_source (str or None).

    Raises:
        ValueError: inconsistent shapes, no yaw source, or an empty window.
    """
    t = np.asarray(t, dtype=float)
    flags = {"base_contact": base_contact, "leg_contact": leg_contact, "fallen": fallen}
    s = _checked_samples(
        len(t),
        base_velocity_world,
        cmd_vx,
        cmd_vy,
        foot_velocities,
        foot_contact,
        tau,
        joint_velocities,
        base_yaw,
        base_quaternion,
        flags,
    )
    window, dt, t_start, t_end = _window(t, s, t_start, t_end, start_delay, command_threshold)
    fall_time, cmd_at_fall = _fall(t, s.cmd_vx, s.cmd_vy, *flags.values())
    return {
        **_window_kpis(s, window, dt, mass, gravity, command_threshold),
        "t_start": float(t_start),
        "t_end": float(t_end),
        "n_samples": float(window.sum()),
        "fell": (0.0 if math.isnan(fall_time) else 1.0) if s.fall_known else math.nan,
        "fall_time": fall_time,
        "cmd_speed_at_fall": cmd_at_fall,
        "fall_source": fall_source if s.fall_known else None,
    }
