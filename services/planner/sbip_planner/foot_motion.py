"""Where each foot stands and how it swings: the stance positions latched each footstep,
the swing splines under way (re-planned every tick) and the feet sampled on the plan."""

from __future__ import annotations

import numpy as np

from sbip_planner import kernels
from sbip_planner.params import PlannerParams
from sbip_planner.terrain_belief import TerrainBelief
from sbip_planner.trajectory import SWING_SIZE, SwingTrajectory


class FootMotion:
    """The feet of the plan, between ticks and over the samples.

    Attributes:
        stance: each foot's position [n_feet, 3] when it was last in stance at the start
            of a footstep (all feet at the first tick).
        lift_off: the feet at the start of the current footstep [n_feet, 3].
    """

    def __init__(self, p: PlannerParams, n_feet: int) -> None:
        self.p = p
        self.n_feet = n_feet
        # Workspaces reused every tick (nothing returned or kept refers to them).
        self._swing_table = np.zeros((n_feet, SWING_SIZE))  # the swings under way, packed
        self._next_table = np.zeros((n_feet, SWING_SIZE))  # the next footstep's, per plan
        self._stance_later = np.empty((n_feet, 3))
        self.reset()

    def reset(self) -> None:
        """Forget the feet of a previous run."""
        self.stance = np.zeros((self.n_feet, 3))
        self.lift_off = np.zeros((self.n_feet, 3))
        self._swing: dict[int, SwingTrajectory] = {}

    def new_footstep(self, feet: np.ndarray, contact_now: np.ndarray) -> None:
        """At the start of a footstep: latch the stance feet and the lift-off positions of
        ``feet`` [n_feet, 3]; the swings of the last footstep are over."""
        self.stance[contact_now] = feet[contact_now]
        self._swing.clear()
        self.lift_off = feet.copy()

    def replan(
        self,
        t: float,
        t0: float,
        footholds: np.ndarray,
        belief: TerrainBelief,
        swing_now: tuple[int, ...],
    ) -> None:
        """Swing splines of the feet in the air now, re-planned from the reference state."""
        for f in swing_now:
            if f in self._swing:
                pos, vel = np.empty(3), np.empty(3)
                kernels.evaluate_swing_compiled(
                    self._swing_table[f], float(t), pos, vel, np.empty(3)
                )
            else:
                pos, vel = self.lift_off[f], np.zeros(3)
            self._swing[f] = self._make_swing(
                t, t0, pos, vel, footholds[f], belief.centres, belief.h_step,
                self._swing_table[f],
            )  # fmt: skip

    def sample(
        self,
        ts: np.ndarray,
        j: np.ndarray,
        contact: np.ndarray,
        t0: float,
        footholds: np.ndarray,
        belief: TerrainBelief,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Foot positions, velocities, accelerations at the samples ``ts`` [n, n_feet, 3]
        (``j``: each sample's footstep after the current one, ``contact`` the schedule's
        flags). A foot swinging now stands on its foothold in later footsteps; the next
        swing of a foot lifts off at the start of the first later footstep it swings in."""
        p, nf = self.p, self.n_feet
        n = ts.size
        later = j != 0
        stance_later = self._stance_later
        swinging = self._swing
        for f in range(nf):
            stance_later[f] = footholds[f] if f in swinging else self.stance[f]
        if later.any():
            swing_later = later[:, None] & ~contact
            for f in range(nf):
                ks = np.flatnonzero(swing_later[:, f])
                if ks.size:
                    t_lift = t0 + int(j[ks[0]]) * p.swing_duration
                    self._make_swing(
                        t_lift, t_lift, stance_later[f], np.zeros(3), footholds[f],
                        belief.centres, belief.h_step, self._next_table[f],
                    )  # fmt: skip
        fp = np.empty((n, nf, 3))
        fv = np.empty((n, nf, 3))
        fa = np.empty((n, nf, 3))
        kernels.sample_feet(
            ts, later, contact, self.stance, stance_later, self._swing_table,
            self._next_table, fp, fv, fa,
        )  # fmt: skip
        return fp, fv, fa

    def _make_swing(
        self,
        t: float,
        t_lift: float,
        pos: np.ndarray,
        vel: np.ndarray,
        foothold: np.ndarray,
        centres: np.ndarray,
        h_step: float,
        params: np.ndarray | None = None,
    ) -> SwingTrajectory:
        """A swing from ``pos``, ``vel`` at ``t`` (lifted off at ``t_lift``) to
        ``foothold``, its apex ``h_step`` above the centre plane at mid-way; packed into
        ``params`` (a table row) when given."""
        p = self.p
        mid_x = 0.5 * (pos[0] + foothold[0])
        mid_y = 0.5 * (pos[1] + foothold[1])
        z_apex = centres[0] * mid_x + centres[1] * mid_y + centres[2] + h_step
        return SwingTrajectory(
            t,
            t_lift,
            p.swing_duration,
            pos,
            vel,
            foothold[:2],
            z_apex,
            foothold[2],
            -p.touchdown_velocity,
            p.swing_horizontal_fraction,
            params,
        )
