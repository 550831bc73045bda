"""Trajectory generation of Section IV-C: base height (18)-(19), footholds (20), step
height (21), cubic swing splines, orientations. Pure functions, arrays in and out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def step_height(nominal: float, delta_avg: float, gain: float, max_increase: float) -> float:
    """Commanded step height (21): ``h_bar + clip(gain * delta_avg, 0, delta_h_max)``.

    The paper's (21) is ``gain = 1``; the authors' code uses 0.5 (config
    ``planner.step_height_gain``).
    """
    return nominal + min(max(gain * delta_avg, 0.0), max_increase)


def base_height(
    nominal: float, height_max: float, delta: float, base_thickness: float, clearance: float
) -> float:
    """CoM height above the contact plane from the prioritised constraints (18)-(19).

    Start from the nominal height; raise it as far as needed for the clearance (19)
    ``h - delta - h_base/2 >= h_cl``; the kinematic limit (18) ``h <= h_max`` has the
    higher priority, so it caps the result.
    """
    h = max(nominal, clearance + delta + 0.5 * base_thickness)
    return min(h, height_max)


def foot_angles(nominal_xy_in_base: np.ndarray, angle: float) -> np.ndarray:
    """Angle of each foot about the heading in (20), from where the feet are at standing.

    Front-left ``+dg``, front-right ``-dg``, hind-left ``pi - dg``, hind-right
    ``-(pi - dg)``; front/hind and left/right are read from the signs of the standing
    foot positions in the base frame, so foot names and order do not matter.

    Args:
        nominal_xy_in_base: (n_feet, 2) standing foot positions in the base frame.
        angle: Delta-gamma [rad].
    """
    out = np.empty(len(nominal_xy_in_base))
    for i, (x, y) in enumerate(nominal_xy_in_base):
        base = angle if x >= 0.0 else math.pi - angle
        out[i] = base if y >= 0.0 else -base
    return out


def footholds_xy(zmp_xy: np.ndarray, yaw: float, radius: float, angles: np.ndarray) -> np.ndarray:
    """Footholds (20) around a ZMP: ``p_f = p_zmp + r [cos(yaw + g_f), sin(yaw + g_f)]``.

    (20) as printed has sign slips in the RF, LH and RH rows; this is the stance it
    describes, rotated by the commanded yaw: diagonal feet are symmetric about the ZMP, so
    the ZMP is the midpoint of every diagonal pair.
    """
    ang = yaw + angles
    return zmp_xy[None, :] + radius * np.column_stack([np.cos(ang), np.sin(ang)])


def cubic_coefficients(
    p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, duration: float
) -> np.ndarray:
    """Coefficients (4, ...) of the cubic with the given end positions and velocities.

    ``p(s) = c0 + c1 s + c2 s^2 + c3 s^3`` for ``s`` in [0, duration].
    """
    p0, v0, p1, v1 = (np.asarray(a, dtype=float) for a in (p0, v0, p1, v1))
    if duration <= 1e-9:
        return np.stack([p1, v1, np.zeros_like(p1), np.zeros_like(p1)])
    t = duration
    dp = p1 - p0
    c2 = (3.0 * dp - (2.0 * v0 + v1) * t) / t**2
    c3 = (-2.0 * dp + (v0 + v1) * t) / t**3
    return np.stack([p0, v0, c2, c3])


def cubic_evaluate(coef: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration of a cubic at ``s``."""
    c0, c1, c2, c3 = coef
    return (
        c0 + s * (c1 + s * (c2 + s * c3)),
        c1 + s * (2.0 * c2 + 3.0 * s * c3),
        2.0 * c2 + 6.0 * s * c3,
    )


# Layout of a swing's packed parameters (one float64 row, read by the sampling kernel):
# times, foothold xy, horizontal cubic x and y, start of the second vertical piece (inf if
# none), the two vertical cubics.
SWING_T_NOW, SWING_T_END, SWING_T_H_END, SWING_FX, SWING_FY = range(5)
SWING_HX, SWING_HY, SWING_T_V1, SWING_V0, SWING_V1 = 5, 9, 13, 14, 18
SWING_SIZE = 22


