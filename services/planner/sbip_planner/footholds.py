"""Footholds (20) of a step: where each foot lands next, around the MPC's ZMPs."""

from __future__ import annotations

import numpy as np

from sbip_planner.gait import TrotGait
from sbip_planner.params import PlannerParams


class Footholds:
    """Touchdown targets of the feet, frozen late in a swing.

    Each foot lands at the end of the footstep in which it next swings, ``foothold_radius``
    from the ZMP of the footstep after it at its angle (20), rotated by the yaw command at
    touchdown, ``touchdown_depth`` below the foot-centre plane. A swinging foot's target
    stops following the MPC from ``foothold_freeze_phase`` on (a late change could ask for
    a jump): the targets frozen so far are held until the next footstep.

    Args:
        p: the planner's settings.
        gait: the planner's gait (its schedule is read, never changed).
        foot_angles: each foot's angle of (20) in the base frame [n_feet].
    """

    def __init__(self, p: PlannerParams, gait: TrotGait, foot_angles: np.ndarray) -> None:
        self.p = p
        self.gait = gait
        self.foot_angles = foot_angles
        self.n_feet = len(foot_angles)
        self._frozen: dict[int, np.ndarray] = {}

    def new_footstep(self) -> None:
        """Forget the frozen targets (a new footstep, or a new run)."""
        self._frozen.clear()

    def plan(
        self,
        t: float,
        t0: float,
        zmp: np.ndarray,
        yaw_cmd: float,
        yaw_rate: float,
        centres: np.ndarray,
        swing_now: tuple[int, ...],
    ) -> np.ndarray:
        """Footholds [n_feet, 3] at ``t`` [s] in the footstep started at ``t0``.

        Args:
            zmp: the MPC's ZMPs of the current and next footsteps [horizon + 1, 2].
            yaw_cmd: the yaw command at ``t`` [rad]; ``yaw_rate`` its rate [rad/s].
            centres: the plane of the foot-sphere centres (the terrain belief's).
            swing_now: the feet in the air now.
        """
        p, nf = self.p, self.n_feet
        next_swing = [-1] * nf
        for j in range(p.horizon + 1):
            pair = self.gait.swing_pair_at(t0 + (j + 0.5) * p.swing_duration)
            if pair is None:
                continue
            for f in pair:
                if next_swing[f] < 0:
                    next_swing[f] = j
        i_zmp = [1] * nf
        yaw_land = np.empty(nf)
        for f in range(nf):
            j = next_swing[f]
            if j < 0:  # standing with no step scheduled: the stance (20) around u_1
                t_land = t
            else:
                i_zmp[f], t_land = min(j + 1, p.horizon), t0 + (j + 1) * p.swing_duration
            yaw_land[f] = yaw_cmd + yaw_rate * (t_land - t)
        ang = yaw_land + self.foot_angles
        circle = np.empty((nf, 2))
        circle[:, 0] = np.cos(ang)
        circle[:, 1] = np.sin(ang)
        xy = zmp[i_zmp] + p.foothold_radius * circle
        footholds = np.empty((nf, 3))
        footholds[:, :2] = xy
        footholds[:, 2] = (
            centres[0] * xy[:, 0] + centres[1] * xy[:, 1] + centres[2] - p.touchdown_depth
        )
        phase_now = self.gait.phase(t)
        frozen = self._frozen
        for f in swing_now:
            if phase_now >= p.foothold_freeze_phase and f in frozen:
                footholds[f] = frozen[f]
            else:
                frozen[f] = footholds[f].copy()
        return footholds