def _cubic(p0: float, v0: float, p1: float, v1: float, duration: float) -> tuple:
    """:func:`cubic_coefficients` of one coordinate, on scalars (the same arithmetic)."""
    if duration <= 1e-9:
        return p1, v1, 0.0, 0.0
    t = duration
    dp = p1 - p0
    c2 = (3.0 * dp - (2.0 * v0 + v1) * t) / t**2
    c3 = (-2.0 * dp + (v0 + v1) * t) / t**3
    return p0, v0, c2, c3


class SwingTrajectory:
    """Swing-foot trajectory of one footstep, re-planned from the current reference state.

    Horizontal: one cubic from the current reference (position, velocity) to the foothold
    with zero velocity, reached at ``horizontal_fraction`` of the swing and held after it
    (1: at touchdown). Vertical: lift to the apex with zero vertical
    velocity at mid-swing, then touchdown over the second half; the piece under way starts
    from the current reference, so position and velocity stay continuous across
    re-plans.

    The coefficients live in one packed row (``params``, layout ``SWING_*``) that
    :func:`sbip_planner.kernels.sample_feet` evaluates for a whole plan at once.
    """

    def __init__(
        self,
        t_now: float,
        t_lift: float,
        duration: float,
        position: np.ndarray,
        velocity: np.ndarray,
        foothold_xy: np.ndarray,
        z_apex: float,
        z_touchdown: float,
        vz_touchdown: float = 0.0,
        horizontal_fraction: float = 1.0,
        params: np.ndarray | None = None,
    ) -> None:
        """Args:
        t_now: time of the re-plan [s] (in [t_lift, t_lift + duration]).
        t_lift: lift-off time [s]; touchdown is at ``t_lift + duration``.
        duration: swing duration T_s [s].
        position, velocity: reference foot state at ``t_now`` (3,).
        foothold_xy: horizontal touchdown target (2,).
        z_apex: height at mid-swing [m] (world).
        z_touchdown: height at touchdown [m] (world).
        vz_touchdown: vertical velocity at touchdown [m/s].
        horizontal_fraction: part of the swing in which the foot reaches the foothold
            horizontally, in (0, 1].
        params: a (SWING_SIZE,) row to fill (a view into the planner's table), or None.
        """
        self.t_lift = t_lift
        self.t_mid = t_lift + 0.5 * duration
        self.t_end = t_lift + duration
        self.t_now = t_now
        self.z_apex = z_apex
        self.t_h_end = max(t_lift + horizontal_fraction * duration, t_now)
        # Python floats: the same IEEE arithmetic as on numpy scalars, several times faster.
        fx, fy = float(foothold_xy[0]), float(foothold_xy[1])
        px, py, pz = np.asarray(position, dtype=float)[:3].tolist()
        vx, vy, vz = np.asarray(velocity, dtype=float)[:3].tolist()
        t_h = self.t_h_end - t_now
        hx = _cubic(px, vx, fx, 0.0, t_h)
        hy = _cubic(py, vy, fy, 0.0, t_h)
        # Vertical pieces: (start time, coefficients), last piece ends at t_end.
        if t_now < self.t_mid:
            v0 = _cubic(pz, vz, z_apex, 0.0, self.t_mid - t_now)
            v1 = _cubic(z_apex, 0.0, z_touchdown, vz_touchdown, self.t_end - self.t_mid)
            t_v1 = self.t_mid
        else:
            v0 = _cubic(pz, vz, z_touchdown, vz_touchdown, self.t_end - t_now)
            v1 = (0.0, 0.0, 0.0, 0.0)
            t_v1 = math.inf
        row = np.empty(SWING_SIZE) if params is None else params
        row[:] = (t_now, self.t_end, self.t_h_end, fx, fy, *hx, *hy, t_v1, *v0, *v1)
        self.params = row
        self._z_touchdown = z_touchdown

    @property
    def foothold(self) -> np.ndarray:
        """Touchdown target (3,) [m]."""
        r = self.params
        return np.array([r[SWING_FX], r[SWING_FY], self._z_touchdown])

    @property
    def h_coef(self) -> np.ndarray:
        """Horizontal cubic coefficients (4, 2), in the time since ``t_now``."""
        r = self.params
        return np.column_stack((r[SWING_HX : SWING_HX + 4], r[SWING_HY : SWING_HY + 4]))

    @property
    def v_pieces(self) -> list[tuple[float, np.ndarray]]:
        """Vertical pieces: (start time, coefficients (4,))."""
        r = self.params
        pieces = [(self.t_now, r[SWING_V0 : SWING_V0 + 4].copy())]
        if r[SWING_T_V1] != math.inf:
            pieces.append((float(r[SWING_T_V1]), r[SWING_V1 : SWING_V1 + 4].copy()))
        return pieces

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Foot position, velocity, acceleration (world) at ``t`` (clamped to the swing)."""
        pos, vel, acc = np.empty(3), np.empty(3), np.empty(3)
        evaluate_swing(self.params.tolist(), t, pos, vel, acc)
        return pos, vel, acc


def evaluate_swing(
    r: np.ndarray | list[float], t: float, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray
) -> None:
    """Evaluate the packed swing ``r`` at ``t`` into ``pos``, ``vel``, ``acc`` (3,).

    The reference the compiled kernel is tested against: clamp to the swing, hold the
    foothold after ``t_h_end``, otherwise the cubic of :func:`cubic_evaluate` (same
    operation order).
    """
    t_now = r[SWING_T_NOW]
    t = min(max(t, t_now), r[SWING_T_END])
    if t >= r[SWING_T_H_END]:  # at the foothold horizontally: hold it
        pos[0], pos[1] = r[SWING_FX], r[SWING_FY]
        vel[0] = vel[1] = acc[0] = acc[1] = 0.0
    else:
        s = t - t_now
        for i, o in ((0, SWING_HX), (1, SWING_HY)):
            c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
            pos[i] = c0 + s * (c1 + s * (c2 + s * c3))
            vel[i] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
            acc[i] = 2.0 * c2 + 6.0 * s * c3
    if t >= r[SWING_T_V1]:
        o, s = SWING_V1, t - r[SWING_T_V1]
    else:
        o, s = SWING_V0, t - t_now
    c0, c1, c2, c3 = r[o], r[o + 1], r[o + 2], r[o + 3]
    pos[2] = c0 + s * (c1 + s * (c2 + s * c3))
    vel[2] = c1 + s * (2.0 * c2 + 3.0 * s * c3)
    acc[2] = 2.0 * c2 + 6.0 * s * c3


def quaternion_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion x y z w of a rotation matrix (w >= 0)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array(
            [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
        )
    else:
        i = int(np.argmax([r[0, 0], r[1, 1], r[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    if q[3] < 0.0:
        q = -q
    return q / np.linalg.norm(q)


def base_rotation(yaw: float, normal: np.ndarray | None = None) -> np.ndarray:
    """Base orientation: yaw about the world z, or aligned to a terrain normal.

    With a normal, the base z axis is the normal and the x axis is the heading
    ``[cos yaw, sin yaw, 0]`` projected onto the plane.
    """
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    if normal is None:
        z = np.array([0.0, 0.0, 1.0])
    else:
        z = normal / np.linalg.norm(normal)
    x = heading - heading.dot(z) * z
    x /= np.linalg.norm(x)
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    return np.column_stack([x, y, z])


def yaw_of(rotation: np.ndarray) -> float:
    """Yaw (heading angle about world z) of a rotation matrix."""
    return math.atan2(rotation[1, 0], rotation[0, 0])


def rotate_heading(v_heading: Sequence[float], yaw: float) -> np.ndarray:
    """Rotate a heading-frame horizontal vector into world x/y."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v_heading[0] - s * v_heading[1], s * v_heading[0] + c * v_heading[1]])
